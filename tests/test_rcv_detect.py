"""Inference with the shipped RCV model on fixed synthetic scenes of a seed never used in
training (the recipe trains on seed 7001)."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from goalgrasp_data.cli import main
from goalgrasp_data.geometry import box_iou_3d
from goalgrasp_data.rcv.detect import DEFAULT_MODEL, Detection, RCVModel, detect_scene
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
    assert f"kept {len(lifted)} box" in res.output and f"of {len(data['objects'])} detections" in res.output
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


def test_shipped_model_carries_a_size_prior_a_classifier_and_its_evaluation():
    m = RCVModel()
    assert set(m.size_prior) == set(m.classes)
    assert all(v["n"] >= 30 for v in m.size_prior.values())
    assert m.has_classifier and m.manifest["imgsz"]["classify"] == 96
    ev = m.manifest["evaluation"]["heldout_seed999"]               # the figures docs/rcv.md shows
    assert ev["seed"] == 999 and set(ev["bins"]) == {"visible>=0.9", "visible 0.5-0.9", "visible<0.5"}
    assert 0 < ev["bins"]["visible>=0.9"]["AP25"] <= 1


def test_group_front_keeps_one_box_per_object_and_its_other_classes_as_votes():
    """Per-class front boxes of one object become one box whose vote holds every class offered
    (best confidence per class); a box elsewhere stays its own object."""
    from goalgrasp_data.rcv.detect import group_front

    xy = np.array([[10, 10, 50, 50], [11, 10, 50, 51], [100, 100, 130, 140], [10, 11, 51, 50], [12, 12, 49, 49.0]])
    cl = np.array([2, 5, 1, 2, 5])
    cf = np.array([0.6, 0.4, 0.3, 0.2, 0.1])
    boxes, cls, conf, votes = group_front((xy[::-1], cl[::-1], cf[::-1]), 6)     # order must not matter
    assert boxes.tolist() == [[10, 10, 50, 50], [100, 100, 130, 140]] and cls.tolist() == [2, 1]
    assert conf.tolist() == [0.6, 0.3]
    assert votes[0].tolist() == [0, 0, 0.6, 0, 0, 0.4] and votes[1].tolist() == [0, 0.3, 0, 0, 0, 0]
    empty = group_front((np.zeros((0, 4)), np.zeros(0, int), np.zeros(0)), 6)
    assert empty[0].shape == (0, 4) and empty[3].shape == (0, 6)


def test_view_votes_count_only_boxes_on_the_same_object():
    from goalgrasp_data.rcv.detect import view_votes

    side = (np.array([[10, 10, 50, 90], [12, 11, 50, 88], [60, 10, 90, 90.0]]), np.array([0, 3, 1]), np.array([0.7, 0.2, 0.9]))
    assert view_votes(side, side[0][0], 4, obb=False).tolist() == [0.7, 0, 0, 0.2]     # the far box is not in
    top = (np.array([[50, 50, 40, 20, 0.3], [52, 49, 38, 22, 0.1], [90, 50, 40, 20, 0.3]]), np.array([2, 0, 1]),
           np.array([0.5, 0.3, 0.8]))
    assert view_votes(top, top[0][0], 3, obb=True).tolist() == [0.3, 0, 0.5]
    assert view_votes(top, None, 3, obb=True).tolist() == [0, 0, 0]


def test_class_scores_floor_lets_the_size_pick_a_class_no_view_named():
    """All views said screw, but the box is pen-sized: with the vote floor and the size prior,
    pen wins; without a prior the votes decide."""
    from goalgrasp_data.rcv.detect import class_scores
    from goalgrasp_data.rcv.labels import size_prior

    rng = np.random.default_rng(1)
    prior = size_prior({"pen": (np.array([0.145, 0.012, 0.012]) * rng.uniform(0.95, 1.05, (40, 3))).tolist(),
                        "screw": (np.array([0.09, 0.012, 0.012]) * rng.uniform(0.95, 1.05, (40, 3))).tolist()})
    classes = ["pen", "screw"]
    votes = np.array([0.0, 0.4])
    assert np.argmax(class_scores(votes, np.array([0.146, 0.012, 0.011]), prior, classes)) == 0
    assert np.argmax(class_scores(votes, None, prior, classes)) == 1
    assert np.argmax(class_scores(votes, np.array([0.146, 0.012, 0.011]), {}, classes)) == 1


def test_square_crop_is_centred_and_padded():
    from goalgrasp_data.rcv.labels import CROP_PAD, square_crop

    img = np.zeros((100, 200, 3), np.uint8)
    img[40:60, 90:110] = 255                                  # a white 20 px square at (100, 50)
    c = square_crop(img, [90, 40, 110, 60], 46, margin=2.3)  # 46 px around it: 1 crop px = 1 image px
    assert c.shape == (46, 46, 3)
    assert (c[13:33, 13:33] == 255).all() and (c[:10] == 0).all()
    edge = square_crop(img, [-20, -20, 20, 20], 40, margin=1.0)      # half outside the image
    assert (edge[:19, :19] == CROP_PAD).all() and (edge[21:, 21:] == 0).all()


def test_crop_set_gives_both_splits_every_class(tmp_path):
    """A class with crops in one split only gets one copied into the other, so ultralytics
    indexes both splits' classes alike; crops.txt lists every crop."""
    from goalgrasp_data.rcv.labels import finish_crop_set, write_crop

    img = np.full((8, 8, 3), 7, np.uint8)
    written = [write_crop(tmp_path, "train", "apple", "a0", img), write_crop(tmp_path, "train", "pen", "p0", img),
               write_crop(tmp_path, "val", "pen", "p1", img), write_crop(tmp_path, "val", "tape", "t1", img)]
    counts = finish_crop_set(tmp_path, written)
    assert counts == {"train": 3, "val": 3}
    for sp in ("train", "val"):
        assert sorted(p.name for p in (tmp_path / sp).iterdir()) == ["apple", "pen", "tape"]
    assert len((tmp_path / "crops.txt").read_text().split()) == 6


def test_point_proposals_cover_what_no_box_explains(catalogue):
    """With no detections, the proposals cover every object that shows enough pixels (each
    object's projected box overlaps one); with the true boxes given, nothing is left over."""
    from goalgrasp_data.geometry.transforms import invert_rigid
    from goalgrasp_data.rcv.detect import iou_xyxy, point_proposals
    from goalgrasp_data.rcv.labels import front_box

    scene, _ = make_scene(catalogue, SynthConfig(), seed=4242, index=1, mix="multi")
    T = scene.camera.table_from_cam
    pb = point_proposals(scene, [], T)
    assert pb.shape[1] == 4 and len(pb) >= 1
    big = [o for o in scene.gt.objects if o.visible_fraction > 0.5 and o.box_table.size.min() > 0.02]
    for o in big:
        fb = front_box(o.box_table, scene.camera, invert_rigid(T))
        assert iou_xyxy(pb, fb[None]).max() > 0.1, o.category
    assert len(point_proposals(scene, [o.box_table for o in scene.gt.objects], T)) == 0


def test_proposals_pass_marks_its_detections(model, catalogue):
    """The second pass only adds: without it the detections are the front detector's alone, and
    every detection says where its box came from."""
    scene, _ = make_scene(catalogue, SynthConfig(), seed=4242, index=1, mix="multi")
    T = scene.camera.table_from_cam
    a = detect_scene(scene, model, T, proposals=False)
    b = detect_scene(scene, model, T)
    assert all(d.source == "front" for d in a) and {d.source for d in b} <= {"front", "points"}
    assert len([d for d in b if d.source == "front"]) == len(a)
    assert all(d.confidence < model.detect_conf for d in b if d.source == "points")


def test_size_prior_allows_a_few_millimetres_on_thin_sides(model):
    """A pen's box 5 mm too thick (0.017 m against 0.012) is still a pen with the shipped prior:
    the prior widens each class's spread by ``SIZE_ABS_M`` relative to its size. Without that
    widening the same box reads as a screw; a real screw's box stays a screw."""
    import goalgrasp_data.rcv.passes.vote as D          # the class vote by size (``rcv.detect`` re-exports it)

    C, prior = model.classes, model.size_prior
    pen, screw = C.index("pen"), C.index("screw")
    ll = D.size_log_likelihood(np.array([0.13, 0.017, 0.016]), prior, C)
    assert ll[pen] > ll[screw] + 2
    ll = D.size_log_likelihood(np.array([0.09, 0.022, 0.02]), prior, C)
    assert ll[screw] > ll[pen] + 2
    old = D.SIZE_ABS_M
    try:
        D.SIZE_ABS_M = 0.0
        ll = D.size_log_likelihood(np.array([0.13, 0.017, 0.016]), prior, C)
        assert ll[pen] < ll[screw] + 1       # without it, the thick sides nearly outweigh the length
    finally:
        D.SIZE_ABS_M = old


def test_pick_pair_takes_the_cross_view_boxes_the_front_box_sees(catalogue):
    """A frustum holds the target and a neighbour behind it; the cross views find the neighbour
    with more confidence. ``pick_pair`` lifts every (top, side) pair, projects it into the camera
    and keeps the one that matches the front box: the target's pair for the target's front box,
    the neighbour's for the neighbour's."""
    from goalgrasp_data.geometry import Box3D
    from goalgrasp_data.rcv.crossview import box_to_view_aabb, box_to_view_obb, views_for_points
    from goalgrasp_data.rcv.detect import pick_pair
    from goalgrasp_data.rcv.labels import front_box
    from goalgrasp_data.geometry.transforms import invert_rigid

    scene, _ = make_scene(catalogue, SynthConfig(), seed=4242, index=0, mix="single")
    T = scene.camera.table_from_cam
    cam_T = invert_rigid(T)
    cam_xy = T[:2, 3]
    away = -cam_xy / np.linalg.norm(cam_xy)                          # from the camera across the table
    target = Box3D.from_yaw(np.r_[0.0, 0.0, 0.045], [0.058, 0.058, 0.09], 0.3)
    behind = Box3D.from_yaw(np.r_[0.09 * away, 0.027], [0.095, 0.095, 0.054], -0.4)
    views = views_for_points(np.zeros((1, 3)), T, 0.002, 256, 0.5 * (target.center + behind.center))
    top = (np.stack([box_to_view_obb(b, views["top"]) for b in (behind, target)]), np.array([0, 1]),
           np.array([0.6, 0.08]))
    side = (np.stack([box_to_view_aabb(b, views["side"]) for b in (behind, target)]), np.array([0, 1]),
            np.array([0.5, 0.1]))
    fb_target = front_box(target, scene.camera, cam_T)
    fb_behind = front_box(behind, scene.camera, cam_T)
    assert pick_pair(top, side, views["top"], views["side"], fb_target, scene.camera, cam_T) == (1, 1)
    assert pick_pair(top, side, views["top"], views["side"], fb_behind, scene.camera, cam_T) == (0, 0)
    empty = (np.zeros((0, 4)), np.zeros(0, int), np.zeros(0))
    assert pick_pair(top, empty, views["top"], views["side"], fb_target, scene.camera, cam_T) == (-1, -1)


def test_front_boxes_equal_front_box_and_mark_boxes_behind_the_camera(catalogue):
    from goalgrasp_data.geometry import Box3D
    from goalgrasp_data.geometry.transforms import invert_rigid
    from goalgrasp_data.rcv.labels import front_box, front_boxes

    scene, _ = make_scene(catalogue, SynthConfig(), seed=4242, index=0, mix="multi")
    cam_T = invert_rigid(scene.camera.table_from_cam)
    boxes = [o.box_table for o in scene.gt.objects]
    behind_cam = Box3D.from_yaw(scene.camera.table_from_cam[:3, 3] + [0, 0, 0.5], [0.05, 0.05, 0.05], 0.0)
    allb = boxes + [behind_cam]
    fb = front_boxes(np.stack([b.center for b in allb]), np.stack([b.size for b in allb]),
                     np.stack([b.R for b in allb]), scene.camera, cam_T)
    for k, b in enumerate(boxes):
        np.testing.assert_allclose(fb[k], front_box(b, scene.camera, cam_T))
    assert np.isnan(fb[-1]).all() and front_box(behind_cam, scene.camera, cam_T) is None


def test_size_prior_is_lenient_with_boxes_that_fall_short(model):
    """A partly hidden pen's box is short (0.10 m of its 0.148): the prior's spread is
    ``SIZE_SHORT_FACTOR`` wider below a class's mean, so the size no longer outvotes the views
    for the screw, while a box past the mean is judged as before."""
    import goalgrasp_data.rcv.passes.vote as D          # the class vote by size (``rcv.detect`` re-exports it)

    C, prior = model.classes, model.size_prior
    pen, screw = C.index("pen"), C.index("screw")
    old = D.SIZE_SHORT_FACTOR
    try:
        D.SIZE_SHORT_FACTOR = 1.0
        sym = D.size_log_likelihood(np.array([0.10, 0.013, 0.012]), prior, C)
        long_sym = D.size_log_likelihood(1.2 * np.exp(prior["pen"]["log_mean"]), prior, C)
    finally:
        D.SIZE_SHORT_FACTOR = old
    assert D.SIZE_SHORT_FACTOR > 1
    short = D.size_log_likelihood(np.array([0.10, 0.013, 0.012]), prior, C)
    assert (short[screw] - short[pen]) < 0.5 < (sym[screw] - sym[pen])
    long_ = D.size_log_likelihood(1.2 * np.exp(prior["pen"]["log_mean"]), prior, C)
    assert long_[pen] == pytest.approx(long_sym[pen])


def _complete_hidden_per_face(box, mean_size_sorted, scene, table_from_cam):
    """Reference for ``complete_hidden``: the same rule, one face at a time (the loop the
    vectorised version replaced)."""
    from goalgrasp_data.geometry.box3d import canonical_yaw_box
    from goalgrasp_data.geometry.pointcloud import project_points
    from goalgrasp_data.geometry.transforms import invert_rigid, transform_points
    import goalgrasp_data.rcv.detect as D

    size = np.asarray(box.size, float)
    target = np.empty(3)
    target[np.argsort(-size, kind="stable")] = np.asarray(mean_size_sorted, float)
    grow = D.COMPLETE_GAIN * np.maximum(target - size, 0.0)
    grow[2] = 0.0
    H, W = scene.depth.shape[:2]
    g = np.linspace(0.15, 0.85, 3)
    lo, hi = -0.5 * size.copy(), 0.5 * size.copy()
    for a in (0, 1):
        if not (size[a] < D.COMPLETE_SHORT * target[a] and grow[a] > 0.005):
            continue
        hidden = []
        for sign in (-1.0, 1.0):
            t, u, w = np.meshgrid(g, g, g, indexing="ij")
            loc = np.zeros((t.size, 3))
            loc[:, a] = sign * (0.5 * size[a] + t.ravel() * grow[a])
            loc[:, 1 - a] = (u.ravel() - 0.5) * size[1 - a]
            loc[:, 2] = (w.ravel() - 0.5) * size[2]
            uv, z = project_points(transform_points(invert_rigid(table_from_cam), box.center + loc @ box.R.T),
                                   scene.camera.K)
            ok = np.isfinite(uv).all(1) & (z > 0)
            px = np.round(uv[ok]).astype(int)
            inside = (px[:, 0] >= 0) & (px[:, 0] < W) & (px[:, 1] >= 0) & (px[:, 1] < H)
            d = np.zeros(ok.sum())
            d[inside] = scene.depth[px[inside, 1], px[inside, 0]]
            behind = (d <= 0) | ~np.isfinite(d) | (d < z[ok] - D.COMPLETE_DEPTH_M)
            hidden.append(ok.sum() > 0 and behind.mean() >= D.COMPLETE_HIDDEN_SHARE)
        part = 0.5 if hidden[0] and hidden[1] else 1.0
        lo[a] -= part * grow[a] * hidden[0]
        hi[a] += part * grow[a] * hidden[1]
    center = box.center + box.R @ (0.5 * (lo + hi))
    ext = hi - lo
    return canonical_yaw_box(center, ext[:2], ext[2], box.yaw)


def test_complete_hidden_grows_short_boxes_of_hidden_objects_only(model, catalogue):
    """``complete_hidden`` on the visible-points boxes of 10 occluded scenes (a box that falls
    short where the object is hidden, like RCV's): the hidden objects' boxes grow towards the
    truth, none gets worse, and the fully visible objects' boxes are left as they are. With the
    depth image pushed far away (every ray sees past the boxes) nothing grows. The vectorised
    code gives the per-face reference's boxes (raised and shifted boxes too)."""
    import dataclasses

    from goalgrasp_data.geometry.box3d import yaw_box_from_points
    from goalgrasp_data.scene.points import object_points_table
    from goalgrasp_data.rcv.detect import complete_hidden

    def iou(x, b):
        return box_iou_3d(([x.center], [x.size], [x.R]), ([b.center], [b.size], [b.R]))[0, 0]

    hidden, visible, far_changed = [], [], 0
    for i in range(10):
        scene, _ = make_scene(catalogue, SynthConfig(), seed=4244, index=i, mix="occluded")
        T = scene.camera.table_from_cam
        far = dataclasses.replace(scene, depth=np.full_like(scene.depth, 50.0))
        for o in scene.gt.objects:
            pts = object_points_table(scene, o.object_id, T)
            if len(pts) < 30:
                continue
            vb = yaw_box_from_points(pts, z_min=0.0)
            mean = np.exp(model.size_prior[o.category]["log_mean"])
            grown = complete_hidden(vb, mean, scene, T)
            for b in (vb, dataclasses.replace(vb, center=vb.center + [0.004, -0.003, 0.01])):
                want = _complete_hidden_per_face(b, mean, scene, T)
                got = complete_hidden(b, mean, scene, T)
                np.testing.assert_allclose(got.center, want.center, atol=1e-12)
                np.testing.assert_allclose(got.size, want.size, atol=1e-12)
            (hidden if o.visible_fraction < 0.9 else visible).append((iou(vb, o.box_table), iou(grown, o.box_table)))
            far_changed += not np.allclose(complete_hidden(vb, mean, far, T).size, vb.size)
    hidden, visible = np.array(hidden), np.array(visible)
    assert len(hidden) >= 8 and len(visible) >= 15
    assert hidden[:, 1].mean() > hidden[:, 0].mean() + 0.03
    assert (hidden[:, 1] > hidden[:, 0] + 1e-6).sum() >= len(hidden) // 3
    assert (hidden[:, 1] < hidden[:, 0] - 1e-6).sum() == 0
    np.testing.assert_allclose(visible[:, 1], visible[:, 0])
    assert far_changed == 0


def test_round_bodies_bring_rcv_boxes_nearer_the_objects(model, catalogue):
    """RCV's boxes of round classes move onto the bodies their points show: over six scenes the
    horizontal centre error of the objects they match falls, and ``detect_scene`` applies it."""
    import copy

    from goalgrasp_data.rcv.detect import fit_round_bodies, suppress_explained

    assert model.round_kinds["apple"] == "ellipsoid" and model.round_kinds["bowl"] == "rim"
    assert model.round_kinds["mug"] == "handle_rim"
    assert model.round_kinds["tape"] == "ring" and "large_box" not in model.round_kinds
    assert {"small_box", "large_box"} <= model.footprint_classes and "tape" not in model.footprint_classes
    before, after = [], []
    for i in range(6):
        scene, _ = make_scene(catalogue, SynthConfig(), seed=4243, index=i, mix="multi")
        T = scene.camera.table_from_cam
        plain = [d for d in detect_scene(scene, model, T, fit_round=False) if d.box_table is not None]
        fitted = copy.deepcopy(plain)
        fit_round_bodies(fitted, model, scene, T)
        if i == 0:
            full = [d for d in detect_scene(scene, model, T) if d.box_table is not None]
            kept = [d for d in suppress_explained(copy.deepcopy(fitted)) if d.box_table is not None]
            assert [d.box_table.center.tolist() for d in full] == [d.box_table.center.tolist() for d in kept]
        for d0, d1 in zip(plain, fitted, strict=True):
            iou, obj = best_iou(d0, scene.gt.objects)
            if iou < 0.3 or obj.category != d0.category:
                continue
            if d0.category not in model.round_kinds:
                continue
            before.append(np.linalg.norm((d0.box_table.center - obj.box_table.center)[:2]))
            after.append(np.linalg.norm((d1.box_table.center - obj.box_table.center)[:2]))
    assert len(before) >= 6
    moved = np.abs(np.array(after) - np.array(before)) > 1e-9
    assert moved.mean() >= 0.5
    assert np.median(after) < 0.8 * np.median(before)


def test_box_class_boxes_turn_to_the_rectangle_their_points_show(model, catalogue):
    """RCV's boxes of box classes turn to their upper points' rectangle (``geometry.box_fit``,
    inside ``fit_round_bodies``): over scenes of boxes among other objects, the mean 3D IoU of
    the box-class boxes with the objects they match rises, and none falls by more than 0.05."""
    from goalgrasp_data.synth.catalogue import Catalogue

    cat = Catalogue({k: catalogue[k] for k in ("small_box", "large_box", "pen", "apple")})
    before, after = [], []
    for i in range(4):
        scene, _ = make_scene(cat, SynthConfig(), seed=4251, index=i, mix="multi")
        T = scene.camera.table_from_cam
        for fit, out in ((False, before), (True, after)):
            for d in detect_scene(scene, model, T, fit_round=fit):
                if d.box_table is not None and d.category in model.footprint_classes:
                    iou, obj = best_iou(d, scene.gt.objects)
                    if obj.category == d.category:
                        out.append((i, obj.object_id, iou))
    b, a = dict(((i, o), v) for i, o, v in before), dict(((i, o), v) for i, o, v in after)
    both = sorted(set(b) & set(a))
    assert len(both) >= 4, (before, after)
    gain = np.array([a[k] - b[k] for k in both])
    assert gain.mean() > 0.03 and gain.min() > -0.05, dict(zip(both, gain.round(3), strict=True))


def test_a_standing_small_box_classed_as_a_jar_is_voted_again_by_its_footprint(model):
    """Seed 101 scene 19: a small box standing on its end (0.085 x 0.039 x 0.116 m) was boxed
    0.086 x 0.064 m and its views voted jar over small box (1.55 against 0.77). Its upper points
    fill a 0.085 x 0.039 rectangle; voted again with that size it is the small box, and its box
    turns to the rectangle. A jar with the same votes, whose points show a round body, stays a jar."""
    from goalgrasp_data.geometry.box3d import canonical_yaw_box
    from goalgrasp_data.rcv.detect import Detection, fit_round_bodies
    from tests.test_box_fit import _cuboid_points
    from tests.test_round_fit import _cylinder_points

    rng = np.random.default_rng(5)
    votes = np.zeros(len(model.classes))
    votes[model.classes.index("jar")], votes[model.classes.index("small_box")] = 1.55, 0.77
    yaw, c = np.radians(-9.0), np.array([0.04, 0.19])
    truth = canonical_yaw_box(np.r_[c, 0.058], [0.085, 0.039], 0.116, yaw)
    box_pts = _cuboid_points(c, [0.085, 0.039, 0.116], yaw, rng)
    jar_pts = _cylinder_points(c, 0.039, 0.116, rng)
    det_box = canonical_yaw_box(np.r_[c, 0.059], [0.086, 0.064], 0.118, yaw)
    a = Detection("jar", 0.15, np.zeros(4), det_box, box_pts, votes=votes.copy())
    b = Detection("jar", 0.15, np.zeros(4), canonical_yaw_box(np.r_[c, 0.059], [0.08, 0.078], 0.118, yaw),
                  jar_pts, votes=votes.copy())
    fit_round_bodies([a, b], model)
    assert a.category == "small_box" and b.category == "jar"
    iou = box_iou_3d(([a.box_table.center], [a.box_table.size], [a.box_table.R]),
                     ([truth.center], [truth.size], [truth.R]))[0, 0]
    assert iou > 0.85
    assert b.box_table.size[0] < 1.2 * b.box_table.size[1]            # the jar's box stays round


def test_a_ring_standing_on_its_edge_gets_its_yaw_from_its_footprint(model):
    """Seed 303 scene 22: a roll of tape standing on its edge (outer diameter 0.111 m, 0.053 m
    thick) was boxed 22 degrees off, and its fingers met the flat faces outside the friction cone.
    Its upper points fill the rectangle of its footprint: the box turns back to within 3 degrees
    and the ring fit keeps its axis across the roll."""
    from goalgrasp_data.geometry.box3d import canonical_yaw_box
    from goalgrasp_data.rcv.detect import Detection, fit_round_bodies
    from tests.test_round_fit import _seen

    rng = np.random.default_rng(6)
    R, ri, w, yaw, c = 0.0555, 0.04, 0.053, np.radians(1.0), np.array([0.058, -0.017])
    u = np.array([np.cos(yaw), np.sin(yaw), 0.0])                 # in the ring's plane, horizontal
    a = np.array([-np.sin(yaw), np.cos(yaw), 0.0])                # the ring's axis
    z = np.array([0.0, 0.0, 1.0])
    n = 8000
    phi, t = rng.uniform(0, 2 * np.pi, n), rng.uniform(-0.5, 0.5, n) * w
    radial = np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * z
    centre = np.r_[c, R]
    outer = centre + R * radial + t[:, None] * a
    rr = np.sqrt(rng.uniform(ri ** 2, R ** 2, n))
    s = np.where(rng.random(n) < 0.5, -0.5, 0.5) * w
    faces = centre + rr[:, None] * radial + s[:, None] * a
    pts = _seen(np.vstack([outer, faces]), np.vstack([radial, np.sign(s)[:, None] * a]), rng)
    truth = canonical_yaw_box(np.r_[c, R], [2 * R, w], 2 * R, yaw)
    det = Detection("tape", 0.09, np.zeros(4), canonical_yaw_box(np.r_[c, R], [0.112, 0.054], 0.112, yaw - np.radians(22)),
                    pts, votes=None)
    fit_round_bodies([det], model)
    err = abs((np.degrees(det.box_table.yaw - yaw) + 90) % 180 - 90)
    assert err < 3.0, err
    iou = box_iou_3d(([det.box_table.center], [det.box_table.size], [det.box_table.R]),
                     ([truth.center], [truth.size], [truth.R]))[0, 0]
    assert iou > 0.8, iou


def test_a_screw_classed_as_a_small_box_is_voted_again_as_the_bar_it_is(model):
    """Seed 101 scene 4: a screw lying on the table (0.100 m, head 0.020 m across) was boxed
    0.110 x 0.054 x 0.030 m, 20 degrees off, and that size made its class a small box although its
    views voted screw (top-5 M x beta 0 against 0.96 with its true box). Its points make a bar a
    screw's size: voted again with the bar's size it is the screw, boxed along its line and as wide
    as its head. A pen's box takes a lying cylinder's cross-section: within 1 mm of its axis,
    though the camera sees only the near side of it."""
    from goalgrasp_data.geometry.box3d import canonical_yaw_box
    from goalgrasp_data.rcv.detect import Detection, fit_round_bodies
    from tests.test_box_fit import _bar_points, _in_box

    rng = np.random.default_rng(13)
    votes = np.zeros(len(model.classes))
    votes[model.classes.index("screw")], votes[model.classes.index("grapefruit")] = 0.83, 0.34
    c, yaw = np.array([-0.031, 0.010]), np.radians(-69.3)
    screw = _bar_points(c, 0.100, 0.012, yaw, rng, head=(0.020, 0.008))
    det = canonical_yaw_box(np.r_[c + [0.011, 0.001], 0.015], [0.110, 0.054], 0.030, yaw + np.radians(19.6))
    a = Detection("small_box", 0.11, np.zeros(4), det, _in_box(screw, det), votes=votes.copy())
    pen_c, pen_yaw, D = np.array([0.06, 0.12]), np.radians(-34.6), 0.0113
    pen = _bar_points(pen_c, 0.150, D, pen_yaw, rng)
    pbox = canonical_yaw_box(np.r_[pen_c, 0.0065], [0.150, 0.012], 0.013, pen_yaw + np.radians(2.0))
    pv = np.zeros(len(model.classes))
    pv[model.classes.index("pen")] = 1.0
    b = Detection("pen", 0.5, np.zeros(4), pbox, _in_box(pen, pbox), votes=pv)
    fit_round_bodies([a, b], model)
    assert a.category == "screw"
    assert abs((np.degrees(a.box_table.yaw - yaw) + 90) % 180 - 90) < 1.5
    assert abs(a.box_table.size[0] - 0.100) < 0.006 and abs(a.box_table.size[1] - 0.020) < 0.003
    n = np.array([-np.sin(pen_yaw), np.cos(pen_yaw)])
    assert abs((b.box_table.center[:2] - pen_c) @ n) < 0.001
    assert abs(b.box_table.size[1] - D) < 0.001 and abs(b.box_table.center[2] - 0.5 * D) < 0.001


def test_a_half_hidden_lying_can_boxed_as_a_cube_lies_along_its_ridge(model):
    """Seed 303 scene 33: a small can lying on the table (0.099 m long, 0.063 m across), a third
    of it hidden, was boxed 0.066 x 0.061 x 0.063 m at 55 degrees to its axis; a box that square
    read as an upright can and kept its yaw (IoU 0.53, top-5 M x beta 0.29 against 0.85). A box
    of an elongated class as high as the class's diameter lies; its ridge (the points near its
    top) runs along its axis, and the lying fit along it brings the yaw back."""
    from goalgrasp_data.geometry.box3d import canonical_yaw_box
    from goalgrasp_data.rcv.detect import Detection, fit_round_bodies
    from tests.test_box_fit import _bar_points

    rng = np.random.default_rng(14)
    c, yaw, L, D = np.array([-0.012, 0.017]), np.radians(-23.9), 0.099, 0.063
    u = np.array([np.cos(yaw), np.sin(yaw)])
    pts = _bar_points(c, L, D, yaw, rng, n=12000)
    pts = pts[(pts[:, :2] - c) @ u < L / 2 - 0.033]                   # the far third hidden
    seen_c = c - 0.0165 * u
    box = canonical_yaw_box(np.r_[seen_c + [0.0, 0.003], 0.0315], [0.066, 0.061], 0.063, yaw + np.radians(54.8))
    votes = np.zeros(len(model.classes))
    votes[model.classes.index("small_cylinder")] = 1.0
    d = Detection("small_cylinder", 0.02, np.zeros(4), box, pts, votes=votes)
    fit_round_bodies([d], model)
    b = d.box_table
    along = b.yaw if b.size[0] >= b.size[1] else b.yaw + np.pi / 2
    assert abs((np.degrees(along - yaw) + 90) % 180 - 90) < 3.0
    n = np.array([-np.sin(yaw), np.cos(yaw)])
    assert abs((b.center[:2] - c) @ n) < 0.003
    assert abs(b.size[2] - D) < 0.004


def test_a_box_floating_over_hidden_space_reaches_down_to_the_table(model, catalogue):
    """``ground_hidden_bottoms``: the ground-truth boxes of half-hidden objects cut to their upper
    half (what a side view sees above a nearer object) reach down to the table again, and a
    ring's top arc boxed flat is voted a ring once it stands; a gap the camera sees through (the
    depth image pushed far away) or one another box fills (a support) stays as it is."""
    import copy
    import dataclasses

    from goalgrasp_data.geometry.box3d import canonical_yaw_box
    from goalgrasp_data.rcv.detect import Detection, class_scores, ground_hidden_bottoms

    def cut(b, keep):
        top = b.center[2] + 0.5 * b.size[2]
        h = keep * b.size[2]
        return canonical_yaw_box(np.r_[b.center[:2], top - 0.5 * h], b.size[:2], h, b.yaw)

    grounded = stayed_far = stayed_support = n = 0
    for i in range(10):
        scene, _ = make_scene(catalogue, SynthConfig(), seed=4244, index=i, mix="occluded")
        T = scene.camera.table_from_cam
        far = dataclasses.replace(scene, depth=np.full_like(scene.depth, 50.0))
        for o in scene.gt.objects:
            if o.visible_fraction > 0.8 or o.box_table.size[2] < 0.05:
                continue
            n += 1
            dets = [Detection(o.category, 0.9, np.zeros(4), cut(o.box_table, 0.5))]
            ground_hidden_bottoms(dets, model, scene, T)
            b = dets[0].box_table
            if abs(b.center[2] - 0.5 * b.size[2]) < 1e-9:
                grounded += 1
                np.testing.assert_allclose(b.center[:2], o.box_table.center[:2], atol=1e-12)
                np.testing.assert_allclose(b.size, o.box_table.size, atol=1e-9)    # top, footprint kept
            dets = [Detection(o.category, 0.9, np.zeros(4), cut(o.box_table, 0.5))]
            ground_hidden_bottoms(dets, model, far, T)
            stayed_far += dets[0].box_table.center[2] - 0.5 * dets[0].box_table.size[2] > 0.01
            support = canonical_yaw_box(np.r_[o.box_table.center[:2], 0.1 * o.box_table.size[2]],
                                        o.box_table.size[:2] * 1.2, 0.2 * o.box_table.size[2], o.box_table.yaw)
            dets = [Detection(o.category, 0.9, np.zeros(4), cut(o.box_table, 0.5)),
                    Detection("large_box", 0.5, np.zeros(4), support)]
            ground_hidden_bottoms(dets, model, scene, T)
            stayed_support += dets[0].box_table.center[2] - 0.5 * dets[0].box_table.size[2] > 0.01
    assert n >= 5
    assert grounded == n
    assert stayed_far == n and stayed_support == n
    # a roll of tape standing on its edge, seen only above a box in front: its top arc
    tape = canonical_yaw_box(np.array([0.0, 0.0, 0.092]), np.array([0.106, 0.053]), 0.03, 0.3)
    votes = np.full(len(model.classes), 0.5)
    flat = model.classes[int(np.argmax(class_scores(votes, tape.size, model.size_prior, model.classes)))]
    scene, _ = make_scene(catalogue, SynthConfig(), seed=4244, index=0, mix="occluded")
    near = dataclasses.replace(scene, depth=np.full_like(scene.depth, 0.05))   # everything hides it
    d = Detection(flat, 0.9, np.zeros(4), copy.deepcopy(tape), votes=votes)
    ground_hidden_bottoms([d], model, near, scene.camera.table_from_cam)
    assert flat != "tape" and d.category == "tape"
    assert d.box_table.size[2] == pytest.approx(0.107)


def test_a_point_proposal_that_fits_no_class_s_size_loses_its_box(model):
    """``drop_unsized_proposals``: a proposal boxed like a mug's handle left outside its box
    (0.099 x 0.015 x 0.061 m, classed a screw) loses its box and says why; a proposal with a
    screw's size keeps it, and so does a front detection of the handle's shape (the front
    detector saw it)."""
    from goalgrasp_data.geometry.box3d import canonical_yaw_box
    from goalgrasp_data.rcv.detect import PROPOSAL_MIN_SIZE_LL, Detection, drop_unsized_proposals, size_log_likelihood

    handle = canonical_yaw_box(np.array([0.0, 0.0, 0.0305]), [0.099, 0.015], 0.061, 0.2)
    screw = canonical_yaw_box(np.array([0.1, 0.0, 0.007]), [0.093, 0.014], 0.014, 0.2)
    ll = size_log_likelihood(handle.size, model.size_prior, ["screw"])[0]
    assert ll < PROPOSAL_MIN_SIZE_LL < size_log_likelihood(screw.size, model.size_prior, ["screw"])[0]
    dets = [Detection("screw", 0.02, np.zeros(4), handle, np.zeros((5, 3)), source="points"),
            Detection("screw", 0.02, np.zeros(4), screw, np.zeros((5, 3)), source="points"),
            Detection("screw", 0.4, np.zeros(4), handle, np.zeros((5, 3)))]
    drop_unsized_proposals(dets, model)
    assert dets[0].box_table is None and dets[0].points_table is None and "fits no screw's size" in dets[0].stop
    assert dets[1].box_table is screw and dets[2].box_table is handle


def test_a_bar_seen_in_two_parts_behind_an_occluder_is_boxed_once(model, catalogue):
    """``merge_split_bars``: seed 202 scene 14's screw, its middle hidden by a jar, was lifted as
    two short screws 22 degrees apart, one grown 26 mm past the tip (top-5 M x beta 0.45 against
    0.63 with its true box). Two boxes of a pen whose middle 4 cm the camera cannot see become one
    box along the whole pen; the same two parts stay apart where the camera sees the table between
    them, and so do two pens lying end to end (longer together than a pen can be)."""
    import dataclasses

    from goalgrasp_data.geometry.box3d import canonical_yaw_box, yaw_box_at
    from goalgrasp_data.rcv.detect import Detection, _bar_limits, merge_split_bars
    from tests.test_box_fit import _bar_points

    rng = np.random.default_rng(21)
    scene, _ = make_scene(catalogue, SynthConfig(), seed=4244, index=0, mix="occluded")
    T = scene.camera.table_from_cam
    hidden = dataclasses.replace(scene, depth=np.full_like(scene.depth, 0.05))   # a surface before all
    seen = dataclasses.replace(scene, depth=np.full_like(scene.depth, 50.0))     # the camera sees through
    limits = {c: _bar_limits(model.size_prior[c]) for c in model.bar_classes}
    L, D, yaw, c = 0.148, 0.0118, np.radians(31.0), np.array([0.02, -0.03])      # the pen class's mean size
    u = np.array([np.cos(yaw), np.sin(yaw)])
    pen = _bar_points(c, L, D, yaw, rng)
    t = (pen[:, :2] - c) @ u
    a_pts, b_pts = pen[t < -0.014], pen[t > 0.026]                # 60 and 48 mm seen, 40 mm hidden

    def dets():
        a = Detection("pen", 0.6, np.zeros(4), yaw_box_at(a_pts, yaw, z_min=0.0), a_pts)
        b = Detection("pen", 0.4, np.zeros(4), yaw_box_at(b_pts, yaw + np.radians(20.0), z_min=0.0), b_pts)
        return [a, b]

    truth = canonical_yaw_box(np.r_[c, 0.5 * D], [L, D], D, yaw)
    ds = dets()
    merge_split_bars(ds, model, limits, hidden, T, pen)
    a, b = ds
    assert b.box_table is None and "merged into the more confident pen box" in b.stop
    assert abs((np.degrees(a.box_table.yaw - yaw) + 90) % 180 - 90) < 1.5
    iou = box_iou_3d(([a.box_table.center], [a.box_table.size], [a.box_table.R]),
                     ([truth.center], [truth.size], [truth.R]))[0, 0]
    assert iou > 0.7, iou
    assert abs(a.box_table.size[0] - L) < 0.005
    ds = dets()
    merge_split_bars(ds, model, limits, seen, T, pen)
    assert all(d.box_table is not None for d in ds)           # the table was seen between them
    # two whole pens end to end: each part alone is a pen, together longer than one can be
    pen2 = _bar_points(c + (L + 0.01) * u, L, D, yaw, rng)
    ds = [Detection("pen", 0.6, np.zeros(4), yaw_box_at(pen, yaw, z_min=0.0), pen),
          Detection("pen", 0.5, np.zeros(4), yaw_box_at(pen2, yaw, z_min=0.0), pen2)]
    merge_split_bars(ds, model, limits, hidden, T, np.vstack([pen, pen2]))
    assert all(d.box_table is not None for d in ds)


def test_no_detection_without_points_keeps_a_box(model, catalogue):
    """A real capture (tests/data/real) made ``rcv detect``, ``grasps`` and ``build-dataset`` fail
    with ``IndexError`` in ``merge_split_bars``: two bar detections stopped at "no top view
    detection at level 2" but kept their level-1 box, with 0 points inside it. After each pass no
    detection without points keeps a box; its stop says why, and the bar passes run on the rest."""
    from goalgrasp_data.geometry.box3d import yaw_box_at
    from goalgrasp_data.rcv.detect import Detection, fit_bars, kept_summary, no_box_without_points
    from tests.test_box_fit import _bar_points

    rng = np.random.default_rng(22)
    scene, _ = make_scene(catalogue, SynthConfig(), seed=4244, index=0, mix="occluded")
    T = scene.camera.table_from_cam
    pen = _bar_points(np.array([0.02, -0.03]), 0.148, 0.0118, np.radians(31.0), rng)
    box = yaw_box_at(pen, np.radians(31.0), z_min=0.0)

    def dets():
        return [Detection("pen", 0.6, np.zeros(4), box, np.zeros((0, 3)), levels=2,
                          stop="no top view detection at level 2"),
                Detection("pen", 0.5, np.zeros(4), box, np.zeros((0, 3)), levels=2,
                          stop="no top view detection at level 2"),
                Detection("pen", 0.4, np.zeros(4), box, pen, levels=2, stop="max_levels"),
                Detection("mug", 0.3, np.zeros(4), box, None, stop="converged")]

    ds = dets()
    fit_bars(ds, model, scene, T)                                 # the old code: IndexError here
    for d in ds[:2] + ds[3:]:
        assert d.box_table is None and d.points_table is None
        assert d.stop.startswith("its box holds no depth points after bar fits")
    assert "(was: no top view detection at level 2)" in ds[0].stop
    assert ds[2].box_table is not None and len(ds[2].points_table) > 0
    assert kept_summary(ds) == "kept 1 box of 4 detections (no box: 3 its box holds no depth points after bar fits)"
    ds = no_box_without_points(dets(), "lifting")
    assert [d.box_table is not None for d in ds] == [False, False, True, False]
    assert kept_summary([]) == "kept 0 boxes of 0 detections"


# -- the passes after the network (rcv/passes): boxes on the table, unknown: boxes, trust ----------

def _multi_scene(catalogue, seed=4242, index=1):
    scene, _ = make_scene(catalogue, SynthConfig(), seed=seed, index=index, mix="multi")
    return scene


def test_every_blob_no_detection_explains_gets_an_unknown_box_of_its_points(catalogue):
    """With no detection at all, every object standing on the table of a render (at least 300
    visible pixels) gets an ``unknown:<shape>`` box of its points (3D IoU >= 0.3 against its
    ground truth, the side hidden from the camera missing), from the points alone."""
    from goalgrasp_data.rcv.passes import Context, run_passes

    scene = _multi_scene(catalogue)
    T = scene.camera.table_from_cam
    dets = run_passes([], Context(scene, None, T))
    assert dets and all(d.source == "blob" and d.category.startswith("unknown:") for d in dets)
    assert all(d.box_table is not None and len(d.points_table) >= 60 and d.confidence == 0.02 for d in dets)
    # support: the share of readings through a box that are its object; far above trust's
    # SUPPORT_MIN (0.15). A curved object lying down fills less of its box (the banana: 0.46)
    assert all(d.support is not None and d.support > 0.4 for d in dets), [(d.category, d.support) for d in dets]
    seen = [o for o in scene.gt.objects if (scene.instance_mask == o.object_id).sum() >= 300]
    assert seen
    for o in seen:
        iou = max(box_iou_3d(([d.box_table.center], [d.box_table.size], [d.box_table.R]),
                             ([o.box_table.center], [o.box_table.size], [o.box_table.R]))[0, 0] for d in dets)
        assert iou >= 0.3, (o.category, iou)
    # the shipped catalogue resolves every unknown: name to a generic category of that shape class
    for d in dets:
        cat = catalogue[d.category]
        assert str(cat.shape_class) == d.category.split(":", 1)[1] and d.category not in catalogue.names()


def test_shape_classes_from_points_alone():
    from goalgrasp_data.geometry.box3d import yaw_box_from_points
    from goalgrasp_data.rcv.passes.unknown import shape_from_points

    rng = np.random.default_rng(5)
    n = 4000

    def boxed(P):
        return shape_from_points(P, yaw_box_from_points(P, z_min=0.0))

    a = rng.uniform(0, 2 * np.pi, n)
    can = np.c_[0.035 * np.cos(a), 0.035 * np.sin(a), rng.uniform(0, 0.12, n)]           # upright can
    lying = np.c_[rng.uniform(-0.1, 0.1, n), 0.03 * np.cos(a), 0.03 + 0.03 * np.sin(a)]  # a can on its side
    u, v = rng.uniform(-1, 1, n), rng.uniform(0, 2 * np.pi, n)
    ball = np.c_[0.04 * np.sqrt(1 - u * u) * np.cos(v), 0.04 * np.sqrt(1 - u * u) * np.sin(v), 0.04 + 0.04 * u]
    face = rng.integers(0, 5, n)                                                          # a box's sides and top
    p = rng.uniform(-0.5, 0.5, (n, 3))
    p[np.arange(n), np.where(face < 4, face % 2, 2)] = np.where(face < 4, np.where(face < 2, -0.5, 0.5), 0.5)
    box = p * [0.16, 0.06, 0.21] + [0, 0, 0.105]
    pen = np.c_[rng.uniform(-0.07, 0.07, n), 0.006 * np.cos(a), 0.006 + 0.006 * np.sin(a)]
    assert [str(boxed(P)) for P in (can, lying, ball, box, pen)] == ["cylinder", "cylinder", "sphere", "box", "tool"]


def test_boxes_beyond_the_table_or_floating_over_seen_space_are_dropped(catalogue):
    from dataclasses import replace

    from goalgrasp_data.geometry.box3d import Box3D
    from goalgrasp_data.rcv.passes import Context, run_passes

    scene = _multi_scene(catalogue)
    T = scene.camera.table_from_cam
    ctx = Context(scene, None, T)
    assert ctx.table is not None and ctx.table.n_points > 1000
    o = scene.gt.objects[0]
    pts = np.asarray(o.box_table.center)[None] + np.zeros((20, 3))
    on = Detection(o.category, 0.9, np.zeros(4), o.box_table, pts)
    far = replace(on, box_table=Box3D.from_yaw(o.box_table.center + [5.0, 0, 0], o.box_table.size, 0.0))
    up = replace(on, box_table=Box3D.from_yaw(o.box_table.center + [0, 0, 0.4], o.box_table.size, 0.0))
    out = run_passes([on, far, up], ctx, without=("unknown_blobs", "duplicates", "explained"))   # one object thrice
    assert out[0].box_table is not None and out[0].support is not None
    assert out[1].box_table is None and out[1].stop.startswith("beyond the table")
    assert out[2].box_table is None and out[2].stop.startswith("not standing on the table")
    assert on.box_table is not None and far.box_table is not None      # the passes return new detections
    with pytest.raises(ValueError, match="no pass named"):
        run_passes([on], ctx, without=("no_such_pass",))


def test_support_says_how_much_of_a_box_is_its_object(catalogue):
    from goalgrasp_data.geometry.box3d import Box3D
    from goalgrasp_data.rcv.passes.trust import support_fraction

    scene = _multi_scene(catalogue)
    T = scene.camera.table_from_cam
    vis = [o for o in scene.gt.objects if o.visible_fraction > 0.8]
    assert vis
    for o in vis:                                       # on its object (a banana fills 41 % of its box)
        assert support_fraction(o.box_table, scene, T) > (0.3 if str(o.shape_class) == "curved" else 0.5)
    empty = Box3D.from_yaw(np.array([0.6, 0.6, 0.05]), np.array([0.08, 0.08, 0.1]), 0.0)
    s = support_fraction(empty, scene, T)               # over the bare table (or off the image)
    assert s is None or s < 0.1


def test_unknown_boxes_get_the_grasps_of_their_shape_class(catalogue):
    """``unknown:<shape>`` resolves to its shape class's generator with default parameters: the
    grasps of an ``unknown:cylinder`` box are those of a catalogue cylinder without grasp
    parameters on the same box and points; an ``unknown:`` name with no shape class is refused."""
    from goalgrasp_data.errors import ConfigError
    from goalgrasp_data.geometry.box3d import Box3D
    from goalgrasp_data.grasp.scene import ObjectInput, scene_grasps

    T = _multi_scene(catalogue).camera.table_from_cam
    box = Box3D.from_yaw(np.array([0.0, 0.0, 0.05]), np.array([0.07, 0.07, 0.10]), 0.3)
    assert not catalogue["small_cylinder"].grasp
    runs = [scene_grasps([ObjectInput(box, name, 0.5, None, 1)], T, catalogue, seed=3)
            for name in ("unknown:cylinder", "small_cylinder")]
    assert len(runs[0].grasps) > 0
    np.testing.assert_array_equal(runs[0].grasps.T, runs[1].grasps.T)
    np.testing.assert_array_equal(runs[0].grasps.kind, runs[1].grasps.kind)
    with pytest.raises(ConfigError, match="unknown category"):
        catalogue["unknown:blob"]


def _fragment_dets():
    """A wall piece (a vertical slab 20 x 10 cm, 3 mm noise, standing on the table), a rim piece
    (the same slab 8 cm up), a box-shaped object (its top and two faces) and a screw lying down,
    each as a point-proposal detection; table frame, metres."""
    from goalgrasp_data.rcv.passes.unknown import fit_blob_box

    rng = np.random.default_rng(0)
    u, w = rng.uniform(0, 0.2, 800), rng.uniform(0.0, 0.1, 800)
    wall = np.stack([0.3 + rng.normal(0, 0.003, 800), u, w], 1)
    rim = wall + [0.0, 0.0, 0.08]
    a, b = rng.uniform(0, 0.08, (2, 600))
    box = np.concatenate([np.stack([a, b, np.full(600, 0.06)], 1),          # top
                          np.stack([a, np.zeros(600), b * 0.75], 1),        # front face
                          np.stack([np.zeros(600), a, b * 0.75], 1)])       # side face
    screw = np.stack([rng.uniform(0, 0.08, 300), rng.normal(0, 0.002, 300), rng.uniform(0, 0.01, 300)], 1)
    return [Detection("unknown:box", 0.02, np.array([0.0, 0, 10, 10]), fit_blob_box(P), P, source=s)
            for P, s in ((wall, "points"), (rim, "blob"), (box, "points"), (screw, "points"))]


def test_no_fragments_drops_walls_and_rims_lifted_from_points_only():
    from dataclasses import replace

    from goalgrasp_data.rcv.passes import Context
    from goalgrasp_data.rcv.passes.fragments import fragment_reason, no_fragments

    dets = _fragment_dets()
    assert "planar fragment" in fragment_reason(dets[0].points_table)
    assert "not standing" in fragment_reason(dets[1].points_table)
    ctx = Context(scene=None, model=None, table_from_cam=np.eye(4))
    ctx.__dict__["cloud"] = (np.zeros((0, 3)), np.zeros((0, 2), int))     # no table seen: its noise unknown
    out = no_fragments(dets, ctx)
    assert [d.box_table is None for d in out] == [True, True, False, False]
    assert "wall or a rim" in out[0].stop and "not standing" in out[1].stop
    assert dets[0].box_table is not None                     # the list it was given is left alone
    front = no_fragments([replace(dets[0], source="front")], ctx)   # the network's boxes are its own
    assert front[0].box_table is not None
    assert ctx.notes["no_fragments"] == {"dropped": 0}


def test_no_fragments_drops_ripples_of_a_noisy_table_only():
    from goalgrasp_data.rcv.passes import Context
    from goalgrasp_data.rcv.passes.fragments import no_fragments, table_noise_m

    rng = np.random.default_rng(1)
    screw = _fragment_dets()[3]                               # 1 cm high, median about 5 mm
    xy = rng.uniform(-0.2, 0.2, (4000, 2))
    for sigma, kept in ((0.0005, True), (0.004, False)):
        table = np.column_stack([xy, rng.normal(0, sigma, 4000)])
        assert abs(table_noise_m(table, np.zeros((1, 2)))[0] - sigma) < 0.3 * sigma + 2e-4
        ctx = Context(scene=None, model=None, table_from_cam=np.eye(4))
        ctx.__dict__["cloud"] = (table, np.zeros((4000, 2), int))
        out = no_fragments([screw], ctx)
        assert (out[0].box_table is not None) == kept
        if not kept:
            assert "depth noise" in out[0].stop
