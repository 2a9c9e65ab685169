"""gg-data label with a user catalogue (pipelines/examples/my_objects.yaml) in a real browser
(Debian's Chromium, headless, Playwright): the class list is the catalogue's, a number key and the
type-to-filter picker set its classes, and labels.json holds them."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from browser import browser, chromium_path, drag, img, open_capture, serve_app  # noqa: E402

from goalgrasp_data.label.app import create_app  # noqa: E402
from goalgrasp_data.rcv.labels import labels_json_from_gt  # noqa: E402
from goalgrasp_data.resources import data_dir  # noqa: E402
from goalgrasp_data.scene.capture_io import read_capture  # noqa: E402
from goalgrasp_data.synth.catalogue import load_catalogue  # noqa: E402
from goalgrasp_data.synth.runner import run_synth  # noqa: E402

pytestmark = pytest.mark.slow
if chromium_path() is None:
    pytest.fail("Debian's chromium is needed for the browser tests: run `make system-deps` (as root) or "
                "`sudo apt-get install chromium`", pytrace=False)

MY_OBJECTS = data_dir("pipelines") / "examples" / "my_objects.yaml"


def test_label_with_the_classes_of_a_user_catalogue(tmp_path):
    caps = tmp_path / "caps"
    run_synth(caps, 1, seed=5, mix=(("multi", 1.0),), catalogue_path=MY_OBJECTS, progress=False)
    cid = "scene_000000"
    gt = labels_json_from_gt(read_capture(caps / cid), np.random.default_rng(0))
    (caps / cid / "gt.json").rename(tmp_path / "gt.json")          # an unlabelled capture to the tool
    mine = load_catalogue(MY_OBJECTS).names()
    app = create_app(caps, classes=mine)                           # what `gg-data label --catalogue` serves
    with browser(tmp_path / "chromium") as ctx, serve_app(app) as url:
        page, errors = open_capture(ctx, url, cid)
        assert page.evaluate("gg.state().config.classes") == mine
        o = gt["objects"][0]
        drag(page, img(page, *o["front"][:2]), img(page, *o["front"][2:]))
        page.wait_for_function("gg.state().cross && gg.state().cross.level === 1")
        page.evaluate("gg.idle()")

        def saved():
            return [x["category"] for x in json.loads((caps / cid / "labels.json").read_text())["objects"]]

        assert saved() == [mine[0]]
        page.click("#objects li")
        page.keyboard.press(str(mine.index("tuna_can") + 1))          # a number key picks a class
        page.evaluate("gg.idle()")
        assert saved() == ["tuna_can"]
        page.keyboard.press("c")                                       # type part of the name, Enter
        page.keyboard.type("must")
        assert page.locator("#class-matches li").all_inner_texts() == ["mustard_bottle"]
        page.keyboard.press("Enter")
        page.evaluate("gg.idle()")
        assert saved() == ["mustard_bottle"]
        # a class of the synthetic catalogue is not offered
        page.keyboard.press("c")
        page.keyboard.type("small_cyl")
        assert page.locator("#class-matches li").all_inner_texts() == []
        page.keyboard.press("Escape")
        assert errors == []
        page.close()


def test_an_image_of_another_catalogue_is_fixed_object_by_object(tmp_path):
    """A real capture labelled with the synthetic classes, opened under a user catalogue: a panel
    names the four objects outside it; re-classing one in the panel saves (the other three keep
    their classes), deleting one saves, and "every pen becomes" re-classes the rest."""
    import shutil

    caps = tmp_path / "caps"
    shutil.copytree(Path(__file__).parent / "data" / "real" / "arc_parallel_0", caps / "arc_parallel_0")
    mine = load_catalogue(MY_OBJECTS).names()
    app = create_app(caps, classes=mine)
    with browser(tmp_path / "chromium") as ctx, serve_app(app) as url:
        page, errors = open_capture(ctx, url, "arc_parallel_0")
        box = page.locator("#outside-box")
        assert box.is_visible() and "4 objects are not of this catalogue" in box.inner_text()
        assert page.locator("#outside-box li b").all_inner_texts() == ["pen", "screw", "pen", "jar"]

        def saved():
            return [o["category"] for o in json.loads((caps / "arc_parallel_0" / "labels.json").read_text())["objects"]]

        # moving the box of an object still outside the catalogue is refused (it changed, so it must
        # be valid): nothing saved, nothing to undo
        page.click("#objects li >> nth=0")
        page.wait_for_function("gg.state().cross && gg.state().sel === 1")
        f = page.evaluate("gg.doc().objects[0].front")
        drag(page, img(page, (f[0] + f[2]) / 2, (f[1] + f[3]) / 2), img(page, (f[0] + f[2]) / 2 + 6, (f[1] + f[3]) / 2))
        page.wait_for_function("document.getElementById('save-state').textContent === 'not saved'")
        assert "'pen' is not one of" in page.locator("#message").inner_text()
        assert page.locator("#undo").is_disabled() and page.evaluate("gg.doc().objects[0].front") == f
        page.locator("#outside-box li").nth(3).locator("select").select_option("mustard_bottle")
        page.evaluate("gg.idle()")
        assert saved() == ["pen", "screw", "pen", "mustard_bottle"]
        page.wait_for_function("document.querySelectorAll('#outside-box li').length === 3")
        page.locator("#outside-box li").nth(1).locator(".fix-delete").click()           # the screw
        page.evaluate("gg.idle()")
        assert saved() == ["pen", "pen", "mustard_bottle"]
        page.wait_for_function("document.querySelectorAll('#outside-box li').length === 2")
        page.select_option("#fix-from", "pen")
        page.select_option("#fix-to", "marker")
        page.click("#fix-all")
        page.wait_for_function("document.getElementById('outside-box').hidden")
        assert saved() == ["marker", "marker", "mustard_bottle"]
        assert page.locator("#message").inner_text().startswith("2 objects of class pen in 1 images are now marker")
        # a moved box loses its levels and says so; undo brings them back and the note goes
        page.click("#objects li >> nth=0")
        page.wait_for_function("gg.state().cross && gg.state().sel === 1")
        f = page.evaluate("gg.doc().objects[0].front")
        drag(page, img(page, (f[0] + f[2]) / 2, (f[1] + f[3]) / 2), img(page, (f[0] + f[2]) / 2 + 6, (f[1] + f[3]) / 2))
        page.wait_for_function("document.getElementById('message').textContent.startsWith('The front box changed')")
        page.evaluate("gg.idle()")
        page.keyboard.press("Control+z")
        page.evaluate("gg.idle()")
        assert page.locator("#message").is_hidden() and page.evaluate("gg.doc().objects[0].levels.length") == 2
        assert errors == []
        page.close()
