"""How far to trust each box: the share of what the camera sees through the box that is the box's
own object (``support``), recorded on each detection beside its confidence and source.

Each pixel of the box's image (every ``STRIDE``-th row and column of the projected box) casts a
ray from the camera; its depth reading either lies inside the box and above the table (the box's
object: *support*), beyond the box's far side or on the table inside it (the camera saw through
the box: *empty*), or in front of the box (an occluder: not counted). ``support = support /
(support + empty)``. A box on its object scores near 1; a box on nothing (over the bare table, in
front of a wall) near 0; a box grown behind an occluder (amodal completion) keeps its score.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

#: the box's image is sampled on every STRIDE-th pixel
STRIDE = 2
#: a reading this near (metres along the ray) the box's near or far side still counts as inside
MARGIN_M = 0.01
#: a reading inside the box but this low (table frame z, metres) is the table seen through it
TABLE_M = 0.01
#: a box with less support than this is a box on nothing (``on_nothing``). On the 16 real
#: captures of tests/data/real with a plane, no box matching a hand-labelled object (2D IoU >= 0.5)
#: was under 0.15; the 11 boxes under it matched none (5 on poseannotator_mallet's carpet)
SUPPORT_MIN = 0.15


def support_fraction(box, scene, table_from_cam: np.ndarray) -> float | None:
    """``support`` (module docstring) of one box (``Box3D``, table frame, metres) in ``scene``
    (depth metres, K), ``table_from_cam`` (4, 4); None where no ray through the box has a depth
    reading that says either way (all occluded, or the box outside the image). Vectorised over
    the box's pixels."""
    import cv2

    from goalgrasp_data.geometry.transforms import invert_rigid

    T = np.asarray(table_from_cam, float)
    cam_from_table = invert_rigid(T)
    K = np.asarray(scene.camera.K, float)
    H, W = scene.depth.shape[:2]
    cor = box.corners() @ cam_from_table[:3, :3].T + cam_from_table[:3, 3]        # (8, 3) camera frame
    if np.any(cor[:, 2] <= 1e-3):
        return None
    uv = cor[:, :2] / cor[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    S = STRIDE
    mask = np.zeros(((H + S - 1) // S, (W + S - 1) // S), np.uint8)
    hull = cv2.convexHull(np.round(uv / S).astype(np.int32))
    cv2.fillConvexPoly(mask, hull, 1)
    v, u = np.nonzero(mask)
    u, v = u * S, v * S
    z = scene.depth[v, u].astype(np.float64)
    ok = np.isfinite(z) & (z > 0)
    u, v, z = u[ok], v[ok], z[ok]
    if not len(z):
        return None
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(len(u))], 1)   # t along d = depth z
    o = box.R.T @ (T[:3, 3] - box.center)                                     # camera centre, box frame
    db = d @ (box.R.T @ T[:3, :3]).T                                          # ray directions, box frame
    db = np.where(np.abs(db) < 1e-12, 1e-12, db)
    half = 0.5 * np.asarray(box.size, float)
    t1, t2 = (-half - o) / db, (half - o) / db
    near = np.minimum(t1, t2).max(axis=1)
    far = np.maximum(t1, t2).min(axis=1)
    hit = near < far
    z, d, near, far = z[hit], d[hit], near[hit], far[hit]
    if not len(z):
        return None
    height = (d * z[:, None]) @ T[2, :3] + T[2, 3]                            # table frame z of the reading
    within = (z >= near - MARGIN_M) & (z <= far + MARGIN_M)
    support = within & (height > TABLE_M)
    empty = (z > far + MARGIN_M) | (within & (height <= TABLE_M))
    n = int(support.sum() + empty.sum())
    return float(support.sum() / n) if n else None


def trust(dets: list, ctx) -> list:
    """Record on every boxed detection its ``support`` (``support_fraction``; None where nothing
    says). Changes no box; does nothing to detections without one."""
    out = []
    for d in dets:
        if d.box_table is not None:
            d = replace(d, support=support_fraction(d.box_table, ctx.scene, ctx.table_from_cam))
        out.append(d)
    return out


def on_nothing(dets: list, ctx) -> list:
    """Drop the boxes whose ``support`` (``trust``) is below ``SUPPORT_MIN``: the camera sees
    through them (a box on a carpet's texture, the bare table, a wall's print). The detection
    stays with its reason. Does nothing to a box whose support is None (nothing says)."""
    out = []
    for d in dets:
        if d.box_table is not None and d.support is not None and d.support < SUPPORT_MIN:
            d = replace(d, box_table=None, points_table=None,
                        stop=f"on nothing: the camera sees through its box ({d.support:.0%} of the readings through it "
                             f"are its object, under {SUPPORT_MIN:.0%})")
        out.append(d)
    return out
