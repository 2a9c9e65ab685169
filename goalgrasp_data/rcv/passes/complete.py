"""Amodal completion by the class's size (pass ``complete``): a lifted box short of its class's
mean size grows towards it on a face the camera cannot see past (the slab behind a nearer
surface), so a partly hidden object's box reaches behind its occluder.

Changes: ``box_table`` of each detection whose class has a size prior and whose box is shorter
than ``COMPLETE_SHORT`` x the class's mean on a horizontal side with a hidden face;
``points_table`` stays the points of the box before it grew (what the camera saw). Does nothing
for a class without a size prior, a box that is long enough, or a face the camera sees past.
Measured (docs/rcv.md, "Amodal completion"; shipped model, half-hidden objects' mean IoU, seeds 998 / 999 / 997
/ 996 / 995 / 994): 0.417 / 0.572 / 0.501 / 0.349 / 0.436 / 0.521 without, 0.468 / 0.589 / 0.526 /
0.396 / 0.469 / 0.539 with; objects >= 90 % visible level or up. ``complete_hidden`` and
``_hidden_share`` are also the bars', the round fits' and the ground pass's test of what the
camera cannot see.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from goalgrasp_data.geometry.box3d import Box3D
from goalgrasp_data.geometry.transforms import invert_rigid


#: amodal completion by the class's size (ours; see ``complete_hidden``). Measured (shipped
#: model; half-hidden objects, mean IoU, seeds 998 / 999 / 997 / 996 / 995 / 994): 0.417 / 0.572
#: / 0.501 / 0.349 / 0.436 / 0.521 without, 0.468 / 0.589 / 0.526 / 0.396 / 0.469 / 0.539 with;
#: objects >= 90 % visible level or up (seed 994: 0.746 -> 0.751). Counting only a nearer
#: surface outside the box as hiding (not the object's own) gave less: 0.459 / 0.596 / 0.527 /
#: 0.383 / 0.462 / 0.539. A side shorter than this share of the class's mean size may grow
COMPLETE_SHORT = 0.85
#: share of the samples beyond a face that must lie behind a nearer surface (or show no depth)
COMPLETE_HIDDEN_SHARE = 0.8
#: a sample is hidden when the depth image is this much nearer than the sample (metres)
COMPLETE_DEPTH_M = 0.01
#: how far towards the class's mean size a hidden side grows (1 = all the way)
COMPLETE_GAIN = 1.0


def complete_hidden(box: Box3D, mean_size_sorted: np.ndarray, scene, table_from_cam: np.ndarray,
                    order=None) -> Box3D:
    """Grow a lifted box (table frame, metres) towards its class's mean size where the growth
    would be out of the camera's sight. For each horizontal box axis whose side is shorter than
    ``COMPLETE_SHORT`` × the class's mean for that rank (``mean_size_sorted`` (3,) metres, large
    to small, as the size prior keeps them), each of its two faces is tested: samples in the slab
    the growth would add are projected into the depth image (``scene.camera``, ``table_from_cam``
    (4, 4)); if at least ``COMPLETE_HIDDEN_SHARE`` of them lie behind a nearer surface (or on a
    pixel without depth), the object could continue there unseen. The side grows by
    ``COMPLETE_GAIN`` × the shortfall, on its hidden face (split between them when both are
    hidden). A face the camera sees past (the table or background beyond it) stays: the object
    ends there. Vectorised over the samples of all faces (one projection). ``order`` (3,): the
    box axes from the one that should be longest to the shortest, where the box's own sizes do not
    tell (a lying can fitted along an axis as short as its diameter); default by size."""
    from goalgrasp_data.geometry.box3d import canonical_yaw_box

    size = np.asarray(box.size, float)
    rank = np.argsort(-size, kind="stable") if order is None else np.asarray(order, int)   # longest first
    target = np.empty(3)
    target[rank] = np.asarray(mean_size_sorted, float)
    grow = COMPLETE_GAIN * np.maximum(target - size, 0.0)
    grow[2] = 0.0                                            # the height is the side view's
    todo = [a for a in (0, 1) if size[a] < COMPLETE_SHORT * target[a] and grow[a] > 0.005]
    if not todo:
        return box
    g = np.linspace(0.15, 0.85, 3)
    t, u, w = (x.ravel() for x in np.meshgrid(g, g, g, indexing="ij"))
    faces = [(a, sign) for a in todo for sign in (-1.0, 1.0)]             # at most 4 faces
    loc = np.zeros((len(faces), t.size, 3))                               # box frame, metres
    for f, (a, sign) in enumerate(faces):
        loc[f, :, a] = sign * (0.5 * size[a] + t * grow[a])
        loc[f, :, 1 - a] = (u - 0.5) * size[1 - a]
        loc[f, :, 2] = (w - 0.5) * size[2]
    share = _hidden_share(box.center + loc @ box.R.T, scene, table_from_cam)
    hidden = dict(zip(faces, share >= COMPLETE_HIDDEN_SHARE, strict=True))
    lo, hi = -0.5 * size, 0.5 * size
    for a in todo:
        part = 0.5 if hidden[(a, -1.0)] and hidden[(a, 1.0)] else 1.0
        lo[a] -= part * grow[a] * hidden[(a, -1.0)]
        hi[a] += part * grow[a] * hidden[(a, 1.0)]
    center = box.center + box.R @ (0.5 * (lo + hi))         # only x, y move: z and height stand
    size = hi - lo
    return canonical_yaw_box(center, size[:2], size[2], box.yaw)


def complete_to_class(box: Box3D, category: str, model, scene, table_from_cam: np.ndarray) -> Box3D:
    """``complete_hidden`` of ``box`` (table frame, metres; ``table_from_cam`` (4, 4)) towards the
    mean size of ``category`` in ``model``'s size prior; the box as it is for a class without one."""
    if category not in model.size_prior:
        return box
    return complete_hidden(box, np.exp(model.size_prior[category]["log_mean"]), scene, table_from_cam)


def _hidden_share(samples_table: np.ndarray, scene, table_from_cam: np.ndarray) -> np.ndarray:
    """Per row of ``samples_table`` (f, s, 3) (table frame, metres): the share of its samples in
    front of which the depth image shows a nearer surface by ``COMPLETE_DEPTH_M`` (or no depth),
    among those the camera's image holds; 0 where none projects in front of the camera."""
    from goalgrasp_data.geometry.pointcloud import project_points
    from goalgrasp_data.geometry.transforms import transform_points

    f = samples_table.shape[0]
    H, W = scene.depth.shape[:2]
    pts_cam = transform_points(invert_rigid(table_from_cam), samples_table.reshape(-1, 3))
    uv, z = project_points(pts_cam, scene.camera.K)
    px = np.round(np.nan_to_num(uv, nan=-1.0)).astype(int)
    seen = np.isfinite(uv).all(1) & (z > 0)
    inside = seen & (px[:, 0] >= 0) & (px[:, 0] < W) & (px[:, 1] >= 0) & (px[:, 1] < H)
    d = np.zeros(len(z))
    d[inside] = scene.depth[px[inside, 1], px[inside, 0]]
    behind = ((d <= 0) | ~np.isfinite(d) | (d < z - COMPLETE_DEPTH_M)) & seen
    return behind.reshape(f, -1).sum(1) / np.maximum(seen.reshape(f, -1).sum(1), 1)


def complete(dets: list, ctx) -> list:
    """The pass: each box (table frame, metres) completed towards its class's mean size
    (``complete_to_class``) where the camera cannot see. New detections where a box grew."""
    out = []
    for d in dets:
        if d.box_table is not None and ctx.model is not None:
            b = complete_to_class(d.box_table, d.category, ctx.model, ctx.scene, ctx.table_from_cam)
            if b is not d.box_table:
                d = replace(d, box_table=b)
        out.append(d)
    return out


def complete_proposals(dets: list, ctx) -> list:
    """``complete`` of the point proposals alone (``source`` "points"): mode 2 completes the
    target's front boxes before it cuts the neighbours' blobs, and the proposals lifted from those
    blobs after."""
    new = complete([d for d in dets if d.source == "points"], ctx)
    it = iter(new)
    return [next(it) if d.source == "points" else d for d in dets]
