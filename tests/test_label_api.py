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


@pytest.fixture
def client(caps):
    return TestClient(create_app(caps))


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
    assert s.json()["doc"]["revision"] == 1 and s.json()["status"] == "labelled"
    on_disk = read_labels_json(caps / cid / "labels.json")
    assert on_disk["objects"][0]["box_table"]["size"] == pytest.approx(b["size"], abs=1e-6)
    lst = client.get("/api/captures").json()
    assert lst["progress"]["labelled"] == 1 and lst["progress"]["total"] == 3
    assert lst["progress"]["per_class"] == {o["category"]: 1}
    assert [c["status"] for c in lst["captures"]] == ["labelled", "empty", "empty"]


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
        assert put(client, cid, {"schema_version": "1.1.0", "image": "rgb.png", "objects": d["objects"]}, 0).status_code == 200
    y = client.post("/api/export", json={"format": "yolo", "val_fraction": 0.0}).json()
    c = client.post("/api/export", json={"format": "coco"}).json()
    ydir, cfile = caps.parent / y["path"], caps.parent / c["path"]
    assert ydir.is_relative_to(caps / "exports") and (ydir / "data.yaml").is_file()
    assert y["counts"]["train"] == 2 and c["counts"]["images"] == 3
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
    r = client.post("/api/captures/scene_000000/suggest")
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

    client = TestClient(create_app(caps))
    d = gt_doc(caps, "scene_000000")
    assert put(client, "scene_000000", {"schema_version": "1.1.0", "image": "rgb.png", "objects": d["objects"]}, 0).status_code == 200
    for cid in ("scene_000001", "scene_000002"):                 # unlabelled real-style captures
        (caps / cid / "gt.json").unlink()
    out = tmp_path / "labels"
    m = write_label_set(sorted(caps.glob("scene_*")), out, load_catalogue().names(), val_fraction=0.0)
    assert m["unlabelled"] == 2
    # the tool's lifted boxes give the label set its per-class size prior
    assert {c: v["n"] for c, v in m["size_prior"].items()} == {
        c: sum(o["category"] == c for o in d["objects"]) for c in {o["category"] for o in d["objects"]}}
    n = len(d["objects"])
    assert m["images"]["front"]["train"] == 1 and m["images"]["top"]["train"] == n * LEVELS
    lines = (out / "front" / "labels" / "train" / "scene_000000.txt").read_text().split("\n")
    assert len([x for x in lines if x]) == n
    r = CliRunner().invoke(main, ["label-export", str(caps), "--format", "coco", "--out", str(tmp_path / "c.json")])
    assert r.exit_code == 0 and "1 images" not in r.output and f"{n} boxes" in r.output


def test_label_command_serves_on_localhost(caps, tmp_path):
    import os
    import subprocess
    import sys
    import time
    import urllib.request

    sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent))
    from browser import free_port

    port = free_port()
    exe = os.path.join(os.path.dirname(sys.executable), "gg-data")
    p = subprocess.Popen([exe, "label", str(caps), "--port", str(port)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        cfg = None
        for _ in range(200):
            try:
                cfg = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/api/config", timeout=1).read())
                break
            except OSError:
                time.sleep(0.1)
        assert cfg is not None and cfg["levels"] == LEVELS and cfg["keys"]["undo"] == "ctrl+z"
        page = urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2).read().decode()
        assert "gg-data label" in page and "app.js" in page
    finally:
        p.terminate()
        p.wait(10)
    bad = tmp_path / "keys.yaml"
    bad.write_text("undo: n\n")
    r = CliRunner().invoke(main, ["label", str(caps), "--keys", str(bad)])
    assert r.exit_code != 0 and "more than one action" in r.output


def test_label_import_export_commands(caps, tmp_path):
    client = TestClient(create_app(caps))
    d = gt_doc(caps, "scene_000001")
    assert put(client, "scene_000001", {"schema_version": "1.1.0", "image": "rgb.png", "objects": d["objects"]}, 0).status_code == 200
    r = CliRunner().invoke(main, ["label-export", str(caps), "--format", "yolo", "--out", str(tmp_path / "y")])
    assert r.exit_code == 0, r.output
    (caps / "scene_000001" / "labels.json").unlink()
    r = CliRunner().invoke(main, ["label-import", str(caps), str(tmp_path / "y"), "--format", "yolo"])
    assert r.exit_code == 0 and f"added {len(d['objects'])} boxes to 1 images" in r.output, r.output
    r = CliRunner().invoke(main, ["label-import", str(caps), str(tmp_path / "y" / "data.yaml"), "--format", "yolo"])
    assert r.exit_code != 0 and "folder" in r.output


def test_label_export_errors_are_clear(caps, tmp_path):
    """COCO into a folder that does not exist yet creates it (as YOLO does); a folder with no
    captures is an error, not an empty file; an existing --out is kept unless --overwrite."""
    client = TestClient(create_app(caps))
    d = gt_doc(caps, "scene_000001")
    assert put(client, "scene_000001", {"schema_version": "1.1.0", "image": "rgb.png", "objects": d["objects"]}, 0).status_code == 200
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
