"""Measure RCV's box uncertainty per class and its phantom detections on held-out synthetic
scenes, and write ``goalgrasp_data/xarm/box_margins.py`` (the table ``check-xarm`` grows boxes by).

A dataset built with RCV boxes and the ground-truth boxes stored (``boxes: rcv``,
``store.gt_boxes: true``, ``store.images: true``), from a seed the shipped model never saw:

    gg-data build-dataset --pipeline m995.yaml --out m995     # 30 scenes, seed 995 (docs/xarm.md)
    python docs/examples/xarm_box_margins.py m995 [--write]

Each detection is put to the ground-truth box it overlaps most (oriented 3D IoU); the most
confident detection of an object (IoU >= 0.1) is its true detection, every other one a phantom
(a piece or duplicate of an object another detection stands for, or nothing). Per true
detection the margin is the smallest growth of the detected box on every side that makes it hold the ground-truth
box: the largest distance of a ground-truth corner outside it (both boxes in the table frame).
The table is the 90th percentile per class (the classes with fewer than 5 matches get the
largest class figure). A true detection of another class than its object is a real object,
counted apart (misclassified). The script prints the confidences of phantoms and of true detections and which
phantoms the "explained by a more confident box" rule of ``xarm.world.target_status`` catches.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from goalgrasp_data.dataset.reader import DatasetReader
from goalgrasp_data.geometry.box3d import box_corners, box_iou_3d, point_box_distance
from goalgrasp_data.xarm.world import WorldConfig, observed_points_table, target_status

QUANTILE = 0.9
#: a detection overlapping no ground-truth box by this oriented 3D IoU is of nothing (the
#: dataset's own match threshold, objects/gt_index)
MIN_IOU = 0.1
MIN_MATCHES = 5


def scene_rows(a: dict, sid: str) -> list[dict]:
    """One row per detection: category, confidence, phantom (bool), margin_m (matched), explained."""
    cats = [c.decode() if isinstance(c, bytes) else str(c) for c in a["objects/category"]]
    gcats = [c.decode() if isinstance(c, bytes) else str(c) for c in a.get("gt_objects/category", [])]
    conf = np.asarray(a["objects/confidence"], float)
    boxes = tuple(a[f"objects/{k}"] for k in ("box_center", "box_size", "box_R"))
    pts = observed_points_table(a, WorldConfig())
    _, why, _ = target_status(conf, boxes, pts, cats, sid, WorldConfig(min_conf=0.0))
    rows = []
    gb = tuple(a[f"gt_objects/{k}"] for k in ("box_center", "box_size", "box_R"))
    iou = box_iou_3d(boxes, gb) if len(gcats) and len(cats) else np.zeros((len(cats), len(gcats)))
    best = iou.argmax(axis=1) if len(gcats) else np.full(len(cats), -1)
    for j, c in enumerate(cats):
        g = int(best[j])
        # the object's primary detection: the most confident one whose best ground truth it is
        rivals = [i for i in range(len(cats)) if best[i] == g and iou[i, g] >= MIN_IOU]
        phantom = g < 0 or iou[j, g] < MIN_IOU or max(rivals, key=lambda i: (conf[i], -i)) != j
        row = {"scene": sid, "index": j, "category": c, "confidence": float(conf[j]), "phantom": bool(phantom),
               "explained": why[j] is not None, "misclassified": bool(not phantom and gcats[g] != c)}
        if not phantom:
            corners = box_corners(*(x[g:g + 1] for x in gb))[0]
            row["margin_m"] = float(point_box_distance(corners, *(x[j:j + 1] for x in boxes)).max())
        rows.append(row)
    return rows


def main(paths: list[str], write: bool):
    rows = []
    for p in paths:
        r = DatasetReader(p)
        for sid in r.scene_ids:
            _, a = r.scene(sid)
            rows += scene_rows(a, f"{Path(p).name}/{sid}")
        r.close()
    true = [x for x in rows if not x["phantom"]]
    ph = [x for x in rows if x["phantom"]]
    by = {}
    for x in true:
        by.setdefault(x["category"], []).append(x["margin_m"])
    table = {c: round(float(np.quantile(v, QUANTILE)), 4) for c, v in sorted(by.items()) if len(v) >= MIN_MATCHES}
    worst = max(table.values())
    for c in by:
        table.setdefault(c, worst)
    tc = np.array([x["confidence"] for x in true])
    print(f"{len(rows)} detections: {len(true)} true ({sum(x['misclassified'] for x in true)} misclassified), "
          f"{len(ph)} phantom")
    print("true confidence quantiles 1/5/10/50 %:", np.quantile(tc, [0.01, 0.05, 0.1, 0.5]).round(3).tolist())
    for x in sorted(ph, key=lambda x: -x["confidence"]):
        print(f"phantom {x['scene']}/{x['index']} {x['category']} conf {x['confidence']:.3f} explained {x['explained']}")
    for t in (0.05, 0.1, 0.15, 0.2, 0.3, 0.5):
        left = [x for x in ph if x["confidence"] >= t and not x["explained"]]
        lost = int((tc < t).sum())
        print(f"min_conf {t}: phantom targets left {len(left)} of {len(ph)}, true detections lost {lost} of {len(tc)}")
    print(json.dumps({c: [len(by[c]), table[c]] for c in sorted(by)}))
    if write:
        out = Path(__file__).resolve().parents[2] / "goalgrasp_data/xarm/box_margins.py"
        lines = [f'    "{c}": {table[c]},                    # {len(by[c])} matched detections' for c in sorted(table)]
        out.write_text(
            '"""RCV box uncertainty per class (metres), generated by ``docs/examples/xarm_box_margins.py'
            f' {" ".join(Path(p).name for p in paths)} --write``\n(do not edit by hand): the {int(QUANTILE * 100)}th '
            "percentile over held-out synthetic scenes of the smallest\ngrowth of a detected box (every side) "
            "that holds its ground-truth box; docs/xarm.md gives the set.\n\"\"\"\n\n"
            "MARGINS_M = {\n" + "\n".join(lines) + "\n}\n"
            f"#: detections measured: true {len(true)}, phantom {len(ph)} (not an object's most confident detection)\n"
            f"MEASURED = {{\"true\": {len(true)}, \"phantom\": {len(ph)}}}\n")
        print(f"wrote {out}")


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if a != "--write"]
    main(args, "--write" in sys.argv)
