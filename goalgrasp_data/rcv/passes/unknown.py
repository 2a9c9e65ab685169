"""Every blob of points standing on the table that no detection explains gets a box fitted to its
points and a shape class from its geometry, named ``unknown:<shape_class>``, so every object gets
grasps (through its shape class's heuristic, ``grasp.generators``) before the user has labelled
anything.
"""

from __future__ import annotations

import numpy as np

from goalgrasp_data.scene.model import ShapeClass

#: the category prefix of a box no class of the model explains (``synth.catalogue`` resolves
#: ``unknown:<shape_class>`` to a generic category of that shape class)
UNKNOWN_PREFIX = "unknown:"
#: the confidence of an unknown box: as a point proposal's (``rcv.detect.PROPOSAL_CONF``), below
#: every front detection; ``support`` (``rcv.passes.trust``) says how well its points fill it
UNKNOWN_CONF = 0.02
#: a blob needs this many points (every ``CLOUD_STRIDE``-th pixel; 4x as many pixels) ...
MIN_POINTS = 60
#: ... its lowest 3 % within this of the table (metres): it stands on it ...
STAND_M = 0.03
#: ... and a box of at least this and at most that side (metres): smaller is a fragment of depth
#: noise or of a boxed object, larger is furniture, a robot or a wall
MIN_SIDE_M = 0.02
MAX_SIDE_M = 0.45
#: the box takes its points' extent between these percentiles along each axis (flying pixels
#: at a real sensor's edges reach centimetres past an object)
TRIM_PCT = (1.0, 99.0)


def unknown_name(shape: str) -> str:
    return UNKNOWN_PREFIX + str(ShapeClass(shape))


def shape_of(name: str) -> ShapeClass | None:
    """The shape class of an ``unknown:<shape_class>`` name, or None for another name."""
    if not isinstance(name, str) or not name.startswith(UNKNOWN_PREFIX):
        return None
    try:
        return ShapeClass(name[len(UNKNOWN_PREFIX):])
    except ValueError:
        return None


def _corner_share(a: np.ndarray, b: np.ndarray) -> float:
    """The share of points whose coordinates (each scaled to [-1, 1] over the box) lie outside the
    ellipse inscribed in the box, grown by 15 %: about 0.6 of a rectangle's outline, near 0 of a
    circle's."""
    r = a * a + b * b
    return float(np.mean(r > 1.15)) if len(r) else 0.0


def shape_from_points(points_table: np.ndarray, box) -> ShapeClass:
    """The grasp stage's shape class of an object from its points (n, 3) and yaw box (table frame,
    metres), by geometry alone: ``tool`` for a thin bar lying on the table (3x longer than wide,
    at most 4 cm wide and 5 cm high); else ``sphere`` where both its footprint and its upright
    profile are round, ``cylinder`` where its footprint is round (upright) or its cross-section
    across the long axis is round (lying, 1.3x longer than tall); else ``box``. A round body's
    points lie inside the ellipse inscribed in its box (``_corner_share`` < 0.25), a box's
    outline reaches the corners."""
    L, W, Hh = (float(x) for x in box.size)
    if L >= 3.0 * W and W <= 0.04 and Hh <= 0.05:
        return ShapeClass.TOOL
    loc = (np.asarray(points_table, float) - box.center) @ box.R          # box frame
    u, v, w = (2.0 * loc[:, k] / max(float(box.size[k]), 1e-6) for k in range(3))
    top = _corner_share(u, v) < 0.25
    if top:
        side = _corner_share(u, w) < 0.25 and 0.7 <= Hh / max(L, 1e-6) <= 1.4
        return ShapeClass.SPHERE if side else ShapeClass.CYLINDER
    if L >= 1.3 * Hh and _corner_share(v, w) < 0.25 and 0.6 <= Hh / max(W, 1e-6) <= 1.6:
        return ShapeClass.CYLINDER
    return ShapeClass.BOX


def fit_blob_box(points_table: np.ndarray):
    """The yaw box (table frame, metres, down to the table) of a blob's points (n, 3): the yaw of
    the smallest footprint (``yaw_box_from_points``) of the points within ``TRIM_PCT``, the extent
    along its axes between those percentiles."""
    from goalgrasp_data.geometry.box3d import canonical_yaw_box, yaw_box_from_points

    P = np.asarray(points_table, float)
    lo, hi = np.percentile(P, TRIM_PCT, axis=0)
    core = P[np.all((P >= lo) & (P <= hi), axis=1)]
    yaw = yaw_box_from_points(core if len(core) >= 3 else P).yaw
    c, s = np.cos(yaw), np.sin(yaw)
    uw = P[:, :2] @ np.array([[c, -s], [s, c]])
    (u0, w0), (u1, w1) = np.percentile(uw, TRIM_PCT, axis=0)
    z1 = float(np.percentile(P[:, 2], TRIM_PCT[1]))
    cu, cw = 0.5 * (u0 + u1), 0.5 * (w0 + w1)
    center = np.array([cu * c - cw * s, cu * s + cw * c, 0.5 * z1])
    return canonical_yaw_box(center, [max(u1 - u0, 1e-3), max(w1 - w0, 1e-3)], max(z1, 1e-3), yaw)


def front_box_of(points_table: np.ndarray, scene, table_from_cam: np.ndarray) -> np.ndarray:
    """[u0, v0, u1, v1] pixels: the image extent of points (n, 3) (table frame, metres) between
    the ``TRIM_PCT`` percentiles, inside the image."""
    from goalgrasp_data.geometry.pointcloud import project_points
    from goalgrasp_data.geometry.transforms import invert_rigid, transform_points

    uv, _ = project_points(transform_points(invert_rigid(table_from_cam), points_table), scene.camera.K)
    uv = uv[np.isfinite(uv).all(1)]
    H, W = scene.depth.shape[:2]
    lo, hi = np.percentile(uv, TRIM_PCT, axis=0)
    return np.array([max(lo[0], 0.0), max(lo[1], 0.0), min(hi[0], W - 1.0), min(hi[1], H - 1.0)])


def unknown_blobs(dets: list, ctx) -> list:
    """Add one detection per blob of above-table points that no kept box holds (``rcv.detect._free_blobs``,
    the blobs the point proposals were lifted from, now without the boxes the network kept):
    a blob of at least ``MIN_POINTS`` points whose lowest 3 % lie within ``STAND_M`` of the table,
    with part of its footprint inside the table's extent (``rcv.passes.table``) where it is known
    and not a piece of wall (``on_a_wall``), gets the box of its points
    (``fit_blob_box``) when every side is between ``MIN_SIDE_M`` and ``MAX_SIDE_M``; its points are
    the full-resolution points inside that box and in no kept box, its class
    ``unknown:<shape_from_points>``, confidence ``UNKNOWN_CONF``, ``source`` "blob", ``stop``
    "fitted to its points", ``front_box`` the image extent of its points (``front_box_of``).
    Does nothing where every blob is explained. Table frame, metres."""
    from goalgrasp_data.geometry.box3d import points_in_boxes
    from goalgrasp_data.rcv.detect import Detection, _free_blobs
    from goalgrasp_data.rcv.labels import TABLE_CLEAR_M
    from goalgrasp_data.rcv.passes.table import EXTENT_MARGIN_M, _footprint, on_a_wall

    kept = [d.box_table for d in dets if d.box_table is not None]
    pts, lab, st, ids = _free_blobs(ctx.scene, kept, ctx.table_from_cam)
    if not len(ids):
        return list(dets)
    ext = ctx.table if ctx.extent else None
    full, _ = ctx.full_cloud
    full = full[full[:, 2] >= TABLE_CLEAR_M]
    if kept and len(full):
        C, S, R = (np.stack(x) for x in zip(*[(b.center, b.size, b.R) for b in kept], strict=True))
        full = full[~points_in_boxes(full, C, S, R, margin=0.005).any(axis=1)]
    new, skipped = [], 0
    for i in ids:
        P = pts[lab == i]
        if len(P) < MIN_POINTS or np.percentile(P[:, 2], 3) > STAND_M:
            skipped += 1
            continue
        box = fit_blob_box(P)
        if not (np.all(box.size[:2] >= MIN_SIDE_M) and np.all(box.size <= MAX_SIDE_M)):
            skipped += 1
            continue
        if ext is not None and float(ext.outside_m(_footprint(box)).min()) > EXTENT_MARGIN_M:
            skipped += 1
            continue
        inside = full[points_in_boxes(full, box.center[None], box.size[None], box.R[None], margin=0.005)[:, 0]]
        if len(inside) < MIN_POINTS or on_a_wall(inside, ctx.cloud[0]):
            skipped += 1
            continue
        shape = shape_from_points(inside, box)
        front = front_box_of(inside, ctx.scene, ctx.table_from_cam)
        new.append(Detection(unknown_name(shape), UNKNOWN_CONF, front, box, inside, levels=0,
                             stop="fitted to its points", source="blob"))
        full = full[~points_in_boxes(full, box.center[None], box.size[None], box.R[None], margin=0.005)[:, 0]]
    ctx.notes["unknown_blobs"] = {"boxed": len(new), "left": skipped}
    return list(dets) + new
