"""Cross-view orthographic projections of points, with the pixel <-> metre map both ways.

Two views per object frustum (DESIGN.md, RCV step 3), both from the table frame (z up, metres):

* ``top``: looking down gravity (along -z). Image u (right) is the camera's right direction
  projected onto the table, ``r``; image v (down) is ``-f``, where ``f`` is the camera's
  forward direction projected onto the table: far things are at the top of the image, as in
  the camera image. Depth (along the viewing direction) is ``-z``.
* ``side``: looking horizontally, perpendicular to the camera's forward direction, along
  ``-r`` (from the scene's right). Image u is ``f`` (farther from the camera is to the right),
  image v is ``-z`` (down is down). Depth is ``-r``.

A view is a canvas of ``width x height`` pixels at a fixed metric scale ``scale_m`` (metres per
pixel) centred on ``center_table``; pixel centres at integer coordinates; the canvas centre is
at ``((width - 1) / 2, (height - 1) / 2)``. ``table_to_px`` and ``px_to_table`` are exact
inverses. Rendering is a z-buffer over splatted points: the point nearest the viewer wins each
pixel; ties break on the point's coordinates and colour, so the image does not depend on the
order of the points.

Colour (documented choice): the point's RGB times a depth cue, ``0.55 + 0.45 (1 - s)`` with
``s`` in [0, 1] the point's depth across the view's points (nearest brightest), so shape reads
in the image as well as colour. Empty pixels are black.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from goalgrasp_data.geometry.box3d import Box3D, box_corners, canonical_yaw_box

VIEWS = ("top", "side")


def view_axes(table_from_cam: np.ndarray) -> dict[str, np.ndarray]:
    """Rows (u axis, v axis, depth axis) of each view, (3, 3) float64 in the table frame.

    ``f`` is the camera's optical axis projected onto the table (the camera's -y if it looks
    straight down), ``r = f x z``; see the module docstring.
    """
    T = np.asarray(table_from_cam, dtype=np.float64)
    z = np.array([0.0, 0.0, 1.0])
    f = T[:3, 2].copy()
    f[2] = 0.0
    if np.linalg.norm(f) < 1e-6:
        f = -T[:3, 1].copy()
        f[2] = 0.0
    f /= np.linalg.norm(f)
    r = np.cross(f, z)
    return {"top": np.stack([r, -f, -z]), "side": np.stack([f, -z, -r])}


@dataclass(frozen=True)
class OrthoView:
    """An orthographic canvas. axes : (3, 3) rows (u, v, depth) unit vectors in the table frame.
    center_table : (3,) metres, the table point at the canvas centre. scale_m : metres per pixel.
    width, height : pixels. name : "top" or "side"."""

    name: str
    axes: np.ndarray
    center_table: np.ndarray
    scale_m: float
    width: int
    height: int

    @property
    def center_px(self) -> np.ndarray:
        return np.array([(self.width - 1) / 2.0, (self.height - 1) / 2.0])

    def table_to_px(self, points_table: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points (n, 3) metres, table frame -> ``uv (n, 2)`` float pixels and ``depth (n,)``
        metres along the viewing direction (relative to the canvas centre; smaller is nearer)."""
        q = (np.asarray(points_table, dtype=np.float64).reshape(-1, 3) - self.center_table) @ self.axes.T
        return q[:, :2] / self.scale_m + self.center_px, q[:, 2]

    def px_to_table(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Inverse of ``table_to_px``: ``uv (n, 2)`` pixels and ``depth (n,)`` metres -> (n, 3)."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        q = np.concatenate([(uv - self.center_px) * self.scale_m, np.asarray(depth, float).reshape(-1, 1)], 1)
        return q @ self.axes + self.center_table


def views_for_points(points_table: np.ndarray, table_from_cam: np.ndarray, scale_m: float = 0.002,
                     size_px: int = 256, center_table: np.ndarray | None = None) -> dict[str, OrthoView]:
    """The top and side views of a point set: fixed ``scale_m`` and a ``size_px`` square canvas,
    centred on ``center_table`` (default: the centre of the points' bounds), so one pixel is always
    the same size in metres (0.002 m x 256 px covers 0.51 m)."""
    P = np.asarray(points_table, dtype=np.float64).reshape(-1, 3)
    if center_table is None:
        if len(P) == 0:
            raise ValueError("views_for_points: no points and no center_table")
        center_table = 0.5 * (P.min(0) + P.max(0))
    axes = view_axes(table_from_cam)
    return {n: OrthoView(n, axes[n], np.asarray(center_table, float), float(scale_m), int(size_px), int(size_px))
            for n in VIEWS}


@dataclass(frozen=True)
class CrossView:
    """A rendered view: image (H, W, 3) uint8, depth (H, W) float32 metres along the view
    (nan where empty), index (H, W) int64 of the winning point (-1 where empty), and the view."""

    image: np.ndarray
    depth: np.ndarray
    index: np.ndarray
    view: OrthoView


def render_view(points_table: np.ndarray, colours: np.ndarray, view: OrthoView, splat: int = 2) -> CrossView:
    """Z-buffer render of points (n, 3) metres (table frame) with colours (n, 3) uint8 into
    ``view``. Each point covers a ``splat x splat`` block of pixels; the nearest point along the
    viewing direction wins each pixel (exact ties: the least coordinates, then colour). Vectorised:
    one ``np.minimum.at`` over all (point, pixel) pairs."""
    P = np.asarray(points_table, dtype=np.float64).reshape(-1, 3)
    C = np.asarray(colours).reshape(-1, 3)
    if len(C) != len(P):
        raise ValueError(f"colours has {len(C)} rows for {len(P)} points")
    H, W = view.height, view.width
    image = np.zeros((H, W, 3), np.uint8)
    depth = np.full((H, W), np.nan, np.float32)
    index = np.full((H, W), -1, np.int64)
    if len(P) == 0:
        return CrossView(image, depth, index, view)
    uv, d = view.table_to_px(P)
    base = np.floor(uv + 0.5 - (splat - 1) / 2.0).astype(np.int64)          # top-left of each splat
    U = base[:, :1] + np.repeat(np.arange(splat), splat)[None]               # (n, s^2) pixel columns
    V = base[:, 1:] + np.tile(np.arange(splat), splat)[None]                 # (n, s^2) pixel rows
    ok = (U >= 0) & (U < W) & (V >= 0) & (V < H) & np.isfinite(d)[:, None]
    flat = (V * W + U)[ok]
    pid = np.broadcast_to(np.arange(len(P))[:, None], U.shape)[ok]
    # nearest first: each pixel's least depth by one unbuffered minimum (no sort); exact depth ties
    # at a pixel, rare, are then broken by the points' own coordinates and colour, so the image
    # does not depend on the order of the points
    dp = d[pid]
    least = np.full(H * W, np.inf)
    np.minimum.at(least, flat, dp)
    at = np.flatnonzero(dp == least[flat])                      # entries at their pixel's least depth
    n_at = np.bincount(flat[at], minlength=H * W)
    one = n_at[flat[at]] == 1
    win_px, win_pt = flat[at[one]], pid[at[one]]
    if not one.all():
        tie = at[~one]
        q, px = pid[tie], flat[tie]
        sub = np.lexsort((C[q, 2], C[q, 1], C[q, 0], P[q, 2], P[q, 1], P[q, 0], px))
        head = np.ones(len(sub), bool)
        head[1:] = px[sub][1:] != px[sub][:-1]
        win_px, win_pt = np.concatenate([win_px, px[sub][head]]), np.concatenate([win_pt, q[sub][head]])
    if len(d) > 1 and np.ptp(d) > 0:
        s = (d - d.min()) / np.ptp(d)
    else:
        s = np.zeros(len(d))
    cue = (0.55 + 0.45 * (1.0 - s))[win_pt, None]
    image.reshape(-1, 3)[win_px] = np.clip(C[win_pt] * cue + 0.5, 0, 255).astype(np.uint8)
    depth.reshape(-1)[win_px] = d[win_pt]
    index.reshape(-1)[win_px] = win_pt
    return CrossView(image, depth, index, view)


def box_to_view_aabb(box_table: Box3D, view: OrthoView) -> np.ndarray:
    """Axis-aligned 2D box ``[u_min, v_min, u_max, v_max]`` (pixels) of a 3D box's 8 corners in
    ``view`` (the amodal label of the box in that view)."""
    uv, _ = view.table_to_px(box_corners(box_table.center[None], box_table.size[None], box_table.R[None])[0])
    return np.concatenate([uv.min(0), uv.max(0)])


def box_to_view_obb(box_table: Box3D, view: OrthoView) -> np.ndarray:
    """Oriented 2D box ``[cu, cv, w, h, angle]`` of a yaw-only box in the top view: centre and
    sizes in pixels (w along the box's x axis), ``angle`` in radians from the image u axis towards
    the image v axis (``atan2`` of the box x axis's (v, u) components)."""
    if view.name != "top":
        raise ValueError("oriented boxes are defined for the top view only")
    uv, _ = view.table_to_px(box_table.center[None])
    ax = view.axes[:2] @ box_table.R[:, 0]                                   # box x in (u, v)
    ang = float(np.arctan2(ax[1], ax[0]))
    return np.array([uv[0, 0], uv[0, 1], box_table.size[0] / view.scale_m, box_table.size[1] / view.scale_m, ang])


def lift_boxes(top_obbs: np.ndarray, side_aabbs: np.ndarray, top: OrthoView, side: OrthoView,
               table_snap_m: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``lift_box`` for n (top, side) pairs at once: ``top_obbs (n, 5)`` and ``side_aabbs (n, 4)``
    pixels -> ``centers (n, 3)``, ``sizes (n, 3)`` metres and ``yaws (n,)`` radians, table frame
    (not canonicalised: size 0 lies along the top box's own axis)."""
    t = np.asarray(top_obbs, dtype=np.float64).reshape(-1, 5)
    sa = np.asarray(side_aabbs, dtype=np.float64).reshape(-1, 4)
    c_top = top.px_to_table(t[:, :2], np.zeros(len(t)))
    z0 = side.px_to_table(sa[:, [0, 1]], np.zeros(len(sa)))[:, 2]
    z1 = side.px_to_table(sa[:, [0, 3]], np.zeros(len(sa)))[:, 2]
    z_lo, z_hi = np.minimum(z0, z1), np.maximum(z0, z1)
    if table_snap_m > 0:
        z_lo = np.where(z_lo < table_snap_m, 0.0, z_lo)
    dir_table = np.stack([np.cos(t[:, 4]), np.sin(t[:, 4])], 1) @ top.axes[:2]    # box x in the table frame
    yaws = np.arctan2(dir_table[:, 1], dir_table[:, 0])
    centers = np.stack([c_top[:, 0], c_top[:, 1], 0.5 * (z_lo + z_hi)], 1)
    sizes = np.stack([t[:, 2] * top.scale_m, t[:, 3] * top.scale_m, z_hi - z_lo], 1)
    return centers, sizes, yaws


def lift_box(top_obb: np.ndarray, side_aabb: np.ndarray, top: OrthoView, side: OrthoView,
             table_snap_m: float = 0.0) -> Box3D:
    """RCV's lift: the footprint and yaw from the top view's oriented box ``[cu, cv, w, h,
    angle]`` and the height from the side view's box ``[u0, v0, u1, v1]`` (its v range is the
    z range). With ``table_snap_m`` > 0 a bottom within that height of the table (z = 0) is put
    on it: tabletop objects rest on the table. Returns a yaw-only Box3D, table frame, canonical."""
    c, s, y = lift_boxes(top_obb, side_aabb, top, side, table_snap_m)
    return canonical_yaw_box(c[0], s[0, :2], s[0, 2], float(y[0]))
