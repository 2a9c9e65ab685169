"""Box sources for grasp generation: where each object's 3D box and points come from.

``rcv`` (default): the RCV detector (``goalgrasp_data.rcv``), from the RGB-D capture alone.
``gt``: the synthetic ground truth (isolates grasp quality from detection). ``visible``: the
non-learned baseline, the smallest yaw box around the object's visible points extended down to
the table (what occlusion costs without RCV). ``visible-fit``: the same box completed by RCV's
geometry, no network (``objects_from_visible``): what perfect instance masks and classes give
without RCV's cross views. ``labels`` / ``file``: the boxes of a file, a
labeller's ``labels.json`` or the ``boxes.json`` of ``gg-data rcv detect`` (detect once, fix by
hand, generate).
All boxes and points are in the table frame (z up), metres.
"""

from __future__ import annotations

import numpy as np

from goalgrasp_data.errors import CaptureError
from goalgrasp_data.geometry.box3d import yaw_box_from_points
from goalgrasp_data.grasp.scene import ObjectInput
from goalgrasp_data.scene.model import Scene
# re-exported: they live below both this stage and RCV
from goalgrasp_data.scene.points import MIN_VISIBLE_POINTS, object_points_table, table_from_cam_of

BOX_SOURCES = ("rcv", "gt", "visible", "visible-fit")
#: box sources that need an RCV model (``rcv``: the detector; ``visible-fit``: its class priors)
MODEL_SOURCES = ("rcv", "visible-fit")
#: box sources read from a file: a labels.json, or any boxes file (``objects_from_boxes_file``)
FILE_SOURCES = ("labels", "file")
__all__ = ["BOX_SOURCES", "FILE_SOURCES", "MIN_VISIBLE_POINTS", "MODEL_SOURCES", "object_points_table",
           "objects_from_boxes_file", "objects_from_rcv", "objects_from_scene", "objects_from_visible",
           "read_boxes_file", "table_from_cam_of"]


def objects_from_rcv(scene: Scene, model=None, conf: float | None = None,
                     target=None, workspace=None) -> tuple[list[ObjectInput], np.ndarray, dict]:
    """Objects from RCV (the default source): boxes, classes, confidences and points from the
    model folder ``model`` (an ``RCVModel``, a path, or None for the shipped default). Detections
    that could not be lifted to 3D are listed in ``skipped`` with their reason.
    ``target`` (a class name or an object id) runs RCV's mode 2 (``rcv.detect.detect_target``):
    only the target's front boxes are lifted; the other objects come as neighbour boxes
    (``ObjectInput.neighbour``, ids after the front boxes') for its filters, and the front boxes
    mode 2 leaves alone are not listed in ``skipped``. ``workspace`` (``scene.workspace.Workspace``):
    boxes only from the points inside it, detections outside skipped (``rcv.workspace``)."""
    from goalgrasp_data.rcv.detect import RCVModel
    from goalgrasp_data.rcv.workspace import detect_in_workspace

    model = model if isinstance(model, RCVModel) else RCVModel(model)
    T = table_from_cam_of(scene)
    dets, neighbours = detect_in_workspace(scene, model, T, workspace, target=target, conf=conf)
    out, skipped = [], {}
    for i, d in enumerate(dets):
        if d.stop.startswith("not lifted: mode 2"):
            continue
        if d.box_table is None or not np.all(d.box_table.size > 0):
            skipped[i + 1] = f"{d.category}: {d.stop}"
            continue
        out.append(ObjectInput(d.box_table, d.category, d.confidence, d.points_table, i + 1))
    for j, b in enumerate(neighbours):
        if np.all(b.size > 0):
            out.append(ObjectInput(b, "", 1.0, None, len(dets) + j + 1, neighbour=True))
    return out, T, skipped


def objects_from_scene(scene: Scene, source: str = "gt", model=None, boxes_file=None,
                       categories=None, target=None) -> tuple[list[ObjectInput], np.ndarray, dict]:
    """The scene's objects as ``ObjectInput`` from box source ``source``; also ``table_from_cam``.
    ``target`` (mode 2, a class name or an object id) lets ``rcv`` lift only what that target's
    grasps need (``objects_from_rcv``); the other sources ignore it (their boxes cost nothing).

    ``source`` ``labels`` or ``file`` reads the boxes of ``boxes_file`` (a labels.json or the
    boxes.json of ``gg-data rcv detect``: ``objects_from_boxes_file``; ``categories`` the known
    class names).

    ``gt``, ``visible`` and ``visible-fit`` need ``gt.json`` and the instance mask (points per
    object; ``visible-fit`` also ``model``, see ``objects_from_visible``). Objects with fewer than
    ``MIN_VISIBLE_POINTS`` visible points get no ``visible`` box (they are left out
    and listed in the returned ``skipped`` {object_id: reason}, as a detector would miss them).
    """
    if source in FILE_SOURCES:
        if boxes_file is None:
            raise ValueError(f"box source {source!r} needs a boxes file")
        return objects_from_boxes_file(scene, boxes_file, categories)
    if source not in BOX_SOURCES:
        raise ValueError(f"unknown box source {source!r}; use one of {BOX_SOURCES + FILE_SOURCES}")
    if source == "rcv":
        return objects_from_rcv(scene, model, target=target)
    if scene.gt is None or scene.instance_mask is None:
        raise CaptureError(scene.name or "scene", f"--boxes {source} needs gt.json and mask.png (a synthetic "
                           "scene or a labelled capture)")
    if source == "visible-fit":
        return objects_from_visible(scene, model)
    table_from_cam = table_from_cam_of(scene)
    out, skipped = [], {}
    for o in scene.gt.objects:
        pts = object_points_table(scene, o.object_id, table_from_cam)
        if source == "gt":
            out.append(ObjectInput(o.box_table, o.category, 1.0, pts, o.object_id))
        elif len(pts) >= MIN_VISIBLE_POINTS:
            out.append(ObjectInput(yaw_box_from_points(pts, z_min=0.0), o.category, 1.0, pts, o.object_id))
        else:
            skipped[o.object_id] = f"{o.category}: only {len(pts)} visible points (< {MIN_VISIBLE_POINTS})"
    return out, table_from_cam, skipped


def objects_from_visible(scene: Scene, model=None) -> tuple[list[ObjectInput], np.ndarray, dict]:
    """Box source ``visible-fit``: each ground-truth object's visible points (the instance mask)
    boxed as ``visible`` does (the smallest yaw box, down to the table), then completed by the
    geometry RCV's boxes get after lifting, with the object's own class: a side shorter than the
    class's mean grows where the camera cannot see (``rcv.detect.complete_to_class``), and bars,
    box footprints and round bodies are fitted to the points (``rcv.detect.fit_round_bodies``).
    No network runs; ``model`` (an ``RCVModel``, a path, or None for the shipped one) gives the
    class priors (sizes, shape kinds). Boxes and points in the table frame (z up), metres; also
    ``table_from_cam`` (4, 4) and ``skipped`` {object_id: reason} as ``objects_from_scene``.
    On seeds 101 / 202 / 303 (docs/eval_grasps.md) it scores below RCV's boxes: the cross views
    see more of a half-hidden object than its visible points do."""
    from goalgrasp_data.rcv.detect import Detection, RCVModel, complete_to_class, fit_round_bodies

    model = model if isinstance(model, RCVModel) else RCVModel(model)
    table_from_cam = table_from_cam_of(scene)
    dets, ids, skipped = [], [], {}
    for o in scene.gt.objects:
        pts = object_points_table(scene, o.object_id, table_from_cam)
        if len(pts) < MIN_VISIBLE_POINTS:
            skipped[o.object_id] = f"{o.category}: only {len(pts)} visible points (< {MIN_VISIBLE_POINTS})"
            continue
        box = complete_to_class(yaw_box_from_points(pts, z_min=0.0), o.category, model, scene, table_from_cam)
        dets.append(Detection(o.category, 1.0, np.zeros(4), box, pts))
        ids.append(o.object_id)
    fit_round_bodies(dets, model, scene, table_from_cam, merge_bars=False)   # the masks tell the objects apart
    out = [ObjectInput(d.box_table, d.category, 1.0, d.points_table, oid) for d, oid in zip(dets, ids, strict=True)]
    return out, table_from_cam, skipped


#: box-file kinds ``objects_from_boxes_file`` reads
BOXES_FILE_KINDS = ("rcv-detect", "labels")
#: a box's points are the scene points within this margin (metres) of it, as RCV takes them
BOX_POINTS_MARGIN = 0.005


def _box_of(path, i: int, oid, d, key: str):
    from goalgrasp_data.geometry.box3d import Box3D

    if not isinstance(d, dict) or not {"center", "size", "R"} <= set(d):
        raise CaptureError(path, f"objects[{i}] (id {oid}): {key} must be an object with center (3), size (3) "
                                 "and R (3x3) in metres")
    try:
        b = Box3D(d["center"], d["size"], d["R"])
    except (ValueError, TypeError) as e:
        raise CaptureError(path, f"objects[{i}] (id {oid}): {key}: {e}") from None
    if not np.all(b.size > 0):
        raise CaptureError(path, f"objects[{i}] (id {oid}): {key} size must be > 0 metres, got {b.size.tolist()}")
    return b


def read_boxes_file(path, table_from_cam: np.ndarray, categories=None) -> tuple[list[tuple], dict, str]:
    """The 3D boxes of a boxes file, in the table frame of ``table_from_cam`` (4, 4, metres, the
    transform the grasps are made with). Returns ``([(object_id, category, confidence, Box3D table
    frame)], skipped {object_id: reason}, kind)``.

    Two kinds, told apart by their content:

    * ``rcv-detect``: the ``boxes.json`` of ``gg-data rcv detect`` (``rcv.detect.detections_to_json``):
      per object ``box_cam`` (OpenCV camera frame) and/or ``box_table`` (the file's own
      ``table_from_cam`` frame), ``category``, ``confidence``. ``box_cam`` is taken into our table
      frame; a ``box_table`` alone goes through the file's ``table_from_cam``. When both are given
      they must agree (within 1 mm / 0.1 degree): after a hand edit of one, delete the other. Objects
      without a box (RCV could not lift them) are skipped with their ``stop`` reason.
    * ``labels``: a labeller's ``labels.json`` (``rcv.labels.read_labels_json``): per object its lifted
      ``box_table`` (the labeller's table frame, which is the capture's ``table_from_cam`` or the
      same plane estimate, ``scene.points.table_from_cam_of``), confidence 1 (``score`` for a
      model pre-label). Objects not lifted to 3D yet are skipped.

    ``categories``, if given, is the list of known class names: another category is an error.
    Every problem is a ``CaptureError`` naming the file and the object.
    """
    from pathlib import Path

    from goalgrasp_data.config_io import load_json_file
    from goalgrasp_data.errors import ConfigError
    from goalgrasp_data.geometry.transforms import invert_rigid
    from goalgrasp_data.synth.catalogue import unknown_category

    path = Path(path)
    if not path.is_file():
        raise CaptureError(path, "boxes file is missing")
    try:
        doc = load_json_file(path)
    except ConfigError as e:
        raise CaptureError(path, str(e).removeprefix(f"{path}: ")) from None
    if not isinstance(doc, dict) or not isinstance(doc.get("objects"), list):
        raise CaptureError(path, "not a boxes file: expected the boxes.json of `gg-data rcv detect` or a labels.json "
                                 "of `gg-data label` (a JSON object with an objects list)")
    T = np.asarray(table_from_cam, float)
    if "image" in doc:                                          # a labeller's labels.json
        from goalgrasp_data.rcv.labels import read_labels_json

        doc, kind = read_labels_json(path), "labels"
    else:
        kind = "rcv-detect"
        file_T = doc.get("table_from_cam")
        if file_T is not None:
            try:
                file_T = np.asarray(file_T, float)
                ok = file_T.shape == (4, 4) and np.all(np.isfinite(file_T))
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise CaptureError(path, "table_from_cam must be a finite 4x4 matrix (metres)")
    out, skipped, seen = [], {}, set()
    for i, o in enumerate(doc["objects"]):
        if not isinstance(o, dict):
            raise CaptureError(path, f"objects[{i}] must be an object, got {type(o).__name__}")
        oid = o.get("id", i + 1)
        if isinstance(oid, bool) or not isinstance(oid, int) or oid < 1:
            raise CaptureError(path, f"objects[{i}]: id must be a positive integer, got {oid!r}")
        if oid in seen:
            raise CaptureError(path, f"objects[{i}]: id {oid} is used twice")
        seen.add(oid)
        cat = o.get("category")
        if not isinstance(cat, str) or not cat:
            raise CaptureError(path, f"objects[{i}] (id {oid}): category must be a class name, got {cat!r}")
        if categories is not None and cat not in categories and unknown_category(cat) is None:
            raise CaptureError(path, f"objects[{i}] (id {oid}): category {cat!r} is not in the catalogue "
                                     f"({', '.join(categories)}); pass the catalogue that has it (--catalogue FILE)")
        conf = o.get("confidence", o.get("score", 1.0)) if kind == "rcv-detect" else \
            (o.get("score", 1.0) if o.get("source") == "model" else 1.0)
        if isinstance(conf, bool) or not isinstance(conf, (int, float)) or not 0.0 <= conf <= 1.0:
            raise CaptureError(path, f"objects[{i}] (id {oid}): confidence must be a number in [0, 1], got {conf!r}")
        if kind == "labels":
            if "box_table" not in o:
                skipped[oid] = f"{cat}: no lifted 3D box in the labels (draw its top and side views in gg-data label)"
                continue
            box = _box_of(path, i, oid, o["box_table"], "box_table")
        else:
            cam = _box_of(path, i, oid, o["box_cam"], "box_cam") if "box_cam" in o else None
            tab = _box_of(path, i, oid, o["box_table"], "box_table") if "box_table" in o else None
            if tab is not None and file_T is None and cam is None:
                raise CaptureError(path, f"objects[{i}] (id {oid}): box_table needs the file's table_from_cam; "
                                         "give it, or give box_cam (camera frame)")
            tab_cam = tab.transformed(invert_rigid(file_T)) if tab is not None and file_T is not None else None
            if cam is not None and tab_cam is not None:
                dc = float(np.abs(cam.center - tab_cam.center).max())
                dR = float(np.degrees(np.arccos(np.clip((np.trace(cam.R.T @ tab_cam.R) - 1) / 2, -1, 1))))
                if dc > 1e-3 or dR > 0.1 or np.abs(cam.size - tab_cam.size).max() > 1e-3:
                    raise CaptureError(path, f"objects[{i}] (id {oid}): box_cam and box_table disagree (centres "
                                             f"{dc * 1000:.1f} mm, rotations {dR:.2f} deg apart); after editing one, "
                                             "delete the other")
            cam = cam if cam is not None else tab_cam
            if cam is None:
                skipped[oid] = f"{cat}: {o.get('stop') or 'no box'}"
                continue
            box = cam.transformed(T)
        out.append((oid, cat, float(conf), box))
    return out, skipped, kind


def objects_from_boxes_file(scene: Scene, path, categories=None) -> tuple[list[ObjectInput], np.ndarray, dict]:
    """Objects from a boxes file (``read_boxes_file``: ``gg-data rcv detect``'s ``boxes.json``, or a
    ``labels.json``), with each box's points: the capture's depth points (table frame, metres)
    within ``BOX_POINTS_MARGIN`` of the box and at least ``rcv.labels.TABLE_CLEAR_M`` above the
    table, as RCV takes them. Also ``table_from_cam`` (4, 4:
    the capture's, else the plane estimate of ``table_from_cam_of``) and ``skipped``
    {object_id: reason} for the file's objects that have no box."""
    from goalgrasp_data.geometry.box3d import points_in_boxes, stack_boxes
    from goalgrasp_data.geometry.pointcloud import backproject
    from goalgrasp_data.geometry.transforms import transform_points

    T = table_from_cam_of(scene)
    rows, skipped, _ = read_boxes_file(path, T, categories)
    if not rows:
        return [], T, skipped
    from goalgrasp_data.rcv.labels import TABLE_CLEAR_M

    pts, _ = backproject(scene.depth, scene.camera.K)
    pts = transform_points(T, pts)
    pts = pts[pts[:, 2] >= TABLE_CLEAR_M]              # as RCV: the table's own points are no object's
    inside = points_in_boxes(pts, *stack_boxes([r[3] for r in rows]), margin=BOX_POINTS_MARGIN)   # (n, m)
    out = [ObjectInput(box, cat, conf, pts[inside[:, j]], oid) for j, (oid, cat, conf, box) in enumerate(rows)]
    return out, T, skipped
