"""Analytic grasp quality (``grasp/quality.py``) on hand-built scenes, table at z = 0."""

import numpy as np
import pytest
import trimesh

from goalgrasp_data.grasp.gripper import GripperSpec
from goalgrasp_data.grasp.quality import DEFAULT_MUS, analytic_quality, antipodal_min_mu

GRIPPER = GripperSpec()
DOWN, Y_AXIS = np.array([0.0, 0.0, -1.0]), np.array([0.0, 1.0, 0.0])


def pose(T, X, Y) -> np.ndarray:
    """(4, 4) table_from_grasp with columns X (approach), Y (closing), Z = X x Y."""
    X, Y = np.asarray(X, float), np.asarray(Y, float)
    P = np.eye(4)
    P[:3, :3] = np.stack([X, Y, np.cross(X, Y)], axis=1)
    P[:3, 3] = T
    return P


def on_table(mesh: trimesh.Trimesh, xy=(0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, faces) of ``mesh`` moved to stand on z = 0 at ``xy``."""
    v = mesh.vertices - [0.0, 0.0, mesh.bounds[0, 2]] + [xy[0], xy[1], 0.0]
    return np.asarray(v), np.asarray(mesh.faces)


def run(poses, width, depth, meshes, target=0, **kw):
    poses = np.asarray(poses, float).reshape(-1, 4, 4)
    n = len(poses)
    return analytic_quality(poses, np.broadcast_to(width, (n,)).astype(float),
                            np.broadcast_to(depth, (n,)).astype(float),
                            np.broadcast_to(target, (n,)).astype(np.int64), meshes, GRIPPER, **kw)


@pytest.fixture(scope="module")
def box_mesh():
    return on_table(trimesh.creation.box(extents=[0.05, 0.05, 0.1]))


def test_top_down_box_grasp_is_a_success(box_mesh):
    q = run(pose([0, 0, 0.1], DOWN, Y_AXIS), 0.07, 0.02, [box_mesh])
    assert not q["collision"][0]
    assert q["contact_both"][0]
    assert q["min_mu"][0] == 0.2
    assert q["success_mu04"][0]
    assert q["contact_width"][0] == pytest.approx(0.05, abs=1e-5)
    assert q["contact_left"][0, 1] == pytest.approx(0.025, abs=1e-5)     # +Y finger on the +y face
    assert q["contact_right"][0, 1] == pytest.approx(-0.025, abs=1e-5)
    assert 0.08 <= q["contact_left"][0, 2] <= 0.1                          # on the pad, below the top


def test_an_opening_wider_than_the_stroke_is_no_success():
    """A box 80 mm across closed on from 101 mm meets its faces like any grasp does, but the xArm
    Gripper opens to 84 mm (UFactory datasheet; ``GripperSpec.stroke_m``): such a candidate (an
    Eq. 4 reject kept in a dataset) is no analytic success, whatever its contacts. From the
    stroke itself the same grasp is one."""
    box = on_table(trimesh.creation.box(extents=[0.080, 0.05, 0.1]))
    q = run(np.stack([pose([0, 0, 0.1], DOWN, [1.0, 0.0, 0.0])] * 2), np.array([0.101, 0.084]), 0.02, [box])
    assert q["contact_both"].all() and not q["collision"].any() and (q["min_mu"] <= 0.4).all()
    assert q["within_stroke"].tolist() == [False, True]
    assert q["success_mu04"].tolist() == [False, True]


def test_too_narrow_width_collides(box_mesh):
    q = run(pose([0, 0, 0.1], DOWN, Y_AXIS), 0.04, 0.02, [box_mesh])
    assert q["collision"][0]
    assert not q["success_mu04"][0]


def test_fingers_below_the_table_collide():
    flat = on_table(trimesh.creation.box(extents=[0.05, 0.05, 0.02]))
    P = pose([0, 0, 0.02], DOWN, Y_AXIS)
    assert run(P, 0.07, 0.03, [flat])["collision"][0]                      # fingertips at z = -0.01
    assert not run(P, 0.07, 0.015, [flat])["collision"][0]                 # fingertips at z = +0.005
    assert not run(P, 0.07, 0.03, [flat], table_z=None)["collision"][0]    # no table, no collision


def test_closing_on_air(box_mesh):
    q = run(pose([0.2, 0, 0.1], DOWN, Y_AXIS), 0.07, 0.02, [box_mesh])
    assert not q["collision"][0]
    assert not q["contact_both"][0]
    assert q["min_mu"][0] == np.inf
    assert np.isnan(q["contact_left"][0]).all() and np.isnan(q["contact_width"][0])


def _expected_mu(cos_angle: float) -> float:
    need = np.tan(np.arccos(cos_angle))
    ok = [m for m in DEFAULT_MUS if m >= need]
    return min(ok) if ok else np.inf


@pytest.mark.parametrize("chord, width", [(0.07, 0.08), (0.09, 0.10)])
def test_sphere_fingertip_chord(chord, width):
    r = 0.06
    sphere = on_table(trimesh.creation.icosphere(subdivisions=4, radius=r))
    h = np.sqrt(r**2 - (chord / 2) ** 2)                                   # chord height above the centre
    depth = r - h                                                          # fingertips close there
    q = run(pose([0, 0, 2 * r], DOWN, Y_AXIS), width, depth, [sphere])
    expected = _expected_mu((chord / 2) / r)
    assert not q["collision"][0]
    assert q["contact_both"][0]
    assert q["contact_width"][0] == pytest.approx(chord, abs=1.5e-3)
    assert q["min_mu"][0] == expected
    assert q["min_mu"][0] > 0.4 and not q["success_mu04"][0]
    if chord == 0.09:
        assert expected == 1.0                                             # tan(acos(0.75)) = 0.88


def test_cylinder_side_grasp_through_axis():
    r = 0.025
    cyl = trimesh.creation.cylinder(radius=r, height=0.1, sections=32)
    cyl.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 32, [0, 0, 1]))  # a face at +y
    mesh = on_table(cyl)
    q = run(pose([-r, 0, 0.05], [1, 0, 0], Y_AXIS), 0.07, r, [mesh])       # fingertips reach the axis
    assert not q["collision"][0]
    assert q["contact_both"][0]
    assert q["min_mu"][0] == 0.2
    assert q["success_mu04"][0]


def test_other_object_between_finger_and_target(box_mesh):
    wall = on_table(trimesh.creation.box(extents=[0.03, 0.006, 0.1]), xy=(0.0, 0.030))
    P = pose([0, 0, 0.1], DOWN, Y_AXIS)
    q = run(P, 0.07, 0.02, [box_mesh, wall], target=0)
    assert q["collision"][0] or not q["contact_both"][0]
    assert not q["collision"][0] and not q["contact_both"][0]             # this layout: met first
    assert np.isnan(q["contact_left"][0]).all()                            # the +Y finger meets the wall
    assert q["contact_right"][0, 1] == pytest.approx(-0.025, abs=1e-5)
    assert q["min_mu"][0] == np.inf and not q["success_mu04"][0]


def test_overlapping_components_count_as_their_union():
    # one mesh made of two overlapping cubes (no coplanar faces); ray parity over both would call
    # their overlap "outside", so each connected component is tested on its own
    a = trimesh.creation.box(extents=[0.2, 0.2, 0.2])
    b = trimesh.creation.box(extents=[0.2, 0.2, 0.2])
    b.apply_translation([0.02, 0.02, 0.02])
    mesh = on_table(trimesh.util.concatenate([a, b]))
    # the whole gripper buried in the overlap
    q = run(pose([0, 0, 0.1], DOWN, Y_AXIS), 0.02, 0.02, [mesh])
    assert q["collision"][0]


def test_rigid_motion_invariance(box_mesh, rng):
    wall = on_table(trimesh.creation.box(extents=[0.03, 0.006, 0.1]), xy=(0.0, 0.030))
    meshes = [box_mesh, wall, on_table(trimesh.creation.icosphere(3, 0.04), xy=(0.15, 0.0))]
    poses = np.stack([pose([0, 0, 0.1], DOWN, Y_AXIS), pose([0, 0, 0.1], DOWN, [1, 0, 0]),
                      pose([0.15, 0, 0.08], DOWN, Y_AXIS), pose([0.2, 0.1, 0.1], DOWN, Y_AXIS)])
    width, depth = np.array([0.07, 0.04, 0.075, 0.07]), np.array([0.02, 0.02, 0.01, 0.02])
    target = np.array([0, 0, 2, 0])
    q0 = analytic_quality(poses, width, depth, target, meshes, GRIPPER)
    yaw = rng.uniform(-np.pi, np.pi)
    M = np.eye(4)
    M[:3, :3] = trimesh.transformations.rotation_matrix(yaw, [0, 0, 1])[:3, :3]
    M[:3, 3] = [0.3, -0.2, 0.7]                                            # table moves to z = 0.7
    moved = [(v @ M[:3, :3].T + M[:3, 3], f) for v, f in meshes]
    q1 = analytic_quality(M @ poses, width, depth, target, moved, GRIPPER, table_z=0.7)
    for k in ("collision", "contact_both", "success_mu04", "min_mu"):
        np.testing.assert_array_equal(q0[k], q1[k], err_msg=k)
    np.testing.assert_allclose(q0["contact_width"], q1["contact_width"], atol=1e-5)
    np.testing.assert_array_equal(q0["collision"], [False, True, False, False])


def test_sampled_collision_matches_exact_box_overlap(rng):
    # against a box-shaped object the exact answer is a separating-axis test of the gripper boxes
    from scipy.spatial.transform import Rotation

    from goalgrasp_data.geometry.box3d import boxes_overlap
    from goalgrasp_data.grasp.gripper import gripper_boxes

    size, c_obj = np.array([0.05, 0.08, 0.1]), np.array([0.1, 0.2, 0.3])
    R_obj = Rotation.random(random_state=3).as_matrix()
    m = trimesh.creation.box(extents=size)
    meshes = [(m.vertices @ R_obj.T + c_obj, m.faces)]
    n = 800
    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, :3, :3] = Rotation.random(n, random_state=4).as_matrix()
    P[:, :3, 3] = c_obj + rng.uniform(-0.12, 0.12, (n, 3))
    width, depth = rng.uniform(0.0, 0.084, n), rng.uniform(0.0, 0.03, n)
    sampled = analytic_quality(P, width, depth, np.zeros(n, np.int64), meshes, GRIPPER, table_z=None)["collision"]

    def exact(shrink):
        c, s = gripper_boxes(width, depth, GRIPPER)
        c_w = np.einsum("nij,nbj->nbi", P[:, :3, :3], c) + P[:, None, :3, 3]
        R_w = np.repeat(P[:, None, :3, :3], 3, axis=1)
        hit = boxes_overlap((c_w.reshape(-1, 3), (s - 2 * shrink).reshape(-1, 3), R_w.reshape(-1, 3, 3)),
                            (c_obj[None], size[None], R_obj[None]))
        return hit.reshape(n, 3).any(axis=1)

    assert 0.1 < sampled.mean() < 0.5
    assert not np.any(sampled & ~exact(5e-4))                              # never a false collision
    assert np.mean(exact(5e-4) & ~sampled) < 0.02                          # misses are rare...
    assert not np.any(exact(2e-3) & ~sampled)                              # ...and shallower than 2 mm


def test_culled_sampling_matches_sampling_every_box(rng):
    # the collision test samples only the gripper boxes that meet a component's bounds; the
    # reference samples every box of every grasp against every component (``gripper_samples``)
    import open3d as o3d
    from scipy.spatial.transform import Rotation

    from goalgrasp_data.grasp.quality import _boxes_meet_aabb, _occupancy_scenes, _shrunk_boxes, gripper_samples

    meshes = [on_table(trimesh.creation.box(extents=[0.05, 0.07, 0.1]), (0.0, 0.0)),
              on_table(trimesh.creation.icosphere(subdivisions=3, radius=0.035), (0.09, 0.02)),
              on_table(trimesh.creation.cylinder(radius=0.02, height=0.15, sections=24), (-0.02, 0.09))]
    n = 1500
    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, :3, :3] = Rotation.random(n, random_state=5).as_matrix()
    P[:, :3, 3] = rng.uniform([-0.1, -0.08, 0.0], [0.16, 0.16, 0.2], (n, 3))
    width, depth = rng.uniform(0.0, 0.12, n), rng.uniform(0.0, 0.03, n)   # some wider than the stroke
    got = analytic_quality(P, width, depth, np.zeros(n, np.int64), meshes, GRIPPER, table_z=None)["collision"]

    ref = np.zeros(n, bool)
    wide = width > GRIPPER.stroke_m[1]                # the same two grids as the code under test
    for group in (np.flatnonzero(~wide), np.flatnonzero(wide)):
        local = gripper_samples(width[group], depth[group], GRIPPER)                  # (g, m, 3)
        pts = (np.einsum("nij,nmj->nmi", P[group, :3, :3], local) + P[group, None, :3, 3]).astype(np.float32)
        for sc, _, _ in _occupancy_scenes([(v.astype(float), f) for v, f in meshes]):
            occ = sc.compute_occupancy(o3d.core.Tensor(pts.reshape(-1, 3)), nsamples=3).numpy()
            ref[group] |= (occ.reshape(len(group), -1) > 0.5).any(axis=1)
    assert 0.1 < ref.mean() < 0.7
    assert np.array_equal(got, ref)

    # the cull itself: a box it calls apart from the bounds has no sample inside them
    c, s = _shrunk_boxes(width, depth, GRIPPER, 5e-4)
    lo, hi = np.array([-0.025, -0.035, 0.0]), np.array([0.025, 0.035, 0.1])
    meet = _boxes_meet_aabb(P, c, s, lo, hi)
    local = gripper_samples(width[~wide], depth[~wide], GRIPPER)
    pts = np.einsum("nij,nmj->nmi", P[~wide, :3, :3], local) + P[~wide, None, :3, 3]
    inside = np.all((pts >= lo) & (pts <= hi), axis=-1).any(axis=1)
    assert inside.any() and not np.any(inside & ~meet[~wide].any(axis=1))
    assert meet.any(axis=1).mean() < 0.9                                           # it does cull


def test_antipodal_min_mu():
    c1, c2 = np.array([[0.0, 0.02, 0.0]] * 4), np.array([[0.0, -0.02, 0.0]] * 4)
    th = np.deg2rad(30)                                                    # tan 30 = 0.577 -> 0.6
    n1 = np.array([[0, -1, 0], [0, -np.cos(th), np.sin(th)], [0, 1, 0], [0, -1, 0]], float)
    n2 = np.array([[0, 1, 0], [0, 1, 0], [0, 1, 0], [0, 1, 0]], float)
    c2[3] = c1[3]                                                          # coincident contacts
    np.testing.assert_array_equal(antipodal_min_mu(c1, c2, n1, n2), [0.2, 0.6, np.inf, np.inf])


def test_many_random_grasps_vectorised(box_mesh, rng):
    meshes = [box_mesh, on_table(trimesh.creation.icosphere(3, 0.04), xy=(0.12, 0.0)),
              on_table(trimesh.creation.cylinder(0.03, 0.12), xy=(-0.1, 0.08))]
    n = 500
    from scipy.spatial.transform import Rotation
    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, :3, :3] = Rotation.random(n, random_state=1).as_matrix()
    P[:, :3, 3] = rng.uniform([-0.15, -0.1, 0.0], [0.18, 0.15, 0.14], (n, 3))
    width, depth = rng.uniform(0.0, 0.08, n), rng.uniform(0.005, 0.03, n)
    target = rng.integers(0, len(meshes), n)
    q = analytic_quality(P, width, depth, target, meshes, GRIPPER)
    for k in ("collision", "contact_both", "success_mu04"):
        assert q[k].shape == (n,) and q[k].dtype == bool
    for k in ("min_mu", "contact_width"):
        assert q[k].shape == (n,) and q[k].dtype == np.float64
    assert q["contact_left"].shape == q["contact_right"].shape == (n, 3)
    assert set(np.unique(q["min_mu"])) <= set(DEFAULT_MUS) | {np.inf}
    np.testing.assert_array_equal(q["success_mu04"], ~q["collision"] & q["contact_both"] & (q["min_mu"] <= 0.4))
    both = q["contact_both"]
    assert np.all(np.isfinite(q["contact_left"][both])) and np.all(q["contact_width"][both] <= width[both] + 1e-3)
    assert np.all(np.isinf(q["min_mu"][~both]))
    assert q["collision"].any() and (~q["collision"]).any() and both.any()


def test_validation_errors(box_mesh):
    P = pose([0, 0, 0.1], DOWN, Y_AXIS)[None]
    ok = dict(width=np.array([0.07]), depth=np.array([0.02]), target=np.array([0]))
    with pytest.raises(ValueError, match=r"poses must be \(n, 4, 4\)"):
        analytic_quality(P[0], **ok, meshes=[box_mesh], gripper=GRIPPER)
    with pytest.raises(ValueError, match="width must be.*depth must be finite"):
        analytic_quality(P, np.zeros(2), np.array([np.nan]), ok["target"], [box_mesh], GRIPPER)
    with pytest.raises(ValueError, match="target must index meshes"):
        analytic_quality(P, ok["width"], ok["depth"], np.array([3]), [box_mesh], GRIPPER)
    open_box = (box_mesh[0], box_mesh[1][:-1])
    with pytest.raises(ValueError, match=r"meshes\[0\] is not watertight"):
        analytic_quality(P, **ok, meshes=[open_box], gripper=GRIPPER)
    with pytest.raises(ValueError, match="mus must be"):
        analytic_quality(P, **ok, meshes=[box_mesh], gripper=GRIPPER, mus=(0.0, 0.4))
    q = analytic_quality(np.zeros((0, 4, 4)), np.zeros(0), np.zeros(0), np.zeros(0, np.int64), [box_mesh], GRIPPER)
    assert q["min_mu"].shape == (0,) and q["contact_left"].shape == (0, 3)


def test_graded_label_on_graspnet_grid_with_contacts_and_normals(box_mesh):
    """The graded label is the smallest mu of GraspNet-1Billion's grid 0.1..1.0 at which two
    contacts are antipodal: for a normal tilted by t from the line of the contacts, the smallest
    grid mu >= tan(t), all angles in one call; a grasp of a box reports its contacts' normals
    (the faces', into the box) and the binary label follows min_mu <= 0.4."""
    from goalgrasp_data.grasp.quality import GRADED_MUS

    assert GRADED_MUS == (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
    t = np.deg2rad([0.0, 4.0, 8.0, 15.0, 25.0, 35.0, 44.0, 50.0])
    c1, c2 = np.tile([0.0, 0.02, 0.0], (len(t), 1)), np.tile([0.0, -0.02, 0.0], (len(t), 1))
    n1 = np.stack([np.zeros_like(t), -np.cos(t), np.sin(t)], axis=1)
    n2 = np.tile([0.0, 1.0, 0.0], (len(t), 1))
    want = [min([m for m in GRADED_MUS if np.tan(x) <= m], default=np.inf) for x in t]
    assert want == [0.1, 0.1, 0.2, 0.3, 0.5, 0.8, 1.0, np.inf]
    np.testing.assert_array_equal(antipodal_min_mu(c1, c2, n1, n2, GRADED_MUS), want)
    q = run(np.stack([pose([0, 0, 0.1], DOWN, Y_AXIS), pose([0.3, 0, 0.1], DOWN, Y_AXIS)]), 0.07, 0.02, [box_mesh],
            mus=GRADED_MUS)
    assert q["min_mu"][0] == 0.1 and q["success_mu04"][0]
    np.testing.assert_allclose(q["normal_left"][0], [0.0, -1.0, 0.0], atol=1e-6)    # +y face, into the box
    np.testing.assert_allclose(q["normal_right"][0], [0.0, 1.0, 0.0], atol=1e-6)
    assert q["min_mu"][1] == np.inf and np.isnan(q["normal_left"][1]).all()           # closing on air
