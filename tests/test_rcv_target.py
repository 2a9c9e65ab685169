"""RCV mode 2 (one target, ``detect_target``): only the target's front boxes get the recursion,
the other objects come as neighbour boxes from their points' extent, and the target's box and
grasps are mode 1's (grasp filter bits too, where the neighbours' boxes agree)."""

import numpy as np
import pytest

from goalgrasp_data.errors import ConfigError
from goalgrasp_data.geometry.box3d import points_in_boxes
from goalgrasp_data.grasp.scene import BOX_COLLISION, EQ5_CLEARANCE, scene_grasps
from goalgrasp_data.grasp.sources import objects_from_scene, object_points_table, table_from_cam_of
from goalgrasp_data.rcv.detect import RCVModel, neighbour_boxes, target_front_indices
from goalgrasp_data.synth.compose import SynthConfig, make_scene

SEED = 997
#: scenes of seed 997 whose target (a screw among 5 others; two large boxes, one of them found
#: only by the point-proposal pass) mode 2 finds
SCENES = (2, 3)


@pytest.fixture(scope="module")
def model():
    return RCVModel()


def _target_of(scene):
    gt = scene.gt
    return gt.by_id(gt.target_id).category if gt.target_id is not None else gt.objects[0].category


def _counting(model, monkeypatch):
    seen = {"top": 0, "side": 0, "front": 0}
    orig = model.predict

    def predict(view, images, conf, timings=None):
        seen[view] += len(images)
        return orig(view, images, conf, timings)

    monkeypatch.setattr(model, "predict", predict)
    return seen


@pytest.mark.parametrize("index", SCENES)
def test_mode2_target_is_mode1s_with_fewer_crops(model, catalogue, monkeypatch, index):
    scene, _ = make_scene(catalogue, SynthConfig(), SEED, index)
    tgt = _target_of(scene)
    seen = _counting(model, monkeypatch)
    o1, T, _ = objects_from_scene(scene, "rcv", model)
    crops1 = dict(seen)
    for k in seen:
        seen[k] = 0
    o2, T2, _ = objects_from_scene(scene, "rcv", model, target=tgt)
    crops2 = dict(seen)
    monkeypatch.undo()
    np.testing.assert_array_equal(T, T2)
    assert crops2["front"] == crops1["front"] == 1
    assert crops2["top"] <= crops1["top"] and crops2["side"] <= crops1["side"]   # lifts only what it needs
    if index == 2:                                   # 6 objects: the neighbours are not lifted
        assert crops2["top"] < crops1["top"] / 2 and crops2["side"] < crops1["side"] / 2

    r1 = scene_grasps(o1, T, catalogue, seed=5, target=tgt)
    r2 = scene_grasps(o2, T, catalogue, seed=5, target=tgt)
    assert r1.objects and {o.object_id for o in r1.objects} == {o.object_id for o in r2.objects}
    assert not any(o.neighbour for o in r2.objects)
    other = ~np.uint8(EQ5_CLEARANCE | BOX_COLLISION)
    by2 = {o.object_id: j for j, o in enumerate(r2.objects)}
    for j, a in enumerate(r1.objects):
        k = by2[a.object_id]
        b = r2.objects[k]
        assert a.category == b.category and a.confidence == b.confidence
        # the cross-view detectors' float32 outputs move by ~1e-5 px between batch sizes (2 mm px)
        np.testing.assert_allclose(a.box_table.center, b.box_table.center, atol=1e-6)
        np.testing.assert_allclose(a.box_table.size, b.box_table.size, atol=1e-6)
        np.testing.assert_allclose(a.box_table.R, b.box_table.R, atol=1e-6)
        assert len(a.points_table) == len(b.points_table)
        g1, g2 = r1.of(j), r2.of(k)
        assert len(g1) == len(g2) > 0
        np.testing.assert_allclose(g1.poses, g2.poses, atol=1e-6)
        np.testing.assert_allclose(g1.width, g2.width, atol=1e-6)
        np.testing.assert_allclose(g1.extra["score"], g2.extra["score"], atol=1e-6)
        np.testing.assert_array_equal(g1.extra["filter_bits"] & other, g2.extra["filter_bits"] & other)

    # where the neighbours' boxes agree (mode 1's neighbours around mode 2's target), all bits agree
    targets2 = [o for o in o2 if not o.neighbour and o.category == tgt]
    ids2 = {o.object_id for o in targets2}
    r3 = scene_grasps(targets2 + [o for o in o1 if o.object_id not in ids2], T, catalogue, seed=5, target=tgt)
    np.testing.assert_array_equal(r3.grasps.extra["filter_bits"], r1.grasps.extra["filter_bits"])
    np.testing.assert_allclose(r3.grasps.poses, r1.grasps.poses, atol=1e-6)


def test_mode2_lifts_the_whole_scene_when_no_cheap_box_is_the_target(model, catalogue, monkeypatch):
    """When none of the boxes mode 2 lifts turns out to be the target (on seed 997 scene 4 a jar
    that mode 1 finds only once its neighbours' lifted boxes cut its blob out; here forced by a
    front vote that ranks no box as the target), mode 2 runs mode 1's full lift and returns its
    detections: it never finds less than mode 1."""
    from goalgrasp_data.rcv import detect

    scene, _ = make_scene(catalogue, SynthConfig(), SEED, SCENES[0])
    tgt = _target_of(scene)
    T = table_from_cam_of(scene)
    full = detect.detect_scene(scene, model, T)
    assert any(d.category == tgt and d.box_table is not None for d in full)
    monkeypatch.setattr(detect, "target_front_indices", lambda *a, **k: np.zeros(0, int))
    dets, neighbours = detect.detect_target(scene, model, T, tgt)
    assert neighbours == [] and len(dets) == len(full)
    for a, b in zip(full, dets, strict=True):
        assert a.category == b.category and (a.box_table is None) == (b.box_table is None)
        if a.box_table is not None:
            np.testing.assert_allclose(a.box_table.center, b.box_table.center, atol=1e-6)
            np.testing.assert_allclose(a.box_table.size, b.box_table.size, atol=1e-6)


def test_neighbour_boxes_hold_every_object_the_camera_sees(catalogue):
    scene, _ = make_scene(catalogue, SynthConfig(), SEED, 5)            # 7 objects, some touching
    T = table_from_cam_of(scene)
    boxes = neighbour_boxes(scene, [], T)
    assert boxes and all(np.all(b.size > 0) and abs(b.center[2] - 0.5 * b.size[2]) < 1e-9 for b in boxes)
    c, s, R = (np.array([getattr(b, k) for b in boxes]) for k in ("center", "size", "R"))
    for o in scene.gt.objects:
        P = object_points_table(scene, o.object_id, T)
        P = P[P[:, 2] > 0.02]
        if len(P) < 200:
            continue
        held = points_in_boxes(P, c, s, R, margin=0.01).any(axis=1)
        assert held.mean() > 0.9, o.category
    # the boxes of the objects themselves explain their points: nothing is left
    gt = [o.box_table for o in scene.gt.objects]
    assert neighbour_boxes(scene, gt, T) == []


def test_target_front_indices():
    classes = ["apple", "mug", "pen"]
    v = np.array([[0.9, 0.1, 0.0], [0.2, 0.3, 0.5], [0.1, 0.0, 0.8]])
    assert target_front_indices("mug", classes, v).tolist() == [0, 1]     # ranked 1st or 2nd
    assert target_front_indices("pen", classes, v).tolist() == [1, 2]
    assert target_front_indices(2, classes, v).tolist() == [1]            # 1-based object id
    assert target_front_indices("7", classes, v).tolist() == []
    with pytest.raises(ConfigError, match="not one of the model's classes"):
        target_front_indices("spoon", classes, v)


def test_cli_grasps_target_runs_mode2(tmp_path, catalogue, monkeypatch):
    from click.testing import CliRunner

    from goalgrasp_data.cli import main
    from goalgrasp_data.rcv import detect
    from goalgrasp_data.scene.capture_io import write_capture

    scene, meshes = make_scene(catalogue, SynthConfig(), SEED, 2)
    write_capture(scene, tmp_path / "s", meshes=meshes)
    calls = []
    real = detect.detect_target
    monkeypatch.setattr(detect, "detect_target", lambda *a, **k: calls.append(a[3]) or real(*a, **k))
    out = tmp_path / "g.npz"
    r = CliRunner().invoke(main, ["grasps", str(tmp_path / "s"), "--target", "screw", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert calls == ["screw"]
    z = np.load(out, allow_pickle=False)
    assert set(z["objects_category"].tolist()) == {"screw"} and len(z["poses"]) > 0
    # a target the model has no class for is refused (a fresh --out: the one --out rule refuses an
    # existing file first) and nothing is written
    out2 = tmp_path / "g2.npz"
    r = CliRunner().invoke(main, ["grasps", str(tmp_path / "s"), "--target", "spoon", "--out", str(out2)])
    assert r.exit_code != 0 and "spoon" in r.output and "model's classes" in r.output, r.output
    assert not out2.exists()
