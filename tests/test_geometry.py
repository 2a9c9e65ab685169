"""Geometry against brute-force references on random boxes."""

import itertools

import numpy as np
import pytest
from scipy.optimize import linprog
from scipy.spatial import ConvexHull, HalfspaceIntersection
from scipy.spatial.transform import Rotation

from goalgrasp_data.errors import GeometryError
from goalgrasp_data.geometry import (
    Box3D, box_corners, box_iou_3d, check_rigid, estimate_table_from_cam, invert_rigid, look_at_cam,
    point_box_distance, points_in_boxes, rot_z, transform_points, yaw_box_from_points,
)


def random_boxes(rng, n, yaw_only=False):
    c = rng.uniform(-0.1, 0.1, (n, 3))
    s = rng.uniform(0.02, 0.2, (n, 3))
    R = rot_z(rng.uniform(-np.pi, np.pi, n)) if yaw_only else Rotation.random(n, random_state=rng).as_matrix()
    return c, s, R


def halfspaces(c, s, R):
    A = np.concatenate([R.T, -R.T])                      # rows: outward normals
    b = np.concatenate([R.T @ c + s / 2, -(R.T @ c) + s / 2])
    return A, b


def reference_iou(a, b):
    """Exact IoU via scipy: Chebyshev centre by LP, half-space intersection, convex hull volume."""
    A1, b1 = halfspaces(*a)
    A2, b2 = halfspaces(*b)
    A, bb = np.concatenate([A1, A2]), np.concatenate([b1, b2])
    res = linprog(np.r_[0, 0, 0, -1], A_ub=np.c_[A, np.ones(len(A))], b_ub=bb,
                  bounds=[(None, None)] * 3 + [(0, None)])
    if res.x is None or res.x[3] < 1e-9:
        return 0.0
    inter = ConvexHull(HalfspaceIntersection(np.c_[A, -bb], res.x[:3]).intersections).volume
    return inter / (np.prod(a[1]) + np.prod(b[1]) - inter)


@pytest.mark.parametrize("yaw_only", [False, True])
def test_iou_matches_halfspace_reference(rng, yaw_only):
    n = 120
    ca, sa, Ra = random_boxes(rng, n, yaw_only)
    cb = ca + rng.normal(0, 0.04, (n, 3))
    sb = sa * rng.uniform(0.6, 1.4, (n, 3))
    Rb = random_boxes(rng, n, yaw_only)[2]
    M = box_iou_3d((ca, sa, Ra), (cb, sb, Rb))
    assert M.shape == (n, n)
    ours = np.diag(M)
    ref = np.array([reference_iou((ca[i], sa[i], Ra[i]), (cb[i], sb[i], Rb[i])) for i in range(n)])
    assert (ref > 0.05).sum() > n // 3          # the test exercises real overlaps
    np.testing.assert_allclose(ours, ref, atol=1e-9)


def test_iou_special_cases(rng):
    c, s, R = random_boxes(rng, 5)
    np.testing.assert_allclose(np.diag(box_iou_3d((c, s, R), (c, s, R))), 1.0, atol=1e-9)
    far = c + 10.0
    assert np.all(box_iou_3d((c, s, R), (far, s, R)) == 0)
    # a box inside another: IoU is the volume ratio
    inner = Box3D([0, 0, 0], [0.1, 0.1, 0.1], np.eye(3))
    outer = Box3D([0, 0, 0.01], [0.2, 0.3, 0.4], rot_z(0.0))
    iou = box_iou_3d(([inner.center], [inner.size], [inner.R]), ([outer.center], [outer.size], [outer.R]))[0, 0]
    assert iou == pytest.approx(0.001 / 0.024, abs=1e-12)
    # half-overlapping axis-aligned cubes share one face plane orientation: IoU = 1/3
    a = ([[0, 0, 0]], [[1, 1, 1]], [np.eye(3)])
    b = ([[0.5, 0, 0]], [[1, 1, 1]], [np.eye(3)])
    assert box_iou_3d(a, b)[0, 0] == pytest.approx(1 / 3, abs=1e-12)


def test_corners_match_sign_enumeration(rng):
    c, s, R = random_boxes(rng, 20)
    cor = box_corners(c, s, R)
    for i in range(20):                                   # brute force: all sign combinations
        brute = np.array([c[i] + R[i] @ (np.array(sg) * s[i] / 2)
                          for sg in itertools.product([-1, 1], repeat=3)])
        d = np.linalg.norm(cor[i][:, None] - brute[None], axis=-1)
        assert np.all(d.min(1) < 1e-12) and len(set(d.argmin(1))) == 8
    local = np.einsum("mji,mkj->mki", R, cor - c[:, None])       # documented order
    assert np.all(local[:, :4, 2] < 0) and np.all(local[:, 4:, 2] > 0)
    np.testing.assert_allclose(local[:, 4:, :2], local[:, :4, :2])
    xy = local[:, :4, :2]
    e1, e2 = xy[:, 1] - xy[:, 0], xy[:, 2] - xy[:, 1]
    cross = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    assert np.all(cross > 0)                              # counter-clockwise seen from +z
    assert np.all(local[:, 0, :2] < 0)                    # corner 0 at (-x, -y)


def test_points_in_boxes_matches_linear_solve(rng):
    c, s, R = random_boxes(rng, 7)
    pts = rng.uniform(-0.25, 0.25, (3000, 3))
    ours = points_in_boxes(pts, c, s, R)
    for j in range(7):
        q = np.linalg.solve(R[j], (pts - c[j]).T).T        # brute force: solve R q = p - c
        ref = np.all(np.abs(q) <= s[j] / 2, axis=1)
        np.testing.assert_array_equal(ours[:, j], ref)
    assert ours.any() and not ours.all()


def test_point_box_distance_against_dense_surface_samples(rng):
    c, s, R = random_boxes(rng, 4)
    pts = rng.uniform(-0.4, 0.4, (400, 3))
    exact = point_box_distance(pts, c, s, R)
    signed = point_box_distance(pts, c, s, R, signed=True)
    inside = points_in_boxes(pts, c, s, R)
    g = np.linspace(-0.5, 0.5, 61)
    uu, vv = [a.ravel() for a in np.meshgrid(g, g)]
    faces = []
    for ax in range(3):
        for sign in (-0.5, 0.5):
            f = np.zeros((len(uu), 3))
            o = [k for k in range(3) if k != ax]
            f[:, ax], f[:, o[0]], f[:, o[1]] = sign, uu, vv
            faces.append(f)
    unit = np.concatenate(faces)
    for j in range(4):
        surf = c[j] + (unit * s[j]) @ R[j].T
        brute = np.linalg.norm(pts[:, None] - surf[None], axis=-1).min(1)
        spacing = s[j].max() / 60
        out = ~inside[:, j]
        assert np.all(exact[out, j] <= brute[out] + 1e-12)
        assert np.all(brute[out] - exact[out, j] <= spacing)
        assert np.all(exact[inside[:, j], j] == 0)
        np.testing.assert_allclose(-signed[inside[:, j], j], brute[inside[:, j]], atol=spacing)
    assert inside.any()


def test_yaw_box_from_points_recovers_rectangle(rng):
    yaw = 0.7
    box = Box3D.from_yaw([0.1, -0.05, 0.04], [0.12, 0.05, 0.08], yaw)
    local = rng.uniform(-0.5, 0.5, (2000, 3)) * box.size
    local[:8] = np.array(list(itertools.product([-0.5, 0.5], repeat=3))) * box.size
    pts = box.center + local @ box.R.T
    fit = yaw_box_from_points(pts, z_min=0.0)
    np.testing.assert_allclose(fit.size, box.size, atol=1e-9)
    np.testing.assert_allclose(fit.center, box.center, atol=1e-9)
    assert fit.yaw == pytest.approx(yaw, abs=1e-9)
    assert box_iou_3d(([fit.center], [fit.size], [fit.R]), ([box.center], [box.size], [box.R]))[0, 0] > 1 - 1e-9


def test_transforms():
    T = look_at_cam([0.5, 0.0, 0.5], [0, 0, 0])
    check_rigid(T)
    p = transform_points(invert_rigid(T), np.array([[0.0, 0.0, 0.0]]))
    assert p[0, 2] == pytest.approx(np.sqrt(0.5))               # target straight ahead on +z
    assert abs(p[0, 0]) < 1e-12 and abs(p[0, 1]) < 1e-12
    assert T[2, 1] < 0                                          # camera y (down) points down
    with pytest.raises(GeometryError, match="not a rigid"):
        check_rigid(np.diag([1.0, 2.0, 1.0, 1.0]), "table_from_cam")
    with pytest.raises(GeometryError, match="4x4"):
        check_rigid(np.eye(3), "table_from_cam")


def test_table_plane_ransac(rng):
    table_from_cam = look_at_cam([0.3, -0.4, 0.6], [0.02, 0.01, 0.0])
    xy = rng.uniform(-0.4, 0.4, (6000, 2))
    table = np.c_[xy, rng.normal(0, 0.001, 6000)]
    clutter = np.c_[rng.uniform(-0.1, 0.1, (1500, 2)), rng.uniform(0.01, 0.15, 1500)]
    pts_cam = transform_points(invert_rigid(table_from_cam), np.concatenate([table, clutter]))
    est = estimate_table_from_cam(pts_cam, rng)
    check_rigid(est)
    n_true = table_from_cam[2, :3]                              # table z in cam coordinates
    n_est = est[2, :3]
    assert np.degrees(np.arccos(np.clip(n_true @ n_est, -1, 1))) < 0.5
    z_in_est = transform_points(est, transform_points(invert_rigid(table_from_cam), table))[:, 2]
    assert np.abs(np.median(z_in_est)) < 1e-3                   # origin on the plane
    with pytest.raises(GeometryError, match="no table plane"):
        estimate_table_from_cam(rng.uniform(-1, 1, (3000, 3)) + [0, 0, 2], rng)


def test_boxes_overlap_agrees_with_exact_intersection(rng):
    from goalgrasp_data.geometry.box3d import boxes_overlap

    ca, sa, Ra = random_boxes(rng, 150)
    cb, sb, Rb = random_boxes(rng, 150)
    ov = np.diag(boxes_overlap((ca, sa, Ra), (cb, sb, Rb)))
    ref = np.array([reference_iou((ca[i], sa[i], Ra[i]), (cb[i], sb[i], Rb[i])) > 0 for i in range(150)])
    np.testing.assert_array_equal(ov, ref)
    assert ov.any() and not ov.all()


def test_iou_of_boxes_read_back_from_rounded_json():
    """Rotations rounded to 8 digits (as in JSON files) are orthonormal only to ~1e-9; equal and
    nearly equal boxes must still overlap (a too tight on-plane tolerance once gave IoU 0)."""
    from goalgrasp_data.geometry import box_iou_3d

    c = np.array([[0.11024852, 0.09404508, 0.04937908]])
    s = np.array([[0.09875816, 0.04275366, 0.09875816]])
    R = np.array([[[0.96581697, 0.25922497, 0.0], [-0.25922497, 0.96581697, 0.0], [0.0, 0.0, 1.0]]])
    assert abs(np.linalg.det(R[0]) - 1) > 1e-9                    # not exactly a rotation
    assert box_iou_3d((c, s, R), (c, s, R))[0, 0] == pytest.approx(1.0, abs=1e-6)
    assert box_iou_3d((c, s, R), (c + 1e-9, s, R))[0, 0] == pytest.approx(1.0, abs=1e-6)
    # shifted 1 mm along every table axis: the overlap of an axis-aligned box shifted by the
    # shift expressed in the box axes (yaw only, so z stays 1 mm)
    d = np.abs(R[0].T @ np.full(3, 1e-3))
    inter = np.prod(s[0] - d)
    assert box_iou_3d((c, s, R), (c + 1e-3, s, R))[0, 0] == pytest.approx(inter / (2 * np.prod(s[0]) - inter), rel=1e-6)
