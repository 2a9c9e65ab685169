"""gg-data label, server side: the JSON API on real capture folders (FastAPI's TestClient), bad
inputs, the two-tab rule, atomic writes, YOLO / COCO round trips, and labels.json -> RCV sets."""

import json
import shutil

import numpy as np
import pytest
from click.testing import CliRunner
from fastapi.testclient import TestClient

from goalgrasp_data.cli import main
from goalgrasp_data.geometry import Box3D, box_iou_3d
from goalgrasp_data.label.app import DEFAULT_KEYS, create_app, load_keys
from goalgrasp_data.rcv.labels import LEVELS, labels_json_from_gt, read_labels_json
from goalgrasp_data.scene.capture_io import read_capture
from goalgrasp_data.synth.runner import run_synth


@pytest.fixture(scope="module")
def captures_src(tmp_path_factory):
    out = tmp_path_factory.mktemp("captures_src") / "caps"
    run_synth(out, 3, seed=21, mix=(("multi", 1.0),))
    return out


@pytest.fixture
def caps(captures_src, tmp_path):
    d = tmp_path / "caps"
    shutil.copytree(captures_src, d)
    return d


def make_client(app, **kw):
    """A client of the app as the tool's own page is: Host 127.0.0.1, the run's token on writes."""
    return TestClient(app, base_url="http://127.0.0.1:8765", headers={"x-gg-token": app.state.token}, **kw)


@pytest.fixture
def client(caps):
    return make_client(create_app(caps))


def gt_doc(caps, cid):
    return labels_json_from_gt(read_capture(caps / cid), np.random.default_rng(0))


def put(client, cid, doc, base):
    return client.put(f"/api/captures/{cid}/labels", json={"base_revision": base, "doc": doc})


def test_workflow_over_the_api(client, caps):
    cid = "scene_000000"
    gt = gt_doc(caps, cid)
    o = gt["objects"][0]
    r = client.post(f"/api/captures/{cid}/views", json={"front": o["front"], "levels": []})
    assert r.status_code == 200, r.text
    v = r.json()
    assert v["level"] == 1 and not v["done"] and v["images"]["top"].startswith("data:image/png;base64,")
    assert v["view"] == o["levels"][0]["view"]          # the same view RCV training renders
    # level 1 labelled -> level 2 views around the lifted box, with that box as a starting guess
    v2 = client.post(f"/api/captures/{cid}/views", json={"front": o["front"], "levels": o["levels"][:1]}).json()
    assert v2["level"] == 2 and "prev_box_table" in v2["view"] and len(v2["guess"]["top"]) == 5
    done = client.post(f"/api/captures/{cid}/views", json={"front": o["front"], "levels": o["levels"]}).json()
    assert done["done"] and len(done["wireframe"]["corners"]) == 8
    true = read_capture(caps / cid).gt.by_id(o["id"]).box_table
    b = Box3D.from_dict(done["box_table"])
    assert box_iou_3d(([true.center], [true.size], [true.R]), ([b.center], [b.size], [b.R]))[0, 0] > 0.99
    b = done["box_table"]
    # save, then the progress counts it
    doc = {"schema_version": "1.1.0", "image": "rgb.png", "objects": [dict(o, source="human")]}
    s = put(client, cid, doc, 0)
    assert s.status_code == 200, s.text
    # a complete box does not make the image done: the user says when it is
    assert s.json()["doc"]["revision"] == 1 and s.json()["status"] == "in progress"
    on_disk = read_labels_json(caps / cid / "labels.json")
    assert on_disk["objects"][0]["box_table"]["size"] == pytest.approx(b["size"], abs=1e-6)
    assert put(client, cid, dict(doc, reviewed=True), 1).json()["status"] == "done"
    lst = client.get("/api/captures").json()
    assert lst["progress"]["done"] == 1 and lst["progress"]["total"] == 3
    assert lst["progress"]["per_class"] == {o["category"]: 1}
    assert [c["status"] for c in lst["captures"]] == ["done", "empty", "empty"]


def test_second_tab_cannot_overwrite(client, caps):
    cid = "scene_000001"
    o = gt_doc(caps, cid)["objects"][0]
    doc_a = {"schema_version": "1.1.0", "image": "rgb.png", "objects": [dict(o, levels=[])]}
    doc_b = {"schema_version": "1.1.0", "image": "rgb.png", "reviewed": True, "objects": []}
    assert put(client, cid, doc_a, 0).status_code == 200            # tab A saves first
    before = (caps / cid / "labels.json").read_bytes()
    r = put(client, cid, doc_b, 0)                                    # tab B, based on revision 0
    assert r.status_code == 409
    assert "another tab" in r.json()["detail"] and r.json()["current"]["revision"] == 1
    assert (caps / cid / "labels.json").read_bytes() == before       # nothing written
    assert put(client, cid, doc_b, 1).status_code == 200            # after reloading, B may save


@pytest.mark.parametrize("name", ["..", ".hidden", "a%2Fb", "..%2F..%2Fetc"])
def test_path_traversal_is_refused(client, name):
    r = client.get(f"/api/captures/{name}/labels")
    assert 400 <= r.status_code < 500
    r = client.put(f"/api/captures/{name}/labels", json={"base_revision": 0, "doc": {}})
    assert 400 <= r.status_code < 500


def test_dotdot_names_a_bad_capture(client):
    r = client.get("/api/captures/../labels")
    assert r.status_code in (400, 404)
    from goalgrasp_data.label.store import Forbidden

    with pytest.raises(Forbidden):
        client.app.state.store.folder("..")
    with pytest.raises(Forbidden):
        client.app.state.store.folder("../caps")


def test_bad_captures_give_4xx_and_write_nothing(client, caps):
    (caps / "scene_000000" / "rgb.png").write_bytes(b"not a png")
    (caps / "scene_000001" / "depth.png").unlink()
    for cid, word in (("scene_000000", "rgb.png"), ("scene_000001", "depth.png")):
        for r in (client.get(f"/api/captures/{cid}/labels"), client.get(f"/api/captures/{cid}/image"),
                  client.post(f"/api/captures/{cid}/views", json={"front": [10, 10, 100, 100], "levels": []}),
                  put(client, cid, {"schema_version": "1.1.0", "image": "rgb.png", "objects": []}, 0)):
            assert r.status_code == 422, r.text
            assert word in r.json()["detail"] and "/work" not in r.json()["detail"]
        assert not (caps / cid / "labels.json").exists()
    # the rest of the folder still works and the list says what is wrong with the broken ones
    lst = client.get("/api/captures").json()
    assert {c["id"]: c["status"] for c in lst["captures"]}["scene_000002"] == "empty"


def test_bad_label_json_gives_4xx(client, caps):
    cid = "scene_000002"
    (caps / cid / "labels.json").write_text("{ not json")
    r = client.get(f"/api/captures/{cid}/labels")
    assert r.status_code == 422 and "labels.json" in r.json()["detail"]
    r = put(client, cid, {"schema_version": "1.1.0", "image": "rgb.png", "objects": []}, 0)
    assert r.status_code == 422
    assert (caps / cid / "labels.json").read_text() == "{ not json"   # the user's file is left alone
    st = [c for c in client.get("/api/captures").json()["captures"] if c["id"] == cid][0]
    assert st["status"] == "error" and "labels.json" in st["error"]


@pytest.mark.parametrize("doc, word", [
    ({"schema_version": "1.1.0", "image": "rgb.png", "objects": [{"id": 1, "category": "dragon", "front": [1, 1, 50, 50]}]}, "dragon"),
    ({"schema_version": "1.1.0", "image": "rgb.png", "objects": [{"id": 1, "category": "apple", "front": [50, 50, 10, 10]}]}, "no area"),
    ({"schema_version": "1.1.0", "image": "rgb.png", "objects": [{"id": 1, "category": "apple", "front": [1, 1, 5000, 50]}]}, "leaves"),
    ({"schema_version": "1.1.0", "image": "rgb.png", "objects": [{"id": 1, "category": "apple", "front": [1, 1]}]}, "front"),
    ({"schema_version": "1.1.0", "image": "rgb.png", "objects": [{"id": 1, "category": "apple", "front": [1, 1, 9, 9]},
                                                                 {"id": 1, "category": "pen", "front": [1, 1, 9, 9]}]}, "twice"),
    ({"schema_version": "1.1.0", "image": "rgb.png", "objects": [{"id": 1, "category": "apple", "front": [1, 1, 9, 9], "colour": 3}]}, "colour"),
    ({"schema_version": "2.0.0", "image": "rgb.png", "objects": []}, "schema_version"),
])
def test_bad_documents_are_refused_with_the_field(client, caps, doc, word):
    r = put(client, "scene_000000", doc, 0)
    assert r.status_code == 422 and word in r.json()["detail"], r.text
    assert not (caps / "scene_000000" / "labels.json").exists()


def test_bad_requests(client):
    cid = "scene_000000"
    assert client.put(f"/api/captures/{cid}/labels", content=b"{oops", headers={"content-type": "application/json"}).status_code == 422
    assert client.put(f"/api/captures/{cid}/labels", json={"doc": {}}).status_code == 422
    assert client.post(f"/api/captures/{cid}/views", json={"front": [1, 2]}).status_code == 422
    r = client.post(f"/api/captures/{cid}/views", json={"front": [0, 0, 4, 4], "levels": []})   # the sky
    assert r.status_code == 422 and "valid depth points" in r.json()["detail"]
    assert client.get("/api/captures/nothere/labels").status_code == 404
    assert client.post("/api/export", json={"format": "voc"}).status_code == 422


def test_atomic_write_leaves_no_partial_file(client, caps, monkeypatch):
    cid = "scene_000000"
    assert put(client, cid, {"schema_version": "1.1.0", "image": "rgb.png", "objects": []}, 0).status_code == 200
    before = (caps / cid / "labels.json").read_bytes()
    import goalgrasp_data.label.store as store_mod

    def crash(*a, **k):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(store_mod.os, "replace", crash)
    with pytest.raises(OSError):
        client.app.state.store.write(cid, {"schema_version": "1.1.0", "image": "rgb.png", "objects": [], "reviewed": True}, 1)
    assert (caps / cid / "labels.json").read_bytes() == before
    assert [p.name for p in (caps / cid).iterdir() if "partial" in p.name] == []


def test_export_import_round_trips(client, caps, tmp_path):
    for cid in ("scene_000000", "scene_000001"):
        d = gt_doc(caps, cid)
        assert put(client, cid, {"schema_version": "1.1.0", "image": "rgb.png", "reviewed": True,
                                 "objects": d["objects"]}, 0).status_code == 200
    y = client.post("/api/export", json={"format": "yolo", "val_fraction": 0.0}).json()
    c = client.post("/api/export", json={"format": "coco"}).json()
    ydir, cfile = caps.parent / y["path"], caps.parent / c["path"]
    assert ydir.is_relative_to(caps / "exports") and (ydir / "data.yaml").is_file()
    assert y["counts"]["train"] == 2 and c["counts"]["images"] == 2 and y["skipped"] == {}
    coco = json.loads(cfile.read_text())
    assert {a["category_id"] for a in coco["annotations"]} <= set(range(1, 16))

    from goalgrasp_data.label.interchange import read_yolo_folder

    originals = {cid: json.loads((caps / cid / "labels.json").read_text()) for cid in ("scene_000000", "scene_000001")}
    for fmt, files in (("yolo", read_yolo_folder(ydir)), ("coco", {"x.json": cfile.read_text()})):
        for cid in originals:                                  # start from empty images
            (caps / cid / "labels.json").unlink()
        r = client.post("/api/import", json={"format": fmt, "files": files}).json()
        assert r["added"] == sum(len(d["objects"]) for d in originals.values()) and r["unmatched"] == []
        for cid, d in originals.items():
            got = json.loads((caps / cid / "labels.json").read_text())
            assert [o["category"] for o in got["objects"]] == [o["category"] for o in d["objects"]]
            np.testing.assert_allclose([o["front"] for o in got["objects"]], [o["front"] for o in d["objects"]], atol=0.02)
            assert all(o["source"] == "human" and o["levels"] == [] for o in got["objects"])
        # the same import again adds nothing (boxes already there)
        again = client.post("/api/import", json={"format": fmt, "files": files}).json()
        assert again["added"] == 0 and again["skipped"] == r["added"]


def test_import_errors_name_the_file(client):
    r = client.post("/api/import", json={"format": "yolo", "files": {"labels/scene_000000.txt": "0 0.5 0.5 0.1 0.1"}})
    assert r.status_code == 422 and "data.yaml" in r.json()["detail"]
    files = {"data.yaml": "names: {0: apple, 1: unicorn}", "labels/scene_000000.txt": "0 0.5 0.5 0.1 0.1"}
    r = client.post("/api/import", json={"format": "yolo", "files": files})
    assert r.status_code == 422 and "unicorn" in r.json()["detail"]
    files = {"data.yaml": "names: [apple]", "labels/train/scene_000000.txt": "0 0.5 0.5 zero 0.1"}
    r = client.post("/api/import", json={"format": "yolo", "files": files})
    assert r.status_code == 422 and "scene_000000.txt:1" in r.json()["detail"]
    r = client.post("/api/import", json={"format": "coco", "files": {"a.json": "[]"}})
    assert r.status_code == 422 and "a.json" in r.json()["detail"]
    files = {"data.yaml": "names: [Apple]", "labels/other_image.txt": "0 0.5 0.5 0.1 0.1"}
    r = client.post("/api/import", json={"format": "yolo", "files": files}).json()
    assert r["added"] == 0 and r["unmatched"] == ["labels/other_image.txt"]


def test_cvat_style_polygon_lines_become_boxes(client, caps):
    files = {"data.yaml": "names: [large_box, apple]",
             "labels/scene_000002.txt": "1 0.10 0.20 0.30 0.20 0.30 0.40 0.10 0.40\n"}
    r = client.post("/api/import", json={"format": "yolo", "files": files}).json()
    assert r["added"] == 1
    o = json.loads((caps / "scene_000002" / "labels.json").read_text())["objects"][0]
    assert o["category"] == "apple"
    np.testing.assert_allclose(o["front"], [64, 115.2, 192, 230.4], atol=0.01)


def test_model_suggestions_are_marked_as_model(client, caps):
    r = client.post("/api/captures/scene_000000/suggest", json={})
    assert r.status_code == 200, r.text
    sug = r.json()["suggestions"]
    assert sug, "the shipped model finds something in a multi-object scene"
    for s in sug:
        assert s["source"] == "model" and 0 < s["score"] <= 1 and len(s["levels"]) == LEVELS
    # accepted as they are, they save as valid labels with source = model
    doc = {"schema_version": "1.1.0", "image": "rgb.png",
           "objects": [dict(id=i + 1, **{k: s[k] for k in ("category", "source", "score", "front", "levels")})
                       for i, s in enumerate(sug)]}
    assert put(client, "scene_000000", doc, 0).status_code == 200
    assert {o["source"] for o in read_labels_json(caps / "scene_000000" / "labels.json")["objects"]} == {"model"}


def test_keys_file(tmp_path):
    f = tmp_path / "keys.yaml"
    f.write_text("draw: d\nnext: ArrowRight\n")
    keys = load_keys(f)
    assert keys["draw"] == "d" and keys["next"] == "ArrowRight" and keys["undo"] == DEFAULT_KEYS["undo"]
    f.write_text("fly: x\n")
    with pytest.raises(ValueError, match="fly"):
        load_keys(f)
    f.write_text("draw: n\n")
    with pytest.raises(ValueError, match="more than one"):
        load_keys(f)


def test_labelled_captures_become_rcv_training_sets(caps, tmp_path):
    """labels.json written by the tool (here: the ground truth's) is what `gg-data rcv labels` reads."""
    from goalgrasp_data.rcv.labels import write_label_set
    from goalgrasp_data.synth.catalogue import load_catalogue

    client = make_client(create_app(caps))
    docs = {cid: gt_doc(caps, cid) for cid in ("scene_000000", "scene_000001")}
    for cid, d in docs.items():                                  # two captures labelled in the tool
        assert put(client, cid, {"schema_version": "1.1.0", "image": "rgb.png", "reviewed": True,
                                 "objects": d["objects"]}, 0).status_code == 200
        (caps / cid / "gt.json").unlink()                        # real-style captures: no ground truth
    (caps / "scene_000002" / "gt.json").unlink()                 # and one not labelled
    out = tmp_path / "labels"
    m = write_label_set(sorted(caps.glob("scene_*")), out, load_catalogue().names(), val_fraction=0.0)
    assert m["unlabelled"] == 1 and m["splits"] == {"train": 1, "val": 1}
    objs = [o for d in docs.values() for o in d["objects"]]
    # the tool's lifted boxes give the label set its per-class size prior
    assert {c: v["n"] for c, v in m["size_prior"].items()} == {
        c: sum(o["category"] == c for o in objs) for c in {o["category"] for o in objs}}
    assert m["images"]["front"] == {"train": 1, "val": 1}
    assert sum(m["images"]["top"].values()) == len(objs) * LEVELS
    n = len(docs["scene_000000"]["objects"])
    lines = next((out / "front" / "labels").rglob("scene_000000.txt")).read_text().split("\n")
    assert len([x for x in lines if x]) == n
    r = CliRunner().invoke(main, ["label-export", str(caps), "--format", "coco", "--out", str(tmp_path / "c.json")])
    assert r.exit_code == 0 and f"2 images, {len(objs)} boxes" in r.output   # the done images only


def test_label_command_serves_on_localhost(caps, tmp_path):
    import os
    import subprocess
    import sys
    import time
    import urllib.error
    import urllib.request

    sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent))
    from browser import free_port

    port = free_port()
    exe = os.path.join(os.path.dirname(sys.executable), "gg-data")
    p = subprocess.Popen([exe, "label", str(caps), "--port", str(port), "--max-objects", "7", "--max-body-mb", "2",
                          "--allow-host", "labeller.lan"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        cfg = None
        for _ in range(300):
            try:
                cfg = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/api/config", timeout=1).read())
                break
            except OSError:
                time.sleep(0.1)
        assert cfg is not None and cfg["levels"] == LEVELS and cfg["keys"]["undo"] == "ctrl+z"
        assert cfg["limits"] == {"max_body_bytes": 2_000_000, "max_objects": 7}
        page = urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2).read().decode()
        assert "gg-data label" in page and "app.js" in page
        for host, ok in (("labeller.lan", True), ("evil.example", False)):
            req = urllib.request.Request(f"http://127.0.0.1:{port}/api/config", headers={"Host": host})
            try:
                assert urllib.request.urlopen(req, timeout=2).status == 200 and ok
            except urllib.error.HTTPError as e:
                assert e.code == 400 and not ok
    finally:
        p.terminate()
        p.wait(10)
    bad = tmp_path / "keys.yaml"
    bad.write_text("undo: n\n")
    r = CliRunner().invoke(main, ["label", str(caps), "--keys", str(bad)])
    assert r.exit_code != 0 and "more than one action" in r.output


def test_label_import_export_commands(caps, tmp_path):
    client = make_client(create_app(caps))
    d = gt_doc(caps, "scene_000001")
    assert put(client, "scene_000001", {"schema_version": "1.1.0", "image": "rgb.png", "reviewed": True,
                                        "objects": d["objects"]}, 0).status_code == 200
    r = CliRunner().invoke(main, ["label-export", str(caps), "--format", "yolo", "--out", str(tmp_path / "y")])
    assert r.exit_code == 0, r.output
    (caps / "scene_000001" / "labels.json").unlink()
    r = CliRunner().invoke(main, ["label-import", str(caps), str(tmp_path / "y"), "--format", "yolo"])
    assert r.exit_code == 0 and f"added {len(d['objects'])} boxes to 1 images" in r.output, r.output
    r = CliRunner().invoke(main, ["label-import", str(caps), str(tmp_path / "y" / "data.yaml"), "--format", "yolo"])
    assert r.exit_code != 0 and "folder" in r.output


# ---------- data integrity ----------

def _level_doc(caps, cid):
    """A one-object document with its levels, as the tool saves it."""
    o = gt_doc(caps, cid)["objects"][0]
    return {"schema_version": "1.1.0", "image": "rgb.png", "objects": [dict(o, source="human")]}


@pytest.mark.parametrize("path, value, field", [
    (("levels", 0, "top", 0), float("nan"), "levels/0/top/0"),            # the top box's centre
    (("levels", 0, "top", 2), float("inf"), "levels/0/top/2"),            # its width
    (("levels", 1, "top", 4), float("-inf"), "levels/1/top/4"),           # its angle
    (("front", 1), float("nan"), "front/1"),
    (("levels", 0, "view", "scale_m"), 1e308, "levels/0/view/scale_m"),   # finite, but lifts to inf
    (("levels", 0, "view", "center_table", 2), 1e300, "levels/0/view/center_table"),
])
def test_non_finite_numbers_are_refused_before_anything_is_written(client, caps, path, value, field):
    cid = "scene_000000"
    good = _level_doc(caps, cid)
    assert put(client, cid, good, 0).status_code == 200
    before = (caps / cid / "labels.json").read_bytes()
    doc = json.loads(json.dumps(good))
    x = doc["objects"][0]
    for k in path[:-1]:
        x = x[k]
    x[path[-1]] = value
    # json.dumps writes NaN / Infinity literals (and 1e308 as it is), as a buggy or hostile page can
    r = client.put(f"/api/captures/{cid}/labels", content=json.dumps({"base_revision": 1, "doc": doc}),
                   headers={"content-type": "application/json"})
    assert r.status_code == 422, r.text
    assert field in r.json()["detail"], r.json()["detail"]
    assert (caps / cid / "labels.json").read_bytes() == before
    got = client.get(f"/api/captures/{cid}/labels")
    assert got.status_code == 200 and got.json()["doc"]["revision"] == 1


def test_a_labels_file_holding_nan_is_named_not_a_500(client, caps):
    cid = "scene_000001"
    doc = _level_doc(caps, cid)
    doc["objects"][0]["levels"][0]["top"][0] = float("nan")
    (caps / cid / "labels.json").write_text(json.dumps(doc))      # e.g. written by an older version
    before = (caps / cid / "labels.json").read_bytes()
    r = client.get(f"/api/captures/{cid}/labels")
    assert r.status_code == 422
    d = r.json()["detail"]
    assert f"{cid}/labels.json" in d and "objects/0/levels/0/top/0" in d and "move the file away" in d
    assert put(client, cid, _level_doc(caps, cid), 0).status_code == 422
    assert (caps / cid / "labels.json").read_bytes() == before
    st = {c["id"]: c for c in client.get("/api/captures").json()["captures"]}[cid]
    assert st["status"] == "error" and "NaN" in st["error"].replace("nan", "NaN")


def test_the_store_never_writes_nan(caps):
    from goalgrasp_data.errors import CaptureError
    from goalgrasp_data.label.store import LabelStore

    store = LabelStore(caps)
    with pytest.raises(CaptureError, match="not saved"):
        store.write("scene_000000", {"schema_version": "1.1.0", "image": "rgb.png", "objects": [], "x": float("inf")}, 0)
    assert not (caps / "scene_000000" / "labels.json").exists()


def test_body_and_object_limits_give_413(caps):
    client = make_client(create_app(caps, max_body_bytes=100_000, max_objects=20))
    cid = "scene_000000"
    obj = lambda i: {"id": i, "category": "apple", "front": [1, 1, 9, 9], "levels": []}   # noqa: E731
    big = {"schema_version": "1.1.0", "image": "rgb.png", "objects": [obj(i) for i in range(1, 3001)]}
    r = put(client, cid, big, 0)
    assert r.status_code == 413 and "limit" in r.json()["detail"] and "--max-body-mb" in r.json()["detail"]
    # a body without Content-Length (chunked) is counted as it arrives
    data = json.dumps({"base_revision": 0, "doc": big}).encode()
    r = client.put(f"/api/captures/{cid}/labels", content=iter([data[i:i + 4096] for i in range(0, len(data), 4096)]),
                   headers={"content-type": "application/json"})
    assert r.status_code == 413
    many = {"schema_version": "1.1.0", "image": "rgb.png", "objects": [obj(i) for i in range(1, 22)]}
    r = put(client, cid, many, 0)
    assert r.status_code == 413 and "21 objects" in r.json()["detail"] and "--max-objects" in r.json()["detail"]
    files = {"data.yaml": "names: [apple]", "labels/scene_000000.txt": "".join(
        f"0 {0.02 + 0.03 * i:.3f} 0.5 0.02 0.02\n" for i in range(25))}
    r = client.post("/api/import", json={"format": "yolo", "files": files})
    assert r.status_code == 413 and "25 objects" in r.json()["detail"]
    assert not (caps / cid / "labels.json").exists()
    many["objects"] = many["objects"][:20]
    assert put(client, cid, many, 0).status_code == 200                  # at the limit: saved


# ---------- security ----------

@pytest.mark.parametrize("host", ["evil.example", "evil.example:8765", "127.0.0.1.evil.example", "[::2]:8765"])
def test_requests_for_another_host_are_refused(client, caps, host):
    cid = "scene_000000"
    r = client.get(f"/api/captures/{cid}/labels", headers={"host": host})
    assert r.status_code == 400 and "--allow-host" in r.json()["detail"]
    r = client.put(f"/api/captures/{cid}/labels", json={"base_revision": 0, "doc": _level_doc(caps, cid)},
                   headers={"host": host})
    assert r.status_code == 400
    assert client.get("/", headers={"host": host}).status_code == 400
    assert not (caps / cid / "labels.json").exists()


def test_the_bound_hosts_are_accepted(caps):
    app = create_app(caps, host="10.1.2.3", allow_hosts=["labeller.lan"])
    c = make_client(app)
    for h in ("127.0.0.1:8765", "localhost", "LOCALHOST:1", "[::1]:8765", "10.1.2.3:8765", "labeller.lan"):
        assert c.get("/api/config", headers={"host": h}).status_code == 200, h
    assert c.get("/api/config", headers={"host": "10.1.2.4"}).status_code == 400


def test_writes_need_json_the_token_and_our_origin(client, caps):
    cid = "scene_000000"
    url = f"/api/captures/{cid}/labels"
    body = json.dumps({"base_revision": 0, "doc": _level_doc(caps, cid)})
    token = client.app.state.token
    cases = [  # (headers, status): what a page of another origin can send without a preflight, and more
        ({"content-type": "text/plain", "x-gg-token": token}, 415),
        ({"content-type": "application/x-www-form-urlencoded", "x-gg-token": token}, 415),
        ({"content-type": "application/json", "x-gg-token": ""}, 403),
        ({"content-type": "application/json", "x-gg-token": "guessed"}, 403),
        ({"content-type": "application/json", "x-gg-token": token, "origin": "http://evil.example"}, 403),
        ({"content-type": "application/json", "x-gg-token": token, "origin": "http://127.0.0.1:9999"}, 403),
        ({"content-type": "application/json", "x-gg-token": token, "origin": "null"}, 403),
    ]
    bare = TestClient(client.app, base_url="http://127.0.0.1:8765")        # no default token header
    for headers, status in cases:
        for method, path in (("PUT", url), ("POST", "/api/import"), ("POST", f"/api/captures/{cid}/suggest"),
                             ("POST", "/api/export")):
            r = bare.request(method, path, content=body, headers=headers)
            assert r.status_code == status, (headers, path, r.text)
    assert not (caps / cid / "labels.json").exists() and not (caps / "exports").exists()
    ok = bare.put(url, content=body, headers={"content-type": "application/json; charset=utf-8", "x-gg-token": token,
                                              "origin": "http://127.0.0.1:8765"})
    assert ok.status_code == 200, ok.text
    # GET needs no token (it changes nothing); the page learns the token from the config
    assert bare.get("/api/config").json()["token"] == token
    assert create_app(caps).state.token != token                          # minted per server run


def test_links_out_of_the_captures_folder_are_refused(client, caps, tmp_path):
    outside = tmp_path / "outside"
    outside.mkdir()
    shutil.copyfile(caps / "scene_000000" / "rgb.png", outside / "secret.png")
    for cid in ("scene_000000", "scene_000001"):
        assert put(client, cid, dict(_level_doc(caps, cid), reviewed=True), 0).status_code == 200
    (caps / "scene_000000" / "rgb.png").unlink()
    (caps / "scene_000000" / "rgb.png").symlink_to(outside / "secret.png")
    before = (caps / "scene_000000" / "labels.json").read_bytes()
    cid = "scene_000000"
    for r in (client.get(f"/api/captures/{cid}/image"), client.get(f"/api/captures/{cid}/labels"),
              client.post(f"/api/captures/{cid}/views", json={"front": [10, 10, 100, 100], "levels": []}),
              put(client, cid, _level_doc(caps, cid), 1)):
        assert r.status_code == 403, r.text
        assert "scene_000000/rgb.png" in r.json()["detail"] and "outside" in r.json()["detail"]
    assert (caps / cid / "labels.json").read_bytes() == before
    # a link that stays inside the folder is fine
    (caps / "scene_000001" / "rgb.png").rename(caps / "scene_000001" / "rgb_orig.png")
    (caps / "scene_000001" / "rgb.png").symlink_to("rgb_orig.png")
    assert client.get("/api/captures/scene_000001/image").status_code == 200
    # a labels.json linked out of the folder is not written through
    (caps / "scene_000002" / "labels.json").symlink_to(outside / "labels.json")
    assert put(client, "scene_000002", {"schema_version": "1.1.0", "image": "rgb.png", "objects": []}, 0).status_code == 403
    assert not (outside / "labels.json").exists()
    # one refused capture: the exports skip it, say so, and export the rest
    for fmt in ("yolo", "coco"):
        r = client.post("/api/export", json={"format": fmt})
        assert r.status_code == 200, r.text
        assert set(r.json()["skipped"]) == {"scene_000000", "scene_000002"} and r.json()["counts"]["images"] == 1
    r = CliRunner().invoke(main, ["label-export", str(caps), "--format", "coco", "--out", str(tmp_path / "c.json")])
    assert r.exit_code == 0 and "warning: skipped scene_000000" in r.output and "1 images" in r.output, r.output
    assert [im["file_name"] for im in json.loads((tmp_path / "c.json").read_text())["images"]] == ["scene_000001/rgb.png"]


# ---------- semantics ----------

def test_done_is_what_the_user_says_and_both_exports_agree(client, caps, tmp_path):
    full = gt_doc(caps, "scene_000000")
    assert len(full["objects"]) >= 2
    one = {"schema_version": "1.1.0", "image": "rgb.png", "objects": full["objects"][:1]}    # 1 of N labelled
    assert put(client, "scene_000000", one, 0).json()["status"] == "in progress"
    assert put(client, "scene_000001", {"schema_version": "1.1.0", "image": "rgb.png", "reviewed": True,
                                        "objects": []}, 0).json()["status"] == "done"     # nothing on it: a negative
    # scene_000002 never touched
    lst = client.get("/api/captures").json()
    assert [c["status"] for c in lst["captures"]] == ["in progress", "done", "empty"]
    assert lst["progress"]["done"] == 1

    def exported(include):
        y = client.post("/api/export", json={"format": "yolo", "include": include, "val_fraction": 0.0}).json()
        c = client.post("/api/export", json={"format": "coco", "include": include}).json()
        ydir, coco = caps.parent / y["path"], json.loads((caps.parent / c["path"]).read_text())
        y_ids = sorted(p.stem for p in ydir.glob("labels/*/*.txt"))
        c_ids = sorted(im["file_name"].split("/")[0] for im in coco["images"])
        assert y_ids == c_ids                                                 # the same images in both
        assert y["counts"]["objects"] == c["counts"]["objects"] == len(coco["annotations"])
        return y_ids, len(coco["annotations"])

    assert exported("done") == (["scene_000001"], 0)
    assert exported("all") == (["scene_000000", "scene_000001"], 1)
    assert client.post("/api/export", json={"format": "coco", "include": "some"}).status_code == 422
    r = CliRunner().invoke(main, ["label-export", str(caps), "--format", "coco", "--out", str(tmp_path / "a.json"),
                                  "--include", "all"])
    assert r.exit_code == 0 and "2 images, 1 boxes" in r.output, r.output


def test_suggestions_take_a_score_threshold(client):
    lo = client.post("/api/captures/scene_000000/suggest", json={"min_score": 0.0}).json()
    hi = client.post("/api/captures/scene_000000/suggest", json={"min_score": 0.6}).json()
    assert lo["suggestions"] and all(s["score"] >= 0.6 for s in hi["suggestions"])
    assert len(hi["suggestions"]) < len(lo["suggestions"])
    assert client.post("/api/captures/scene_000000/suggest", json={"min_score": 2}).status_code == 422
    st = client.get("/api/model").json()
    assert st["phase"] == "ready" and st["load_s"] > 0


def test_suggestions_at_the_lowest_threshold_hold_the_point_proposals(caps):
    """An object the front detector cannot see (its pixels painted the table's colour, its
    depth kept) is suggested from its points below the proposals' confidence, and not above it."""
    import dataclasses

    from goalgrasp_data.rcv.detect import PROPOSAL_CONF
    from goalgrasp_data.scene.capture_io import write_capture

    sc = read_capture(caps / "scene_000001")
    o = max(sc.gt.objects, key=lambda o: (sc.instance_mask == o.object_id).sum())   # the most pixels
    rgb = sc.rgb.copy()
    rgb[sc.instance_mask == o.object_id] = np.median(sc.rgb[sc.instance_mask == 0], axis=0).astype(rgb.dtype)
    write_capture(dataclasses.replace(sc, rgb=rgb), caps / "painted")
    client = make_client(create_app(caps))
    lo = client.post("/api/captures/painted/suggest", json={"min_score": 0.0}).json()["suggestions"]
    hi = client.post("/api/captures/painted/suggest", json={"min_score": 0.05}).json()["suggestions"]
    assert any(s["score"] == pytest.approx(PROPOSAL_CONF) for s in lo)
    assert all(s["score"] >= 0.05 for s in hi)


def test_views_carry_the_side_view_cues(client, caps):
    from goalgrasp_data.rcv.labels import VIEW_SCALE_M

    o = gt_doc(caps, "scene_000000")["objects"][0]
    v = client.post("/api/captures/scene_000000/views", json={"front": o["front"], "levels": []}).json()
    cues = v["cues"]
    assert cues["camera"] == {"top": "bottom", "side": "left"}
    assert cues["bar_px"] == pytest.approx(0.05 / VIEW_SCALE_M)
    # the ground line is the side box's bottom for an object standing on the table (z = 0)
    assert cues["ground_v"] == pytest.approx(o["levels"][0]["side"][3], abs=3)


def test_label_export_errors_are_clear(caps, tmp_path):
    """COCO into a folder that does not exist yet creates it (as YOLO does); a folder with no
    captures is an error, not an empty file; an existing --out is kept unless --overwrite."""
    client = make_client(create_app(caps))
    d = gt_doc(caps, "scene_000001")
    assert put(client, "scene_000001", {"schema_version": "1.1.0", "image": "rgb.png", "reviewed": True,
                                        "objects": d["objects"]}, 0).status_code == 200
    coco = tmp_path / "missing_dir" / "x.json"
    r = CliRunner().invoke(main, ["label-export", str(caps), "--format", "coco", "--out", str(coco)])
    assert r.exit_code == 0 and json.loads(coco.read_text())["annotations"], r.output
    before = coco.read_bytes()
    r = CliRunner().invoke(main, ["label-export", str(caps), "--format", "coco", "--out", str(coco)])
    assert r.exit_code == 2 and "--overwrite" in r.stderr and coco.read_bytes() == before
    r = CliRunner().invoke(main, ["label-export", str(caps), "--format", "coco", "--out", str(coco), "--overwrite"])
    assert r.exit_code == 0, r.output
    empty = tmp_path / "no_captures"
    empty.mkdir()
    r = CliRunner().invoke(main, ["label-export", str(empty), "--format", "coco", "--out", str(tmp_path / "e.json")])
    assert r.exit_code == 2 and "no captures" in r.stderr and not (tmp_path / "e.json").exists()
