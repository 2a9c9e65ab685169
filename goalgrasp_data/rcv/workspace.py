"""RCV within a workspace (``scene.workspace``): boxes only from the points inside it.

The detectors run on the capture with no depth outside the workspace (``restrict_scene``), so no
frustum, cross view or point proposal holds a point from outside; a detection whose front box
holds no points inside, or whose lifted box's centre lies outside, loses its box with the reason
(``stop`` "outside the workspace: ..."), never silently. Boxes in the table frame, metres.
"""

from __future__ import annotations

import numpy as np

from goalgrasp_data.scene.workspace import Workspace, restrict_scene

#: the stop reason of a detection dropped for the workspace starts with this
OUTSIDE = "outside the workspace"


def mark_outside(dets: list, scene, inner, ws: Workspace, table_from_cam: np.ndarray) -> list:
    """Drop, with their reason, the detections (``rcv.detect.Detection``, table frame) that lie
    outside ``ws``: a lifted box whose centre is outside it, or a front box (pixels) that holds
    depth readings in ``scene`` but none in the restricted ``inner``. In place; returns ``dets``."""
    K = scene.camera.K
    for d in dets:
        if d.box_table is not None:
            if not ws.points_inside(d.box_table.center[None], table_from_cam, K)[0]:
                c = ", ".join(f"{x:.3f}" for x in d.box_table.center)
                d.stop = f"{OUTSIDE}: its box centre ({c}) m, table frame, is outside {_name(ws)}"
                d.box_table, d.points_table = None, None
            continue
        u0, v0, u1, v1 = (int(round(x)) for x in np.asarray(d.front_box, float))
        sl = (slice(max(v0, 0), max(v1 + 1, 0)), slice(max(u0, 0), max(u1 + 1, 0)))
        if (scene.depth[sl] > 0).any() and not (inner.depth[sl] > 0).any():
            d.stop = f"{OUTSIDE}: its 2D box holds no depth point inside {_name(ws)}"
    return dets


def _name(ws: Workspace) -> str:
    from pathlib import Path

    return f"the workspace ({Path(ws.origin).name})" if ws.origin else "the workspace"


def detect_in_workspace(scene, model, table_from_cam: np.ndarray, ws: Workspace | None, target=None,
                        conf: float | None = None, **kw):
    """``rcv.detect.detect_scene`` (``target`` None) or ``detect_target`` on the points of
    ``scene`` inside ``ws`` (``table_from_cam`` (4, 4) metres, fitted to all points beforehand),
    with the detections outside marked (``mark_outside``). Returns ``(detections, neighbours)``
    (neighbour boxes, table frame, mode 2 only; those outside the workspace are left out: the
    observed-geometry checks still see their points). ``ws`` None: no restriction."""
    from goalgrasp_data.rcv.detect import detect_scene, detect_target

    inner = restrict_scene(scene, ws, table_from_cam)
    if target is None:
        dets, nb = detect_scene(inner, model, table_from_cam, conf=conf, extent=ws is None, **kw), []
    else:
        dets, nb = detect_target(inner, model, table_from_cam, target, conf=conf, extent=ws is None, **kw)
    if ws is not None:
        mark_outside(dets, scene, inner, ws, table_from_cam)
        nb = [b for b in nb if ws.points_inside(b.center[None], table_from_cam, scene.camera.K)[0]]
    return dets, nb
