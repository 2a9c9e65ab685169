"""Pure numpy geometry: transforms, oriented boxes, point clouds, plane fitting.

Nothing here opens a file. Frames and units: ``docs/frames.md``.
"""

from goalgrasp_data.geometry.box3d import (
    Box3D,
    CORNER_SIGNS,
    box_corners,
    box_iou_3d,
    box_volume,
    boxes_overlap,
    stack_boxes,
    point_box_distance,
    points_in_boxes,
    yaw_box_from_points,
)
from goalgrasp_data.geometry.plane import estimate_table_from_cam, fit_plane_ransac
from goalgrasp_data.geometry.pointcloud import backproject, project_points
from goalgrasp_data.geometry.transforms import (
    check_rigid,
    invert_rigid,
    look_at_cam,
    rot_x,
    rot_y,
    rot_z,
    transform_points,
)

__all__ = [
    "Box3D", "CORNER_SIGNS", "box_corners", "box_iou_3d", "box_volume", "boxes_overlap", "stack_boxes", "point_box_distance",
    "points_in_boxes", "yaw_box_from_points", "estimate_table_from_cam", "fit_plane_ransac",
    "backproject", "project_points", "check_rigid", "invert_rigid", "look_at_cam", "rot_x",
    "rot_y", "rot_z", "transform_points",
]
