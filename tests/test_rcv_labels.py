"""RCV label sets from ground truth, and a real (tiny) ultralytics training run."""

import json

import numpy as np
from click.testing import CliRunner

from goalgrasp_data.cli import main
from goalgrasp_data.geometry import box_iou_3d
from goalgrasp_data.rcv import lift_box
from goalgrasp_data.rcv.labels import LEVELS, gt_samples, jitter_box, level_views, yolo_line
from goalgrasp_data.synth.runner import run_synth


def test_labels_lift_back_to_the_ground_truth(scenes, catalogue, rng):
    scene, _ = scenes["occluded"][0]
    names = catalogue.names()
    samples = gt_samples(scene, names, rng)
    fronts = [s for s in samples if s.view == "front"]
    assert len(fronts) == len([o for o in scene.gt.objects if o.visible_fraction >= 0.1])
    tops = {s.name: s for s in samples if s.view == "top"}
    sides = {s.name: s for s in samples if s.view == "side"}
    assert tops.keys() == sides.keys() and len(tops) == LEVELS * len(fronts)
    T = scene.camera.table_from_cam
    # recompute the level-1 views and lift the labels: the ground-truth box comes back
    from goalgrasp_data.geometry import invert_rigid
    from goalgrasp_data.rcv.labels import front_box, frustum_points

    for o in scene.gt.objects:
        name = f"{scene.name}_o{o.object_id}_L1"
        if name not in tops:
            continue
        b2 = front_box(o.box_table, scene.camera, invert_rigid(T))
        pts, cols = frustum_points(scene, b2, T)
        assert np.all(pts[:, 2] >= 0.004)                       # the table is not in the frustum
        _, _, views = level_views(pts, cols, T, None)
        lifted = lift_box(tops[name].label, sides[name].label, views["top"].view, views["side"].view)
        b = o.box_table
        iou = box_iou_3d(([b.center], [b.size], [b.R]), ([lifted.center], [lifted.size], [lifted.R]))[0, 0]
        assert iou > 0.999
        assert tops[name].cls == names.index(o.category)


def test_yolo_lines_are_normalised(rng):
    from goalgrasp_data.rcv.labels import Sample

    det = Sample("side", "x", np.zeros((100, 200, 3), np.uint8), 3, np.array([20.0, 10.0, 60.0, 50.0]))
    assert yolo_line(det, 200, 100) == "3 0.200000 0.300000 0.200000 0.400000"
    obb = Sample("top", "x", np.zeros((100, 100, 3), np.uint8), 1, np.array([50.0, 50.0, 40.0, 20.0, 0.0]))
    vals = np.array(yolo_line(obb, 100, 100).split()[1:], float).reshape(4, 2)
    assert sorted(map(tuple, vals.round(6))) == sorted([(0.7, 0.6), (0.3, 0.6), (0.3, 0.4), (0.7, 0.4)])


def test_jitter_moves_the_box(rng, scenes):
    b = scenes["single"][0][0].gt.objects[0].box_table
    j = jitter_box(b, rng)
    iou = box_iou_3d(([b.center], [b.size], [b.R]), ([j.center], [j.size], [j.R]))[0, 0]
    assert 0.2 < iou < 0.999


def test_label_set_and_one_epoch_training(tmp_path):
    runner = CliRunner()
    run_synth(tmp_path / "s", 3, seed=31, mix=(("multi", 1.0),), progress=False)
    res = runner.invoke(main, ["rcv", "labels", str(tmp_path / "s"), "--out", str(tmp_path / "labels"),
                               "--val-fraction", "0.34"])
    assert res.exit_code == 0, res.output
    man = json.loads((tmp_path / "labels" / "labels.json").read_text())
    assert man["views"] == ["classify", "front", "side", "top"] and len(man["classes"]) == 15
    crops = list((tmp_path / "labels" / "classify").rglob("*.png"))
    assert len(crops) == sum(man["images"]["classify"].values()) > 0
    assert {p.parent.name for p in crops} <= set(man["classes"])
    for v in ("front", "side", "top"):
        imgs = list((tmp_path / "labels" / v / "images").rglob("*.png"))
        labs = list((tmp_path / "labels" / v / "labels").rglob("*.txt"))
        assert len(imgs) == len(labs) > 0
    res = runner.invoke(main, ["rcv", "train", str(tmp_path / "labels"), "--out", str(tmp_path / "model"),
                               "--epochs", "1", "--imgsz", "64", "--batch", "8"])
    assert res.exit_code == 0, res.output
    m = json.loads((tmp_path / "model" / "manifest.json").read_text())
    assert m["views"] == ["front", "top", "side", "classify"] and m["classes"] == man["classes"]
    assert m["imgsz"]["classify"] == 96 and "metrics/accuracy_top1" in m["metrics"]["classify"]
    assert m["weights_format"] == "npz-state-dict.v1"
    from goalgrasp_data.outputs import MARKER    # the output marker (README "Conventions")

    assert sorted(p.name for p in (tmp_path / "model").iterdir() if p.name != MARKER) == sorted(
        [f"{v}.npz" for v in m["views"]] + ["manifest.json"])      # tensors only: no pickled .pt, no run folder
    for v in m["views"]:
        w = tmp_path / "model" / f"{v}.npz"
        assert w.is_file() and w.stat().st_size > 1e6              # real weights, a nano model
        assert str(tmp_path).encode() not in w.read_bytes()        # no machine paths inside
        with np.load(w, allow_pickle=False) as z:                  # numbers only, nothing to unpickle
            assert all(z[k].dtype.kind in "fi" for k in z.files)
    assert len(m["data_sha256"]) == 64
    # the crop classifier of the 1-epoch model gives a distribution over the model's classes
    from goalgrasp_data.rcv.detect import RCVModel
    from goalgrasp_data.scene.capture_io import read_capture

    model = RCVModel(tmp_path / "model")
    scene = read_capture(sorted((tmp_path / "s").glob("scene_*"))[0])
    probs = model.classify(scene.rgb, np.array([[100, 100, 180, 200], [0, 0, 50, 40.0]]))
    assert probs.shape == (2, 15) and np.allclose(probs.sum(1), 1, atol=1e-4) and (probs >= 0).all()
    res = runner.invoke(main, ["rcv", "train", str(tmp_path / "s"), "--out", str(tmp_path / "m2")])
    assert res.exit_code == 2 and "not a label set" in res.output


def test_labels_json_from_gt_matches_the_schema(scenes, rng):
    from goalgrasp_data.rcv.labels import labels_json_from_gt
    from goalgrasp_data.schemas import validate_json

    scene, _ = scenes["multi"][0]
    rec = labels_json_from_gt(scene, rng)
    assert validate_json(rec, "labels/rcv_labels.v1") == []
    assert len(rec["objects"]) >= 2 and all(len(o["levels"]) == LEVELS for o in rec["objects"])
    bad = json.loads(json.dumps(rec))
    bad["objects"][0]["top"] = [1, 2, 3]
    problems = validate_json(bad, "labels/rcv_labels.v1")
    assert problems and "objects/0" in problems[0]


def test_recipe_with_scenes_per_view(tmp_path):
    """A recipe whose views train on different scene counts: label sets per count, one merged
    model folder whose manifest names each view's label-set hash and carries the recipe."""
    import yaml

    from goalgrasp_data.rcv.detect import RCVModel
    from goalgrasp_data.rcv.train import train_from_recipe

    recipe = {"seed": 2, "scenes": {"front": 3, "top": 2, "side": 2}, "mix": "multi=1", "val_fraction": 0.5,
              "batch": 8, "epochs": {"front": 1, "top": 1, "side": 1}, "imgsz": {"front": 64, "top": 64, "side": 64},
              "detect_conf": 0.07}
    (tmp_path / "r.yaml").write_text(yaml.safe_dump(recipe))       # seed 2: scenes 0-1 give a train and a val split
    m = train_from_recipe(tmp_path / "r.yaml", tmp_path / "model", tmp_path / "work")
    assert m["views"] == ["front", "top", "side"] and m["detect_conf"] == 0.07 and m["recipe"] == recipe
    f2 = json.loads((tmp_path / "work" / "labels_2" / "labels.json").read_text())
    f3 = json.loads((tmp_path / "work" / "labels_3" / "labels.json").read_text())
    assert f2["scenes"] == 2 and f3["scenes"] == 3
    assert m["data_sha256"]["top"] == m["data_sha256"]["side"] != m["data_sha256"]["front"]
    model = RCVModel(tmp_path / "model")                    # loads as a model folder
    assert model.detect_conf == 0.07 and all((tmp_path / "model" / f"{v}.npz").is_file() for v in m["views"])


def test_data_hash_is_the_same_wherever_the_labels_are(tmp_path):
    """The same label set written to two folders hashes the same (data.yaml's absolute ``path:``
    is left out), and a changed label file changes the hash."""
    from goalgrasp_data.rcv.labels import write_label_set
    from goalgrasp_data.rcv.train import data_hash
    from goalgrasp_data.synth.catalogue import load_catalogue

    run_synth(tmp_path / "s", 2, seed=32, mix=(("multi", 1.0),), progress=False)
    dirs = sorted((tmp_path / "s").glob("scene_*"))
    names = load_catalogue().names()
    write_label_set(dirs, tmp_path / "a" / "labels", names, seed=3)
    write_label_set(dirs, tmp_path / "b" / "other", names, seed=3)
    assert str(tmp_path / "a") in (tmp_path / "a" / "labels" / "front" / "data.yaml").read_text()
    assert data_hash(tmp_path / "a" / "labels") == data_hash(tmp_path / "b" / "other")
    lab = sorted((tmp_path / "b" / "other" / "top" / "labels").rglob("*.txt"))[0]
    lab.write_text(lab.read_text() + "0 0.5 0.5 0.5 0.5 0.6 0.6 0.4 0.6\n")
    assert data_hash(tmp_path / "a" / "labels") != data_hash(tmp_path / "b" / "other")


def test_rcv_labels_label_export_and_the_page_take_the_same_images_and_name_every_skip(tmp_path):
    """One definition of a labelled image (``label_selection``): done by default, ``--include all``
    also the images not done that hold boxes. Both commands name every image they skip (not done)
    and every object lacking levels; the page's list says the same statuses."""
    import shutil
    from pathlib import Path

    from fastapi.testclient import TestClient

    from goalgrasp_data.label.app import create_app

    real = Path(__file__).parent / "data" / "real"
    caps = tmp_path / "caps"
    for n in ("6dof_red_mug", "6dof_blue_mug", "6dof_green_bowl", "6dof_white_bowl"):
        shutil.copytree(real / n, caps / n)

    def edit(n, f):
        p = caps / n / "labels.json"
        d = json.loads(p.read_text())
        f(d)
        p.write_text(json.dumps(d))

    edit("6dof_green_bowl", lambda d: d.update(reviewed=False))                      # not done
    edit("6dof_white_bowl", lambda d: d["objects"][0].update(levels=[]))             # done, 0 of 2 levels
    r = CliRunner().invoke(main, ["rcv", "labels", str(caps), "--out", str(tmp_path / "set")])
    assert r.exit_code == 0, r.output
    assert "skipped 6dof_green_bowl: not marked done (1 object(s))" in r.output
    assert "6dof_white_bowl: object 1 (bowl): 0 of 2 levels" in r.output
    m = json.loads((tmp_path / "set" / "labels.json").read_text())
    assert m["scenes"] == 3 and m["skipped"] == {"6dof_green_bowl": m["skipped"]["6dof_green_bowl"]}
    r = CliRunner().invoke(main, ["label-export", str(caps), "--format", "coco", "--out", str(tmp_path / "c.json")])
    assert r.exit_code == 0 and "skipped 6dof_green_bowl: not marked done" in r.output, r.output
    coco = json.loads((tmp_path / "c.json").read_text())
    assert sorted(im["file_name"].split("/")[0] for im in coco["images"]) == ["6dof_blue_mug", "6dof_red_mug",
                                                                             "6dof_white_bowl"]
    lst = TestClient(create_app(caps), base_url="http://127.0.0.1").get("/api/captures").json()
    assert [c["status"] for c in lst["captures"]] == ["done", "in progress", "done", "done"]
    r = CliRunner().invoke(main, ["rcv", "labels", str(caps), "--out", str(tmp_path / "all"), "--include", "all"])
    assert r.exit_code == 0 and "skipped" not in r.output, r.output
    assert json.loads((tmp_path / "all" / "labels.json").read_text())["scenes"] == 4
