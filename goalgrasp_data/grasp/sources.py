"""Box sources for grasp generation: where each object's 3D box and points come from.

``rcv`` (default): the RCV detector (``goalgrasp_data.rcv``), from the RGB-D capture alone.
``gt``: the synthetic ground truth (isolates grasp quality from detection). ``visible``: the
non-learned baseline, the smallest yaw box around the object's visible points extended down to
the table (what occlusion costs without RCV).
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

BOX_SOURCES = ("rcv", "gt", "visible")
__all__ = ["BOX_SOURCES", "MIN_VISIBLE_POINTS", "object_points_table", "objects_from_rcv", "objects_from_scene",
           "table_from_cam_of"]
def objects_from_rcv(scene: Scene, model=None, conf: float | None = None,
                     target=None) -> tuple[list[ObjectInput], np.ndarray, dict]:
    """Objects from RCV (the default source): boxes, classes, confidences and points from the
    model folder ``model`` (an ``RCVModel``, a path, or None for the shipped default). Detections
    that could not be lifted to 3D are listed in ``skipped`` with their reason.
    ``target`` (a class name or an object id) runs RCV's mode 2 (``rcv.detect.detect_target``):
    only the target's front boxes are lifted; the other objects come as neighbour boxes
    (``ObjectInput.neighbour``, ids after the front boxes') for its filters, and the front boxes
    mode 2 leaves alone are not listed in ``skipped``."""
    from goalgrasp_data.rcv.detect import RCVModel, detect_scene, detect_target

    model = model if isinstance(model, RCVModel) else RCVModel(model)
    T = table_from_cam_of(scene)
    if target is None:
        dets, neighbours = detect_scene(scene, model, T, conf=conf), []
    else:
        dets, neighbours = detect_target(scene, model, T, target, conf=conf)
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


def objects_from_scene(scene: Scene, source: str = "gt", model=None,
                       target=None) -> tuple[list[ObjectInput], np.ndarray, dict]:
    """The scene's objects as ``ObjectInput`` from box source ``source``; also ``table_from_cam``.
    ``target`` (mode 2, a class name or an object id) lets ``rcv`` lift only what that target's
    grasps need (``objects_from_rcv``); the other sources ignore it (their boxes cost nothing).

    Both sources need the instance mask (points per object); ``gt`` needs ``gt.json``. Objects
    with fewer than ``MIN_VISIBLE_POINTS`` visible points get no ``visible`` box (they are left out
    and listed in the returned ``skipped`` {object_id: reason}, as a detector would miss them).
    """
    if source not in BOX_SOURCES:
        raise ValueError(f"unknown box source {source!r}; use one of {BOX_SOURCES}")
    if source == "rcv":
        return objects_from_rcv(scene, model, target=target)
    if scene.gt is None or scene.instance_mask is None:
        raise CaptureError(scene.name or "scene", f"--boxes {source} needs gt.json and mask.png (a synthetic "
                           "scene or a labelled capture)")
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
