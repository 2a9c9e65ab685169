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


# --- bars: thin objects lying on the table (pens, screws) -------------------------------------

#: points below this height (metres above the table) are the table's, not a bar's
BAR_MIN_Z_M = 0.003
#: the fewest bar points a fit needs
BAR_MIN_POINTS = 30
#: the band around the principal line that holds the bar's points: half-width in metres
BAR_BAND_M = 0.015
#: the band must hold this share of the points (else the points are not one bar)
BAR_MIN_SHARE = 0.6
#: a bar is at least this many times as long as it is wide
BAR_MIN_RATIO = 2.5
#: cells along the bar; at least ``BAR_MIN_FILL`` of them must hold a point (a line, not two blobs)
BAR_CELL_M = 0.005
BAR_MIN_FILL = 0.8
#: the width and the length are these percentiles of the band's points (depth noise at the edges)
BAR_WIDTH_PERCENTILES = (0.5, 99.5)
BAR_LENGTH_PERCENTILES = (0.5, 99.5)
#: the top is this height percentile: a pen's 99.5th reads 3 mm above its 10 mm (the lying
#: cylinder's fit then refuses the radius), a screw resting on its head and tip rises to it
BAR_TOP_PERCENTILE = 98.0
#: growing along the line with the scene's points: the line goes on while the next point is
#: nearer than this gap, within the bar's width plus ``BAR_GROW_ACROSS_M`` either side and no
#: higher than its top plus ``BAR_GROW_ABOVE_M``
BAR_GROW_GAP_M = 0.006
BAR_GROW_ACROSS_M = 0.003
BAR_GROW_ABOVE_M = 0.005


def _bar_frame(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The unit direction (2,) of the principal axis of the centred table-plane points ``q``
    (n, 2) and the unit normal across it."""
    ax = np.linalg.eigh(q.T @ q)[1][:, -1]
    return ax, np.array([-ax[1], ax[0]])


def _grow_end(t: np.ndarray, end: float, sign: float, limit: float) -> float:
    """How far a line's ``end`` (metres along it) moves in direction ``sign`` over the sorted
    positions ``t`` of the points beyond it: to the last point reached with no gap wider than
    ``BAR_GROW_GAP_M``, at most ``limit`` metres."""
    d = np.sort(sign * (t - end))
    d = d[(d > 0) & (d <= limit)]
    if len(d) == 0:
        return end
    gaps = np.diff(np.r_[0.0, d])
    stop = np.flatnonzero(gaps > BAR_GROW_GAP_M)
    reach = d[stop[0] - 1] if len(stop) and stop[0] > 0 else (0.0 if len(stop) else d[-1])
    return end + sign * reach


def fit_bar(box: Box3D, points_table: np.ndarray, scene_points: np.ndarray | None = None,
            max_length: float | None = None, max_width: float | None = None,
            min_fill: float = BAR_MIN_FILL) -> tuple[Box3D, dict]:
    """A thin object lying on the table (a pen, a screw) boxed along the line its points show.

    ``box`` and ``points_table`` (n, 3) in the table frame (z up, the table at z = 0), metres.
    The points above ``BAR_MIN_Z_M`` give the principal line in the table plane (twice: the second
    time from the band of ``BAR_BAND_M`` around the first line only); the band's percentiles give
    the length and the width, its ``BAR_TOP_PERCENTILE`` height percentile the top, the width is
    at least the top (a round bar lying on the table), and the box stands on the table.
    With ``scene_points`` (m, 3, table frame: every observed point above the table), each end then
    grows along the line over the scene's points within the bar's cross-section, gap by gap
    (``BAR_GROW_*``), up to ``max_length`` in all: a box the detector cut short of a pen reaches
    its tip. Refused (``box`` returned, ``info['fitted']`` False with a ``reason``): too few
    points, a band holding under ``BAR_MIN_SHARE`` of them, a bar wider than ``max_width`` or not
    ``BAR_MIN_RATIO`` times as long as wide, or a line with gaps (its 5 mm cells under ``min_fill``
    occupied; a caller that has checked the gaps are hidden space passes less). Vectorised over
    points; returns ``(box, info)`` with ``yaw_change_deg``, ``grown_m`` (length added by the
    scene's points)."""
    P = np.asarray(points_table, np.float64).reshape(-1, 3)
    P = P[P[:, 2] > BAR_MIN_Z_M]
    if len(P) < BAR_MIN_POINTS:
        return box, {"fitted": False, "reason": f"{len(P)} points above the table (< {BAR_MIN_POINTS})"}
    xy = P[:, :2]
    c0 = xy.mean(axis=0)
    ax, nrm = _bar_frame(xy - c0)
    for _ in range(2):                                 # the line again from its band alone
        band = np.abs((xy - c0) @ nrm) <= BAR_BAND_M
        if band.sum() < BAR_MIN_POINTS:
            break
        c0 = xy[band].mean(axis=0)
        ax, nrm = _bar_frame(xy[band] - c0)
    t, s = (xy - c0) @ ax, (xy - c0) @ nrm
    band = np.abs(s - np.median(s)) <= BAR_BAND_M
    if band.mean() < BAR_MIN_SHARE or band.sum() < BAR_MIN_POINTS:
        return box, {"fitted": False, "reason": f"{band.mean():.0%} of the points near one line (< {BAR_MIN_SHARE:.0%})"}
    t, s, z = t[band], s[band], P[band, 2]
    lo_t, hi_t = np.percentile(t, BAR_LENGTH_PERCENTILES)
    lo_s, hi_s = np.percentile(s, BAR_WIDTH_PERCENTILES)
    top = float(np.percentile(z, BAR_TOP_PERCENTILE))
    # a round bar lying on the table is as wide as it is high, and the camera sees only its near
    # side across: a screw's head 20 mm across reads 16 mm wide, never 20 mm high
    width = max(hi_s - lo_s, top)
    mid = 0.5 * (lo_s + hi_s)
    lo_s, hi_s = mid - 0.5 * width, mid + 0.5 * width
    yaw = float(np.arctan2(ax[1], ax[0]))
    info = {"yaw_change_deg": float(np.degrees((yaw - box.yaw + np.pi / 2) % np.pi - np.pi / 2)), "grown_m": 0.0}
    if max_width is not None and width > max_width:
        return box, {**info, "fitted": False, "reason": f"{width * 1e3:.1f} mm wide (> {max_width * 1e3:.1f})"}
    if hi_t - lo_t < BAR_MIN_RATIO * max(width, 1e-3):
        return box, {**info, "fitted": False,
                     "reason": f"{(hi_t - lo_t) * 1e3:.0f} mm long and {width * 1e3:.1f} mm wide (< {BAR_MIN_RATIO} x)"}
    n_cells = max(int(np.ceil((hi_t - lo_t) / BAR_CELL_M)), 1)
    cells = np.floor((t - lo_t) / (hi_t - lo_t) * n_cells).astype(int)
    fill = len(np.unique(cells[(cells >= 0) & (cells < n_cells)])) / n_cells
    info["fill"] = fill
    if fill < min_fill:
        return box, {**info, "fitted": False, "reason": f"points fill {fill:.0%} of the line (< {min_fill:.0%})"}
    if scene_points is not None and (max_length is None or hi_t - lo_t < max_length):
        S = np.asarray(scene_points, np.float64).reshape(-1, 3)
        ts, ss = (S[:, :2] - c0) @ ax, (S[:, :2] - c0) @ nrm
        near = ((ss >= lo_s - BAR_GROW_ACROSS_M) & (ss <= hi_s + BAR_GROW_ACROSS_M)
                & (S[:, 2] > BAR_MIN_Z_M) & (S[:, 2] <= top + BAR_GROW_ABOVE_M))
        room = np.inf if max_length is None else max_length - (hi_t - lo_t)
        new_hi = _grow_end(ts[near], hi_t, 1.0, room)
        new_lo = _grow_end(ts[near], lo_t, -1.0, room - (new_hi - hi_t))
        info["grown_m"] = float((new_hi - hi_t) + (lo_t - new_lo))
        lo_t, hi_t = new_lo, new_hi
    centre = c0 + ax * 0.5 * (lo_t + hi_t) + nrm * 0.5 * (lo_s + hi_s)
    out = canonical_yaw_box(np.r_[centre, 0.5 * top], np.array([hi_t - lo_t, width]), top, yaw)
    return out, {**info, "fitted": True}
