"""A capture's points where the stages need them: the table frame of a capture and one
object's visible points. Below the box sources (grasp) and RCV, which both use it.

All points are metres; ``table_from_cam`` (4, 4) maps the OpenCV camera frame to the
gravity-aligned table frame (z up, origin on the table plane)."""

from __future__ import annotations

import numpy as np

from goalgrasp_data.geometry.plane import estimate_table_from_cam, up_of_camera
from goalgrasp_data.geometry.pointcloud import backproject
from goalgrasp_data.geometry.transforms import transform_points
from goalgrasp_data.scene.model import Scene

#: an object needs this many visible points for a visible-points box or an RCV evaluation match
MIN_VISIBLE_POINTS = 30


def table_from_cam_of(scene: Scene, seed: int = 0, crop=None) -> np.ndarray:
    """The scene's ``table_from_cam`` (4, 4, metres): the camera's own if it has one (a given
    plane always wins; refused when it puts the camera under its table), else the supporting
    plane fitted to the depth image's points (camera frame; ``crop`` = (lo (3,), hi (3,))
    camera-frame metres keeps only the workspace's points; the up direction of the camera's
    ``base_from_cam``, if any, levels it), see ``estimate_table_from_cam``."""
    from goalgrasp_data.errors import GeometryError
    from goalgrasp_data.scene.plane_view import check_camera_above

    where = scene.name or "capture"
    if scene.camera.table_from_cam is not None:
        return check_camera_above(scene.camera.table_from_cam, f"{where}: table_from_cam")
    pts, _ = backproject(scene.depth, scene.camera.K, stride=2)
    try:
        return estimate_table_from_cam(pts, np.random.default_rng(seed), crop=crop, up=up_of_camera(scene.camera))
    except GeometryError as e:
        raise GeometryError(f"{where}: {e}") from None


def object_points_table(scene: Scene, object_id: int, table_from_cam: np.ndarray) -> np.ndarray:
    """Visible points (n, 3) of one object, table frame, metres, from the instance mask and depth."""
    pts, _ = backproject(scene.depth, scene.camera.K, mask=scene.instance_mask == object_id)
    return transform_points(table_from_cam, pts)
