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


def _rot(axis, deg):
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.deg2rad(deg) * np.asarray(axis, float)).as_matrix()


def test_the_top_view_turns_to_match_the_photo_of_a_near_top_down_camera():
    """A camera looking straight down, tilted 8° to its side: the top view's "far" (the tilt)
    is the photo's left or right, so the view turns a quarter; a camera looking across the table
    needs no turn."""
    from goalgrasp_data.geometry.transforms import invert_rigid
    from goalgrasp_data.label.views import photo_turn
    from goalgrasp_data.rcv.crossview import views_for_points

    K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    down = np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])       # camera x = table x, z = table -z
    turns = {}
    for name, R in {"across": _rot([1, 0, 0], -120), "down_tilted_side": _rot([0, 1, 0], 8) @ down,
                    "down_tilted_forward": _rot([1, 0, 0], 8) @ down}.items():
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = [0.0, 0.0, 0.6] if name != "across" else [0.0, -0.5, 0.4]     # metres above the table
        v = views_for_points(np.zeros((1, 3)), T, 0.002, 256, np.array([0.0, 0.0, 0.05]))["top"]
        turns[name] = photo_turn(v, K, invert_rigid(T))
    assert turns["across"] == 0
    assert turns["down_tilted_side"] in (1, 3)
    assert turns["down_tilted_forward"] in (0, 2)


def test_cross_views_drop_flying_pixels_and_dim_the_other_objects(tmp_path):
    """On a real capture with four objects: the views of one object dim the points of the other
    labelled objects (their 3D boxes sent as ``others``); the depth streaks between an edge and the
    background (flying pixels) are not in the views shown."""
    import base64

    import cv2

    from goalgrasp_data.label.views import flying_points
    from goalgrasp_data.scene.capture_io import read_capture

    caps = copy_real(tmp_path, ["arc_parallel_0"])
    c = client_of(create_app(caps))
    r = c.get("/api/captures/arc_parallel_0/labels").json()
    o = r["doc"]["objects"][3]                            # the jar, whose frustum holds a pen
    others = [b["box_table"] for k, b in r["boxes"].items() if b and int(k) != o["id"]]

    def views(oth):
        j = c.post("/api/captures/arc_parallel_0/views", json={"front": o["front"], "levels": [], "others": oth}).json()
        return {k: cv2.imdecode(np.frombuffer(base64.b64decode(j["images"][k].split(",")[1]), np.uint8), 1).astype(int)
                for k in ("top", "side")}

    plain, dimmed = views([]), views(others)
    for k in ("top", "side"):
        lit = plain[k].sum(2) > 0
        darker = (dimmed[k].sum(2) < 0.5 * plain[k].sum(2)) & lit
        assert darker.sum() > 50, k                        # some points belong to the neighbours
        assert darker.sum() < 0.9 * lit.sum(), k           # the object's own points keep their colour
    bad = c.post("/api/captures/arc_parallel_0/views", json={"front": o["front"], "levels": [],
                                                             "others": [{"center": [0, 0]}]})
    assert bad.status_code == 422 and "others/0" in bad.json()["detail"]
    rng = np.random.default_rng(1)
    plane = np.c_[rng.uniform(0, 0.1, (20000, 2)), np.zeros(20000)]                # a surface, 0.7 mm apart
    ray = np.linspace([0.05, 0.05, 0.0], [0.05, 0.2, 0.25], 60)                     # a streak, 5 mm apart
    fly = flying_points(np.r_[plane, ray])
    assert fly[-55:].all() and fly[:-60].mean() < 0.01                              # (its foot is on the surface)
    scene = read_capture(REAL / "poseannotator_mallet")                             # streaks off its edges
    from goalgrasp_data.rcv.labels import frustum_points
    from goalgrasp_data.scene.points import table_from_cam_of

    o = json.loads((REAL / "poseannotator_mallet" / "labels.json").read_text())["objects"][1]
    pts, _ = frustum_points(scene, np.array(o["front"]), table_from_cam_of(scene))
    assert 0.01 < flying_points(pts).mean() < 0.06


def test_an_image_opened_is_detected_once_in_the_background(tmp_path):
    """With ``prefetch`` (what `gg-data label` serves) opening an image queues its detection while
    the model is idle; the suggestions asked for then are those, not a second run."""
    caps = copy_real(tmp_path, ["6dof_sugar"], keep_labels=False)
    app = create_app(caps, classes=MINE, preload_model=True, prefetch=True)
    c = client_of(app)
    assert c.get("/api/captures/6dof_sugar/labels").status_code == 200
    runner = app.state.runner
    deadline = time.time() + 300
    while not runner._cache and time.time() < deadline:           # detected on the model's thread
        time.sleep(0.2)
    (key, t), made = next(iter(runner._cache.items()))
    assert key[0] == "6dof_sugar" and t == runner.detect_conf
    r = c.post("/api/captures/6dof_sugar/suggest", json={"min_score": t}).json()
    assert [s["front"] for s in r["suggestions"]] == [s["front"] for s in made] and len(runner._cache) == 1


def test_the_side_view_dims_the_surfaces_it_sees_from_behind():
    """The cracker box's panel that faces the camera's left is seen from behind by the side view
    (from the camera's right): its print would read mirrored, so it is dimmed there; the top view
    and the points themselves (``frustum_normals`` = ``frustum_points``) are unchanged."""
    import base64

    import cv2

    from goalgrasp_data.label.views import frustum_normals, next_level
    from goalgrasp_data.rcv.labels import frustum_points, render_from_record
    from goalgrasp_data.scene.capture_io import read_capture
    from goalgrasp_data.scene.points import table_from_cam_of

    scene = read_capture(REAL / "6dof_cheezit")
    T = table_from_cam_of(scene)
    o = json.loads((REAL / "6dof_cheezit" / "labels.json").read_text())["objects"][0]
    p1, c1 = frustum_points(scene, np.array(o["front"]), T)
    p2, c2, n = frustum_normals(scene, np.array(o["front"]), T)
    assert np.array_equal(p1, p2) and np.array_equal(c1, c2) and n.shape == p1.shape
    r = next_level(scene, T, o["front"], [])
    side = cv2.imdecode(np.frombuffer(base64.b64decode(r["images"]["side"].split(",")[1]), np.uint8), 1)
    plain = render_from_record(p1, c1, T, r["view"])["side"].image
    lit = plain.sum(2) > 0
    assert side[lit].mean() < 0.8 * plain[lit].mean()
