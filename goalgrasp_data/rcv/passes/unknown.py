"""Every blob of points standing on the table that no detection explains gets a box fitted to its
points and a shape class from its geometry, named ``unknown:<shape_class>``, so every object gets
grasps (through its shape class's heuristic, ``grasp.generators``) before the user has labelled
anything.
"""

from __future__ import annotations

from dataclasses import dataclass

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


#: segmentation of the points standing on the table (``segment_standing``): depth readings are
#: filled into holes up to FILL_PX pixels from a reading (the nearest surface: a sparse sensor's
#: grid of readings, a shelf camera's, becomes one surface) ...
FILL_PX = 2
#: ... pixels whose point is higher than SEG_MIN_Z_M above the table are an object's ...
SEG_MIN_Z_M = 0.01
#: ... and two neighbouring pixels belong to different surfaces where their depths differ by more
#: than JUMP_M + JUMP_K x depth^2 (metres; a structured-light or stereo sensor's error grows with
#: the square of the distance)
JUMP_M = 0.012
JUMP_K = 0.02
#: a segment needs this many pixels (full resolution) to be looked at
SEG_MIN_PIXELS = 300
#: a segment whose points are at least this share inside the boxes kept so far is explained
HELD_SHARE = 0.5


def _point_map(scene, table_from_cam: np.ndarray):
    """The filled depth image of ``scene`` (``FILL_PX``: each hole takes the nearest surface in a
    (2 FILL_PX + 1)^2 window) as points in the table frame: ``(P (H, W, 3) metres, depth (H, W)
    metres, valid (H, W) bool after filling, measured (H, W) bool before)``."""
    import cv2

    D = np.asarray(scene.depth, np.float64)
    meas = np.isfinite(D) & (D > 0)
    H, W = D.shape
    k = 2 * FILL_PX + 1
    near = cv2.erode(np.where(meas, D, np.inf).astype(np.float32), np.ones((k, k), np.uint8))
    Df = np.where(meas, D, near.astype(np.float64))
    ok = np.isfinite(Df) & (Df > 0)
    Df = np.where(ok, Df, 0.0)
    K = np.asarray(scene.camera.K, float)
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    cam = np.stack([(u - K[0, 2]) * Df / K[0, 0], (v - K[1, 2]) * Df / K[1, 1], Df], -1)
    T = np.asarray(table_from_cam, float)
    return cam @ T[:3, :3].T + T[:3, 3], Df, ok, meas


def _surface_edges(D: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels on a boundary between surfaces: the farther pixel of each pair of
    4-neighbours (both with a depth ``D``, metres) whose depths jump (``JUMP_M``, ``JUMP_K``)."""
    H, W = D.shape
    thr = JUMP_M + JUMP_K * D * D
    e = np.zeros((H, W), bool)
    for dv, du in ((0, 1), (1, 0)):
        a, b = D[:H - dv, :W - du], D[dv:, du:]
        jump = ok[:H - dv, :W - du] & ok[dv:, du:] & (np.abs(a - b) > np.maximum(thr[:H - dv, :W - du], thr[dv:, du:]))
        e[:H - dv, :W - du] |= jump & (a > b)
        e[dv:, du:] |= jump & (b >= a)
    return e


def segment_standing(scene, table_from_cam: np.ndarray):
    """The surfaces above the table, one label per connected surface: the pixels of the filled
    point map (``_point_map``) higher than ``SEG_MIN_Z_M``, cut at the surface boundaries
    (``_surface_edges``), 4-connected (OpenCV), of at least ``SEG_MIN_PIXELS``. Returns
    ``(labels (H, W) int32, ids (k,) the labels kept, P (H, W, 3) table frame metres, measured
    (H, W) bool: a pixel with its own depth reading)``."""
    import cv2

    P, D, ok, meas = _point_map(scene, table_from_cam)
    obj = ok & (P[..., 2] > SEG_MIN_Z_M)
    m = (obj & ~_surface_edges(D, ok)).astype(np.uint8)
    _, lab, st, _ = cv2.connectedComponentsWithStats(m, connectivity=4)
    ids = np.flatnonzero(st[:, cv2.CC_STAT_AREA] >= SEG_MIN_PIXELS)
    return lab, ids[ids > 0], P, meas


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


def front_box_of(points_table: np.ndarray, scene, table_from_cam: np.ndarray, pct=TRIM_PCT) -> np.ndarray:
    """[u0, v0, u1, v1] pixels: the image extent of points (n, 3) (table frame, metres) between
    the ``pct`` percentiles (default ``TRIM_PCT``), inside the image."""
    from goalgrasp_data.geometry.pointcloud import project_points
    from goalgrasp_data.geometry.transforms import invert_rigid, transform_points

    uv, _ = project_points(transform_points(invert_rigid(table_from_cam), points_table), scene.camera.K)
    uv = uv[np.isfinite(uv).all(1)]
    H, W = scene.depth.shape[:2]
    lo, hi = np.percentile(uv, pct, axis=0)
    return np.array([max(lo[0], 0.0), max(lo[1], 0.0), min(hi[0], W - 1.0), min(hi[1], H - 1.0)])


#: a kept box whose points lie at least this share on one segment that is an object belongs to it
CLAIM_SHARE = 0.5
#: a segment's image extent is that of all its points: the depth jumps have cut it from the
#: flying pixels at its edges (the 1st-99th percentiles, TRIM_PCT, found 16 of the 45 objects
#: of tests/data/real, all of them 18)
SEG_PCT = (0.0, 100.0)


@dataclass(eq=False)
class Segments:
    """The surfaces standing on the table (``segment_standing``): ``lab`` (H, W) int32 labels,
    ``ids`` (k,) the labels looked at; per segment its measured points (table frame, metres), the
    box of an object (``fit_blob_box``) or None, and why it is no object (None where it is one):
    "small", "not standing" (its lowest 3 % over ``STAND_M`` above the table and the space under
    them seen empty; where it is hidden behind a nearer surface, ``_hidden_below``, the segment
    may still be an object), "thin" (a footprint side under ``MIN_SIDE_M``: a rim, a wall's edge),
    "large" (a side over ``MAX_SIDE_M``: a wall, furniture), "beyond" (the table's extent) or
    "wall" (``table.on_a_wall``)."""

    lab: np.ndarray
    ids: np.ndarray
    points: list
    boxes: list
    why: list

    def share_of(self, points_table: np.ndarray, scene, table_from_cam: np.ndarray) -> tuple[int, float]:
        """``(k, share)``: the segment (index into ``ids``; -1 for none) on which most of the
        pixels of ``points_table`` (n, 3, table frame, metres) lie and the share of them on it (0
        where none lies on a segment looked at)."""
        from goalgrasp_data.geometry.pointcloud import project_points
        from goalgrasp_data.geometry.transforms import invert_rigid, transform_points

        H, W = self.lab.shape
        if points_table is None or not len(points_table) or not len(self.ids):
            return -1, 0.0
        uv, _ = project_points(transform_points(invert_rigid(np.asarray(table_from_cam, float)), points_table),
                               scene.camera.K)
        uv = np.round(uv[np.isfinite(uv).all(1)]).astype(int)
        uv = uv[(uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)]
        if not len(uv):
            return -1, 0.0
        k = np.searchsorted(self.ids, self.lab[uv[:, 1], uv[:, 0]])
        on = (k < len(self.ids)) & (self.ids[np.minimum(k, len(self.ids) - 1)] == self.lab[uv[:, 1], uv[:, 0]])
        if not on.any():
            return -1, 0.0
        cnt = np.bincount(k[on], minlength=len(self.ids))
        return int(np.argmax(cnt)), float(cnt.max() / len(uv))


#: the space under a segment is sampled under its lowest LOW_SHARE of points (at most LOW_MAX of
#: them) at LOW_STEPS heights between it and the table
LOW_SHARE = 0.1
LOW_MAX = 200
LOW_STEPS = (0.2, 0.5, 0.8)


def _hidden_below(P: np.ndarray, ctx) -> bool:
    """Whether the camera cannot see the space between a segment's lowest points (``P`` (n, 3),
    table frame, metres) and the table: at least ``detect.GROUND_HIDDEN_SHARE`` of the samples
    there lie behind a nearer surface or where there is no depth (``detect._hidden_share``): an
    object whose lower part is hidden behind another, not one that floats."""
    from goalgrasp_data.rcv.detect import GROUND_HIDDEN_SHARE, _hidden_share

    low = P[np.argsort(P[:, 2])[:max(1, min(LOW_MAX, int(LOW_SHARE * len(P))))]]
    samples = np.repeat(low[None], len(LOW_STEPS), axis=0)
    samples[:, :, 2] = np.asarray(LOW_STEPS)[:, None] * low[None, :, 2]
    return bool(_hidden_share(samples.reshape(1, -1, 3), ctx.scene, ctx.table_from_cam)[0] >= GROUND_HIDDEN_SHARE)


def standing_segments(ctx) -> Segments:
    """The ``Segments`` of ``ctx`` (``rcv.passes.Context``), computed once (kept in
    ``ctx.notes["segments"]``). A segment is an object where it has at least ``4 x MIN_POINTS``
    measured points, its lowest 3 % within ``STAND_M`` of the table, a box between ``MIN_SIDE_M``
    and ``MAX_SIDE_M`` a side, part of its footprint inside the table's extent (where known and
    switched on) and is no piece of wall; where its lowest points are higher, it is still one when
    the space under them is hidden behind a nearer surface (``_hidden_below``). A segment larger
    than any object has its walls peeled off (``_peel_walls``) and what is left of it is looked
    at as segments of their own (an object lying against a tote's wall)."""
    from goalgrasp_data.rcv.passes.table import EXTENT_MARGIN_M, _footprint, on_a_wall

    if "segments" in ctx.notes:
        return ctx.notes["segments"]
    lab, ids, Pmap, meas = segment_standing(ctx.scene, ctx.table_from_cam)
    ext = ctx.table if ctx.extent else None
    sel = meas & np.isin(lab, ids)
    order = np.argsort(lab[sel], kind="stable")
    pts_all, lab_all = Pmap[sel][order], lab[sel][order]
    starts, ends = np.searchsorted(lab_all, ids, "left"), np.searchsorted(lab_all, ids, "right")

    def an_object(P):
        if len(P) < 4 * MIN_POINTS:
            return None, "small"
        if np.percentile(P[:, 2], 3) > STAND_M:
            if not _hidden_below(P, ctx):
                return None, "not standing"
        box = fit_blob_box(P)
        if not np.all(box.size[:2] >= MIN_SIDE_M):
            return None, "thin"
        if not np.all(box.size <= MAX_SIDE_M):
            return None, "large"
        if ext is not None and float(ext.outside_m(_footprint(box)).min()) > EXTENT_MARGIN_M:
            return None, "beyond"
        if on_a_wall(P, ctx.cloud[0]):
            return None, "wall"
        return box, None

    points = [pts_all[a:b] for a, b in zip(starts, ends, strict=True)]
    fits = [an_object(P) for P in points]
    ids = list(ids)
    for k in [k for k, f in enumerate(fits) if f[1] == "large"]:
        for sub in _peel_walls(lab, int(ids[k]), Pmap, meas):
            P = Pmap[(lab == sub) & meas]
            ids.append(sub)
            points.append(P)
            fits.append(an_object(P))
    ids = np.asarray(ids, dtype=lab.dtype)
    order = np.argsort(ids)
    ids, points, fits = ids[order], [points[i] for i in order], [fits[i] for i in order]
    seg = Segments(lab, ids, points, [f[0] for f in fits], [f[1] for f in fits])
    ctx.notes["segments"] = seg
    return seg


#: the walls peeled off a segment larger than any object (``_peel_walls``): at most PEEL_PLANES
#: planes, each of at least PEEL_SHARE of the segment's measured points within PEEL_M of it
#: (RANSAC, ``geometry.plane.fit_plane_ransac``) and at least PEEL_TILT_DEG from horizontal
PEEL_PLANES = 8
PEEL_SHARE = 0.05
PEEL_M = 0.012
PEEL_TILT_DEG = 40.0
#: a piece left whose points lie (median) within PEEL_NEAR_M of a wall taken is that wall's fringe
PEEL_NEAR_M = 0.03


def _peel_walls(lab: np.ndarray, label: int, Pmap: np.ndarray, meas: np.ndarray) -> list[int]:
    """Cut the walls (``PEEL_*``) out of the segment ``label`` of ``lab`` (H, W; changed in place:
    what is left of it once its walls are taken, 4-connected components of at least
    ``SEG_MIN_PIXELS``, gets new labels) and return the new labels: an object lying against a
    tote's wall or standing in front of a bin's back wall, which no depth jump parts from it.
    ``Pmap`` (H, W, 3) table frame metres; ``meas`` the pixels with a reading."""
    import cv2

    from goalgrasp_data.errors import GeometryError
    from goalgrasp_data.geometry.plane import fit_plane_ransac

    pix = lab == label
    rest = pix.copy()
    rng = np.random.default_rng(0)
    planes = []
    for _ in range(PEEL_PLANES):
        P = Pmap[rest & meas]
        if len(P) < SEG_MIN_PIXELS:
            break
        try:
            n, d, _ = fit_plane_ransac(P, rng, threshold=PEEL_M, iterations=200, min_inlier_fraction=PEEL_SHARE,
                                       min_inliers=SEG_MIN_PIXELS)
        except GeometryError:
            break
        if np.degrees(np.arccos(min(abs(float(n[2])), 1.0))) < PEEL_TILT_DEG:
            break
        on = rest & (np.abs(Pmap @ n + d) < PEEL_M)
        rest &= ~on
        planes.append((n, d))
    if rest.sum() == pix.sum():
        return []
    m = cv2.morphologyEx(rest.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    n_c, cc, st, _ = cv2.connectedComponentsWithStats(m, connectivity=4)
    new, top = [], int(lab.max())
    for c in range(1, n_c):
        if st[c, cv2.CC_STAT_AREA] >= SEG_MIN_PIXELS:
            Q = Pmap[(cc == c) & meas]
            near = np.min([np.abs(Q @ n + d) for n, d in planes], axis=0) if len(Q) else np.zeros(1)
            if float(np.median(near)) < PEEL_NEAR_M:
                continue                              # the wall's own fringe
            top += 1
            lab[cc == c] = top
            new.append(top)
    return new


def _claim_segments(dets: list, ctx, seg: Segments) -> tuple[list, set]:
    """Each segment that is an object and on which at least ``CLAIM_SHARE`` of the points of one
    or more kept boxes lie (each a box that ``no_fragments`` and ``on_nothing`` will keep): the
    one whose own front box overlaps the segment's image extent most (2D IoU; then the most
    confident) keeps its class and confidence and takes that extent as its front box
    (``front_box_of``), with the 3D box, points and source of the one whose box holds most of the
    segment's points (itself on a tie); the others lose their box (a part or a duplicate of the
    same object). Returns the new list and the segments claimed (indices into ``seg.ids``)."""
    from dataclasses import replace

    from goalgrasp_data.geometry.box3d import points_in_boxes
    from goalgrasp_data.rcv.detect import iou_xyxy
    from goalgrasp_data.rcv.passes.lifted import fragment_reason
    from goalgrasp_data.rcv.passes.trust import SUPPORT_MIN, support_fraction

    owner = {}
    for j, d in enumerate(dets):
        if d.box_table is None or d.points_table is None or not len(d.points_table):
            continue
        if d.source != "front" and fragment_reason(d.points_table) is not None:
            continue                                  # no_fragments will take its box
        sup = support_fraction(d.box_table, ctx.scene, ctx.table_from_cam)
        if sup is not None and sup < SUPPORT_MIN:
            continue                                  # on_nothing will take its box
        k, share = seg.share_of(d.points_table, ctx.scene, ctx.table_from_cam)
        if k >= 0 and seg.boxes[k] is not None and share >= CLAIM_SHARE:
            owner.setdefault(k, []).append(j)
    out = list(dets)
    for k, js in owner.items():
        front = front_box_of(seg.points[k], ctx.scene, ctx.table_from_cam, SEG_PCT)
        agree = iou_xyxy(np.array([dets[j].front_box for j in js], float).reshape(-1, 4), front[None])[:, 0]
        js = [js[i] for i in np.lexsort((-np.array([dets[j].confidence for j in js]), -agree))]
        P = seg.points[k]
        held = [int(points_in_boxes(P, dets[j].box_table.center[None], dets[j].box_table.size[None],
                                    dets[j].box_table.R[None], margin=0.01)[:, 0].sum()) for j in js]
        best = js[int(np.argmax(held))]               # the first of the most holding: the claimant on a tie
        out[js[0]] = replace(dets[js[0]], front_box=front, box_table=dets[best].box_table,
                             points_table=dets[best].points_table, source=dets[best].source)
        for j in js[1:]:
            out[j] = replace(dets[j], box_table=None, points_table=None,
                             stop=f"a part or a duplicate of the {dets[js[0]].category} on the same surface")
    return out, set(owner)


def unknown_blobs(dets: list, ctx) -> list:
    """Give each object standing on the table one box (``standing_segments``: the points above
    the table cut at depth jumps, so that objects side by side or in front of a wall are apart).
    A segment that kept boxes lie on (``_claim_segments``) gives the most confident of them its
    image extent as the front box and takes the others' boxes. A segment that is an object, that
    no kept box lies on and that has less than ``HELD_SHARE`` of its points in a kept box (grown by
    1 cm) gets a detection of its own: the box of its points (``fit_blob_box``), its points the
    segment's, class ``unknown:<shape_from_points>``, confidence ``UNKNOWN_CONF``, ``source``
    "blob", ``stop`` "fitted to its points", ``front_box`` the image extent of its points
    (``front_box_of``). Table frame, metres."""
    from goalgrasp_data.geometry.box3d import points_in_boxes
    from goalgrasp_data.rcv.detect import Detection

    seg = standing_segments(ctx)
    if not len(seg.ids):
        return list(dets)
    dets, claimed = _claim_segments(list(dets), ctx, seg)
    kept = [d.box_table for d in dets if d.box_table is not None]
    if kept:
        C, S, R = (np.stack(x) for x in zip(*[(b.center, b.size, b.R) for b in kept], strict=True))
    new, skipped = [], 0
    for k, (P, box) in enumerate(zip(seg.points, seg.boxes, strict=True)):
        if box is None or k in claimed or (kept and points_in_boxes(P, C, S, R, margin=0.01).any(axis=1).mean()
                                           >= HELD_SHARE):
            skipped += 1
            continue
        shape = shape_from_points(P, box)
        front = front_box_of(P, ctx.scene, ctx.table_from_cam, SEG_PCT)
        new.append(Detection(unknown_name(shape), UNKNOWN_CONF, front, box, P, levels=0,
                             stop="fitted to its points", source="blob"))
    ctx.notes["unknown_blobs"] = {"boxed": len(new), "left": skipped, "claimed": len(claimed)}
    return dets + new
