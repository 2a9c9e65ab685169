"""Boxes only from what stands on the table: the table's visible extent, and the pass that drops
the boxes beyond it.

The extent is what the camera sees of the support: the valid depth pixels within
``BAND_M`` of the plane (table frame, metres), their image regions of at least
``MIN_REGION_PIXELS`` (a 5 x 5 closing, 8-connected), and the convex hull of their points in the
table's xy plane. Objects standing on the table hide part of it but lie inside that hull; a
shelf, a robot, the room's floor or a second table beyond it lie outside.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

#: points this near the plane (table frame z, metres) are the table, or the feet of what stands on it
BAND_M = (-0.01, 0.012)
#: image regions of table pixels smaller than this (full-resolution pixels) are not the table
#: (a box's top at the table's height, a patch of floor seen through a gap)
MIN_REGION_PIXELS = 400
#: with fewer table points than this (at the cloud's stride) nothing is known of the extent
MIN_TABLE_POINTS = 150
#: a box whose centre lies this far (metres) outside the extent is beyond the table, unless its
#: points touch the table (their lowest 5 % within TOUCH_M of it) and a bottom corner lies within
#: the margin: an object at the back hides the table behind it
EXTENT_MARGIN_M = 0.03
TOUCH_M = 0.02
#: image regions of table pixels with less than this share of the largest region's are not the
#: table (a neighbouring tote's contents at the floor's height, a second table)
REGION_SHARE = 0.25
#: a box whose bottom is this high (metres) above the table over space the camera sees (the
#: share of samples of the gap hidden behind a nearer surface below ``detect.GROUND_HIDDEN_SHARE``),
#: with no other box under it, does not stand on the table (a box lifted off a bin's back wall,
#: a shelf's lip, a robot arm over the table)
FLOAT_M = 0.05


#: a box whose points lie within WALL_SLAB_M (95th percentile) of one plane within
#: WALL_TILT_DEG of vertical, at least WALL_MIN_M long, is a wall where that plane's points run on
#: past either end of the box (over WALL_RUN_M, at least WALL_RUN_SHARE of the density inside):
#: a tote's or a bin's wall, not a box's face (nothing in its plane beyond its edges)
WALL_SLAB_M = 0.012
WALL_TILT_DEG = 25.0
WALL_MIN_M = 0.10
WALL_RUN_M = 0.05
WALL_RUN_SHARE = 0.3


@dataclass(frozen=True)
class TableExtent:
    """``hull`` (k, 2): the convex hull of the table's visible points, table frame xy, metres,
    counter-clockwise; ``n_points`` the table points it holds (at the cloud's stride)."""

    hull: np.ndarray
    n_points: int

    def outside_m(self, xy: np.ndarray) -> np.ndarray:
        """(n,) how far (metres) each point (n, 2) table-frame xy lies outside the hull (0 inside).
        Vectorised over points and hull edges."""
        P = np.asarray(xy, float).reshape(-1, 2)
        A, B = self.hull, np.roll(self.hull, -1, axis=0)
        e = B - A                                             # (k, 2) edges, counter-clockwise
        L = np.linalg.norm(e, axis=1)
        nrm = np.stack([e[:, 1], -e[:, 0]], 1) / np.where(L > 0, L, 1.0)[:, None]   # outward normals
        signed = ((P[:, None, :] - A[None]) * nrm[None]).sum(-1)    # (n, k) > 0 outside edge j
        if not (signed > 0).any():
            return np.zeros(len(P))
        t = np.clip(((P[:, None, :] - A[None]) * e[None]).sum(-1) / np.where(L > 0, L * L, 1.0)[None], 0, 1)
        dist = np.linalg.norm(P[:, None, :] - (A[None] + t[..., None] * e[None]), axis=-1).min(axis=1)
        return np.where((signed > 1e-9).any(axis=1), dist, 0.0)


def table_extent(ctx) -> TableExtent | None:
    """The table's visible extent (module docstring) of ``ctx`` (``rcv.passes.Context``), or None
    where fewer than ``MIN_TABLE_POINTS`` table points are seen."""
    import cv2

    from goalgrasp_data.rcv.passes import CLOUD_STRIDE

    pts, px = ctx.cloud
    if not len(pts):
        return None
    S = CLOUD_STRIDE
    H, W = ctx.scene.depth.shape[:2]
    band = (pts[:, 2] > BAND_M[0]) & (pts[:, 2] < BAND_M[1])
    mask = np.zeros(((H + S - 1) // S, (W + S - 1) // S), np.uint8)
    q = px[band] // S
    mask[q[:, 1], q[:, 0]] = 1
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
    _, lab, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    area = stats[:, cv2.CC_STAT_AREA].astype(float)
    area[0] = 0.0
    big = np.flatnonzero((area * S * S >= MIN_REGION_PIXELS) & (area >= REGION_SHARE * area.max()))
    keep = band.copy()
    keep[band] = np.isin(lab[q[:, 1], q[:, 0]], big)
    if keep.sum() < MIN_TABLE_POINTS:
        return None
    hull = cv2.convexHull(pts[keep, :2].astype(np.float32)).reshape(-1, 2).astype(np.float64)
    if len(hull) >= 3:                                    # counter-clockwise (x right, y up)
        x, y = hull[:, 0], hull[:, 1]
        if np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) < 0:
            hull = hull[::-1]
    return TableExtent(hull, int(keep.sum())) if len(hull) >= 3 else None


def floating(boxes: list, scene, table_from_cam: np.ndarray) -> np.ndarray:
    """(n,) bool: which boxes (``Box3D``, table frame, metres) float: the bottom more than
    ``FLOAT_M`` above the table, the gap under it seen by the camera (``detect._hidden_share`` of
    its 3 x 3 x 3 samples below ``GROUND_HIDDEN_SHARE``) and no other of ``boxes`` under it (a
    support: a stacked object). The samples as ``detect.ground_hidden_bottoms`` takes them, which
    lowered every box whose gap is hidden before this runs. Vectorised over boxes."""
    from goalgrasp_data.geometry.box3d import points_in_boxes, stack_boxes
    from goalgrasp_data.rcv.detect import GROUND_HIDDEN_SHARE, _hidden_share

    out = np.zeros(len(boxes), bool)
    if not boxes:
        return out
    c, sz, R = stack_boxes(boxes)
    bottom = c[:, 2] - 0.5 * sz[:, 2]
    todo = np.flatnonzero(bottom > FLOAT_M)
    if not len(todo):
        return out
    g = np.linspace(0.15, 0.85, 3)
    u, v, t = (x.ravel() for x in np.meshgrid(g, g, g, indexing="ij"))
    loc = np.zeros((len(todo), u.size, 3))
    loc[:, :, 0] = (u - 0.5) * sz[todo, 0:1]
    loc[:, :, 1] = (v - 0.5) * sz[todo, 1:2]
    samples = c[todo, None, :] + np.einsum("kij,ksj->ksi", R[todo], loc)
    samples[:, :, 2] = t * bottom[todo, None]
    share = _hidden_share(samples, scene, table_from_cam)
    occupied = points_in_boxes(samples.reshape(-1, 3), c, sz, R).reshape(len(todo), u.size, len(boxes))
    occupied[np.arange(len(todo)), :, todo] = False
    out[todo] = (share < GROUND_HIDDEN_SHARE) & ~occupied.any(axis=(1, 2))
    return out


def on_a_wall(points_table: np.ndarray, cloud_table: np.ndarray) -> bool:
    """Whether a box's points (n, 3) are a piece of a wall (``WALL_*``): one near-vertical plane
    whose points in ``cloud_table`` (the scene's, table frame, metres) run on past the points'
    horizontal ends. Metres, table frame."""
    P = np.asarray(points_table, float)
    if len(P) < 30:
        return False
    m = P.mean(0)
    _, _, Vt = np.linalg.svd(P - m, full_matrices=False)
    n = Vt[2]
    if abs(n[2]) > np.sin(np.deg2rad(WALL_TILT_DEG)):
        return False
    if np.percentile(np.abs((P - m) @ n), 95) > WALL_SLAB_M:
        return False
    a = np.array([-n[1], n[0], 0.0])
    a /= max(np.linalg.norm(a), 1e-9)
    t = (P - m) @ a
    t0, t1 = np.percentile(t, [2, 98])
    if t1 - t0 < WALL_MIN_M:
        return False
    z0, z1 = np.percentile(P[:, 2], [2, 98])
    Q = cloud_table
    Q = Q[(np.abs((Q - m) @ n) < WALL_SLAB_M) & (Q[:, 2] >= z0) & (Q[:, 2] <= z1)]
    tq = (Q - m) @ a
    inside = np.count_nonzero((tq >= t0) & (tq <= t1)) / (t1 - t0)
    runs = [np.count_nonzero((tq > t1) & (tq <= t1 + WALL_RUN_M)), np.count_nonzero((tq < t0) & (tq >= t0 - WALL_RUN_M))]
    return bool(inside > 0 and max(runs) / WALL_RUN_M >= WALL_RUN_SHARE * inside)


def _footprint(b) -> np.ndarray:
    """(5, 2) the centre and the 4 bottom corners of a box, table frame xy."""
    return np.vstack([b.center[None, :2], b.corners()[:4, :2]])


def on_the_table(dets: list, ctx) -> list:
    """Drop the boxes of what does not stand on the table: a box whose centre lies more than
    ``EXTENT_MARGIN_M`` outside the table's visible extent (``table_extent``: the background, a
    shelf or floor beyond the table; for a box whose points touch the table, ``TOUCH_M``, its
    nearest bottom corner: an object at the back hides the table behind it; not where the extent is unknown,
    ``ctx.table`` None, or switched off, ``ctx.extent`` False: a workspace restricts the points
    instead), a box on a piece of wall (``on_a_wall``), and a box that floats over space the
    camera sees with nothing under it (``floating``). The detection stays
    in the list with its reason. Boxes in the table frame."""
    ext = ctx.table if ctx.extent else None
    live = [i for i, d in enumerate(dets) if d.box_table is not None]
    off = np.zeros(len(live))
    if ext is not None and live:
        fp = ext.outside_m(np.concatenate([_footprint(dets[i].box_table) for i in live])).reshape(-1, 5)
        touch = np.array([np.percentile(dets[i].points_table[:, 2], 5) <= TOUCH_M for i in live])
        off = np.where(touch, fp.min(axis=1), fp[:, 0])     # the centre, or any corner of what touches it
    out = list(dets)
    beyond = set()
    for i, o in zip(live, off, strict=True):
        if o > EXTENT_MARGIN_M:
            c = ", ".join(f"{x:.3f}" for x in dets[i].box_table.center[:2])
            out[i] = replace(dets[i], box_table=None, points_table=None,
                             stop=f"beyond the table: its box (centre {c} m, table frame) lies {o:.2f} m outside "
                                  "the table's visible extent")
            beyond.add(i)
        elif on_a_wall(dets[i].points_table, ctx.cloud[0]):
            out[i] = replace(dets[i], box_table=None, points_table=None,
                             stop="on a wall: its points are one vertical plane that runs on past the box")
            beyond.add(i)
    rest = [i for i in live if i not in beyond]
    fl = floating([dets[i].box_table for i in rest], ctx.scene, ctx.table_from_cam)
    for i in np.asarray(rest)[fl] if rest else []:
        b = dets[i].box_table
        out[i] = replace(dets[i], box_table=None, points_table=None,
                         stop=f"not standing on the table: its bottom is {b.center[2] - 0.5 * b.size[2]:.2f} m above "
                              "it over space the camera sees, with no box under it")
    return out
