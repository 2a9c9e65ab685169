"""Screenshots of gg-data label for docs/labelling.md: every screen of the workflow, taken in
Debian's Chromium (headless, 1400x900) on synthetic captures, through the server as
`gg-data label` runs it (model loaded at start). Run: .venv/bin/python docs/figures/label_screens.py"""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import numpy as np  # noqa: E402

OUT = ROOT / "docs" / "img"


def main():
    from browser import browser, drag, draw_object, img, serve_app

    from goalgrasp_data.label.app import create_app
    from goalgrasp_data.rcv.labels import LEVELS, labels_json_from_gt
    from goalgrasp_data.scene.capture_io import read_capture
    from goalgrasp_data.synth.runner import run_synth

    tmp = Path(tempfile.mkdtemp(prefix="label_screens_"))
    caps = tmp / "caps"
    run_synth(caps, 3, seed=21, mix=(("multi", 1.0),), progress=False)
    cid = "scene_000000"
    gt = labels_json_from_gt(read_capture(caps / cid), np.random.default_rng(0))
    OUT.mkdir(parents=True, exist_ok=True)
    shots = []

    def shot(page, name):
        page.wait_for_timeout(150)
        page.screenshot(path=str(OUT / f"label_{name}.png"))
        shots.append(name)

    app = create_app(caps, preload_model=True)
    with serve_app(app) as url, browser(tmp / "chromium") as ctx:
        page = ctx.new_page()
        page.set_viewport_size({"width": 1400, "height": 900})
        page.goto(f"{url}/#{cid}")
        page.wait_for_function("window.gg && window.gg.ready")
        shot(page, "1_start")
        objs = sorted(gt["objects"], key=lambda o: -(o["front"][2] - o["front"][0]))
        o = objs[0]
        page.select_option("#class", str(page.evaluate(f"gg.state().config.classes.indexOf('{o['category']}')")))
        u0, v0, u1, v1 = o["front"]
        drag(page, img(page, u0, v0), img(page, u1, v1))
        page.wait_for_function("gg.state().cross && gg.state().cross.level === 1")
        shot(page, "2_front_box_level1_views")
        page.keyboard.press("Escape")
        page.keyboard.press("Control+z")
        page.evaluate("gg.idle()")
        for ob in objs[:3]:
            page.keyboard.press("Escape")
            draw_object(page, ob, LEVELS)
        # fix the classes to the true ones through the class list (an edit like any other)
        for i, ob in enumerate(objs[:3]):
            page.click(f"#objects li:nth-child({i + 1})")
            page.select_option("#class", str(page.evaluate(f"gg.state().config.classes.indexOf('{ob['category']}')")))
        page.evaluate("gg.idle()")
        page.click("#objects li:nth-child(1)")
        page.click("#level-tabs button:nth-child(2)")
        page.wait_for_function("gg.state().cross && gg.state().cross.level === 2")
        shot(page, "3_level2_and_wireframes")
        # the class picker: every class by a few letters of its name
        page.keyboard.press("c")
        page.keyboard.type("cyl")
        shot(page, "6_class_picker")
        page.keyboard.press("Escape")
        page.keyboard.press("n")
        page.wait_for_function("gg.state().cid === 'scene_000001' && gg.doc() !== null")
        page.keyboard.press("m")
        page.wait_for_function("document.getElementById('model-progress').textContent.includes('·')")
        shot(page, "4a_model_running")
        page.wait_for_function("gg.state().suggestions.length > 0 && !gg.state().suggesting", timeout=120000)
        shot(page, "4_model_suggestions")
        page.keyboard.press("a")
        page.wait_for_function("gg.doc().objects.length === 1")
        page.evaluate("gg.idle()")
        b = ctx.new_page()
        b.set_viewport_size({"width": 1400, "height": 900})
        b.goto(f"{url}/#scene_000001")
        b.wait_for_function("window.gg && window.gg.ready")
        page.keyboard.press("r")
        page.evaluate("gg.idle()")
        b.keyboard.press("r")                     # tab b is behind: its save is refused, it reloads
        b.evaluate("gg.idle()")
        shot(b, "5_two_tabs_conflict")
        b.close()
        # an image whose labels.json holds NaN: the banner and the canvas say which file and what to do
        doc = labels_json_from_gt(read_capture(caps / "scene_000002"), np.random.default_rng(0))
        doc["objects"][0]["levels"][0]["top"][2] = float("nan")
        (caps / "scene_000002" / "labels.json").write_text(json.dumps(doc))
        page.evaluate("location.hash = '#scene_000002'")
        page.wait_for_function("gg.state().cid === 'scene_000002' && gg.state().openError")
        shot(page, "7_unreadable_labels")
    shutil.rmtree(tmp, ignore_errors=True)
    print("wrote " + ", ".join(f"docs/img/label_{s}.png" for s in shots))


if __name__ == "__main__":
    main()
