"""Grasp checks against the depth image (grasp.observed) and the fair evaluator's rules."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from goalgrasp_data.cli import main
from goalgrasp_data.geometry.box3d import points_in_boxes
from goalgrasp_data.geometry.pointcloud import backproject
from goalgrasp_data.grasp.evaluate import aggregate, assign_to_objects, evaluate_scene, origin_offset
from goalgrasp_data.grasp.generators import GraspConfig
from goalgrasp_data.grasp.graspset import GraspSet, frames_from_xy, kind_code
from goalgrasp_data.grasp.gripper import GripperSpec
from goalgrasp_data.grasp.io import load_grasp_config, to_graspnet_rows
from goalgrasp_data.grasp.observed import (Observation, collision_hits, gripper_sweep_boxes, points_between_pads,
                                           refine_openings, unknown_share)
from goalgrasp_data.grasp.scene import OBS_COLLISION, scene_grasps
from goalgrasp_data.grasp.observed import observation_from_scene
from goalgrasp_data.grasp.sources import objects_from_scene
from goalgrasp_data.scene.capture_io import read_capture
from goalgrasp_data.synth.runner import run_synth

GR = GripperSpec()
K = np.array([[500.0, 0, 160], [0, 500.0, 120], [0, 0, 1]])


def _rot(rng, n):
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
                     np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
                     np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], 1)


def test_collision_matches_brute_force():
    """The KD-tree check equals testing every point against every (grown) gripper box."""
    rng = np.random.default_rng(3)
    pts = rng.uniform(-0.2, 0.2, size=(80, 3)) + [0, 0, 0.6]
    n = 400
    R, T = _rot(rng, n), rng.uniform(-0.1, 0.1, size=(n, 3)) + [0, 0, 0.6]
    w, d = rng.uniform(0.0, 0.08, n), rng.uniform(0.0, 0.03, n)
    obs = Observation(pts, np.zeros((240, 320), np.float32), K)
    margin, sweep = 0.004, 0.05
    got = collision_hits(R, T, w, d, GR, obs, margin, sweep)
    c_loc, s_loc = gripper_sweep_boxes(w, d, GR, sweep)
    centers = T[:, None] + np.einsum("nij,nkj->nki", R, c_loc)
    Rs = np.repeat(R[:, None], 3, axis=1)
    ref = points_in_boxes(pts, centers.reshape(-1, 3), s_loc.reshape(-1, 3) + 2 * margin,
                          Rs.reshape(-1, 3, 3)).any(axis=0).reshape(n, 3).any(axis=1)
    assert 0.05 < ref.mean() < 0.95                     # both outcomes occur
    np.testing.assert_array_equal(got, ref)
    # counting points between the pads against the same brute force
    from goalgrasp_data.grasp.observed import closing_region

    dense = rng.uniform(-0.15, 0.15, size=(3000, 3)) + [0, 0, 0.6]
    cnt = points_between_pads(R, T, w, d, GR, dense)
    c2, s2 = closing_region(w, d, GR)
    ref2 = points_in_boxes(dense, T + np.einsum("nij,nj->ni", R, c2), s2, R).sum(axis=0)
    assert ref2.max() > 5 and (ref2 == 0).any()
    np.testing.assert_array_equal(cnt, ref2)


def _wall_scene():
    """A camera looking along +z at a box whose front face is the plane z = 0.5 m for
    |x|, |y| <= 0.05 m; the rest of the image sees a far plane at 1.5 m."""
    depth = np.full((240, 320), 1.5, np.float32)
    v, u = np.mgrid[0:240, 0:320]
    x, y = (u - 160) * 0.5 / 500, (v - 120) * 0.5 / 500
    face = (np.abs(x) <= 0.05) & (np.abs(y) <= 0.05)
    depth[face] = 0.5
    pts, _ = backproject(depth, K, mask=face)
    return Observation(pts, depth, K)


def _grasp_along(approach, T, width=0.04, depth=0.02):
    R = frames_from_xy(np.array([approach], float), np.array([[0.0, 1.0, 0.0]]))
    return R, np.array([T], float), np.array([width]), np.array([depth])


def test_finger_entering_a_seen_face_is_refused_and_one_in_front_is_kept():
    obs = _wall_scene()
    # approaching the face head-on, grasp point on the surface: the fingers push into the face
    R, T, w, d = _grasp_along([0, 0, 1], [0.0, 0.0, 0.5])
    assert collision_hits(R, T, w, d, GR, obs, 0.002, 0.05)[0]
    cfg = GraspConfig()                                          # and with the configured defaults
    assert collision_hits(R, T, w, d, GR, obs, cfg.observed_margin_m, cfg.approach_sweep_m,
                          cfg.observed_min_points)[0]
    assert unknown_share(R, T, w, d, GR, obs)[0] >= 0.5          # the fingertips are behind the surface
    # the same gripper stopped 4 cm in front of the face: free space the camera looked through
    R, T, w, d = _grasp_along([0, 0, 1], [0.0, 0.0, 0.5 - 0.04 - 0.02 - 0.003])
    assert not collision_hits(R, T, w, d, GR, obs, 0.002, 0.0)[0]
    assert unknown_share(R, T, w, d, GR, obs)[0] == 0.0
    # a side grasp whose finger slides along the face 1 mm in front of it collides with the margin
    R, T, w, d = _grasp_along([1, 0, 0], [0.0, 0.0, 0.5 - 0.001 - 0.01])
    assert collision_hits(R, T, w, d, GR, obs, 0.002, 0.0)[0]


def test_refinement_widens_a_too_narrow_opening():
    """Target points 50 mm across the closing axis between 30 mm pads: the opening becomes the
    points' extent plus the clearance and the grasp point moves to their middle."""
    cfg = GraspConfig()
    rng = np.random.default_rng(0)
    pts = np.stack([rng.uniform(-0.01, 0.01, 500), rng.uniform(-0.02, 0.03, 500),
                    rng.uniform(-0.005, 0.005, 500)], 1) + [0, 0, 0.6]
    R = np.repeat(np.eye(3)[None], 2, axis=0)        # X = +x approach, Y = +y closing
    T = np.array([[-0.01, 0, 0.6], [-0.01, 0, 0.6]])
    width, depth = np.array([0.03, 0.075]), np.array([0.02, 0.02])
    T2, w2, refined, between = refine_openings(R, T, width, depth, GR, pts, cfg, 5)
    assert refined.tolist() == [True, False]
    assert w2[0] == pytest.approx(0.05 + cfg.clearance_m, abs=1e-3) and w2[0] < GR.w_max_m
    assert T2[0, 1] == pytest.approx(0.005, abs=1e-3)
    assert w2[1] == width[1] and np.all(T2[1] == T[1])
    np.testing.assert_array_equal(between, points_between_pads(R, T2, w2, depth, GR, pts))
    # after refinement no target point lies in a finger any more
    obs = Observation(pts, np.zeros((240, 320), np.float32), K)
    assert collision_hits(R, T, width, depth, GR, obs, 0.0, 0.0)[0]
    assert not collision_hits(R, T2, w2, depth, GR, obs, 0.0, 0.0)[0]


def test_refinement_opens_as_far_as_eq4_allows_when_the_full_clearance_does_not_fit():
    """A standing box 70 mm thick, its points 3 mm off the grasp point, between pads 67 mm apart
    (a box fitted to its points): extent plus clearance (82 mm) is more than Eq. 4 lets through,
    so the opening is the widest that passes, centred on the points, and no point is in a
    finger any more. A body wider than that cannot be cleared: whatever the refinement does
    (it sees only the points within the widest opening's reach), the fingers still meet it."""
    from goalgrasp_data.grasp.generators import OPENING_SPARE_M

    cfg = GraspConfig()
    rng = np.random.default_rng(3)
    R = np.eye(3)[None]
    T = np.array([[-0.01, 0, 0.6]])
    width, depth = np.array([0.067]), np.array([0.02])
    for extent, clears in ((0.070, True), (0.0795, False)):
        pts = np.stack([rng.uniform(-0.01, 0.01, 800), 0.003 + rng.uniform(-0.5, 0.5, 800) * extent,
                        rng.uniform(-0.005, 0.005, 800)], 1) + [0, 0, 0.6]
        pts[:2, 1] = 0.003 + np.array([-0.5, 0.5]) * extent                 # the extremes are seen
        T2, w2, refined, _ = refine_openings(R, T, width, depth, GR, pts, cfg, 5)
        obs = Observation(pts, np.zeros((240, 320), np.float32), K)
        assert collision_hits(R, T, width, depth, GR, obs, 0.0, 0.0)[0]
        assert w2[0] <= GR.w_max_m - OPENING_SPARE_M + 1e-9
        assert collision_hits(R, T2, w2, depth, GR, obs, 0.0, 0.0)[0] != clears, extent
        if clears:
            assert refined[0] and w2[0] == pytest.approx(GR.w_max_m - OPENING_SPARE_M, abs=1e-6)
            assert T2[0, 1] == pytest.approx(0.003, abs=1e-4)


@pytest.fixture(scope="module")
def scene_dirs(tmp_path_factory):
    out = tmp_path_factory.mktemp("obsscenes")
    run_synth(out, 2, seed=23, mix=(("multi", 1.0),), progress=False)
    return sorted(out.glob("scene_*"))


def test_scene_grasps_mark_observed_collisions(scene_dirs, catalogue):
    """With boxes shrunk by 1 cm (a detector's error), the observation refuses grasps that the
    box filters let through; without it the bits never appear (the old behaviour)."""
    from goalgrasp_data.geometry.box3d import Box3D
    from goalgrasp_data.grasp.scene import ObjectInput

    gripper, cfg = load_grasp_config()
    scene = read_capture(scene_dirs[0])
    objs, tfc, _ = objects_from_scene(scene, "gt")
    small = [ObjectInput(Box3D(o.box_table.center, np.maximum(o.box_table.size - 0.01, 0.005), o.box_table.R),
                         o.category, 1.0, o.points_table, o.object_id) for o in objs]
    plain = scene_grasps(small, tfc, catalogue, gripper, cfg)
    seen = scene_grasps(small, tfc, catalogue, gripper, cfg, observation=observation_from_scene(scene, tfc))
    assert not np.any(plain.grasps.extra["filter_bits"] & OBS_COLLISION)
    assert np.any(seen.grasps.extra["filter_bits"] & OBS_COLLISION)
    assert "unknown_share" in seen.grasps.extra and "refined" in seen.grasps.extra


def _every_check_on_every_grasp(g_cam, obj, cam_from_table, observation, eq_args, gripper, cfg):
    """Reference for ``scene.observed_checks``: refinement, Eq. 2-5 and both observed bits on
    every candidate, none skipped (what the code did before the checks were staged)."""
    from goalgrasp_data.grasp import observed as ob
    from goalgrasp_data.grasp.graspset import GraspSet
    from goalgrasp_data.grasp.scene import OBS_EMPTY, filter_bits

    pts = ob.thin_points(np.asarray(obj.points_table, float) @ cam_from_table[:3, :3].T + cam_from_table[:3, 3],
                         ob.VOXEL_M)
    T, w, _, inside = ob.refine_openings(g_cam.R, g_cam.T, g_cam.width, g_cam.depth, gripper, pts, cfg,
                                         cfg.empty_min_points)
    g = GraspSet(g_cam.R, T, w, g_cam.depth, g_cam.kind, g_cam.frame, dict(g_cam.extra))
    bits = filter_bits(g, *eq_args, gripper, cfg)
    hit = ob.collision_hits(g.R, g.T, g.width, g.depth, gripper, observation, cfg.observed_margin_m,
                            cfg.approach_sweep_m, cfg.observed_min_points)
    bits |= np.where(hit, OBS_COLLISION, 0).astype(np.uint8)
    bits |= np.where(inside < cfg.empty_min_points, OBS_EMPTY, 0).astype(np.uint8)
    return g, bits


def test_staged_checks_accept_what_every_check_on_every_grasp_accepts(scene_dirs, catalogue, monkeypatch):
    """Skipping the checks a grasp's earlier failure makes moot changes nothing that matters: the
    same grasps survive, with the same poses and widths, and every rejected grasp keeps its first
    failing reason; only the observed bits of grasps a box filter already refused are not set."""
    from goalgrasp_data.geometry.box3d import Box3D
    from goalgrasp_data.grasp import scene as sc

    gripper, cfg = load_grasp_config()
    for d in scene_dirs:
        scene = read_capture(d)
        objs, tfc, _ = objects_from_scene(scene, "gt")
        # boxes 1 cm short of the truth, as a detector's error: observed hits and refinements occur
        objs = [sc.ObjectInput(Box3D(o.box_table.center, np.maximum(o.box_table.size - 0.01, 0.005), o.box_table.R),
                               o.category, 1.0, o.points_table, o.object_id) for o in objs]
        obs = observation_from_scene(scene, tfc)
        staged = scene_grasps(objs, tfc, catalogue, gripper, cfg, observation=obs)
        with monkeypatch.context() as m:
            m.setattr(sc, "observed_checks", _every_check_on_every_grasp)
            full = scene_grasps(objs, tfc, catalogue, gripper, cfg, observation=obs)
        a, b = staged.grasps.extra["filter_bits"], full.grasps.extra["filter_bits"]
        np.testing.assert_array_equal(a == 0, b == 0)
        ok = a == 0
        assert ok.sum() > 20 and np.any(b & OBS_COLLISION) and np.any(staged.grasps.extra["refined"])
        np.testing.assert_allclose(staged.grasps.T[ok], full.grasps.T[ok], atol=1e-12)
        np.testing.assert_allclose(staged.grasps.width[ok], full.grasps.width[ok], atol=1e-12)
        np.testing.assert_array_equal(a & -a, b & -b)                                # the lowest set bit
        box_bits = 63
        np.testing.assert_array_equal(a[(a & box_bits) == 0], b[(a & box_bits) == 0])
        assert np.all((a & ~np.uint8(box_bits))[(a & box_bits) != 0] == 0)


def test_missing_peer_file_counts_zero(scene_dirs, catalogue, tmp_path):
    gripper, cfg = load_grasp_config()
    recs, extra = evaluate_scene(scene_dirs[0], catalogue, gripper, cfg, "gt", tmp_path / "nothing.npy")
    assert extra["missing_file"] and recs and all(r.top5_m_beta == 0 for r in recs)
    summary = aggregate(recs, [extra])
    assert summary["missing_grasp_files"] == [scene_dirs[0].name]
    assert summary["overall"]["objects"] == len(recs) and summary["overall"]["top5_m_beta"] == 0
    # through the CLI: one scene's file written, the other's missing: both scenes count
    d = scene_dirs[1]
    scene = read_capture(d)
    objs, tfc, _ = objects_from_scene(scene, "gt")
    res = scene_grasps(objs, tfc, catalogue, gripper, cfg, observation=observation_from_scene(scene, tfc))
    np.save(tmp_path / f"{d.name}.npy", to_graspnet_rows(res.grasps.select(np.flatnonzero(res.survivors))))
    out = tmp_path / "ev.json"
    r = CliRunner().invoke(main, ["eval-grasps", str(d.parent), "--grasps", str(tmp_path), "--out", str(out)])
    assert r.exit_code == 0, r.output
    s = json.loads(out.read_text())["summary"]
    assert s["scenes"] == 2 and s["missing_grasp_files"] == [scene_dirs[0].name]
    assert "no grasp file" in r.output
    n0 = len(read_capture(scene_dirs[0]).gt.objects)
    assert s["overall"]["objects"] == n0 + len(scene.gt.objects)


def test_offset_origin_is_detected_and_thin_objects_assigned_by_the_fingers(scene_dirs, catalogue):
    gripper, cfg = load_grasp_config()
    d = scene_dirs[1]
    scene = read_capture(d)
    objs, tfc, _ = objects_from_scene(scene, "gt")
    g = scene_grasps(objs, tfc, catalogue, gripper, cfg).grasps
    g = g.select(np.flatnonzero(g.extra["filter_bits"] == 0))
    assert origin_offset(g, scene, tfc, gripper) is None
    back = GraspSet(g.R, g.T - 0.10 * g.approach, g.width, g.depth, g.kind, "cam")     # a hand-base frame
    assert origin_offset(back, scene, tfc, gripper) == pytest.approx(0.10, abs=0.021)
    # a grasp whose origin sits 1.5 cm beside an object, the open fingers around it: it goes to that object
    o = scene.gt.objects[0]
    cam_from_table = np.linalg.inv(tfc)
    box = o.box_table.transformed(cam_from_table)
    ax = box.R[:, 0]
    half = 0.5 * box.size[0]
    approach = -cam_from_table[:3, :3] @ np.array([0.0, 0.0, 1.0])       # down onto the table
    Y = ax - (ax @ approach) * approach
    Y /= np.linalg.norm(Y)
    R = frames_from_xy(approach[None], Y[None])
    T = (box.center + (half + 0.015) * Y)[None]
    beside = GraspSet(R, T, np.array([2 * (half + 0.015) + 0.01]), np.array([0.02]),
                      np.array([kind_code("external")], np.int16), "cam")
    assert assign_to_objects(beside, scene, tfc, gripper=gripper)[0] == o.object_id
