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
def chromium(tmp_path_factory):
    """One Chromium for the module (Playwright's sync API runs one at a time per process)."""
    with browser(tmp_path_factory.mktemp("chromium")) as ctx:
        yield ctx


@pytest.fixture(scope="module")
def session(tmp_path_factory, chromium):
    root = tmp_path_factory.mktemp("label_browser")
    caps = root / "caps"
    run_synth(caps, 3, seed=21, mix=(("multi", 1.0),))
    gt = {cid: labels_json_from_gt(read_capture(caps / cid), np.random.default_rng(0)) for cid in
          ("scene_000000", "scene_000001", "scene_000002")}
    for cid in gt:                                  # the tool sees them as real, unlabelled captures
        (caps / cid / "gt.json").rename(root / f"{cid}.gt.json")
    app = create_app(caps)
    with serve_app(app) as url:
        yield {"url": url, "ctx": chromium, "caps": caps, "gt": gt, "root": root, "app": app}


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
    assert "done 1 / 3" in page.locator("#progress").inner_text()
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
    assert "next image not done" in page.locator("#keys").inner_text()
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
    docs = [on_disk(s, c) for c in ("scene_000000", "scene_000001", "scene_000002")]
    assert n_labels == sum(len(d["objects"]) for d in docs if d and d.get("reviewed"))     # the images marked done
    assert n_labels > 0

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


# ---------- what a new user hit (issue 19): each point checked in the page ----------

@pytest.fixture(scope="module")
def fresh_session(tmp_path_factory, chromium):
    """Four unlabelled multi-object captures behind their own server and browser."""
    root = tmp_path_factory.mktemp("label_browser_2")
    caps = root / "caps"
    run_synth(caps, 4, seed=33, mix=(("multi", 1.0),))
    gt = {p.name: labels_json_from_gt(read_capture(p), np.random.default_rng(0)) for p in sorted(caps.glob("scene_*"))}
    for cid in gt:
        (caps / cid / "gt.json").rename(root / f"{cid}.gt.json")
    app = create_app(caps)
    with serve_app(app) as url:
        yield {"url": url, "ctx": chromium, "caps": caps, "gt": gt, "root": root, "app": app}


@pytest.fixture
def fs(fresh_session):
    for p in fresh_session["caps"].glob("*/labels.json"):
        p.unlink()
    yield fresh_session


def api_put(page, cid, doc, base=0):
    """A save from the page itself, as the tool makes it (JSON and the run's token)."""
    return page.evaluate("""async ([cid, doc, base]) => { const c = gg.state().config;
        const r = await fetch(`/api/captures/${cid}/labels`, {method: 'PUT', headers: {'Content-Type': 'application/json',
            [c.token_header]: c.token}, body: JSON.stringify({base_revision: base, doc})}); return r.status; }""",
                         [cid, doc, base])


def test_undo_history_never_crosses_to_another_image(fs):
    s = fs
    page = open_page(s, "scene_000001")
    o = s["gt"]["scene_000001"]["objects"][0]
    drag(page, img(page, *o["front"][:2]), img(page, *o["front"][2:]))
    page.evaluate("gg.idle()")
    page.keyboard.press("r")
    page.evaluate("gg.idle()")
    before = on_disk(s, "scene_000001")
    assert before["reviewed"] is True and len(before["objects"]) == 1
    # the next image fails to open (here: its colour image is gone, so the server refuses it; a
    # file moved on disk fails the same way every time, where a routed request depends on timing)
    rgb = s["caps"] / "scene_000002" / "rgb.png"
    rgb.rename(rgb.with_name("rgb.png.away"))
    try:
        page.keyboard.press("n")
        page.wait_for_function("gg.state().cid === 'scene_000002' && gg.state().openError", polling=100)
        assert "cannot be opened" in page.locator("#message").inner_text()
        for key in ("Control+z", "Control+z", "Control+y", "Control+Shift+Z"):
            page.keyboard.press(key)
        page.click("#undo", force=True)
        page.evaluate("gg.idle()")
        assert on_disk(s, "scene_000002") is None                    # nothing of scene_000001 landed here
        assert on_disk(s, "scene_000001") == before
    finally:
        rgb.with_name("rgb.png.away").rename(rgb)
    # and an image that opens starts with an empty history
    page.keyboard.press("n")
    page.wait_for_function("gg.state().cid === 'scene_000003' && gg.doc() !== null")
    page.keyboard.press("Control+z")
    page.evaluate("gg.idle()")
    assert on_disk(s, "scene_000003") is None and on_disk(s, "scene_000001") == before
    assert page.errors == []
    page.close()


def test_an_unreadable_labels_file_says_what_to_do(fs):
    s, cid = fs, "scene_000003"
    doc = json.loads(json.dumps(s["gt"][cid]))
    doc["reviewed"] = False
    doc["objects"][0]["levels"][0]["top"][0] = float("nan")
    (s["caps"] / cid / "labels.json").write_text(json.dumps(doc))
    before = (s["caps"] / cid / "labels.json").read_bytes()
    page = open_page(s, cid)
    page.wait_for_function("gg.state().openError")
    msg = page.locator("#message").inner_text()
    assert f"{cid}/labels.json" in msg and "move the file away" in msg and "Internal Server Error" not in msg
    page.keyboard.press("r")
    page.evaluate("gg.idle()")
    assert (s["caps"] / cid / "labels.json").read_bytes() == before
    # the page cannot save NaN either: the server refuses it with the field, and the file stays
    (s["caps"] / cid / "labels.json").unlink()
    page.reload()
    page.wait_for_function("window.gg && window.gg.ready && gg.doc() !== null")
    r = page.evaluate("""async () => { const c = gg.state().config; const r = await fetch('/api/captures/scene_000003/labels',
        {method: 'PUT', headers: {'Content-Type': 'application/json', [c.token_header]: c.token},
         body: '{"base_revision": 0, "doc": {"schema_version": "1.1.0", "image": "rgb.png", "objects": [{"id": 1, ' +
               '"category": "apple", "front": [10, 10, NaN, 50]}]}}'}); return [r.status, (await r.json()).detail]; }""")
    assert r[0] == 422 and "objects/0/front/2" in r[1]
    assert on_disk(s, cid) is None
    page.close()


def test_a_box_on_bare_table_is_not_kept(fs):
    from goalgrasp_data.grasp.sources import table_from_cam_of
    from goalgrasp_data.rcv.labels import frustum_points

    s, cid = fs, "scene_000000"
    scene = read_capture(s["caps"] / cid)
    T = table_from_cam_of(scene)
    fronts = np.array([o["front"] for o in s["gt"][cid]["objects"]])
    bare = None
    for v in range(330, scene.camera.height - 40, 20):              # a box on the table, away from every object
        for u in range(40, scene.camera.width - 40, 20):
            b = np.array([u, v, u + 30, v + 30], float)
            apart = (fronts[:, 0] > b[2] + 5) | (fronts[:, 2] < b[0] - 5) | (fronts[:, 1] > b[3] + 5) | (fronts[:, 3] < b[1] - 5)
            if apart.all() and len(frustum_points(scene, b, T)[0]) < 10:
                bare = b
                break
        if bare is not None:
            break
    assert bare is not None
    page = open_page(s, cid)
    drag(page, img(page, *bare[:2]), img(page, *bare[2:]))
    page.evaluate("gg.idle()")
    page.wait_for_function("!document.getElementById('message').hidden")
    assert "valid depth points" in page.locator("#message").inner_text()
    assert page.evaluate("gg.doc().objects.length") == 0 and page.evaluate("gg.state().history.length") == 0
    assert on_disk(s, cid) is None                                    # no zero-level object, no "in progress"
    # a box moved onto bare table goes back where it was
    o = s["gt"][cid]["objects"][0]
    drag(page, img(page, *o["front"][:2]), img(page, *o["front"][2:]))
    page.wait_for_function("gg.state().cross && gg.state().cross.level === 1")
    page.evaluate("gg.idle()")
    kept = on_disk(s, cid)["objects"][0]["front"]
    cu, cv = (o["front"][0] + o["front"][2]) / 2, (o["front"][1] + o["front"][3]) / 2
    du, dv = (bare[0] + bare[2]) / 2 - cu, (bare[1] + bare[3]) / 2 - cv
    w, h = (o["front"][2] - o["front"][0]) / 2, (o["front"][3] - o["front"][1]) / 2
    if max(w, h) < 40:                                                # small enough to sit on the bare patch alone
        drag(page, img(page, cu, cv), img(page, cu + du, cv + dv))
        page.evaluate("gg.idle()")
        assert on_disk(s, cid)["objects"][0]["front"] == kept
    assert page.errors == []
    page.close()


EVIL_PAGE = """<!doctype html><html><body><form id="f" method="POST" enctype="text/plain" target="sink"></form>
<iframe name="sink"></iframe><script>
const T = "%(target)s", out = {};
async function tryIt(name, url, init) {
  try { const r = await fetch(T + url, init); out[name] = "status " + r.status + " type " + r.type; }
  catch (e) { out[name] = "refused: " + e.name; }
}
(async () => {
  const doc = JSON.stringify({base_revision: 0, doc: {schema_version: "1.1.0", image: "rgb.png", reviewed: true, objects: []}});
  // simple requests (no preflight): they reach the server, which must refuse them
  await tryIt("import_text", "/api/import", {method: "POST", mode: "no-cors", headers: {"Content-Type": "text/plain"},
    body: JSON.stringify({format: "yolo", files: {"data.yaml": "names: [apple]", "scene_000000.txt": "0 0.5 0.5 0.2 0.2"}})});
  await tryIt("export_text", "/api/export", {method: "POST", mode: "no-cors", headers: {"Content-Type": "text/plain"},
    body: JSON.stringify({format: "coco"})});
  // a JSON write, with and without a guessed token: the preflight is refused
  await tryIt("put_json", "/api/captures/scene_000000/labels", {method: "PUT", headers: {"Content-Type": "application/json"}, body: doc});
  await tryIt("put_token", "/api/captures/scene_000000/labels", {method: "PUT",
    headers: {"Content-Type": "application/json", "X-GG-Token": "guess"}, body: doc});
  // reading the token from the config needs CORS, which the server never grants
  await tryIt("config", "/api/config", {});
  // a plain form post
  const f = document.getElementById("f"); f.action = T + "/api/export";
  const i = document.createElement("input"); i.name = '{"format": "yolo", "x": "'; i.value = '"}'; f.appendChild(i); f.submit();
  await new Promise((ok) => setTimeout(ok, 800));
  window.done = out;
})();
</script></body></html>"""


def test_a_page_of_another_origin_cannot_write(fs):
    import http.server
    import threading

    from browser import free_port

    s = fs
    target = s["url"]
    html = (EVIL_PAGE % {"target": target}).encode()

    class Page(http.server.BaseHTTPRequestHandler):
        def do_GET(self):
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.send_header("Content-Length", str(len(html)))
            self.end_headers()
            self.wfile.write(html)

        def log_message(self, *a):
            pass

    port = free_port()
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", port), Page)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    refused0 = dict(s["app"].refused)
    try:
        page = s["ctx"].new_page()
        page.goto(f"http://localhost:{port}/")                       # another origin: host and port differ
        page.wait_for_function("window.done", timeout=20000)
        out = page.evaluate("window.done")
        page.close()
    finally:
        srv.shutdown()
    assert out["put_json"].startswith("refused") and out["put_token"].startswith("refused"), out
    assert out["config"].startswith("refused"), out                  # the token cannot be read cross-site
    assert not (s["caps"] / "scene_000000" / "labels.json").exists() and not (s["caps"] / "exports").exists()
    grew = {k: v - refused0.get(k, 0) for k, v in s["app"].refused.items()}
    # every one arrived and was refused on its Origin: the two simple requests, the two preflights
    # (so the PUTs were never sent) and the form post
    assert grew.get("origin", 0) >= 5, grew
    # while the tool's own page writes (it sends the token)
    page = open_page(s, "scene_000000")
    page.keyboard.press("r")
    page.evaluate("gg.idle()")
    assert on_disk(s, "scene_000000")["reviewed"] is True
    page.close()


def test_keys_redo_and_every_class(fs):
    s, cid = fs, "scene_000001"
    page = open_page(s, cid)
    o = s["gt"][cid]["objects"][0]
    drag(page, img(page, *o["front"][:2]), img(page, *o["front"][2:]))
    page.wait_for_function("gg.state().cross && gg.state().cross.level === 1")
    page.evaluate("gg.idle()")
    page.keyboard.press("Control+z")
    page.evaluate("gg.idle()")
    assert on_disk(s, cid)["objects"] == []
    page.keyboard.press("Control+Shift+Z")                           # redo, not a second undo
    page.evaluate("gg.idle()")
    assert len(on_disk(s, cid)["objects"]) == 1
    # classes past the ninth: c, type part of the name, Enter
    classes = page.evaluate("gg.state().config.classes")
    assert len(classes) > 9
    page.click("#objects li")
    page.keyboard.press("c")
    assert page.locator("#class-filter").is_visible()
    page.keyboard.type("small cyl")
    assert page.locator("#class-matches li").all_inner_texts() == ["small_cylinder"]
    page.keyboard.press("Enter")
    page.evaluate("gg.idle()")
    assert on_disk(s, cid)["objects"][0]["category"] == "small_cylinder" and classes.index("small_cylinder") >= 9
    assert not page.locator("#class-filter").is_visible()
    page.keyboard.press("c")
    page.keyboard.type("t")                                          # several matches: arrows pick
    names = page.locator("#class-matches li").all_inner_texts()
    assert names == [c for c in classes if "t" in c.replace("_", "")]
    page.keyboard.press("ArrowDown")
    page.keyboard.press("Enter")
    page.evaluate("gg.idle()")
    assert on_disk(s, cid)["objects"][0]["category"] == names[1]
    page.keyboard.press("c")
    page.keyboard.press("Escape")                                    # closes without a change
    page.evaluate("gg.idle()")
    assert on_disk(s, cid)["objects"][0]["category"] == names[1]
    assert page.errors == []
    page.close()


def test_done_is_what_the_user_says(fs):
    s = fs
    page = open_page(s, "scene_000000")
    full = s["gt"]["scene_000000"]
    one = {"schema_version": "1.1.0", "image": "rgb.png", "objects": full["objects"][:1]}   # 1 of 4, all levels
    assert len(full["objects"]) >= 2 and len(one["objects"][0]["levels"]) == LEVELS
    assert api_put(page, "scene_000000", one) == 200
    assert api_put(page, "scene_000001", {"schema_version": "1.1.0", "image": "rgb.png", "reviewed": True,
                                          "objects": []}) == 200
    page.reload()
    page.wait_for_function("window.gg && window.gg.ready")
    opt = page.locator("#capture option[value=scene_000000]")        # the full name, its status a mark and a title
    assert opt.inner_text() == "… scene_000000" and "in progress" in opt.get_attribute("title")
    assert "done 1 / 4" in page.locator("#progress").inner_text()
    page.select_option("#capture", "scene_000003")
    page.wait_for_function("gg.state().cid === 'scene_000003' && gg.doc() !== null")
    page.keyboard.press("r")                                          # done: nothing to label on it
    page.evaluate("gg.idle()")
    page.keyboard.press("u")                                          # wraps round to the partly labelled one
    page.wait_for_function("gg.state().cid === 'scene_000000'")
    page.keyboard.press("u")                                          # skips done scene_000001
    page.wait_for_function("gg.state().cid === 'scene_000002'")
    page.click("#export-coco")
    page.wait_for_function("gg.lastExport !== null")
    r = page.evaluate("gg.lastExport")
    assert r["counts"]["images"] == 2 and r["counts"]["objects"] == 0    # the two done images, negatives
    page.close()


def _paint_largest_object(folder: Path) -> bytes:
    """Paint the capture's largest object the table's colour in its rgb.png (its depth kept), so
    that the front detector sees it weakly or not at all and a point proposal (``PROPOSAL_CONF``)
    may find it; returns the file's bytes before."""
    from PIL import Image

    before = (folder / "rgb.png").read_bytes()
    rgb = np.asarray(Image.open(folder / "rgb.png").convert("RGB")).copy()
    mask = np.asarray(Image.open(folder / "mask.png"))
    ids, counts = np.unique(mask[mask > 0], return_counts=True)
    rgb[mask == ids[np.argmax(counts)]] = np.median(rgb[mask == 0], axis=0).astype(rgb.dtype)
    Image.fromarray(rgb).save(folder / "rgb.png")
    return before


def test_suggestions_show_progress_and_take_a_threshold(fs):
    """Suggestions at threshold 0 hold the low-scoring ones (for an object whose pixels are painted
    the table's colour: a point proposal or a weak front box, at most ``PROPOSAL_CONF``; the
    scene's own spurious low detections come and go as RCV's boxes improve), a threshold hides
    them, and a new run asks for no less."""
    from goalgrasp_data.rcv.detect import PROPOSAL_CONF

    s, cid = fs, "scene_000002"
    before = _paint_largest_object(s["caps"] / cid)
    try:
        _suggestions_at_thresholds(s, cid, PROPOSAL_CONF)
    finally:
        (s["caps"] / cid / "rgb.png").write_bytes(before)


def _suggestions_at_thresholds(s, cid, proposal_conf):
    page = open_page(s, cid)
    page.fill("#min-score", "0")
    page.locator("#min-score").dispatch_event("change")
    page.click("#front", position={"x": 5, "y": 5}, button="right")
    page.keyboard.press("m")
    page.wait_for_function("!document.getElementById('model-progress').hidden")
    assert "model" in page.locator("#model-progress").inner_text()
    page.wait_for_function("gg.state().suggestions.length > 0 && !gg.state().suggesting", timeout=120000)
    assert page.locator("#model-progress").is_hidden()
    all_scores = page.evaluate("gg.state().suggestions.map(x => x.score)")
    # the low ones are there at 0: the painted object, found by a point proposal or a weak front box
    assert min(all_scores) <= proposal_conf, all_scores
    page.fill("#min-score", "0.5")
    page.locator("#min-score").dispatch_event("change")
    kept = page.evaluate("gg.state().suggestions.map(x => x.score)")
    assert kept == [x for x in all_scores if x >= 0.5] and page.evaluate("localStorage.getItem('gg.minScore')") == "0.5"
    page.keyboard.press("m")                                          # a new run asks the model for >= 0.5 only
    page.wait_for_function("!gg.state().suggesting && gg.state().suggestMs > 0", timeout=120000)
    page.wait_for_function("!gg.state().suggesting")
    assert all(x >= 0.5 for x in page.evaluate("gg.state().suggestions.map(x => x.score)"))
    # accepting one shows its class in the class list
    if page.evaluate("gg.state().suggestions.length"):
        cat = page.evaluate("gg.state().suggestions[0].category")
        page.keyboard.press("a")
        page.wait_for_function("gg.doc().objects.length === 1")
        page.evaluate("gg.idle()")
        assert page.evaluate("gg.state().config.classes[+document.getElementById('class').value]") == cat
    page.close()


def test_side_view_cues_and_the_polish(fs):
    s, cid = fs, "scene_000003"
    page = open_page(s, cid)
    page.set_viewport_size({"width": 1400, "height": 900})
    page.wait_for_timeout(100)
    assert page.evaluate("document.documentElement.scrollWidth <= document.documentElement.clientWidth")
    o = s["gt"][cid]["objects"][0]
    top0 = page.evaluate("document.getElementById('front').getBoundingClientRect().top")
    draw_object(page, o, LEVELS)
    # cues: a ground line in the side view at the table's row, the camera side, a scale bar
    page.click("#level-tabs button:nth-child(1)")
    page.wait_for_function("gg.state().cross && gg.state().cross.level === 1 && gg.state().cross.scaleBar")
    cues = page.evaluate("gg.state().cross.data.cues")
    assert cues["camera"] == {"top": "bottom", "side": "left"}
    row = page.evaluate("""() => { const t = gg.state().cross.vt.side, q = gg.state().cross.data.cues;
        return Math.round(t.oy + (q.ground_v + 0.5) * t.s); }""")
    px = page.evaluate(f"""() => {{ const c = document.getElementById('side').getContext('2d');
        const d = c.getImageData(0, {row}, 40, 1).data; let n = 0;
        for (let i = 0; i < d.length; i += 4) n += d[i] > 150 && d[i + 1] > 110 && d[i + 2] < 140; return n; }}""")
    assert px >= 10                                                   # the dashed tan line is drawn on that row
    bar = page.evaluate("gg.state().cross.scaleBar")
    t = page.evaluate("gg.state().cross.vt.top.s")
    assert bar["top"]["px"] == pytest.approx(bar["top"]["m"] / cues["scale_m"] * t, rel=1e-6)
    # the level-2 starting box shows a small angle as small, never as its value -180 degrees
    page.click("#level-tabs button:nth-child(2)")
    page.wait_for_function("gg.state().cross && gg.state().cross.level === 2")
    ang = page.evaluate("gg.state().cross.top[4] * 180 / Math.PI")
    assert -90 < ang <= 90
    # a message floats over the page: the canvas does not move
    page.evaluate("window.message ? 0 : 0")
    page.keyboard.press("Escape")
    bare = [5, 5, 25, 25]                                             # the top-left corner: no points there
    drag(page, img(page, *bare[:2]), img(page, *bare[2:]))
    page.evaluate("gg.idle()")
    page.wait_for_function("!document.getElementById('message').hidden")
    assert page.evaluate("document.getElementById('front').getBoundingClientRect().top") == top0
    assert page.evaluate("document.documentElement.scrollWidth <= document.documentElement.clientWidth")
    # changing only the hash switches the image
    page.evaluate("location.hash = '#scene_000001'")
    page.wait_for_function("gg.state().cid === 'scene_000001' && gg.doc() !== null")
    # after a conflict reload the tab is in sync, and says so
    b = open_page(s, "scene_000001")
    page.keyboard.press("r")
    page.evaluate("gg.idle()")
    b.keyboard.press("r")
    b.evaluate("gg.idle()")
    assert "another tab" in b.locator("#message").inner_text()
    assert b.locator("#save-state").inner_text().startswith("reloaded rev")
    assert page.errors == [] and b.errors == []
    b.close()
    page.close()
