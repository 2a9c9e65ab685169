"""A detected box of a flat-faced object turned and cut to the rectangle its top points show
(pure array functions).

RCV's top-view detector gives a box's yaw well for a long footprint and badly for a nearly
square one: on seed 101's 40 scenes, 8 of 22 boxes lying flat were 10-39 degrees off, and the box
then grew across the corners (a small box 0.125 x 0.089 m read as 0.134 x 0.114 m), over a pen
beside it whose grasps all failed Eq. 5 against it. The camera sees a box's top face whole from
almost any pose above the table, and the top of a cuboid is its footprint: the smallest
rectangle around the points of its upper part fixes the yaw and the extents that were seen.

``fit_footprint`` does this for one box and keeps the box where the fit is not trusted (too few
points, points that do not fill the rectangle, a rectangle much larger or smaller than the box).
Frames: the box and the points in the table frame (z up, the table at z = 0), metres.
"""

from __future__ import annotations

import numpy as np

from goalgrasp_data.geometry.box3d import Box3D, canonical_yaw_box

#: the points above this share of the box's height (from its bottom) are its upper part: the top
#: face and the top of the side faces, above a lower neighbour (a pen beside a small box)
UPPER_SHARE = 0.6
#: the fewest upper points a fit needs
MIN_POINTS = 60
#: at most this many upper points are used (every k-th), and of them at most this many enter
#: the coarse and the fine yaw search (even subsamples): 3-5 ms per box on one core
MAX_POINTS = 4000
SEARCH_POINTS = (1000, 1500)
#: extents are these percentiles of the points along each axis (depth noise at the edges)
EDGE_PERCENTILES = (0.5, 99.5)
#: the coarse yaw search's step over the 90 degrees a rectangle repeats in, then a fine step
#: over one coarse step either side
COARSE_STEP_DEG = 3.0
FINE_STEP_DEG = 0.25
#: cells of this size on the fitted rectangle; the share of them holding a point must reach
#: ``MIN_FILL`` (two objects' points, or an L of a half-hidden face, do not fill a rectangle)
FILL_CELL_M = 0.01
MIN_FILL = 0.7
#: the fitted rectangle's area against the detected footprint's: outside this range the fit
#: stands for something else than the box (a neighbour's points, a sliver)
AREA_RANGE = (0.4, 1.2)


def _extents(uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The ``EDGE_PERCENTILES`` of ``uv`` (..., n) along its last axis (order statistics, no
    interpolation: one partition for both)."""
    n = uv.shape[-1]
    k = np.clip(np.round(np.asarray(EDGE_PERCENTILES) / 100.0 * (n - 1)).astype(int), 0, n - 1)
    part = np.partition(uv, k, axis=-1)
    return part[..., k[0]], part[..., k[1]]


def fit_footprint(box: Box3D, points_table: np.ndarray) -> tuple[Box3D, dict]:
    """The yaw box ``box`` (table frame, metres) turned to the smallest-area rectangle around the
    points ``points_table`` (n, 3, table frame) of its upper part (``UPPER_SHARE``), its centre
    and horizontal extents those of the rectangle; the height and vertical place stand. Returns
    ``(box, info)``: info ``fitted`` (bool), ``reason`` when not, ``yaw_change_deg``, ``fill``.
    A hidden side comes out short; ``rcv.detect`` grows it afterwards where the camera cannot see
    (``complete_hidden``). Vectorised over yaw candidates and points."""
    P = np.asarray(points_table, np.float64).reshape(-1, 3)
    bottom = box.center[2] - 0.5 * box.size[2]
    up = P[P[:, 2] >= bottom + UPPER_SHARE * box.size[2], :2]
    if len(up) < MIN_POINTS:
        return box, {"fitted": False, "reason": f"{len(up)} upper points (< {MIN_POINTS})"}
    up = up[::-(-len(up) // MAX_POINTS)]
    c0 = up.mean(axis=0)
    q = up - c0

    def project(qs, yaws):
        c, s = np.cos(yaws), np.sin(yaws)
        Q = np.ascontiguousarray(qs.T)
        return np.stack([c, s], 1) @ Q, np.stack([-s, c], 1) @ Q               # (k, n) each

    # coarse: robust extents (order statistics) of a subsample at every COARSE_STEP_DEG
    qs = q[np.linspace(0, len(q) - 1, min(len(q), SEARCH_POINTS[0])).astype(int)]
    coarse = box.yaw + np.radians(np.arange(-45.0, 45.0, COARSE_STEP_DEG))
    u, v = project(qs, coarse)
    (lo_u, hi_u), (lo_v, hi_v) = _extents(u), _extents(v)
    y0 = coarse[int(np.argmin((hi_u - lo_u) * (hi_v - lo_v)))]
    # fine: the same on a larger subsample at every FINE_STEP_DEG within a coarse step
    qf = q[np.linspace(0, len(q) - 1, min(len(q), SEARCH_POINTS[1])).astype(int)]
    fine = y0 + np.radians(np.arange(-COARSE_STEP_DEG, COARSE_STEP_DEG + 1e-9, FINE_STEP_DEG))
    u, v = project(qf, fine)
    (lo_u, hi_u), (lo_v, hi_v) = _extents(u), _extents(v)
    yaw = fine[int(np.argmin((hi_u - lo_u) * (hi_v - lo_v)))]
    c, s = np.cos(yaw), np.sin(yaw)
    uv = np.stack([q[:, 0] * c + q[:, 1] * s, -q[:, 0] * s + q[:, 1] * c])
    lo, hi = _extents(uv)
    size = hi - lo
    if np.any(size < FILL_CELL_M):                    # a line or a sliver of points: no rectangle
        return box, {"fitted": False, "reason": f"the upper points span {size.min() * 1e3:.1f} mm across"}
    area0 = float(box.size[0] * box.size[1])
    ratio = float(size[0] * size[1]) / area0
    # fill: the share of FILL_CELL_M cells over the rectangle that hold an upper point
    n_cells = np.maximum(np.ceil(size / FILL_CELL_M).astype(int), 1)
    ij = np.floor((uv.T - lo) / size * n_cells).astype(int)
    ok = np.all((ij >= 0) & (ij < n_cells), axis=1)
    fill = len(np.unique(ij[ok, 0] * n_cells[1] + ij[ok, 1])) / float(np.prod(n_cells))
    dyaw = float(np.degrees((yaw - box.yaw + np.pi / 4) % (np.pi / 2) - np.pi / 4))
    info = {"yaw_change_deg": dyaw, "fill": fill, "area_ratio": ratio}
    if fill < MIN_FILL:
        return box, {**info, "fitted": False, "reason": f"points fill {fill:.0%} of the rectangle (< {MIN_FILL:.0%})"}
    if not AREA_RANGE[0] <= ratio <= AREA_RANGE[1]:
        return box, {**info, "fitted": False, "reason": f"rectangle {ratio:.2f} x the box's footprint"}
    R2 = np.array([[c, -s], [s, c]])
    centre = np.r_[c0 + R2 @ (0.5 * (lo + hi)), box.center[2]]
    return canonical_yaw_box(centre, size, box.size[2], yaw), {**info, "fitted": True}
