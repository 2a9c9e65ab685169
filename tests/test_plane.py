"""The table plane for any camera pose above the table: oriented by the side the camera is on
(never by the image's up), the supporting plane among the large ones, a workspace crop, and a
clear error (saying how to give the plane) where no supporting plane is found."""

from __future__ import annotations

import numpy as np
import pytest

from goalgrasp_data.errors import GeometryError
from goalgrasp_data.geometry.plane import PlaneRefused, estimate_table_from_cam, estimate_table_plane
from goalgrasp_data.geometry.transforms import invert_rigid, look_at_cam, rot_z, transform_points


def _pose(el_deg: float, az_deg: float = 30.0, roll_deg: float = 0.0, r: float = 0.7) -> np.ndarray:
    """``table_from_cam`` (4, 4) of a camera ``r`` m from the table origin, ``el_deg`` above the
    horizon, rolled ``roll_deg`` about its optical axis."""
    el, az = np.deg2rad(el_deg), np.deg2rad(az_deg)
    horiz = np.array([np.cos(az), np.sin(az), 0.0])
    eye = r * np.array([np.cos(el) * horiz[0], np.cos(el) * horiz[1], np.sin(el)])
    T = look_at_cam(eye, np.zeros(3), up=(0, 0, 1) if el_deg < 89.5 else -horiz)
    R = np.eye(4)
    R[:3, :3] = rot_z(np.deg2rad(roll_deg))
    return T @ R


def _table_scene(rng, n_table=6000, n_objects=2500, half=0.5, floor=None, clutter_below=0):
    """Table-frame points (n, 3) metres: a table square of side ``2 half`` at z = 0, noisy by
    1.5 mm, boxes of points standing on it, an optional floor ``floor`` m below (n_floor points
    on a larger square) and random clutter under the table."""
    xy = rng.uniform(-half, half, (n_table, 2))
    parts = [np.c_[xy, rng.normal(0, 0.0015, n_table)]]
    for _ in range(5):                                   # five boxes of 4-12 cm on the table
        c = rng.uniform(-0.2, 0.2, 2)
        s = rng.uniform(0.04, 0.12, 3)
        p = rng.uniform(-0.5, 0.5, (n_objects // 5, 3)) * s
        p[:, :2] += c
        p[:, 2] += s[2] / 2
        parts.append(p)
    if floor is not None:
        depth, n_floor = floor
        fxy = rng.uniform(-1.5, 1.5, (n_floor, 2))
        fxy = fxy[np.abs(fxy).max(1) > half]
        parts.append(np.c_[fxy, np.full(len(fxy), -depth)])
    if clutter_below:                                    # under and beside the table (+x)
        parts.append(np.c_[rng.uniform(half + 0.1, half + 0.5, clutter_below), rng.uniform(-half, half, clutter_below),
                           rng.uniform(-0.4, -0.05, clutter_below)])
    return np.concatenate(parts)


def _angle(T, T_true) -> float:
    return float(np.rad2deg(np.arccos(np.clip(T[2, :3] @ T_true[2, :3], -1, 1))))


def _seen_from(T_true, pts_table):
    """Camera-frame points of ``pts_table`` in front of the camera."""
    p = transform_points(invert_rigid(T_true), pts_table)
    return p[p[:, 2] > 0.05]


@pytest.mark.parametrize("name, el, roll", [
    ("stand", 55.0, 3.0), ("low", 35.0, -4.0), ("steep", 85.0, 0.0), ("straight down", 90.0, 0.0),
    ("rolled 180", 60.0, 180.0), ("rolled 90", 70.0, 90.0), ("down rolled", 90.0, 137.0)])
def test_plane_is_right_for_every_camera_pose_above(name, el, roll):
    # the image's up means nothing: the normal is oriented by the camera's side, and the camera
    # centre is above its table (the old code refused straight down and flipped a rolled table)
    rng = np.random.default_rng(1)
    T_true = _pose(el, roll_deg=roll)
    pts = _seen_from(T_true, _table_scene(rng))
    T = estimate_table_from_cam(pts, np.random.default_rng(0))
    assert _angle(T, T_true) < 2.0, name
    assert T[2, 3] == pytest.approx(T_true[2, 3], abs=0.01)        # camera height above the table
    assert np.median(transform_points(T, pts)[:, 2]) > -0.005        # what it sees is on or above it


def test_the_table_wins_over_a_larger_floor_under_it():
    rng = np.random.default_rng(2)
    T_true = _pose(50.0)
    pts = _seen_from(T_true, _table_scene(rng, n_table=3000, floor=(0.75, 30000)))
    T, best, cands = estimate_table_plane(pts, np.random.default_rng(0))
    assert len(cands) >= 2 and max(int(c.inliers.sum()) for c in cands) > best.inliers.sum()   # the floor is larger
    assert _angle(T, T_true) < 2.0 and T[2, 3] == pytest.approx(T_true[2, 3], abs=0.01)


def test_a_box_top_on_the_table_is_not_the_table():
    # one large box: its top is a large plane with nothing below but its own sides and the table;
    # the table is the one under the objects
    rng = np.random.default_rng(7)
    T_true = _pose(65.0, r=0.55)
    xy = rng.uniform(-0.5, 0.5, (8000, 2))
    top = np.c_[rng.uniform(-0.15, 0.15, (4000, 2)), np.full(4000, 0.2)]
    side = np.c_[rng.uniform(-0.15, 0.15, 1500), np.full(1500, 0.15), rng.uniform(0, 0.2, 1500)]
    side2 = np.c_[np.full(1500, 0.15), rng.uniform(-0.15, 0.15, 1500), rng.uniform(0, 0.2, 1500)]
    table = np.c_[xy, np.zeros(8000)]
    table = table[np.abs(table[:, :2]).max(1) > 0.16]
    pts = _seen_from(T_true, np.concatenate([table, top, side, side2]))
    T = estimate_table_from_cam(pts, np.random.default_rng(0))
    assert _angle(T, T_true) < 2.0 and T[2, 3] == pytest.approx(T_true[2, 3], abs=0.01)


def test_a_plane_with_much_under_it_is_refused_with_how_to_give_one():
    # a shelf top seen from above with clutter under it: no supporting plane, and no silent guess
    rng = np.random.default_rng(3)
    T_true = _pose(55.0)
    pts = _seen_from(T_true, _table_scene(rng, n_objects=500, clutter_below=3000))
    with pytest.raises(GeometryError) as e:
        estimate_table_from_cam(pts, np.random.default_rng(0))
    msg = str(e.value)
    assert "no supporting table plane" in msg and "below it" in msg
    assert "table_from_cam" in msg and "camera.json" in msg and "--table-from-cam" in msg and "gg-data plane" in msg


def test_no_plane_at_all_says_how_to_give_one():
    pts = np.random.default_rng(4).uniform(-0.5, 0.5, (4000, 3)) + [0, 0, 1.0]
    with pytest.raises(GeometryError, match="--table-from-cam"):
        estimate_table_from_cam(pts, np.random.default_rng(0))


def test_a_wall_seen_edge_on_is_not_a_table():
    # points only on a plane that the optical axis runs along (a bin wall under a camera
    # looking straight down): refused, not taken for the table
    rng = np.random.default_rng(5)
    u = rng.uniform(-0.3, 0.3, (5000, 2))
    pts = np.c_[u[:, 0], np.full(5000, 0.2), 0.8 + u[:, 1]]      # the plane y = 0.2, along z
    with pytest.raises(GeometryError, match="optical axis"):
        estimate_table_from_cam(pts, np.random.default_rng(0))


def test_workspace_crop_keeps_the_table_of_the_workspace():
    # a table beside clutter further down: refused as a whole, found within a crop around the table
    rng = np.random.default_rng(6)
    T_true = _pose(60.0, az_deg=100.0)
    pts = _seen_from(T_true, _table_scene(rng, n_objects=500, clutter_below=3000))
    with pytest.raises(GeometryError):
        estimate_table_from_cam(pts, np.random.default_rng(0))
    on = transform_points(T_true, pts)[:, 2] > -0.01
    lo, hi = pts.min(0) - 0.01, pts.max(0) + 0.01
    lo[0] = pts[~on][:, 0].max() + 0.01                  # the clutter is on the image's left: cut it off
    crop = (lo, hi)
    assert not np.all((pts[~on] >= crop[0]) & (pts[~on] <= crop[1]), axis=1).any()   # the clutter is out
    T = estimate_table_from_cam(pts, np.random.default_rng(0), crop=crop)
    assert _angle(T, T_true) < 2.0 and T[2, 3] == pytest.approx(T_true[2, 3], abs=0.01)
    with pytest.raises(GeometryError, match="crop"):
        estimate_table_from_cam(pts, np.random.default_rng(0), crop=(crop[1], crop[0]))


def _boxes_on(rng, z0: float, n: int, centre=(0.0, 0.0), spread=0.2, count=4, size=(0.04, 0.12)):
    """Points (n, 3) table frame, metres: the surfaces (top and sides) of ``count`` boxes of
    ``size`` (4-12 cm) standing at height ``z0``."""
    parts = []
    for _ in range(count):
        c = np.asarray(centre) + rng.uniform(-spread, spread, 2)
        s = rng.uniform(*size, 3)
        p = rng.uniform(-0.5, 0.5, (n // count, 3))
        face = rng.integers(0, 5, len(p))                # 0-3 the sides, 4 the top
        ax = np.where(face < 4, face % 2, 2)
        p[np.arange(len(p)), ax] = np.where(face < 4, np.where(face < 2, -0.5, 0.5), 0.5)
        p = p * s
        p[:, :2] += c
        p[:, 2] += z0 + s[2] / 2
        parts.append(p)
    return np.concatenate(parts)


def test_a_desk_against_a_wall_with_a_chair_under_it_is_the_table():
    # the old choice took the wall: the desk had its front panel, a chair and the floor below it
    rng = np.random.default_rng(11)
    T_true = _pose(45.0, az_deg=-90.0, r=0.9)            # the camera at -y, looking at the wall at +y
    desk = np.c_[rng.uniform(-0.6, 0.6, 5000), rng.uniform(-0.4, 0.4, 5000), rng.normal(0, 0.0015, 5000)]
    wall = np.c_[rng.uniform(-1.0, 1.0, 9000), np.full(9000, 0.42), rng.uniform(-0.75, 0.6, 9000)]
    floor = np.c_[rng.uniform(-1.0, 1.0, 6000), rng.uniform(-1.2, 0.42, 6000), np.full(6000, -0.75)]
    floor = floor[~((np.abs(floor[:, 0]) < 0.6) & (np.abs(floor[:, 1]) < 0.4))]
    panel = np.c_[rng.uniform(-0.6, 0.6, 800), np.full(800, -0.4), rng.uniform(-0.2, 0.0, 800)]
    chair = np.c_[rng.uniform(-0.2, 0.2, 900), rng.uniform(-0.7, -0.45, 900), rng.uniform(-0.75, -0.3, 900)]
    pts = _seen_from(T_true, np.concatenate([desk, wall, floor, panel, chair, _boxes_on(rng, 0.0, 2000)]))
    T, best, cands = estimate_table_plane(pts, np.random.default_rng(0))
    assert _angle(T, T_true) < 2.0 and T[2, 3] == pytest.approx(T_true[2, 3], abs=0.01)
    assert len(cands) >= 3                               # the wall and the floor were candidates


def test_two_tables_holding_objects_are_refused_with_the_candidates():
    # a step: two parallel tops 25 cm apart, objects on both; the depth alone does not say which
    rng = np.random.default_rng(12)
    T_true = _pose(60.0)
    low = np.c_[rng.uniform(-0.5, 0.0, (5000, 2)) + [0, 0.25], rng.normal(0, 0.0015, 5000)]
    high = np.c_[rng.uniform(0.0, 0.5, (5000, 2)) - [0, 0.25], 0.25 + rng.normal(0, 0.0015, 5000)]
    objs = np.concatenate([_boxes_on(rng, 0.0, 1500, (-0.25, 0.0), 0.1, 3), _boxes_on(rng, 0.25, 1500, (0.25, 0.0), 0.1, 3)])
    pts = _seen_from(T_true, np.concatenate([low, high, objs]))
    with pytest.raises(PlaneRefused) as e:
        estimate_table_plane(pts, np.random.default_rng(0))
    msg = str(e.value)
    assert "not clear" in msg and "--pick" in msg and "--up" in msg and "--crop" in msg and "--workspace" in msg
    assert len(e.value.candidates) >= 2 and e.value.points.shape == pts.shape
    # a pick settles it: candidate N as numbered in the message
    for k, c in enumerate(e.value.candidates):
        T, best, _ = estimate_table_plane(pts, np.random.default_rng(0), pick=k + 1)
        assert best.offset == pytest.approx(c.offset)


def _shelf(rng):
    """A camera looking horizontally into a shelf bin (table frame, metres): the bin floor at
    z = 0 seen at a grazing angle, mostly under the items, a back wall 0.55 m ahead, a ceiling,
    and boxes of 8-25 cm (books, tissue boxes) standing on the floor; ``table_from_cam`` of the
    camera 0.12 m above the floor."""
    T_true = look_at_cam(np.array([0.0, -0.5, 0.12]), np.array([0.0, 0.5, 0.12]))
    floor = np.c_[rng.uniform(-0.25, 0.25, 1500), rng.uniform(-0.2, 0.05, 1500), rng.normal(0, 0.0015, 1500)]
    back = np.c_[rng.uniform(-0.3, 0.3, 8000), np.full(8000, 0.05), rng.uniform(0.0, 0.35, 8000)]
    ceil = np.c_[rng.uniform(-0.3, 0.3, 3000), rng.uniform(-0.2, 0.05, 3000), np.full(3000, 0.36)]
    pts = np.concatenate([floor, back, ceil, _boxes_on(rng, 0.0, 6000, (0.0, -0.1), 0.12, 4, (0.08, 0.25))])
    return T_true, _seen_from(T_true, pts)


def test_a_horizontal_view_into_a_shelf_is_right_with_up():
    rng = np.random.default_rng(13)
    T_true, pts = _shelf(rng)
    up = T_true[2, :3]                                   # the table's +z in the camera frame (an IMU, a pose)
    T, best, _ = estimate_table_plane(pts, np.random.default_rng(0), up=up)
    assert _angle(T, T_true) < 2.0 and T[2, 3] == pytest.approx(T_true[2, 3], abs=0.01)
    # without up, a back wall with items in front of it looks like a table under a camera looking
    # straight down (docs/your_own_objects.md says to give --up or base_from_cam there)
    # an up direction nothing is level with: refused, naming it
    with pytest.raises(PlaneRefused, match="up direction"):
        estimate_table_plane(pts[np.abs(pts @ up + T_true[2, 3]) > 0.05], np.random.default_rng(0),
                             up=np.cross(up, [1.0, 0.0, 0.0]))


def test_a_level_view_puts_the_table_origin_among_the_planes_points():
    """A camera looking level into a shelf bin meets the bin's floor far beyond what it sees (an
    axis 0.05 deg below level met it 1.6 km away and every label view was refused as 'more than
    100 m from the table origin'): the origin is then the inliers' centroid on the plane."""
    from goalgrasp_data.geometry.plane import table_from_cam_of_plane

    tilt = np.deg2rad(0.05)                                  # the optical axis 0.05 deg below level
    normal = np.array([0.0, -np.cos(tilt), -np.sin(tilt)])   # up, facing the camera (y_cam down)
    offset = 0.15                                            # floor 15 cm below the camera
    xs, zs = np.meshgrid(np.linspace(-0.2, 0.2, 21), np.linspace(0.3, 0.7, 21))
    y = (-offset - normal[0] * xs - normal[2] * zs) / normal[1]
    pts = np.stack([xs, y, zs], -1).reshape(-1, 3)
    T = table_from_cam_of_plane(normal, offset, pts, np.arange(len(pts)))
    origin_cam = np.linalg.inv(T)[:3, 3]
    assert abs(normal @ origin_cam + offset) < 1e-9                      # on the plane
    assert np.linalg.norm(origin_cam - pts.mean(0)) < 0.01                # among its points
    # a camera looking down meets the plane within its points: the origin is still the axis hit
    normal2 = np.array([0.0, -np.cos(0.8), np.sin(0.8)])
    hit = np.array([0.0, 0.0, 0.6])
    off2 = -normal2 @ hit
    pts2 = hit + np.random.default_rng(0).normal(size=(200, 3)) * 0.1
    pts2 -= (pts2 @ normal2 + off2)[:, None] * normal2
    T2 = table_from_cam_of_plane(normal2, off2, pts2, np.arange(200))
    assert np.allclose(np.linalg.inv(T2)[:3, 3], hit, atol=1e-9)
