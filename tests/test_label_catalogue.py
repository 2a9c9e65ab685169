"""gg-data label under a user catalogue (pipelines/examples/my_objects.yaml), server side, on the
committed real captures (tests/data/real, NOTICE.md): the shipped model still suggests, with
shape classes (``unknown:<shape_class>``) for the classes it does not share; an image labelled
under another catalogue names its objects outside the catalogue and can be fixed one object at
a time; a folder-wide re-class."""

import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from goalgrasp_data.label.app import create_app
from goalgrasp_data.label.views import label_category
from goalgrasp_data.rcv.detect import Detection
from goalgrasp_data.rcv.passes.unknown import UNKNOWN_PREFIX
from goalgrasp_data.resources import data_dir
from goalgrasp_data.synth.catalogue import load_catalogue

REAL = Path(__file__).parent / "data" / "real"
MINE = load_catalogue(data_dir("pipelines") / "examples" / "my_objects.yaml").names()


def copy_real(tmp_path, names, keep_labels=True):
    caps = tmp_path / "caps"
    caps.mkdir()
    for n in names:
        shutil.copytree(REAL / n, caps / n)
        if not keep_labels:
            (caps / n / "labels.json").unlink()
    return caps


def client_of(app):
    return TestClient(app, base_url="http://127.0.0.1:8765", headers={"x-gg-token": app.state.token})


def test_the_shipped_model_suggests_shape_classes_under_a_user_catalogue(tmp_path):
    caps = copy_real(tmp_path, ["6dof_red_mug"], keep_labels=False)
    app = create_app(caps, classes=MINE, preload_model=True)      # what `gg-data label --catalogue` serves
    c = client_of(app)
    assert c.get("/api/model").json()["phase"] in ("loading", "ready")   # never "not loaded" once started
    cfg = c.get("/api/config").json()
    assert cfg["classes"] == MINE and cfg["model_shapes"] is True
    r = c.post("/api/captures/6dof_red_mug/suggest", json={})
    assert r.status_code == 200, r.text
    sug = r.json()["suggestions"]
    assert sug, "no suggestion on a real capture under a user catalogue"
    assert all(s["category"] in MINE or s["category"].startswith(UNKNOWN_PREFIX) for s in sug)
    # the mug is found: a shape-class box over the labelled mug, with both levels ready to accept
    mug = json.loads((REAL / "6dof_red_mug" / "labels.json").read_text())["objects"][0]["front"]

    def iou(a, b):
        w = max(0, min(a[2], b[2]) - max(a[0], b[0]))
        h = max(0, min(a[3], b[3]) - max(a[1], b[1]))
        return w * h / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - w * h)

    best = max(sug, key=lambda s: iou(s["front"], mug))
    assert iou(best["front"], mug) > 0.5 and len(best["levels"]) == 2
    assert best["category"].startswith(UNKNOWN_PREFIX)


def test_a_model_of_the_users_classes_suggests_them():
    """A fine-tuned model's classes are label classes: its detections keep them; a class it does
    not share with the labels becomes the shape class of the box's points."""
    from goalgrasp_data.geometry import Box3D

    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-0.04, 0.04, (400, 2)), rng.uniform(0, 0.18, 400)]
    pts = pts[np.hypot(pts[:, 0], pts[:, 1]) < 0.03]                      # an upright cylinder
    box = Box3D(np.array([0, 0, 0.09]), np.array([0.06, 0.06, 0.18]), np.eye(3))
    d = Detection("mustard_bottle", 0.9, np.array([10.0, 10, 60, 90]), box, pts)
    assert label_category(d, MINE) == "mustard_bottle"
    d.category = "jar"                                                    # the shipped model's class
    assert label_category(d, MINE) == "unknown:cylinder"
    assert label_category(d, None) == "jar"


def test_an_image_of_another_catalogue_names_its_objects_and_saves_one_fix(tmp_path):
    caps = copy_real(tmp_path, ["arc_parallel_0", "arc_parallel_1"])
    c = client_of(create_app(caps, classes=MINE))
    r = c.get("/api/captures/arc_parallel_0/labels").json()
    assert [o["category"] for o in r["outside"]] == ["pen", "screw", "pen", "jar"]
    assert r["problems"] and all(b is not None for b in r["boxes"].values())     # the boxes still show
    doc = r["doc"]
    doc["objects"][3]["category"] = "mustard_bottle"                     # re-class one object
    s = c.put("/api/captures/arc_parallel_0/labels", json={"base_revision": doc["revision"], "doc": doc})
    assert s.status_code == 200, s.text
    assert [o["category"] for o in s.json()["outside"]] == ["pen", "screw", "pen"]
    doc = s.json()["doc"]
    del doc["objects"][1]                                                # delete another
    s = c.put("/api/captures/arc_parallel_0/labels", json={"base_revision": doc["revision"], "doc": doc})
    assert s.status_code == 200, s.text
    saved = json.loads((caps / "arc_parallel_0" / "labels.json").read_text())
    assert [o["category"] for o in saved["objects"]] == ["pen", "pen", "mustard_bottle"]
    # a changed object must be valid: a new class outside the catalogue is still refused
    doc = s.json()["doc"]
    doc["objects"][0]["front"][0] += 1
    s = c.put("/api/captures/arc_parallel_0/labels", json={"base_revision": doc["revision"], "doc": doc})
    assert s.status_code == 422 and "'pen' is not one of" in s.json()["detail"]
    # folder-wide: every "pen" becomes a tuna_can, in both images, in one step
    r = c.post("/api/reclass", json={"from": "pen", "to": "tuna_can"})
    assert r.status_code == 200, r.text
    assert r.json()["images"] == ["arc_parallel_0", "arc_parallel_1"] and r.json()["objects"] == 4
    cats = [o["category"] for o in json.loads((caps / "arc_parallel_1" / "labels.json").read_text())["objects"]]
    assert cats == ["jar", "tuna_can", "screw", "tuna_can"]
    assert c.post("/api/reclass", json={"from": "jar", "to": "pen"}).status_code == 422   # not a class here
