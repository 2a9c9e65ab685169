"""Label documents against a hostile user (issue 29, items 12-14): one validator for saves,
imports and readers; imports all or nothing; absurd numbers refused with the field named (never
a 500); a FIFO never waited on; a file the old code wrote stays fixable. Real server (FastAPI's
TestClient), real capture folders, real CLI."""

import copy
import json
import os
import re
import shutil
import subprocess
import sys
import threading

import numpy as np
import pytest
from click.testing import CliRunner
from fastapi.testclient import TestClient

from goalgrasp_data.cli import main
from goalgrasp_data.label.app import create_app
from goalgrasp_data.label.document import check_doc
from goalgrasp_data.rcv.label_doc import LEVELS as DOC_LEVELS
from goalgrasp_data.rcv.labels import LEVELS, labels_json_from_gt, read_capture_labels, read_labels_json
from goalgrasp_data.scene.capture_io import read_capture
from goalgrasp_data.synth.catalogue import load_catalogue
from goalgrasp_data.synth.runner import run_synth

CLASSES = load_catalogue().names()
#: a problem starts with the path of its field (``objects/0/front``) or a file and line
FIELD = re.compile(r"^[A-Za-z_()][\w()/.\- ]*(:\d+)?(: annotations\[\d+\](/bbox)?)?: ")


@pytest.fixture(scope="module")
def captures_src(tmp_path_factory):
    out = tmp_path_factory.mktemp("safety_src") / "caps"
    run_synth(out, 3, seed=21, mix=(("multi", 1.0),))
    return out


@pytest.fixture(scope="module")
def gt_docs(captures_src):
    return {p.name: labels_json_from_gt(read_capture(p), np.random.default_rng(0))
            for p in sorted(captures_src.iterdir()) if (p / "camera.json").is_file()}


@pytest.fixture
def caps(captures_src, tmp_path):
    d = tmp_path / "caps"
    shutil.copytree(captures_src, d)
    return d


def make_client(d):
    app = create_app(d)
    return TestClient(app, base_url="http://127.0.0.1:8765", headers={"x-gg-token": app.state.token},
                      raise_server_exceptions=False)


def labels_files(d) -> dict:
    return {p.parent.name: p.read_bytes() for p in sorted(d.glob("*/labels.json")) if p.is_file()}


def doc_of(gt_docs, cid, n=1):
    return {"schema_version": "1.1.0", "image": "rgb.png", "objects": copy.deepcopy(gt_docs[cid]["objects"][:n])}


def put(client, cid, doc, base=0):
    return client.put(f"/api/captures/{cid}/labels", json={"base_revision": base, "doc": doc})


def test_the_two_level_counts_agree():
    assert DOC_LEVELS == LEVELS


# ---------- item 12: imports ----------

def test_a_yolo_import_with_one_bad_box_writes_nothing(caps):
    c = make_client(caps)
    files = {"data.yaml": "names: [apple]", "labels/scene_000000.txt": "0 0.5 0.5 0.1 0.1\n",
             "labels/scene_000001.txt": "0 0.5 0.5 0.1 0.1\n0 nan 0.5 0.1 0.1\n"}
    r = c.post("/api/import", json={"format": "yolo", "files": files})
    assert r.status_code == 422 and "scene_000001.txt:2" in r.json()["detail"], r.text
    assert labels_files(caps) == {}                        # the first capture was not written either


@pytest.mark.parametrize("fmt, files, where", [
    ("yolo", {"data.yaml": "names: [apple]", "labels/scene_000000.txt": "0 0.5 0.5 0.1 0.1\n0 0.5 0.5 0 0.1\n"},
     "scene_000000.txt:2"),
    ("yolo", {"data.yaml": "names: [apple]", "labels/scene_000000.txt": "0 0.5 0.5 -0.005 0.1\n"}, "scene_000000.txt:1"),
    ("yolo", {"data.yaml": "names: [apple]", "labels/scene_000000.txt": "0 0.5 0.5 0.001 0.1\n"}, "scene_000000.txt:1"),
    ("coco", {"a.json": json.dumps({"images": [{"id": 1, "file_name": "scene_000001.png"}],
                                    "categories": [{"id": 1, "name": "apple"}],
                                    "annotations": [{"image_id": 1, "category_id": 1, "bbox": [10, 10, -5, 20]}]})},
     "annotations[0]"),
    ("coco", {"a.json": '{"images": [{"id": 1, "file_name": "scene_000001.png"}], "categories": [{"id": 1, '
                        '"name": "apple"}], "annotations": [{"image_id": 1, "category_id": 1, "bbox": [NaN, 1, 5, 5]}]}'},
     "annotations[0]"),
    ("coco", {"a.json": json.dumps({"images": [{"id": 1, "file_name": "scene_000001.png"}],
                                    "categories": [{"id": 1, "name": "apple"}],
                                    "annotations": [{"image_id": 1, "category_id": 1, "bbox": [5000, 10, 5, 20]}]})},
     "annotations[0]"),
])
def test_imported_boxes_without_area_or_numbers_are_refused(caps, fmt, files, where):
    c = make_client(caps)
    r = c.post("/api/import", json={"format": fmt, "files": files})
    assert r.status_code == 422 and where in r.json()["detail"] and "nothing was imported" in r.json()["detail"], r.text
    assert labels_files(caps) == {}


def test_imported_boxes_are_clipped_and_the_image_stays_saveable(caps):
    """A box a tool wrote a hair outside [0, 1] is clipped into the image; the saved document
    passes the validator, so the image can be saved again as it is."""
    c = make_client(caps)
    files = {"data.yaml": "names: [apple]", "labels/scene_000000.txt": "0 0.002 0.5 0.01 0.1\n"}
    r = c.post("/api/import", json={"format": "yolo", "files": files})
    assert r.status_code == 200 and r.json()["added"] == 1, r.text
    got = c.get("/api/captures/scene_000000/labels").json()
    assert got["doc"]["objects"][0]["front"][0] == 0 and got["problems"] == []
    assert put(c, "scene_000000", got["doc"], got["doc"]["revision"]).status_code == 200


def test_a_linked_capture_folder_is_named_and_the_rest_imported(caps, tmp_path):
    """The choice: a capture folder that is a link is never followed (inside the folder or not):
    it is listed with its message, refused by name, and left out of imports and exports."""
    os.symlink(caps / "scene_000000", caps / "linked")              # inside the captures folder
    outside = tmp_path / "elsewhere"
    shutil.copytree(caps / "scene_000002", outside)
    os.symlink(outside, caps / "linked_out")                         # outside it
    c = make_client(caps)
    files = {"data.yaml": "names: [apple]", "labels/scene_000001.txt": "0 0.5 0.5 0.1 0.1\n",
             "labels/linked.txt": "0 0.5 0.5 0.1 0.1\n"}
    r = c.post("/api/import", json={"format": "yolo", "files": files})
    assert r.status_code == 200, r.text
    assert r.json()["added"] == 1 and set(r.json()["refused"]) == {"linked", "linked_out"}
    assert "is a link" in r.json()["refused"]["linked"]
    assert set(labels_files(caps)) == {"scene_000001"} and not (outside / "labels.json").exists()
    coco = {"images": [{"id": 1, "file_name": "linked/rgb.png"}], "categories": [{"id": 1, "name": "apple"}],
            "annotations": [{"image_id": 1, "category_id": 1, "bbox": [10, 10, 50, 50]}]}
    r = c.post("/api/import", json={"format": "coco", "files": {"a.json": json.dumps(coco)}})
    assert r.status_code == 200 and r.json()["added"] == 0 and r.json()["unmatched"] == ["linked/rgb.png"]
    for name in ("linked", "linked_out"):
        r = put(c, name, {"schema_version": "1.1.0", "image": "rgb.png", "objects": []})
        assert r.status_code == 403 and name in r.json()["detail"]
    lst = {x["id"]: x for x in c.get("/api/captures").json()["captures"]}
    assert lst["linked"]["status"] == "error" and "link" in lst["linked"]["error"]
    assert lst["scene_000001"]["status"] == "in progress"
    (tmp_path / "y" / "labels").mkdir(parents=True)
    (tmp_path / "y" / "data.yaml").write_text("names: [apple]")
    (tmp_path / "y" / "labels" / "scene_000002.txt").write_text("0 0.5 0.5 0.2 0.2\n")
    r = CliRunner().invoke(main, ["label-import", str(caps), str(tmp_path / "y"), "--format", "yolo"])
    assert r.exit_code == 0 and "added 1 boxes" in r.output, r.output
    assert "warning: left out linked: linked is a link" in r.output and "left out linked_out" in r.output, r.output


def test_an_import_is_undone_when_a_later_file_cannot_be_renamed(caps, gt_docs, monkeypatch):
    """All or nothing down to the renames: the second capture's rename fails (a full disk, say)
    after the first was swapped in; the first file gets its old bytes back."""
    c = make_client(caps)
    assert put(c, "scene_000000", doc_of(gt_docs, "scene_000000")).status_code == 200
    before = labels_files(caps)
    import goalgrasp_data.label.store as store_mod

    real, calls = store_mod.os.replace, []

    def replace(a, b):
        calls.append(b)
        if len(calls) == 2:
            raise OSError(28, "No space left on device")
        return real(a, b)

    monkeypatch.setattr(store_mod.os, "replace", replace)
    files = {"data.yaml": "names: [apple]", "labels/scene_000000.txt": "0 0.1 0.1 0.05 0.05\n",
             "labels/scene_000001.txt": "0 0.5 0.5 0.1 0.1\n"}
    r = c.post("/api/import", json={"format": "yolo", "files": files})
    assert r.status_code == 500 and "No space left on device" in r.json()["detail"], r.text
    assert len(calls) == 3                                       # two renames, then the first put back
    assert labels_files(caps) == before
    assert not [p for p in caps.rglob("*partial*")] and not [p for p in caps.rglob("*.back")]


# ---------- item 13: absurd numbers ----------

def _set(path, value):
    def mut(doc):
        *head, last = path
        x = doc
        for k in head:
            x = x[k]
        x[last] = value
    return mut


ABSURD = [
    ("front[2] = 10**400", _set(["objects", 0, "front", 2], 10 ** 400), "objects/0/front/2"),
    ("objects = 5", _set(["objects"], 5), "objects"),
    ("id = 10**400", _set(["objects", 0, "id"], 10 ** 400), "objects/0/id"),
    ("id = 2**31", _set(["objects", 0, "id"], 2 ** 31), "objects/0/id"),
    ("scale_m = 1e-300", _set(["objects", 0, "levels", 0, "view", "scale_m"], 1e-300), "objects/0/levels/0/view/scale_m"),
    ("scale_m = 3.0", _set(["objects", 0, "levels", 1, "view", "scale_m"], 3.0), "objects/0/levels/1/view/scale_m"),
    ("size_px = 10**12", _set(["objects", 0, "levels", 0, "view", "size_px"], 10 ** 12), "objects/0/levels/0/view/size_px"),
    ("top w = 0", _set(["objects", 0, "levels", 0, "top", 2], 0), "objects/0/levels/0/top"),
    ("side far off the view", _set(["objects", 0, "levels", 0, "side"], [900, 900, 950, 950]), "objects/0/levels/0/side"),
    ("prev_box_table size 0", _set(["objects", 0, "levels", 1, "view", "prev_box_table", "size"], [0, 0, 0]),
     "objects/0/levels/1/view/prev_box_table/size"),
    ("front of zero width", _set(["objects", 0, "front", 2], None), "objects/0/front"),
    ("three levels", lambda d: d["objects"][0]["levels"].append(d["objects"][0]["levels"][-1]), "objects/0/levels"),
]


@pytest.mark.parametrize("name, mut, field", ABSURD, ids=[a[0] for a in ABSURD])
def test_absurd_numbers_are_refused_with_the_field(caps, gt_docs, name, mut, field):
    c = make_client(caps)
    doc = doc_of(gt_docs, "scene_000000")
    if name == "front of zero width":
        f = doc["objects"][0]["front"]
        mut = _set(["objects", 0, "front", 2], f[0])
    mut(doc)
    r = put(c, "scene_000000", doc)
    assert r.status_code == 422, (r.status_code, r.text[:300])
    assert field in r.json()["detail"], r.json()["detail"]
    assert labels_files(caps) == {}


def test_absurd_request_numbers_are_refused(caps, gt_docs):
    c = make_client(caps)
    doc = doc_of(gt_docs, "scene_000000")
    for base in (10 ** 400, -1, True, 1.5):
        r = c.put("/api/captures/scene_000000/labels", json={"base_revision": base, "doc": doc})
        assert r.status_code == 422, (base, r.text)
    body = '{"base_revision": 0, "doc": {"schema_version": "1.1.0", "image": "rgb.png", "objects": [], "x": %s}}' % ("9" * 5000)
    r = c.put("/api/captures/scene_000000/labels", content=body.encode(), headers={"content-type": "application/json"})
    assert r.status_code == 422 and "not JSON" in r.json()["detail"]
    assert labels_files(caps) == {}


def test_readers_refuse_a_hand_edited_file_by_name_and_go_on(caps, gt_docs, tmp_path):
    """rcv labels and label-export: the capture whose labels.json fails the validator is skipped
    with its file and field named; the others are used. (Before: an id of 10**400 crashed
    rcv labels with a file name too long; a negative width trained and exported as it was.)"""
    for cid, d in gt_docs.items():
        (caps / cid / "labels.json").write_text(json.dumps(d))
    bad = copy.deepcopy(gt_docs["scene_000001"])
    bad["objects"][0]["id"] = 10 ** 400
    (caps / "scene_000001" / "labels.json").write_text(json.dumps(bad))
    neg = copy.deepcopy(gt_docs["scene_000002"])
    u0, v0, u1, v1 = neg["objects"][0]["front"]
    neg["objects"][0]["front"] = [u1, v0, u0, v1]                      # negative width, as the old import wrote
    (caps / "scene_000002" / "labels.json").write_text(json.dumps(neg))
    r = CliRunner().invoke(main, ["label-export", str(caps), "--format", "coco", "--out", str(tmp_path / "c.json")])
    assert r.exit_code == 0, r.output
    assert "skipped scene_000001" in r.output and "objects/0/id" in r.output
    assert "skipped scene_000002" in r.output and "objects/0/front" in r.output and "no area" in r.output
    coco = json.loads((tmp_path / "c.json").read_text())
    assert [im["file_name"] for im in coco["images"]] == ["scene_000000/rgb.png"]
    assert all(a["bbox"][2] > 0 and a["bbox"][3] > 0 for a in coco["annotations"])
    docs, refused = read_capture_labels(sorted(p for p in caps.iterdir() if p.is_dir()))
    assert set(refused) == {caps / "scene_000001", caps / "scene_000002"} and set(docs) == {caps / "scene_000000"}
    with pytest.raises(Exception, match="objects/0/id"):
        read_labels_json(caps / "scene_000001" / "labels.json")
    # rcv labels goes on with the good capture and the synthetic ground truth of the others? No:
    # a refused labels.json is not replaced by gt.json (the user's labels win); two captures are needed
    shutil.copytree(caps / "scene_000000", caps / "scene_000003")
    r = CliRunner().invoke(main, ["rcv", "labels", str(caps), "--out", str(tmp_path / "set")])
    assert r.exit_code == 0, r.output
    assert "skipped scene_000001" in r.output and "skipped scene_000002" in r.output
    assert json.loads((tmp_path / "set" / "labels.json").read_text())["scenes"] == 2


# ---------- item 17: files handed to label-import that are not what they say ----------

@pytest.mark.parametrize("fmt, make, words", [
    ("coco", lambda t: (t / "cocodir").mkdir() or t / "cocodir", ["cocodir: is a folder", "--format yolo"]),
    ("coco", lambda t: (t / "a.json").write_bytes(b'{"images": [], "categories": [{"id": 1, "name": "apple\xff"}], '
                                                  b'"annotations": []}') and t / "a.json",
     ["a.json: not UTF-8 text (byte 54)"]),
    ("coco", lambda t: os.mkfifo(t / "f.json") or t / "f.json", ["f.json: is a FIFO"]),
    ("yolo", lambda t: [(t / "y" / "labels").mkdir(parents=True), (t / "y" / "data.yaml").write_text("names: [apple]"),
                        (t / "y" / "labels" / "scene_000000.txt").write_bytes(b"0 0.5 0.5 0.1 0.1 \xff\xfe\n")] and t / "y",
     ["scene_000000.txt: not UTF-8 text (byte 18)"]),
], ids=["coco-folder", "coco-not-utf8", "coco-fifo", "yolo-not-utf8"])
def test_label_import_of_a_folder_fifo_or_non_utf8_file_is_named(caps, tmp_path, fmt, make, words):
    """label-import DIR --format coco gave IsADirectoryError, a COCO or YOLO file with bytes that
    are not UTF-8 a UnicodeDecodeError traceback; each is now a message naming the file, exit 2,
    nothing written (the CLI in its own process, so a FIFO waited on is a timeout)."""
    src = make(tmp_path)
    p = subprocess.run([sys.executable, "-c", "from goalgrasp_data.cli import main; main()", "label-import", str(caps),
                        str(src), "--format", fmt], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, (p.returncode, p.stderr[-2000:])
    assert "Traceback" not in p.stderr and p.stderr.startswith("error: "), p.stderr[-2000:]
    for w in words:
        assert w in p.stderr, p.stderr
    assert labels_files(caps) == {}


def test_label_export_reads_images_in_a_folder_named_with_any_bytes(captures_src, gt_docs, tmp_path):
    """label-export decoded each image with cv2.imread(path), which ends the process (SIGSEGV) on
    a path that is not UTF-8 (here the folder of captures, b'caps\\xff'); the bytes are now read by
    Python (safe_read.read_image). A capture whose own name is not UTF-8 is skipped by name (the
    label tool's capture names are letters, digits, '.', '_', '-')."""
    root = os.fsencode(tmp_path) + b"/caps\xff"
    os.mkdir(root)
    for cid in sorted(gt_docs)[:2]:
        dst = root + b"/" + cid.encode()
        shutil.copytree(captures_src / cid, os.fsdecode(dst))
        with open(dst + b"/labels.json", "w") as f:
            f.write(json.dumps(gt_docs[cid]))
    for fmt, out in (("coco", tmp_path / "c.json"), ("yolo", tmp_path / "y")):
        p = subprocess.run([sys.executable, "-c", "from goalgrasp_data.cli import main; main()", "label-export", root,
                            "--format", fmt, "--include", "all", "--out", str(out)], capture_output=True, timeout=300)
        assert p.returncode == 0, (p.returncode, p.stderr[-2000:])
        assert b"skipped" not in p.stderr, p.stderr
    assert len(json.loads((tmp_path / "c.json").read_text())["images"]) == 2
    assert len(list((tmp_path / "y" / "images").rglob("*.png"))) == 2
    import yaml

    assert yaml.safe_load((tmp_path / "y" / "data.yaml").read_text())["path"] == str(tmp_path / "y")
    # an export into a folder named with such bytes: data.yaml is still YAML (no path:, which
    # ultralytics then takes as the data.yaml's folder)
    p = subprocess.run([sys.executable, "-c", "from goalgrasp_data.cli import main; main()", "label-export", root,
                        "--format", "yolo", "--include", "all", "--out", os.fsencode(tmp_path) + b"/y\xfe"],
                       capture_output=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    with open(os.fsencode(tmp_path) + b"/y\xfe/data.yaml", "rb") as f:
        d = yaml.safe_load(f.read().decode("utf-8"))
    assert "path" not in d and d["train"] == "images/train"
    shutil.copytree(captures_src / "scene_000002", os.fsdecode(root + b"/scene\xfe"))
    p = subprocess.run([sys.executable, "-c", "from goalgrasp_data.cli import main; main()", "label-export", root,
                        "--format", "coco", "--include", "all", "--out", str(tmp_path / "c2.json")], capture_output=True,
                       timeout=300)
    assert p.returncode == 0 and b"skipped scene\\udcfe: 'scene\\udcfe' is not a capture name" in p.stderr, p.stderr


# ---------- item 14: a FIFO named labels.json or gt.json ----------

def _in_thread(fn, timeout_s=30):
    out = {}

    def run():
        try:
            out["r"] = fn()
        except BaseException as e:                               # noqa: BLE001 - reported below
            out["e"] = e
    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(timeout_s)
    return t.is_alive(), out


def _unblock(fifo):
    """Open the FIFO's write end once so a reader stuck on it returns (the old code's hang)."""
    try:
        fd = os.open(fifo, os.O_WRONLY | os.O_NONBLOCK)
        os.close(fd)
    except OSError:
        pass


def test_a_fifo_named_labels_json_is_refused_not_waited_on(caps, gt_docs, tmp_path):
    fifo = caps / "scene_000001" / "labels.json"
    os.mkfifo(fifo)
    c = make_client(caps)
    for call in (lambda: c.get("/api/captures"), lambda: c.get("/api/captures/scene_000001/labels"),
                 lambda: put(c, "scene_000001", doc_of(gt_docs, "scene_000001"))):
        hung, out = _in_thread(call)
        if hung:
            _unblock(fifo)
        assert not hung, "the request waited on the FIFO"
        r = out["r"]
        assert r.status_code in (200, 422), r.text
        text = r.text
        assert "scene_000001/labels.json" in text and "FIFO" in text, text[:300]
    assert fifo.exists() and not fifo.is_file()                     # left as it is
    lst = {x["id"]: x for x in c.get("/api/captures").json()["captures"]}
    assert lst["scene_000001"]["status"] == "error" and lst["scene_000000"]["status"] == "empty"
    # label-export in its own process, so a hang is a timeout, never a stuck suite
    (caps / "scene_000000" / "labels.json").write_text(json.dumps(dict(gt_docs["scene_000000"], reviewed=True)))
    exe = [sys.executable, "-c", "from goalgrasp_data.cli import main; main()"]
    try:
        p = subprocess.run([*exe, "label-export", str(caps), "--format", "coco", "--out", str(tmp_path / "c.json")],
                           capture_output=True, text=True, timeout=120)
    except subprocess.TimeoutExpired:
        _unblock(fifo)
        pytest.fail("label-export waited on the FIFO")
    assert p.returncode == 0, p.stderr
    assert "skipped scene_000001" in p.stderr and "FIFO" in p.stderr
    assert len(json.loads((tmp_path / "c.json").read_text())["images"]) == 1


@pytest.mark.parametrize("name", ["labels.json", "gt.json"])
def test_rcv_labels_names_a_fifo_and_reads_the_others(caps, name):
    fifo = caps / "scene_000001" / name
    fifo.unlink(missing_ok=True)
    os.mkfifo(fifo)
    hung, out = _in_thread(lambda: read_capture_labels(sorted(p for p in caps.iterdir() if p.is_dir())))
    if hung:
        _unblock(fifo)
    assert not hung
    docs, refused = out["r"]
    assert list(refused) == [caps / "scene_000001"] and "FIFO" in refused[caps / "scene_000001"]
    assert name in refused[caps / "scene_000001"]


# ---------- a file the old code wrote stays fixable ----------

def test_an_invalid_saved_file_loads_and_a_valid_edit_saves(caps, gt_docs, tmp_path):
    cid = "scene_000000"
    old = doc_of(gt_docs, cid, n=2)
    u0, v0, u1, v1 = old["objects"][1]["front"]
    old["objects"][1] = {"id": 7, "category": "apple", "source": "human", "front": [u1, v0, u0, v1], "levels": []}
    old.update(revision=3, reviewed=True)
    (caps / cid / "labels.json").write_text(json.dumps(old))                  # what the old import wrote
    c = make_client(caps)
    g = c.get(f"/api/captures/{cid}/labels")
    assert g.status_code == 200 and g.json()["doc"]["revision"] == 3
    assert any(p.startswith("objects/1/front") and "no area" in p for p in g.json()["problems"])
    assert put(c, cid, g.json()["doc"], 3).status_code == 422                  # as it is: still refused, named
    r = CliRunner().invoke(main, ["label-export", str(caps), "--format", "coco", "--out", str(tmp_path / "a.json")])
    assert r.exit_code == 0 and f"skipped {cid}" in r.output
    fixed = copy.deepcopy(g.json()["doc"])
    fixed["objects"][1]["front"] = [u0, v0, u1, v1]                            # the user redraws the box
    s = put(c, cid, fixed, 3)
    assert s.status_code == 200, s.text
    assert s.json()["doc"]["revision"] == 4 and read_labels_json(caps / cid / "labels.json", CLASSES)
    r = CliRunner().invoke(main, ["label-export", str(caps), "--format", "coco", "--out", str(tmp_path / "b.json")])
    assert r.exit_code == 0 and "skipped" not in r.output and "1 images, 2 boxes" in r.output, r.output


# ---------- property: every document validates or is refused with a field ----------

def _mutations(rng, doc):
    """A seeded random edit of a valid document: a number made absurd, a type changed, a list
    emptied or grown, a key dropped or added."""
    values = [0, -1, 1e-300, 1e300, 10 ** 20, 2 ** 53, 10 ** 400, -0.0, 0.5, 4096, 1e5, "x", None, True, [], {}, [1, 2], 3.7]
    paths = []
    stack = [((), doc)]
    while stack:
        p, v = stack.pop()
        paths.append(p)
        if isinstance(v, dict):
            stack += [((*p, k), w) for k, w in v.items()]
        elif isinstance(v, list):
            stack += [((*p, i), w) for i, w in enumerate(v)]
    out = copy.deepcopy(doc)
    for _ in range(int(rng.integers(1, 4))):
        p = paths[int(rng.integers(len(paths)))]
        if not p:
            continue
        x = out
        try:
            for k in p[:-1]:
                x = x[k]
            op = rng.integers(4)
            if op == 0 and isinstance(x, (dict, list)):
                x[p[-1]] = values[int(rng.integers(len(values)))]
            elif op == 1 and isinstance(x, dict):
                x.pop(p[-1], None)
            elif op == 2 and isinstance(x, dict):
                x["extra"] = 1
            elif isinstance(x, (dict, list)) and isinstance(x[p[-1]], (int, float)) and not isinstance(x[p[-1]], bool):
                x[p[-1]] = x[p[-1]] * float(rng.choice([-1.0, 0.0, 1e-6, 1e6]))
        except (KeyError, IndexError, TypeError):
            continue
    return out


def test_random_documents_validate_or_name_a_field(gt_docs, caps):
    rng = np.random.default_rng(29)
    base = doc_of(gt_docs, "scene_000000", n=3)
    cam = read_capture(caps / "scene_000000").camera
    W, H = cam.width, cam.height
    assert check_doc(base, CLASSES, W, H) == []
    leaves, stack = [], [((), base)]
    while stack:                                                  # every number, in turn, made absurd
        p, v = stack.pop()
        if isinstance(v, dict):
            stack += [((*p, k), w) for k, w in v.items()]
        elif isinstance(v, list):
            stack += [((*p, i), w) for i, w in enumerate(v)]
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            leaves.append(p)
    for p in leaves:
        for value in (10 ** 400, -1e300, 0):
            d = copy.deepcopy(base)
            _set(list(p), value)(d)
            assert all(FIELD.match(q) for q in check_doc(d, CLASSES, W, H)), (p, value)
    refused = 0
    for _ in range(500):
        d = _mutations(rng, base)
        problems = check_doc(d, CLASSES, W, H)
        refused += bool(problems)
        for p in problems:
            assert FIELD.match(p), p
    assert refused > 250                                          # the edits mostly break something
    c = make_client(caps)                                         # and through the server: 200 or a 4xx naming it
    for i in range(25):
        d = _mutations(rng, base)
        r = put(c, "scene_000000", d, c.get("/api/captures/scene_000000/labels").json()["doc"]["revision"])
        assert r.status_code in (200, 413, 422), (i, r.status_code, r.text[:300])
        if r.status_code == 422:
            assert ": " in r.json()["detail"]
