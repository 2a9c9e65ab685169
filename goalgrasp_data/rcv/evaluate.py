"""``gg-data rcv eval``: RCV against synthetic ground truth, with the visible-points box beside it.

Per ground-truth object: the oriented 3D IoU of the best same-class detection (0 if none), and
of the non-learned baseline (the smallest yaw box around its visible points, down to the table).
AP@0.25 and AP@0.5 (all-point interpolation; detections matched greedily by confidence to
unmatched same-class ground truth in the same scene), per class and per visible-fraction bin
(>= 0.9, 0.5-0.9, < 0.5): ground truth outside a bin is ignored there, and so are the detections
matched to it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from goalgrasp_data.geometry.box3d import box_iou_3d, stack_boxes, yaw_box_from_points
from goalgrasp_data.scene.points import MIN_VISIBLE_POINTS, object_points_table
from goalgrasp_data.rcv.detect import RCVModel, detect_scene

BINS = {"visible>=0.9": (0.9, 1.01), "visible 0.5-0.9": (0.5, 0.9), "visible<0.5": (0.0, 0.5)}


def average_precision(scores, tp, n_gt) -> float:
    """All-point interpolated AP from per-detection scores and TP flags, with n_gt ground truths."""
    if n_gt == 0:
        return float("nan")
    order = np.argsort(-np.asarray(scores, float), kind="stable")
    tp = np.asarray(tp, float)[order]
    ctp, cfp = np.cumsum(tp), np.cumsum(1 - tp)
    rec = ctp / n_gt
    prec = ctp / np.maximum(ctp + cfp, 1e-12)
    mrec = np.concatenate([[0], rec, [1]])
    mpre = np.concatenate([[0], prec, [0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    i = np.flatnonzero(mrec[1:] != mrec[:-1])
    return float(np.sum((mrec[i + 1] - mrec[i]) * mpre[i + 1]))


def scene_records(scene_dir: Path, model: RCVModel, conf: float | None = None):
    """Per-scene ground truth records and detections with their IoU to every ground truth."""
    from goalgrasp_data.scene.capture_io import read_capture

    scene = read_capture(scene_dir)
    T = scene.camera.table_from_cam
    dets = [d for d in detect_scene(scene, model, T, conf=conf) if d.box_table is not None]
    gts = scene.gt.objects
    iou = (box_iou_3d(stack_boxes([d.box_table for d in dets]), stack_boxes([o.box_table for o in gts]))
           if dets else np.zeros((0, len(gts))))
    recs = []
    for j, o in enumerate(gts):
        same = [i for i, d in enumerate(dets) if d.category == o.category]
        pts = object_points_table(scene, o.object_id, T)
        base = 0.0
        if len(pts) >= MIN_VISIBLE_POINTS:
            b = yaw_box_from_points(pts, z_min=0.0)
            base = float(box_iou_3d(stack_boxes([b]), stack_boxes([o.box_table]))[0, 0])
        recs.append({"scene": scene.name, "object_id": o.object_id, "category": o.category,
                     "visible_fraction": float(o.visible_fraction), "rcv_iou": float(iou[same, j].max()) if same else 0.0,
                     "baseline_iou": base})
    det_recs = [{"category": d.category, "confidence": d.confidence, "iou": iou[i].tolist()} for i, d in enumerate(dets)]
    return recs, det_recs


def _ap_for(gt_by_scene, det_by_scene, classes, thr, in_bin):
    out = {}
    for c in classes:
        scores, tps, n_gt = [], [], 0
        for s, gts in gt_by_scene.items():
            g_idx = [j for j, g in enumerate(gts) if g["category"] == c]
            n_gt += sum(in_bin(gts[j]) for j in g_idx)
            used = set()
            for d in sorted([d for d in det_by_scene.get(s, []) if d["category"] == c], key=lambda d: -d["confidence"]):
                cand = [(d["iou"][j], j) for j in g_idx if j not in used and d["iou"][j] >= thr]
                if cand:
                    _, j = max(cand)
                    used.add(j)
                    if not in_bin(gts[j]):
                        continue                                   # matched outside the bin: ignored
                    scores.append(d["confidence"])
                    tps.append(1)
                else:
                    scores.append(d["confidence"])
                    tps.append(0)
        if n_gt:
            out[c] = average_precision(scores, tps, n_gt)
    return out


def evaluate_rcv(scene_dirs: list[Path], model: RCVModel, conf: float | None = None) -> dict:
    gt_by_scene, det_by_scene, all_recs = {}, {}, []
    for d in scene_dirs:
        recs, dets = scene_records(d, model, conf)
        gt_by_scene[d.name] = recs
        det_by_scene[d.name] = dets
        all_recs += recs
    classes = sorted({r["category"] for r in all_recs})
    out = {"scenes": len(scene_dirs), "objects": len(all_recs), "model": str(model.dir), "bins": {}, "per_class": {}}
    for name, (lo, hi) in BINS.items():
        in_bin = (lambda g, lo=lo, hi=hi: lo <= g["visible_fraction"] < hi)
        rs = [r for r in all_recs if in_bin(r)]
        ap25 = _ap_for(gt_by_scene, det_by_scene, classes, 0.25, in_bin)
        ap50 = _ap_for(gt_by_scene, det_by_scene, classes, 0.5, in_bin)
        out["bins"][name] = {"objects": len(rs),
                             "rcv_mean_iou": float(np.mean([r["rcv_iou"] for r in rs])) if rs else None,
                             "baseline_mean_iou": float(np.mean([r["baseline_iou"] for r in rs])) if rs else None,
                             "AP25": float(np.nanmean(list(ap25.values()))) if ap25 else None,
                             "AP50": float(np.nanmean(list(ap50.values()))) if ap50 else None}
        # detection and box quality apart: objects found with the right class (IoU > 0), and
        # the IoU of their boxes beside the visible-points box of the same objects
        found = [r for r in rs if r["rcv_iou"] > 0]
        out["bins"][name].update({
            "found_share": len(found) / len(rs) if rs else None,
            "rcv_mean_iou_found": float(np.mean([r["rcv_iou"] for r in found])) if found else None,
            "baseline_mean_iou_found": float(np.mean([r["baseline_iou"] for r in found])) if found else None})
    every = lambda g: True  # noqa: E731
    ap25, ap50 = _ap_for(gt_by_scene, det_by_scene, classes, 0.25, every), _ap_for(gt_by_scene, det_by_scene, classes, 0.5, every)
    for c in classes:
        rs = [r for r in all_recs if r["category"] == c]
        out["per_class"][c] = {"objects": len(rs), "AP25": ap25.get(c), "AP50": ap50.get(c),
                               "rcv_mean_iou": float(np.mean([r["rcv_iou"] for r in rs])),
                               "baseline_mean_iou": float(np.mean([r["baseline_iou"] for r in rs]))}
    out["mAP25"] = float(np.nanmean(list(ap25.values()))) if ap25 else None
    out["mAP50"] = float(np.nanmean(list(ap50.values()))) if ap50 else None
    out["objects_detail"] = all_recs
    return out
