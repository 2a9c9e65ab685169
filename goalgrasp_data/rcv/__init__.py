"""Recursive Cross-View (RCV): 3D boxes from 2D detectors on the RGB image and on orthographic
cross-view projections of the points (DESIGN.md, "RCV").

This stage so far holds the cross-view projection (``crossview``): views with an exact
pixel <-> metre map, a vectorised z-buffer renderer, and the projection of 3D boxes into views
and their lifting back. Training, inference and evaluation build on it.
"""

from goalgrasp_data.rcv.crossview import (
    CrossView, OrthoView, box_to_view_aabb, box_to_view_obb, lift_box, render_view, view_axes, views_for_points,
)

__all__ = ["CrossView", "OrthoView", "box_to_view_aabb", "box_to_view_obb", "lift_box", "render_view",
           "view_axes", "views_for_points"]
