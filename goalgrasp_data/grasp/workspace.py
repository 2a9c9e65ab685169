"""Objects and grasps within a workspace (``scene.workspace``).

Boxes come from the points inside the workspace only (``rcv.workspace`` for RCV; the other box
sources read the capture with no depth outside it). An object whose box centre lies outside is
no target and gets no grasps, but stays an obstacle: it becomes a neighbour box
(``ObjectInput.neighbour``) for the other objects' Eq. 5 and gripper filters, and is listed as
skipped with the reason. Grasps whose grasp point lies outside are removed. The table plane and
the observed-geometry checks (``grasp.observed``) keep using all the capture's points, so a
robot arm or a bin wall outside the workspace still rejects the grasps that would hit it.
Boxes and points in the table frame, grasps in the camera frame, metres.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from goalgrasp_data.grasp.scene import SceneGrasps
from goalgrasp_data.grasp.sources import objects_from_rcv, objects_from_scene, table_from_cam_of
from goalgrasp_data.scene.workspace import Workspace, restrict_scene

OUTSIDE = "outside the workspace"


def objects_in_workspace(scene, ws: Workspace | None, source: str = "gt", model=None, boxes_file=None,
                         categories=None, target=None):
    """``grasp.sources.objects_from_scene`` within ``ws`` (None: the whole scene): returns
    ``(objects, table_from_cam (4, 4) fitted to all points, skipped {object_id: reason})``;
    objects outside come back as neighbours (obstacles only)."""
    if ws is None:
        return objects_from_scene(scene, source, model, boxes_file, categories, target=target)
    T = table_from_cam_of(scene)
    if source == "rcv":
        return objects_from_rcv(scene, model, target=target, workspace=ws)
    inner = restrict_scene(scene, ws, T)
    objs, _, skipped = objects_from_scene(inner, source, model, boxes_file, categories, target=target)
    K = scene.camera.K
    centres = np.array([o.box_table.center for o in objs], float).reshape(-1, 3)
    inside = ws.points_inside(centres, T, K)
    out = []
    for o, ok in zip(objs, inside, strict=True):
        if ok or o.neighbour:
            out.append(o)
            continue
        out.append(replace(o, neighbour=True, points_table=None))
        c = ", ".join(f"{x:.3f}" for x in o.box_table.center)
        skipped[o.object_id] = f"{o.category}: {OUTSIDE} (box centre {c} m, table frame): an obstacle only"
    if scene.gt is not None:                       # gt objects left out for want of points inside
        gt_out = {g.object_id: g for g in scene.gt.objects
                  if not ws.points_inside(g.box_table.center[None], T, K)[0]}
        for oid in list(skipped):
            if oid in gt_out and not skipped[oid].startswith(f"{gt_out[oid].category}: {OUTSIDE}"):
                skipped[oid] = f"{gt_out[oid].category}: {OUTSIDE} (no points inside it)"
    return out, T, skipped


def grasps_in_workspace(res: SceneGrasps, ws: Workspace | None, table_from_cam: np.ndarray,
                        K: np.ndarray) -> tuple[SceneGrasps, int]:
    """``res`` without the grasps whose grasp point ``T`` (camera frame) lies outside ``ws``
    (``table_from_cam`` (4, 4), ``K`` the intrinsics for a mask), offsets recomputed; also how
    many were removed. Vectorised over grasps."""
    g = res.grasps
    if ws is None or len(g) == 0:
        return res, 0
    from goalgrasp_data.geometry.transforms import transform_points

    keep = ws.points_inside(transform_points(np.asarray(table_from_cam, float), g.T), table_from_cam, K)
    if keep.all():
        return res, 0
    per = np.repeat(np.arange(len(res.objects)), np.diff(res.offsets))
    counts = np.bincount(per[keep], minlength=len(res.objects))
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return SceneGrasps(g.select(np.flatnonzero(keep)), offsets, res.objects), int((~keep).sum())
