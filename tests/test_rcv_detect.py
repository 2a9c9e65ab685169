"""Inference with the shipped RCV model on fixed synthetic scenes of a seed never used in
training (the recipe trains on seed 7001)."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from goalgrasp_data.cli import main
from goalgrasp_data.geometry import box_iou_3d
from goalgrasp_data.rcv.detect import DEFAULT_MODEL, RCVModel, detect_scene
from goalgrasp_data.scene.capture_io import write_capture
from goalgrasp_data.synth.compose import SynthConfig, make_scene

IOU_FLOOR = 0.5


@pytest.fixture(scope="module")
def model():
    return RCVModel()


def best_iou(det, objects):
    ious = [box_iou_3d(([det.box_table.center], [det.box_table.size], [det.box_table.R]),
                       ([o.box_table.center], [o.box_table.size], [o.box_table.R]))[0, 0] for o in objects]
    return max(ious), objects[int(np.argmax(ious))]


def test_shipped_model_recovers_a_single_object(model, catalogue):
    m = json.loads((DEFAULT_MODEL / "manifest.json").read_text())
    assert m["recipe"]["seed"] != 4242
    scene, _ = make_scene(catalogue, SynthConfig(), seed=4242, index=0, mix="single")
    dets = [d for d in detect_scene(scene, model, scene.camera.table_from_cam) if d.box_table is not None]
    assert dets, "no detection"
    iou, obj = best_iou(max(dets, key=lambda d: d.confidence), scene.gt.objects)
    assert iou >= IOU_FLOOR
    assert np.all(np.abs(dets[0].box_table.R[:, 2] - [0, 0, 1]) < 1e-9)      # yaw-only, table frame


def test_cli_detect_writes_boxes_in_both_frames(tmp_path, catalogue):
    scene, meshes = make_scene(catalogue, SynthConfig(), seed=4242, index=1, mix="multi")
    write_capture(scene, tmp_path / "cap", meshes=meshes)
    res = CliRunner().invoke(main, ["rcv", "detect", str(tmp_path / "cap"), "--out", str(tmp_path / "b.json")])
    assert res.exit_code == 0, res.output
    data = json.loads((tmp_path / "b.json").read_text())
    T = np.array(data["table_from_cam"])
    lifted = [o for o in data["objects"] if "box_table" in o]
    assert lifted
    for o in lifted:                                   # the camera-frame box is the same box
        c_t, c_c = np.array(o["box_table"]["center"]), np.array(o["box_cam"]["center"])
        np.testing.assert_allclose(T[:3, :3] @ c_c + T[:3, 3], c_t, atol=1e-9)


def test_refine_with_points_moves_seen_faces_only():
    """A detected box 1 cm too short at +x where the points reach past it, and 3 cm too long at
    -y where the points stop 7 cm short (a hidden face): the seen face moves half-way to the
    points, the hidden one keeps the detector's amodal extent, the bottom stays on the table."""
    from goalgrasp_data.geometry import Box3D
    from goalgrasp_data.rcv.detect import REFINE_SEEN_M, refine_with_points

    rng = np.random.default_rng(0)
    true_lo, true_hi = np.array([-0.05, -0.03, 0.0]), np.array([0.04, 0.03, 0.08])
    pts = rng.uniform(true_lo, true_hi, (4000, 3))
    pts = pts[pts[:, 1] > -0.03 + 0.04]                         # -y side hidden: points from y = 0.01
    det = Box3D.from_yaw([-0.01, -0.015, 0.04], [0.08, 0.09, 0.08], 0.0)   # x: -0.05..0.03, y: -0.06..0.03
    out = refine_with_points(det, pts)
    lo, hi = out.corners().min(0), out.corners().max(0)           # table frame (yaw 0 or 90 deg)
    assert hi[0] == pytest.approx((0.03 + 0.04) / 2, abs=0.002)  # seen, short: half-way out
    assert lo[0] == pytest.approx(-0.05, abs=0.002)              # seen, right: stays
    assert lo[1] == pytest.approx(-0.06, abs=1e-9)               # hidden (points stop 7 cm short)
    assert -0.06 + REFINE_SEEN_M < 0.01                          # the -y face is beyond "seen"
    assert lo[2] == pytest.approx(0.0, abs=1e-9)
    assert np.sin(2 * out.yaw) == pytest.approx(0.0, abs=1e-9)


def test_refine_turns_an_elongated_box_to_its_points():
    from goalgrasp_data.geometry import Box3D
    from goalgrasp_data.geometry.transforms import rot_z, transform_points
    from goalgrasp_data.rcv.detect import refine_with_points

    rng = np.random.default_rng(1)
    pts = rng.uniform([-0.08, -0.01, 0.0], [0.08, 0.01, 0.02], (3000, 3))
    T = np.eye(4)
    T[:3, :3] = rot_z(0.3)
    pts = transform_points(T, pts)
    det = Box3D.from_yaw([0, 0, 0.01], [0.16, 0.03, 0.02], 0.3 + np.deg2rad(12))
    out = refine_with_points(det, pts)
    d = (out.yaw - 0.3 + np.pi / 2) % np.pi - np.pi / 2
    assert abs(d) < np.deg2rad(1.5)
    assert refine_with_points(det, pts[:5]) is det               # too few points: unchanged


def test_lift_boxes_equals_lift_box():
    from goalgrasp_data.geometry import Box3D, box_iou_3d
    from goalgrasp_data.rcv.crossview import lift_box, lift_boxes, views_for_points

    views = views_for_points(np.zeros((1, 3)), np.eye(4)[[0, 2, 1, 3]] * [1, -1, 1, 1], 0.002, 256, np.zeros(3))
    rng = np.random.default_rng(2)
    tops = np.c_[rng.uniform(60, 190, (6, 2)), rng.uniform(10, 60, (6, 2)), rng.uniform(-3, 3, 6)]
    sides = np.c_[rng.uniform(40, 120, (6, 2)), rng.uniform(130, 200, (6, 2))]
    c, s, y = lift_boxes(tops, sides, views["top"], views["side"], table_snap_m=0.03)
    for k in range(6):
        one = lift_box(tops[k], sides[k], views["top"], views["side"], table_snap_m=0.03)
        b = Box3D.from_yaw(c[k], s[k], y[k])
        assert box_iou_3d(([b.center], [b.size], [b.R]), ([one.center], [one.size], [one.R]))[0, 0] == pytest.approx(1, abs=1e-6)


def test_size_prior_tells_a_pen_from_a_screw():
    """The class vote weighs each class by how well the lifted box's size fits its training sizes:
    equal votes for pen and screw, a 0.145 m long box is a pen, a 0.09 m one a screw."""
    from goalgrasp_data.rcv.detect import size_log_likelihood
    from goalgrasp_data.rcv.labels import size_prior

    rng = np.random.default_rng(0)
    prior = size_prior({"pen": (np.array([0.145, 0.012, 0.012]) * rng.uniform(0.9, 1.1, (40, 3))).tolist(),
                        "screw": (np.array([0.012, 0.09, 0.012]) * rng.uniform(0.9, 1.1, (40, 3))).tolist()})
    assert prior["pen"]["n"] == 40
    assert np.exp(prior["screw"]["log_mean"][0]) == pytest.approx(0.09, rel=0.05)   # sorted: pose-free
    classes = ["pen", "screw", "apple"]
    ll = size_log_likelihood([0.013, 0.14, 0.012], prior, classes)
    assert ll[0] > ll[1] and ll[2] == 0.0                       # no prior for apple: neutral
    ll = size_log_likelihood([0.088, 0.012, 0.013], prior, classes)
    assert ll[1] > ll[0]


def test_shipped_model_carries_a_size_prior():
    m = RCVModel()
    assert set(m.size_prior) == set(m.classes)
    assert all(v["n"] >= 30 for v in m.size_prior.values())
