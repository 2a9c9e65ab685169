"""gg-data label from start to export on three committed real captures (tests/data/real,
NOTICE.md) with a user catalogue, in a real browser (Debian's Chromium, headless, Playwright),
counting every user action (clicks, drags, keys): two objects taken from the shipped model's
suggestions (shape classes, classed with one key), one drawn by hand through both levels."""

import json
import shutil
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from browser import browser, chromium_path, drag, img, serve_app, view  # noqa: E402

from goalgrasp_data.geometry import Box3D, box_iou_3d  # noqa: E402
from goalgrasp_data.label.app import create_app  # noqa: E402
from goalgrasp_data.resources import data_dir  # noqa: E402
from goalgrasp_data.synth.catalogue import load_catalogue  # noqa: E402

pytestmark = pytest.mark.slow
if chromium_path() is None:
    pytest.fail("Debian's chromium is needed for the browser tests: run `make system-deps` (as root) or "
                "`sudo apt-get install chromium`", pytrace=False)

REAL = Path(__file__).parent / "data" / "real"
#: capture -> (the user's class, how it is labelled)
PLAN = {"6dof_cheezit": ("cracker_box", "suggestion"), "6dof_mustard": ("mustard_bottle", "hand"),
        "6dof_sugar": ("sugar_box", "suggestion")}
#: the targets of the issue, per object, for both levels
MAX_WITH_SUGGESTION, MAX_BY_HAND = 4, 8


class Actions:
    """The page driven through counted user actions only."""

    def __init__(self, page):
        self.page, self.n = page, {"click": 0, "drag": 0, "key": 0}

    def click(self, xy):
        self.page.mouse.click(*xy)
        self.n["click"] += 1

    def drag(self, a, b):
        drag(self.page, a, b)
        self.n["drag"] += 1

    def key(self, k):
        self.page.keyboard.press(k)
        self.n["key"] += 1

    def total(self):
        return sum(self.n.values())


def iou2(a, b):
    w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    return w * h / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - w * h)


def test_label_three_real_captures_with_a_user_catalogue_counting_actions(tmp_path):
    cat = tmp_path / "objects.yaml"                 # my_objects.yaml plus the cracker box of one capture
    cat.write_text((data_dir("pipelines") / "examples" / "my_objects.yaml").read_text()
                   + "  cracker_box:\n    shape_class: box\n")
    classes = load_catalogue(cat).names()
    caps = tmp_path / "caps"
    hand = {}
    for cid in PLAN:
        shutil.copytree(REAL / cid, caps / cid)
        hand[cid] = json.loads((caps / cid / "labels.json").read_text())["objects"][0]
        (caps / cid / "labels.json").unlink()                      # unlabelled, as a user gets them
    app = create_app(caps, classes=classes, preload_model=True)    # what `gg-data label --catalogue` serves
    per_object = {}
    with browser(tmp_path / "chromium") as ctx, serve_app(app) as url:
        page = ctx.new_page()
        errors = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(url)
        page.wait_for_function("window.gg && window.gg.ready")
        assert page.locator("#model-state").inner_text() != "model not loaded"
        act = Actions(page)
        for cid in PLAN:                                            # the page opens the first not done
            page.wait_for_function(f"gg.state().cid === {json.dumps(cid)} && !!gg.doc()")
            want, how = PLAN[cid]
            h = hand[cid]
            before = act.total()
            if how == "suggestion":
                page.wait_for_function("gg.state().model && gg.state().model.phase === 'ready'")
                act.key("m")
                page.wait_for_function("!gg.state().suggesting && gg.state().suggestions.length > 0")
                sug = page.evaluate("gg.state().suggestions")
                best = max(range(len(sug)), key=lambda i: iou2(sug[i]["front"], h["front"]))
                assert iou2(sug[best]["front"], h["front"]) > 0.7, (cid, sug)
                assert sug[best]["category"].startswith("unknown:")  # a shape class: the model knows none of these
                if page.evaluate("gg.state().selSug") != best:
                    f = sug[best]["front"]
                    act.click(img(page, (f[0] + f[2]) / 2, (f[1] + f[3]) / 2))
                act.key(str(classes.index(want) + 1))               # one key: its class, accepted
            else:
                act.key(str(classes.index(want) + 1))               # the class of the next box
                u0, v0, u1, v1 = h["front"]
                act.drag(img(page, u0, v0), img(page, u1, v1))
                page.wait_for_function("gg.state().cross && gg.state().cross.level === 1")
                cu, cv, w, ht, _ = h["levels"][0]["top"]            # a round bottle: its footprint unturned
                act.drag(view(page, "top", cu - w / 2, cv - ht / 2), view(page, "top", cu + w / 2, cv + ht / 2))
                sb = h["levels"][0]["side"]
                act.drag(view(page, "side", sb[0], sb[1]), view(page, "side", sb[2], sb[3]))
                act.key("Enter")
                page.wait_for_function("gg.state().cross && gg.state().cross.level === 2")
                act.key("Enter")                                    # level 2 comes drawn from level 1
                page.wait_for_function("gg.state().cross && gg.state().cross.finished")
                assert page.locator("#finished").is_visible()
                assert page.locator("#confirm-level").is_disabled()
            page.wait_for_function("gg.doc().objects.length === 1 && gg.doc().objects[0].levels.length === 2")
            page.evaluate("gg.idle()")
            per_object[cid] = (how, act.total() - before)
            if how == "suggestion":                                 # asked again: the one taken stays hidden
                page.keyboard.press("m")
                page.wait_for_function("!gg.state().suggesting")
                assert page.evaluate("gg.state().suggestions.length") >= 1
                assert page.evaluate("visibleSuggestions().every(({ sg }) => "
                                     "boxIoU(sg.front, gg.doc().objects[0].front).iou <= 0.5)")
            act.key("r")                                            # done
            page.evaluate("gg.idle()")
            saved = json.loads((caps / cid / "labels.json").read_text())
            assert saved["reviewed"] and [o["category"] for o in saved["objects"]] == [want]
            o = saved["objects"][0]
            a, b = Box3D.from_dict(o["box_table"]), Box3D.from_dict(h["box_table"])
            iou = box_iou_3d(([a.center], [a.size], [a.R]), ([b.center], [b.size], [b.R]))[0, 0]
            assert iou > 0.5, (cid, iou)                            # the box a person drew by hand
            if cid != list(PLAN)[-1]:
                act.key("u")                                        # the next image not done
        bb = page.locator("#export-coco").bounding_box()
        act.click((bb["x"] + bb["width"] / 2, bb["y"] + bb["height"] / 2))      # export
        page.wait_for_function("gg.lastExport !== null")
        ex = page.evaluate("gg.lastExport")
        assert ex["counts"]["images"] == 3 and ex["counts"]["objects"] == 3
        coco = json.loads((caps.parent / ex["path"]).read_text())
        assert sorted(c["name"] for c in coco["categories"] if any(a["category_id"] == c["id"] for a in coco["annotations"])) \
            == sorted(w for w, _ in PLAN.values())
        assert errors == []
        print("\nactions per object:", per_object, "total:", act.n, "suggest ms:",
              [round(x) for x in page.evaluate("gg.suggestMs")])
        page.close()
    for cid, (how, n) in per_object.items():
        assert n <= (MAX_WITH_SUGGESTION if how == "suggestion" else MAX_BY_HAND), (cid, how, n)
