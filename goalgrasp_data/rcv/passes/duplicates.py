"""3D non-maximum suppression (pass ``duplicates``): one object lifted twice keeps one box, so it
does not crowd out its own grasps through Eq. 5.

Changes: a lifted detection that overlaps a more confident lifted box by more than
``NMS_IOU_3D`` (3D IoU), or is of the same class with ``NMS_POINT_SHARE`` of its points inside
that box, loses its box and points; ``stop`` names the detection it duplicates. Does nothing with
fewer than two boxes or where no two overlap. The network stage also runs it between levels
(``rcv.detect``), so a duplicate stops before it costs the next level's crops. Measured: the
same-class share by points, a pen's two boxes on seed 101 at a 3D IoU of 0.2, top-5 M x beta
0.533 -> 0.540 (docs/rcv.md, "Duplicates").
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from goalgrasp_data.geometry.box3d import box_iou_3d, points_in_boxes

#: 3D boxes overlapping a more confident detection by more than this IoU are the same object
NMS_IOU_3D = 0.25
#: ... and so is a detection of the same class whose points lie at least this share inside a more
#: confident one's box (grown by ``NMS_POINT_MARGIN_M``): a thin object lifted twice at two yaws
#: overlaps itself by a small IoU (a pen's two boxes on seed 101: 0.2; its grasps then all
#: failed Eq. 5 and box collision against its own twin; top-5 M x beta 0.533 -> 0.540)
NMS_POINT_SHARE = 0.8
NMS_POINT_MARGIN_M = 0.005


def suppress_duplicates(dets: list, iou_thr: float = NMS_IOU_3D,
                        among: list[int] | None = None) -> list:
    """3D non-maximum suppression: a lifted box (table frame) that overlaps a more confident
    lifted box by more than ``iou_thr``, or of the same class with ``NMS_POINT_SHARE`` of its
    points (``points_table``, where it has them) inside that box, loses its box (a new detection
    in the returned list, ``stop`` says which detection it duplicates; ``dets`` is left alone), so one object does not crowd out its own
    grasps through Eq. 5.
    ``among``: only these indices of ``dets`` take part (``detect_scene`` uses it between levels,
    so a duplicate stops before it costs the next level's crops)."""
    out = list(dets)
    idx = range(len(dets)) if among is None else among
    lifted = [i for i in idx if dets[i].box_table is not None]
    if len(lifted) < 2:
        return out
    from goalgrasp_data.geometry.box3d import stack_boxes

    order = sorted(lifted, key=lambda i: -dets[i].confidence)
    boxes = stack_boxes([dets[i].box_table for i in order])
    iou = box_iou_3d(boxes, boxes)
    # share[a, b]: of detection a's points, the share inside b's box, where a and b are one class
    share = np.zeros_like(iou)
    cats = np.array([dets[i].category for i in order])
    for a, i in enumerate(order):
        same = np.flatnonzero((cats == cats[a]) & (np.arange(len(order)) != a))
        P = dets[i].points_table
        if len(same) and P is not None and len(P):
            share[a, same] = points_in_boxes(P, boxes[0][same], boxes[1][same], boxes[2][same],
                                             margin=NMS_POINT_MARGIN_M).mean(axis=0)
    kept: list[int] = []
    for a, i in enumerate(order):
        dup = next((b for b in kept if iou[a, b] > iou_thr or share[a, b] >= NMS_POINT_SHARE), None)
        if dup is None:
            kept.append(a)
        else:
            out[i] = replace(dets[i], box_table=None, points_table=None,
                             stop=(f"duplicate of detection {order[dup] + 1} (3D IoU {iou[a, dup]:.2f}, "
                                   f"{share[a, dup]:.0%} of its points in that box)"))
    return out


def duplicates(dets: list, ctx=None) -> list:
    """The pass: ``suppress_duplicates`` over every detection. Returns a new list."""
    return suppress_duplicates(dets)
