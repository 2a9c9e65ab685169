"""gg-data label in a real browser: Debian's Chromium, headless, driven by Playwright, against the
real server on a free port. Draw on the RGB view, see the projections, label both levels, reload,
undo / redo, shortcuts, model pre-labels, two tabs, and export YOLO then train a detector on it."""

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from browser import browser, chromium_path, drag, draw_object, img, serve_app  # noqa: E402

from goalgrasp_data.geometry import Box3D, box_iou_3d  # noqa: E402
from goalgrasp_data.label.app import create_app  # noqa: E402
from goalgrasp_data.rcv.labels import LEVELS, labels_json_from_gt  # noqa: E402
from goalgrasp_data.scene.capture_io import read_capture  # noqa: E402
from goalgrasp_data.synth.runner import run_synth  # noqa: E402

pytestmark = pytest.mark.slow
if chromium_path() is None:
    pytest.fail("Debian's chromium is needed for the browser tests: run `make system-deps` (as root) or "
                "`sudo apt-get install chromium`", pytrace=False)


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    root = tmp_path_factory.mktemp("label_browser")
    caps = root / "caps"
    run_synth(caps, 3, seed=21, mix=(("multi", 1.0),))
    gt = {cid: labels_json_from_gt(read_capture(caps / cid), np.random.default_rng(0)) for cid in
          ("scene_000000", "scene_000001", "scene_000002")}
    for cid in gt:                                  # the tool sees them as real, unlabelled captures
        (caps / cid / "gt.json").rename(root / f"{cid}.gt.json")
    app = create_app(caps)
    with serve_app(app) as url, browser(root / "chromium") as ctx:
        yield {"url": url, "ctx": ctx, "caps": caps, "gt": gt, "root": root}


def open_page(s, cid):
    page = s["ctx"].new_page()
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"{s['url']}/#{cid}")
    page.wait_for_function("window.gg && window.gg.ready")
    page.errors = errors
    return page


def on_disk(s, cid):
    p = s["caps"] / cid / "labels.json"
    return json.loads(p.read_text()) if p.exists() else None


def test_label_an_image_in_the_browser(session):
    s, cid = session, "scene_000000"
    page = open_page(s, cid)
    o = s["gt"][cid]["objects"][0]
    draw_object(page, o, LEVELS)
    saved = on_disk(s, cid)
    assert saved["revision"] >= 3 and len(saved["objects"]) == 1
    got = saved["objects"][0]
    assert got["category"] == page.evaluate("gg.state().config.classes[0]") and got["source"] == "human"
    assert len(got["levels"]) == LEVELS
    # the 3D box the mouse drew is the object's (ground truth kept out of the tool's sight)
    b = Box3D.from_dict(got["box_table"])
    tb = read_gt_box(s, cid, o["id"])
    assert box_iou_3d(([tb.center], [tb.size], [tb.R]), ([b.center], [b.size], [b.R]))[0, 0] > 0.75
    # the cross views zoom at the cursor and pan; the boxes drawn in them stay where they are
    page.click("#level-tabs button:nth-child(1)")
    page.wait_for_function("gg.state().cross && gg.state().cross.level === 1")
    top_before = page.evaluate("gg.state().cross.top")
    p0 = page.evaluate("gg.viewToClient('top', 128, 128)")
    page.mouse.move(*page.evaluate("gg.viewToClient('top', 100, 100)"))
    page.mouse.wheel(0, -300)
    p1 = page.evaluate("gg.viewToClient('top', 128, 128)")
    drag(page, p1, [p1[0] + 20, p1[1]], button="right")
    p2 = page.evaluate("gg.viewToClient('top', 128, 128)")
    assert p1 != p0 and abs(p2[0] - p1[0] - 20) < 1.5
    assert page.evaluate("gg.state().cross.top") == top_before
    # the box is drawn back on the image as a projected wireframe
    assert len(page.evaluate(f"gg.state().boxes[{got['id']}].wireframe.corners")) == 8
    # set the class of the selected object with a number key: an edit, saved
    page.keyboard.press("3")
    page.evaluate("gg.idle()")
    assert on_disk(s, cid)["objects"][0]["category"] == page.evaluate("gg.state().config.classes[2]")
    page.keyboard.press("Control+z")                                    # undo the class change
    page.evaluate("gg.idle()")
    assert on_disk(s, cid)["objects"][0]["category"] == got["category"]

    # a second box, then undo and redo it: the file follows every step
    o2 = s["gt"][cid]["objects"][1]
    page.keyboard.press("Escape")
    u0, v0, u1, v1 = o2["front"]
    drag(page, img(page, u0, v0), img(page, u1, v1))
    page.wait_for_function("gg.state().cross && gg.state().cross.level === 1")
    page.evaluate("gg.idle()")
    assert len(on_disk(s, cid)["objects"]) == 2
    page.keyboard.press("Control+z")
    page.evaluate("gg.idle()")
    assert len(on_disk(s, cid)["objects"]) == 1
    page.keyboard.press("Control+y")
    page.evaluate("gg.idle()")
    assert len(on_disk(s, cid)["objects"]) == 2
    page.click("#undo")
    page.evaluate("gg.idle()")
    assert len(on_disk(s, cid)["objects"]) == 1

    # delete with the key, undo it; mark reviewed with the key
    page.click("#objects li")
    page.keyboard.press("Delete")
    page.evaluate("gg.idle()")
    assert on_disk(s, cid)["objects"] == []
    page.keyboard.press("Control+z")
    page.keyboard.press("r")
    page.evaluate("gg.idle()")
    assert len(on_disk(s, cid)["objects"]) == 1 and on_disk(s, cid)["reviewed"] is True

    # reload: the labels are there, in the list and drawn
    page.reload()
    page.wait_for_function("window.gg && window.gg.ready")
    assert page.evaluate("gg.doc().objects.length") == 1
    assert page.locator("#objects li").count() == 1
    assert page.locator("#reviewed").is_checked()
    assert "labelled 1 / 3" in page.locator("#progress").inner_text()
    # zoom and pan change the view, not the labels
    c0 = img(page, 100, 100)
    page.mouse.move(*img(page, 320, 288))
    page.mouse.wheel(0, -400)
    c1 = img(page, 100, 100)
    drag(page, img(page, 320, 288), [img(page, 320, 288)[0] + 50, img(page, 320, 288)[1]], button="right")
    c2 = img(page, 100, 100)
    assert c1 != c0 and abs(c2[0] - c1[0] - 50) < 1
    page.keyboard.press("0")
    assert img(page, 100, 100) == pytest.approx(c0, abs=0.5)
    assert page.evaluate("gg.doc().objects.length") == 1

    # navigation shortcuts: next image, then next unlabelled (skips the labelled one)
    page.keyboard.press("n")
    page.wait_for_function("gg.state().cid === 'scene_000001'")
    page.keyboard.press("p")
    page.wait_for_function("gg.state().cid === 'scene_000000'")
    page.keyboard.press("u")
    page.wait_for_function("gg.state().cid === 'scene_000001'")
    # the shortcuts are on screen
    assert "next unlabelled image" in page.locator("#keys").inner_text()
    assert page.errors == []
    page.close()


def read_gt_box(s, cid, oid):
    from goalgrasp_data.scene.capture_io import read_gt

    return read_gt(s["root"] / f"{cid}.gt.json").by_id(oid).box_table


def test_model_pre_labels_accepted_with_one_key(session):
    s, cid = session, "scene_000001"
    page = open_page(s, cid)
    page.keyboard.press("m")
    page.wait_for_function("gg.state().suggestions.length > 0", timeout=120000)
    score = page.evaluate("gg.state().suggestions[0].score")
    assert "suggestion" in page.locator("#suggestions").inner_text()
    page.keyboard.press("a")
    page.wait_for_function("gg.doc().objects.length === 1")
    page.evaluate("gg.idle()")
    o = on_disk(s, cid)["objects"][0]
    assert o["source"] == "model" and o["score"] == pytest.approx(score) and len(o["levels"]) == LEVELS
    # editing a model box makes it a human label
    page.keyboard.press("3")
    page.evaluate("gg.idle()")
    o = on_disk(s, cid)["objects"][0]
    assert o["source"] == "human" and "score" not in o
    page.close()


def test_two_tabs_cannot_corrupt_the_labels(session):
    s, cid = session, "scene_000002"
    a, b = open_page(s, cid), open_page(s, cid)
    o = s["gt"][cid]["objects"][0]
    u0, v0, u1, v1 = o["front"]
    drag(a, img(a, u0, v0), img(a, u1, v1))                        # tab A adds a box and saves
    a.evaluate("gg.idle()")
    assert len(on_disk(s, cid)["objects"]) == 1
    b.keyboard.press("r")                                           # tab B, still on revision 0
    b.evaluate("gg.idle()")
    assert "another tab" in b.locator("#message").inner_text()
    assert b.evaluate("gg.doc().objects.length") == 1               # B now shows A's labels
    doc = on_disk(s, cid)
    assert len(doc["objects"]) == 1 and doc["reviewed"] is False   # A's save stands, whole
    b.keyboard.press("r")                                           # after the reload B can save
    b.evaluate("gg.idle()")
    assert on_disk(s, cid)["reviewed"] is True and len(on_disk(s, cid)["objects"]) == 1
    a.close()
    b.close()


def test_export_yolo_and_train_a_detector_on_it(session, tmp_path):
    s = session
    page = open_page(s, "scene_000000")
    page.click("#export-yolo")
    page.wait_for_function("gg.lastExport !== null")
    out = s["caps"].parent / page.evaluate("gg.lastExport.path")
    page.close()
    assert out.parent == s["caps"] / "exports" and (out / "data.yaml").is_file()
    n_labels = sum(len([ln for ln in p.read_text().splitlines() if ln]) for p in out.glob("labels/*/*.txt"))
    assert n_labels == sum(len(on_disk(s, c)["objects"]) for c in ("scene_000000", "scene_000001", "scene_000002"))

    from goalgrasp_data.rcv.train import setup_ultralytics

    setup_ultralytics()
    from ultralytics import YOLO

    res = YOLO("yolov8n.yaml").train(data=str(out / "data.yaml"), epochs=1, imgsz=64, batch=4, workers=0,
                                     device="cpu", plots=False, project=str(tmp_path / "runs"), name="rgb",
                                     exist_ok=True, verbose=False, amp=False)
    weights = Path(res.save_dir) / "weights" / "last.pt"
    assert weights.is_file()
    pred = YOLO(str(weights)).predict(str(next(out.glob("images/*/*.png"))), imgsz=64, verbose=False)
    assert len(pred) == 1 and pred[0].boxes is not None
    shutil.rmtree(tmp_path / "runs", ignore_errors=True)
