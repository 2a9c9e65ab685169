"""Recall of the detection path on the committed real captures (``tests/data/real``), against
their hand labels (each capture's ``labels.json``, drawn in ``gg-data label``).

Run:
  .venv/bin/python benchmarks/real_recall.py                         # every labelled capture, shipped model
  .venv/bin/python benchmarks/real_recall.py --only 6dof_red_mug apc_shelf_07
  .venv/bin/python benchmarks/real_recall.py --model my_model --catalogue cat.yaml --json

**Detection** is what ``gg-data rcv detect CAPTURE --out boxes.json`` (and ``gg-data grasps``
without ``--boxes``) runs: ``read_capture``, the table plane ``table_from_cam_of`` (the
capture's own, else estimated from its depth), ``RCVModel(--model)`` with ``--catalogue``, the
capture's own workspace if it has one (``resolve_workspace``), ``detect_in_workspace`` and
``detections_to_json``. A **box** is an object of that JSON with a 3D box (``box_table``): the
ones ``grasps`` generates grasps on. Detections without one (``stop`` says why) are counted
apart. A capture whose plane is refused, or on which the command fails (a crash), gets no box:
its objects count as missed and the refusal or the crash is reported (``refused``).

**Matching** is in the image (pixels, 2D IoU), with the detector's own 2D box (``front_box_px``
of the boxes JSON: the front detection's box, or for a point proposal / ``unknown:`` box the
box of its points). The 3D box projected into the image (its 8 corners, clipped to the image)
is matched the same way and reported beside it (``proj_*``).
- **found**: hand-labelled objects with a box of IoU >= ``--iou`` (0.5), any class; one box
  per object and one object per box, greedily by IoU.
- **right class**: the same with only boxes of the object's own class.
- **stray**: boxes on nothing or beyond the table: boxes that overlap no labelled object
  (IoU < ``--iou`` with every label and no label covers half of the box). Every object standing
  on the support is labelled, so such a box is on the support itself, a wall, or something
  beyond the support. Share = stray / boxes.
- **partial**: the other boxes that were not matched (on a labelled object, but a part of it, a
  duplicate, or several objects in one box).

Prints a table and a total; ``--json`` prints the same as JSON instead (per capture: the
labels, the boxes with their best IoU and class, and the counts).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

REAL = ROOT / "tests" / "data" / "real"


def iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of every box of ``a`` (n, 4) against every box of ``b`` (m, 4), ``[u0, v0, u1, v1]``
    pixels; (n, m)."""
    a = np.asarray(a, float).reshape(-1, 4)
    b = np.asarray(b, float).reshape(-1, 4)
    lo = np.maximum(a[:, None, :2], b[None, :, :2])
    hi = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(hi - lo, 0, None), axis=2)
    area_a = np.prod(np.clip(a[:, 2:] - a[:, :2], 0, None), axis=1)
    area_b = np.prod(np.clip(b[:, 2:] - b[:, :2], 0, None), axis=1)
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def cover_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Share of each box of ``b`` (m, 4) that lies inside each box of ``a`` (n, 4); (n, m)."""
    a = np.asarray(a, float).reshape(-1, 4)
    b = np.asarray(b, float).reshape(-1, 4)
    lo = np.maximum(a[:, None, :2], b[None, :, :2])
    hi = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(hi - lo, 0, None), axis=2)
    area_b = np.prod(np.clip(b[:, 2:] - b[:, :2], 0, None), axis=1)
    return inter / np.maximum(area_b[None, :], 1e-12)


def greedy_match(iou: np.ndarray, thr: float, allowed: np.ndarray | None = None) -> list[tuple[int, int, float]]:
    """One-to-one matches (label, box, iou) of an (n_labels, n_boxes) IoU matrix, highest first,
    each at least ``thr``; ``allowed`` (same shape, bool) masks pairs out."""
    m = np.where(allowed, iou, 0.0) if allowed is not None else iou.copy()
    out = []
    if m.size == 0:
        return out
    order = np.dstack(np.unravel_index(np.argsort(-m, axis=None), m.shape))[0]
    used_l, used_b = set(), set()
    for i, j in order:
        if m[i, j] < thr:
            break
        if i in used_l or j in used_b:
            continue
        used_l.add(int(i)); used_b.add(int(j))
        out.append((int(i), int(j), float(m[i, j])))
    return out


def projected_box_px(box_table: dict, table_from_cam: np.ndarray, K: np.ndarray, width: int, height: int) -> list[float]:
    """The image box ``[u0, v0, u1, v1]`` (pixels, clipped to the image) of a 3D box (table frame,
    metres) through the camera (``table_from_cam`` 4x4, ``K`` 3x3)."""
    from goalgrasp_data.geometry import Box3D
    from goalgrasp_data.geometry.transforms import invert_rigid

    b = Box3D.from_dict(box_table)
    s = np.array([[i, j, k] for i in (-0.5, 0.5) for j in (-0.5, 0.5) for k in (-0.5, 0.5)])
    corners = b.center + (s * b.size) @ b.R.T                           # (8, 3) table frame
    cam = invert_rigid(np.asarray(table_from_cam, float))
    pc = corners @ cam[:3, :3].T + cam[:3, 3]
    z = np.maximum(pc[:, 2], 1e-3)
    u = K[0, 0] * pc[:, 0] / z + K[0, 2]
    v = K[1, 1] * pc[:, 1] / z + K[1, 2]
    return [float(np.clip(u.min(), 0, width - 1)), float(np.clip(v.min(), 0, height - 1)),
            float(np.clip(u.max(), 0, width - 1)), float(np.clip(v.max(), 0, height - 1))]


def score_capture(labels: list[dict], boxes: list[dict], thr: float = 0.5, key: str = "front_box_px") -> dict:
    """Counts of one capture: ``labels`` [{category, front}], ``boxes`` [{category, <key>}]
    (pixels). Returns found / right_class / stray / partial and the per-box best IoU."""
    L = np.array([o["front"] for o in labels], float).reshape(-1, 4)
    D = np.array([b[key] for b in boxes], float).reshape(-1, 4)
    iou = iou_matrix(L, D)
    same = np.array([[lo["category"] == b["category"] for b in boxes] for lo in labels], bool).reshape(len(labels), len(boxes))
    found = greedy_match(iou, thr)
    right = greedy_match(iou, thr, same)
    cover = cover_matrix(L, D)
    on_obj = ((iou >= thr) | (cover >= 0.5)).any(axis=0) if len(labels) else np.zeros(len(boxes), bool)
    matched_boxes = {j for _, j, _ in found}
    stray = int((~on_obj).sum())
    return {"labels": len(labels), "boxes": len(boxes), "found": len(found), "right_class": len(right),
            "stray": stray, "partial": int(len(boxes) - stray - len(matched_boxes)),
            "best_iou": [round(float(x), 3) for x in (iou.max(axis=0) if len(labels) else np.zeros(len(boxes)))],
            "found_pairs": [[i, j, round(s, 3)] for i, j, s in found]}


def load_labels(folder: Path, classes: list[str] | None = None) -> dict:
    """A capture's ``labels.json``, checked by the project's label validator (``classes``: the
    catalogue's names; the image size from ``camera.json``)."""
    from goalgrasp_data.rcv.label_doc import check_labels_doc, read_regular_bytes

    doc = json.loads(read_regular_bytes(folder / "labels.json"))
    cam = json.loads(read_regular_bytes(folder / "camera.json"))
    problems = check_labels_doc(doc, classes, cam["width"], cam["height"])
    if problems:
        raise ValueError(f"{folder / 'labels.json'}: " + "; ".join(problems[:5]))
    return doc


def detect(folder: Path, model, catalogue) -> tuple[dict | None, str | None, float]:
    """The boxes JSON ``gg-data rcv detect`` writes for one capture, or (None, why) when the
    command would stop (the plane refused, a capture error); with the seconds it took."""
    from goalgrasp_data.errors import GGDataError
    from goalgrasp_data.rcv.detect import detections_to_json
    from goalgrasp_data.rcv.workspace import detect_in_workspace
    from goalgrasp_data.scene.capture_io import read_capture
    from goalgrasp_data.scene.points import table_from_cam_of
    from goalgrasp_data.scene.workspace import resolve_workspace

    t0 = time.perf_counter()
    try:
        scene = read_capture(folder)
        T = table_from_cam_of(scene)
        ws = resolve_workspace(scene, None)
        dets, _ = detect_in_workspace(scene, model, T, ws)
    except (GGDataError, ValueError) as e:
        return None, f"{type(e).__name__}: {str(e).splitlines()[0][:160]}", time.perf_counter() - t0
    except Exception as e:                            # a crash of the command: reported, the others go on
        import traceback

        where = traceback.extract_tb(e.__traceback__)[-1]
        return None, f"crash: {type(e).__name__}: {str(e)[:120]} ({Path(where.filename).name}:{where.lineno} {where.name})", \
            time.perf_counter() - t0
    data = detections_to_json(dets, T)
    data["K"] = scene.camera.K.tolist()
    data["size"] = [scene.camera.width, scene.camera.height]
    return data, None, time.perf_counter() - t0


def label_catalogue_classes(path: str | None = None) -> list[str]:
    """The class names the hand labels are checked against (default: the shipped catalogue,
    the one the real captures were labelled with)."""
    from goalgrasp_data.synth.catalogue import load_catalogue

    return list(load_catalogue(path).names())


def evaluate(names: list[str], model_dir: str | None = None, catalogue_file: str | None = None, thr: float = 0.5,
             root: Path = REAL, label_catalogue: str | None = None) -> dict:
    """Per capture and in total: labels, boxes, found, right class, stray, partial (see the module
    docstring), for the 2D box of the boxes JSON and for the projected 3D box."""
    from goalgrasp_data.rcv.detect import RCVModel
    from goalgrasp_data.synth.catalogue import load_catalogue

    model = RCVModel(model_dir)
    catalogue = load_catalogue(catalogue_file)
    model.use_catalogue(catalogue)
    label_classes = label_catalogue_classes(label_catalogue)
    rows = []
    for name in names:
        folder = root / name
        doc = load_labels(folder, label_classes)
        labels = [{"category": o["category"], "front": o["front"]} for o in doc["objects"]]
        data, why, secs = detect(folder, model, catalogue)
        objs = data["objects"] if data else []
        boxes = [o for o in objs if "box_table" in o]
        row = {"capture": name, "refused": why, "detections": len(objs), "seconds": round(secs, 1)}
        if data:
            K = np.asarray(data["K"], float)
            w, h = data["size"]
            for b in boxes:
                b["proj_box_px"] = projected_box_px(b["box_table"], data["table_from_cam"], K, w, h)
        s2d = score_capture(labels, boxes, thr, "front_box_px")
        s3d = score_capture(labels, boxes, thr, "proj_box_px") if boxes else dict(s2d)
        row.update({k: s2d[k] for k in ("labels", "boxes", "found", "right_class", "stray", "partial")})
        row.update({f"proj_{k}": s3d[k] for k in ("found", "right_class", "stray")})
        row["unknown_boxes"] = sum(str(b["category"]).startswith("unknown") for b in boxes)
        row["label_objects"] = labels
        row["box_objects"] = [{"category": b["category"], "confidence": round(float(b["confidence"]), 3),
                               "source": b.get("source"), "front_box_px": [round(float(x), 1) for x in b["front_box_px"]],
                               "proj_box_px": [round(float(x), 1) for x in b["proj_box_px"]], "best_iou": s2d["best_iou"][j]}
                              for j, b in enumerate(boxes)]
        row["found_pairs"] = s2d["found_pairs"]
        rows.append(row)
    keys = ("labels", "boxes", "found", "right_class", "stray", "partial", "proj_found", "proj_right_class",
            "proj_stray", "unknown_boxes", "detections")
    total = {k: int(sum(r[k] for r in rows)) for k in keys}
    total["refused"] = sum(r["refused"] is not None for r in rows)
    total["recall"] = total["found"] / max(total["labels"], 1)
    total["recall_right_class"] = total["right_class"] / max(total["labels"], 1)
    total["stray_share"] = total["stray"] / max(total["boxes"], 1)
    total["proj_recall"] = total["proj_found"] / max(total["labels"], 1)
    return {"model": model_dir or "shipped", "catalogue": catalogue_file or "pipelines/categories.yaml", "iou": thr,
            "match_box": "front_box_px (the detector's 2D box in the boxes JSON)", "captures": rows, "total": total}


def labelled_captures(root: Path = REAL) -> list[str]:
    return sorted(p.parent.name for p in root.glob("*/labels.json"))


def table(res: dict) -> str:
    head = (f"{'capture':<22} {'labels':>6} {'boxes':>5} {'found':>5} {'class':>5} {'stray':>5} {'part':>4} "
            f"{'unk':>3} {'p.found':>7}  note")
    lines = [f"model {res['model']}, IoU >= {res['iou']} on {res['match_box']}", head, "-" * len(head)]
    for r in res["captures"]:
        lines.append(f"{r['capture']:<22} {r['labels']:>6} {r['boxes']:>5} {r['found']:>5} {r['right_class']:>5} "
                     f"{r['stray']:>5} {r['partial']:>4} {r['unknown_boxes']:>3} {r['proj_found']:>7}  "
                     f"{r['refused'][:110] if r['refused'] else ''}")
    t = res["total"]
    lines.append("-" * len(head))
    lines.append(f"{'total':<22} {t['labels']:>6} {t['boxes']:>5} {t['found']:>5} {t['right_class']:>5} {t['stray']:>5} "
                 f"{t['partial']:>4} {t['unknown_boxes']:>3} {t['proj_found']:>7}")
    lines.append(f"found {t['found']}/{t['labels']} = {100 * t['recall']:.0f} % (projected 3D box: "
                 f"{100 * t['proj_recall']:.0f} %), right class {t['right_class']}/{t['labels']} = "
                 f"{100 * t['recall_right_class']:.0f} %, stray {t['stray']}/{t['boxes']} = "
                 f"{100 * t['stray_share']:.0f} % of boxes, {t['refused']} capture(s) refused or failed")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", nargs="+", help="capture names (default: every capture with labels.json)")
    ap.add_argument("--root", default=str(REAL), help="folder of captures (default tests/data/real)")
    ap.add_argument("--model", default=None, help="RCV model folder (default: the shipped model)")
    ap.add_argument("--catalogue", default=None, help="catalogue YAML (default pipelines/categories.yaml)")
    ap.add_argument("--iou", type=float, default=0.5)
    ap.add_argument("--json", action="store_true", help="print JSON instead of the table")
    a = ap.parse_args(argv)
    root = Path(a.root)
    names = a.only or labelled_captures(root)
    import contextlib

    with contextlib.redirect_stdout(sys.stderr):      # the detectors' own messages stay off --json's stdout
        res = evaluate(names, a.model, a.catalogue, a.iou, root)
    print(json.dumps(res, indent=1) if a.json else table(res))


if __name__ == "__main__":
    main()
