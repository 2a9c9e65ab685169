"""The table plane for any camera pose above the table: oriented by the side the camera is on
(never by the image's up), the supporting plane among the large ones, a workspace crop, and a
clear error (saying how to give the plane) where no supporting plane is found."""

from __future__ import annotations

import numpy as np
import pytest

from goalgrasp_data.errors import GeometryError
from goalgrasp_data.geometry.plane import estimate_table_from_cam, estimate_table_plane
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
