"""Cross-class duplicates by points (pass ``explained``): a box that explains no point the more
confident boxes do not explain already is dropped.

Changes: a lifted detection whose points lie at least ``NMS_POINT_SHARE`` inside the union of the
more confident kept boxes (any class, grown by ``NMS_POINT_MARGIN_M``) loses its box and points;
``stop`` says why. Does nothing with fewer than two boxes, for a detection without points, or
where each box has its own points. Measured (docs/rcv.md, "Duplicates"): a false small box lifted
over a pen and its neighbour (seed 101 scene 36) failed every grasp of the pen through Eq. 5; on
seeds 101 / 202 each of the 12 detections it drops matches no object a more confident box had not
already (best IoU with any other object <= 0.18).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from goalgrasp_data.geometry.box3d import points_in_boxes
from goalgrasp_data.rcv.passes.duplicates import NMS_POINT_MARGIN_M, NMS_POINT_SHARE


def suppress_explained(dets: list, share: float = NMS_POINT_SHARE,
                       margin_m: float = NMS_POINT_MARGIN_M) -> list:
    """Cross-class duplicates by points: a lifted detection whose points (``points_table``, table
    frame) lie at least ``share`` inside the union of the more confident kept boxes (any class,
    grown by ``margin_m`` metres) explains nothing those boxes do not, and loses its box (a new
    detection in the returned list, ``stop`` says why). Mode 1 runs it on the final boxes: a small box lifted
    over a pen and the edge of its neighbour overlaps neither by a 3D IoU NMS would see, and
    its box failed every grasp of the pen through Eq. 5 (seed 101 scene 36; on seeds 101 / 202
    every detection this rule drops matches no object a more confident box had not already)."""
    out = list(dets)
    lifted = sorted((i for i, d in enumerate(dets) if d.box_table is not None), key=lambda i: -dets[i].confidence)
    if len(lifted) < 2:
        return out
    from goalgrasp_data.geometry.box3d import stack_boxes

    C, S, R = stack_boxes([dets[i].box_table for i in lifted])
    kept: list[int] = [0]
    for a in range(1, len(lifted)):                  # per detection; its points are one call
        P = dets[lifted[a]].points_table
        if P is not None and len(P):
            k = np.asarray(kept)
            inside = points_in_boxes(P, C[k], S[k], R[k], margin=margin_m).any(axis=1).mean()
            if inside >= share:
                out[lifted[a]] = replace(dets[lifted[a]], box_table=None, points_table=None,
                                         stop=f"explained by more confident boxes ({inside:.0%} of its points inside them)")
                continue
        kept.append(a)
    return out


def explained(dets: list, ctx=None) -> list:
    """The pass: ``suppress_explained`` over every detection. Returns a new list."""
    return suppress_explained(dets)
