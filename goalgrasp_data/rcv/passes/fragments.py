"""Boxes lifted from points alone (a point proposal, ``source`` "points", or an ``unknown:`` box,
``source`` "blob") only where those points are an object standing on the table: not a piece of
a wall or a rim (a tote's, a shelf bin's), which the network never called an object.

A box of the network (``source`` "front") keeps its box unless the surface its points lie on
(``unknown.standing_segments``: the points above the table cut at depth jumps) is larger than
any object (a wall, a tote's side), floats over space the camera sees or lies beyond the table's
extent: its image evidence is its own, but those surfaces are no object on the table.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

# the rule for boxes lifted from points lives in rcv.passes.lifted (rcv.passes.unknown reads it too)
from goalgrasp_data.rcv.passes.lifted import PLANE_SPREAD, STAND_M, THIN_M, TILT_DEG, fragment_reason  # noqa: F401

#: a blob whose points' median height is at most NOISE_K times the table's own depth noise near
#: it (1.4826 x the median absolute deviation of the heights of the table points, within
#: ``table.BAND_M`` of the plane, within NOISE_NEAR_M of the box's centre in xy) is a ripple of
#: that noise, not an object; a render without noise has none, so nothing is dropped there
NOISE_K = 2.5
NOISE_NEAR_M = 0.15
#: with fewer table points than this near a box, its noise is not known (nothing is dropped)
NOISE_MIN_POINTS = 100


def table_noise_m(cloud_table: np.ndarray, centers_xy: np.ndarray) -> np.ndarray:
    """(k,) the table's depth noise (metres; 1.4826 x MAD of the heights of the points of
    ``cloud_table`` (n, 3, table frame) within ``table.BAND_M`` of the plane) within
    ``NOISE_NEAR_M`` (xy) of each of ``centers_xy`` (k, 2); NaN where fewer than
    ``NOISE_MIN_POINTS`` are there. Vectorised over points."""
    from goalgrasp_data.rcv.passes.table import BAND_M

    Q = np.asarray(cloud_table, float).reshape(-1, 3)
    Q = Q[(Q[:, 2] > BAND_M[0]) & (Q[:, 2] < BAND_M[1])]
    out = np.full(len(centers_xy), np.nan)
    for k, c in enumerate(np.asarray(centers_xy, float).reshape(-1, 2)):
        z = Q[np.einsum("ij,ij->i", Q[:, :2] - c, Q[:, :2] - c) < NOISE_NEAR_M ** 2, 2]
        if len(z) >= NOISE_MIN_POINTS:
            out[k] = 1.4826 * float(np.median(np.abs(z - np.median(z))))
    return out


#: a box whose points lie at least this share on one surface (``unknown.standing_segments``) is
#: on that surface
ON_SURFACE_SHARE = 0.5
#: ... and on a surface larger than any object with this share
ON_WALL_SHARE = 0.4
#: which surfaces no box is on, whatever its source: one larger than any object (a wall, a tote's
#: side), one that floats, one beyond the table's extent (on the real captures: stray 8/32 -> 7/31,
#: found 18 of 45 unchanged); and which no box lifted from points alone is on
NO_BOX_ON = ("large", "not standing", "beyond")
NO_POINT_BOX_ON = ("large", "thin", "small", "not standing", "beyond", "wall")
WHY_TEXT = {"large": "a surface larger than any object (a wall, a tote's or a bin's side, furniture)",
            "thin": "a surface thinner than any object (a rim, a wall's edge)",
            "small": "a surface too small to be an object",
            "not standing": "a surface that does not reach down to the table (the camera sees the space under it)",
            "beyond": "a surface beyond the table's extent",
            "wall": "a piece of a wall",
            None: "no surface standing on the table"}


def surface_reason(d, ctx) -> str | None:
    """Why a boxed detection ``d`` is on no object by the surface its points lie on
    (``unknown.standing_segments``), or None: any box on a surface of ``NO_BOX_ON``; a box
    lifted from points alone (``source`` "points" or "blob") on one of ``NO_POINT_BOX_ON`` or
    with less than ``ON_SURFACE_SHARE`` of its points on any one surface standing on the table.
    A box at least ``ON_WALL_SHARE`` on a surface larger than any object is on it. A network box
    on a surface that floats keeps its box where its own points reach within ``STAND_M`` of the
    table or the space under them is hidden (``unknown._hidden_below``): a box's top face seen at
    a grazing angle is cut from its sides by the depth jump, and a round body's lowest points
    curve away from the camera. Nothing is said without a depth image."""
    from goalgrasp_data.rcv.passes.unknown import standing_segments

    if getattr(ctx.scene, "depth", None) is None:
        return None                                   # no depth image: no surfaces to say by
    seg = standing_segments(ctx)
    k, share = seg.share_of(d.points_table, ctx.scene, ctx.table_from_cam)
    why = seg.why[k] if k >= 0 and share >= ON_SURFACE_SHARE else "none"
    if k >= 0 and seg.why[k] == "large" and share >= ON_WALL_SHARE:
        why = "large"
    if why == "not standing" and d.source == "front":
        from goalgrasp_data.rcv.passes.unknown import _hidden_below

        P = np.asarray(d.points_table, float)     # its own points may reach the table past the surface
        if float(P[:, 2].min()) <= STAND_M or _hidden_below(P, ctx):
            return None
    if why in NO_BOX_ON or (d.source in ("points", "blob") and (why in NO_POINT_BOX_ON or why == "none")):
        what = WHY_TEXT.get(why if why != "none" else None)
        return f"on {what}: {share:.0%} of its points lie on it"
    return None


def no_fragments(dets: list, ctx) -> list:
    """Drop the box of each detection on a surface that is no object (``surface_reason``), and of
    each detection lifted from points alone (``source`` "points" or "blob")
    whose points are no object on the table (``fragment_reason``), or a ripple of the table's
    own depth noise (their median height at most ``NOISE_K`` x ``table_noise_m`` near the box);
    it stays in the list with the reason as its ``stop``. Table frame, metres."""
    live = [i for i, d in enumerate(dets)
            if d.box_table is not None and d.source in ("points", "blob") and d.points_table is not None
            and len(d.points_table)]
    noise = table_noise_m(ctx.cloud[0], np.array([dets[i].box_table.center[:2] for i in live]).reshape(-1, 2)) \
        if live else np.zeros(0)
    sigma = dict(zip(live, noise, strict=True))
    out, dropped = [], 0
    for i, d in enumerate(dets):
        if d.box_table is not None and d.points_table is not None and len(d.points_table):
            why = surface_reason(d, ctx)
            if why:
                out.append(replace(d, box_table=None, points_table=None, stop=why))
                dropped += 1
                continue
        if i in sigma:
            why = fragment_reason(d.points_table)
            med = float(np.median(d.points_table[:, 2]))
            if why is None and np.isfinite(sigma[i]) and med <= NOISE_K * sigma[i]:
                why = (f"a ripple of the table's depth noise: its points' median height {med * 1000:.0f} mm is within "
                       f"{NOISE_K:g} x the table's noise there ({sigma[i] * 1000:.1f} mm)")
            if why:
                d = replace(d, box_table=None, points_table=None, stop=why)
                dropped += 1
        out.append(d)
    ctx.notes["no_fragments"] = {"dropped": dropped}
    return out
