"""Cross-view projections for the labelling tool, lifted boxes and model pre-labels.

The tool walks one object through RCV's recursion (DESIGN.md, RCV) exactly as training and
inference do (``rcv.labels``): level 1 renders the top and side views of the front box's frustum;
the boxes drawn there lift to a 3D box; level k > 1 renders the views around that box (grown by
``GROW_M``). Frames: points and boxes in the table frame (z up), metres; view pixels as in
``rcv.crossview``; image pixels (u, v) = (column, row).
"""

from __future__ import annotations

import base64
import threading
from collections import OrderedDict
from pathlib import Path

import numpy as np

from goalgrasp_data.errors import GGDataError
from goalgrasp_data.geometry.box3d import EDGES, Box3D, box_corners
from goalgrasp_data.geometry.pointcloud import project_points
from goalgrasp_data.geometry.transforms import invert_rigid, transform_points
from goalgrasp_data.rcv.crossview import box_to_view_aabb, box_to_view_obb
from goalgrasp_data.rcv.labels import (LEVELS, frustum_points, level_views, levels_for_box, lift_level,
                                       render_from_record, view_record)

MIN_POINTS = 10


class LabelInputError(GGDataError, ValueError):
    """A request the projections cannot answer (too few points, a level without its boxes)."""


def png_data_url(image_rgb: np.ndarray) -> str:
    """An RGB uint8 image as a ``data:image/png;base64,...`` URL (fast PNG level)."""
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image_rgb[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 1])
    return "data:image/png;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def wireframe_px(box: Box3D, K: np.ndarray, cam_from_table: np.ndarray) -> dict | None:
    """A table-frame box (metres) projected into the image: ``corners`` (8, 2) pixels in
    ``CORNER_SIGNS`` order and ``edges`` (12, 2) index pairs; None if a corner is behind the camera."""
    cor = box_corners(box.center[None], box.size[None], box.R[None])[0]
    uv, z = project_points(transform_points(cam_from_table, cor), K)
    if np.any(z <= 0):
        return None
    return {"corners": np.round(uv, 2).tolist(), "edges": EDGES.tolist()}


def box_json(box: Box3D) -> dict:
    d = box.to_dict()
    return {k: np.round(np.asarray(v, float), 6).tolist() for k, v in d.items()}


#: flying pixels: a point with fewer than ``FLYING_MIN`` points (itself included) in the 3 x 3 x 3
#: cells of ``FLYING_CELL_M`` around its own is one of the sparse streaks a real sensor leaves
#: along the rays between an object's edge and what is behind it (a surface seen at 0.5-1 m holds
#: tens to hundreds there; measured on tests/data/real, this drops 1.5-4 % of a frustum's points,
#: 98-99 % the same ones as a 5 mm ball with at least 10 points)
FLYING_CELL_M = 0.0035
FLYING_MIN = 16
#: points of other objects, or outside the current box, keep this share of their colour
DIM = 0.3


def flying_points(points: np.ndarray) -> np.ndarray:
    """(n,) bool: the flying pixels among points (n, 3) metres (``FLYING_MIN`` in the 27 cells of
    ``FLYING_CELL_M`` around each point's cell). Vectorised: the occupied cells sorted once, each
    neighbour offset looked up with ``searchsorted``. For the cross views shown to the user only:
    training and the saved view records use every point."""
    P = np.asarray(points, float).reshape(-1, 3)
    if len(P) == 0:
        return np.zeros(0, bool)
    q = np.floor(P / FLYING_CELL_M).astype(np.int64)
    q -= q.min(0) - 1
    n = int(q.max()) + 2
    key = (q[:, 0] * n + q[:, 1]) * n + q[:, 2]
    cells, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    near = np.zeros(len(cells), np.int64)
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                k = cells + (dx * n + dy) * n + dz
                j = np.minimum(np.searchsorted(cells, k), len(cells) - 1)
                near += np.where(cells[j] == k, cnt[j], 0)
    return near[inv.ravel()] < FLYING_MIN


def display_points(scene, front, table_from_cam: np.ndarray, others=(), current: Box3D | None = None):
    """The frustum points the user sees (``rcv.labels.frustum_points`` less the flying pixels,
    ``flying_points``): (n, 3) table frame, metres, and colours (n, 3) uint8, those of other
    objects (inside a box of ``others``, outside ``current``) or outside ``current`` (the box of
    the level before) dimmed to ``DIM``."""
    from goalgrasp_data.geometry.box3d import points_in_boxes

    pts, cols, normals = frustum_normals(scene, np.asarray(front, float), table_from_cam)
    keep = ~flying_points(pts)
    pts, cols, normals = pts[keep], cols[keep].astype(np.float32), normals[keep]
    dim = np.zeros(len(pts), bool)
    if others:
        C, S, R = (np.stack(x) for x in zip(*[(b.center, b.size, b.R) for b in others], strict=True))
        dim |= points_in_boxes(pts, C, S, R, margin=0.003).any(axis=1)
    if current is not None:
        inside = points_in_boxes(pts, [current.center], [current.size], [current.R], margin=0.003)[:, 0]
        dim = (dim & ~inside) | ~inside
    cols[dim] *= DIM
    return pts, cols.astype(np.uint8), normals


def frustum_normals(scene, front, table_from_cam: np.ndarray):
    """``rcv.labels.frustum_points`` (the same points, in the same order: (n, 3) table frame,
    metres, and colours (n, 3) uint8) with each point's surface normal (n, 3), unit, turned to
    face the camera, from its depth neighbours (NaN where a neighbour has no depth)."""
    from goalgrasp_data.geometry.pointcloud import backproject
    from goalgrasp_data.rcv.labels import TABLE_CLEAR_M

    u0, v0, u1, v1 = [int(round(x)) for x in front]
    m = np.zeros(scene.depth.shape, bool)
    m[max(v0, 0):v1 + 1, max(u0, 0):u1 + 1] = True
    pts, px = backproject(scene.depth, scene.camera.K, mask=m)
    pts = transform_points(table_from_cam, pts)
    G = np.full(scene.depth.shape + (3,), np.nan)
    G[px[:, 1], px[:, 0]] = pts
    H, W = scene.depth.shape
    u, v = px[:, 0], px[:, 1]
    du = G[v, np.minimum(u + 1, W - 1)] - G[v, np.maximum(u - 1, 0)]
    dv = G[np.minimum(v + 1, H - 1), u] - G[np.maximum(v - 1, 0), u]
    n = np.cross(du, dv)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    to_cam = np.asarray(table_from_cam, float)[:3, 3] - pts
    n *= np.where(np.einsum("ij,ij->i", n, to_cam) < 0, -1.0, 1.0)[:, None]
    keep = pts[:, 2] >= TABLE_CLEAR_M
    return pts[keep], scene.rgb[px[keep, 1], px[keep, 0]], n[keep]


#: a surface the side view sees from behind (its normal at least this far from the viewer, as a
#: cosine) is one the camera saw from its other side: its print would read mirrored, so it is dimmed
BACK_COS = -0.25
BACK_DIM = 0.45


def photo_turn(top_view, K: np.ndarray, cam_from_table: np.ndarray) -> int:
    """Quarter turns (0-3, clockwise on screen) that bring the top view's "up" nearest to "up" in
    the photo: 0 for a camera looking across the table (far is up in both); a camera looking
    nearly straight down sees the table turned, by up to 180°."""
    c = np.asarray(top_view.center_table, float)
    step = 0.01
    pts = np.stack([c, c + [step, 0, 0], c + [0, step, 0]])
    uv, z = project_points(transform_points(cam_from_table, pts), K)
    if np.any(z <= 0):
        return 0
    J = np.stack([uv[1] - uv[0], uv[2] - uv[0]], axis=1) / step        # image px per table metre (x, y)
    try:
        t = np.linalg.solve(J, [0.0, -1.0])                          # table direction of photo-up
    except np.linalg.LinAlgError:
        return 0
    t = np.r_[t / max(np.linalg.norm(t), 1e-12), 0.0]
    w, _ = top_view.table_to_px(np.stack([c, c + 0.01 * t]))
    d = w[1] - w[0]
    phi = np.arctan2(d[1], d[0])                                     # where photo-up points in the view
    turn = (-np.pi / 2 - phi) % (2 * np.pi)                          # the screen turn that puts it up
    return int(np.round(turn / (np.pi / 2))) % 4


def next_level(scene, table_from_cam: np.ndarray, front, levels: list[dict], others=()) -> dict:
    """What the tool shows after a front box (``[u0, v0, u1, v1]`` px) and ``levels`` (records
    already labelled, in order): the lifted box of the last level (table frame, metres) with its
    wireframe in the image, and, while fewer than ``LEVELS`` are labelled, the next level's view
    record, its top and side images (PNG data URLs) with the pixel extent of their points
    (``[u0, v0, u1, v1]``, for zooming), and the previous box projected into them as a starting point (top: ``[cu, cv, w, h, angle]``, side: ``[u0, v0, u1, v1]``).
    The images shown leave out flying pixels and dim the points of ``others`` (the 3D boxes of
    the other labelled objects) and those outside the previous level's box (``display_points``),
    and, in the side view, the surfaces it sees from behind (``BACK_COS``: mirrored print);
    ``turn.top`` is the quarter turns that match the top view to the photo (``photo_turn``)."""
    front = np.asarray(front, float)
    pts, cols = frustum_points(scene, front, table_from_cam)
    if len(pts) < MIN_POINTS:
        raise LabelInputError(f"the box {np.round(front).astype(int).tolist()} holds {len(pts)} valid depth points above "
                              f"the table (need {MIN_POINTS}); draw it around an object")
    cam_from_table = invert_rigid(table_from_cam)
    prev = lift_level(levels[-1], table_from_cam) if levels else None
    out = {"level": len(levels) + 1, "levels": LEVELS, "n_frustum_points": int(len(pts)), "done": len(levels) >= LEVELS,
           "box_table": box_json(prev) if prev is not None else None,
           "wireframe": wireframe_px(prev, scene.camera.K, cam_from_table) if prev is not None else None}
    if out["done"]:
        return out
    kept, _, views = level_views(pts, cols, table_from_cam, prev)
    if views is None or len(kept) == 0:
        raise LabelInputError(f"no points left inside the level {len(levels)} box: redraw that level's boxes")
    out["n_points"] = int(len(kept))
    out["view"] = view_record(views, prev)
    dp, dc, dn = display_points(scene, front, table_from_cam, others, prev)
    shown = render_from_record(dp, dc, table_from_cam, out["view"])        # the same canvases, cleaner
    toward = -views["side"].view.axes[2]                                   # from the points to the side viewer
    back = np.einsum("ij,j->i", np.nan_to_num(dn), toward) < BACK_COS
    if back.any():                                                         # seen from behind: dimmed
        sc = dc.astype(np.float32)
        sc[back] *= BACK_DIM
        shown["side"] = render_from_record(dp, sc.astype(np.uint8), table_from_cam, out["view"])["side"]
    out["images"] = {k: png_data_url(v.image) for k, v in shown.items()}
    out["turn"] = {"top": photo_turn(views["top"].view, scene.camera.K, cam_from_table)}
    out["extent"] = {k: _extent(v.index >= 0) for k, v in views.items()}
    out["cues"] = view_cues(views["side"].view)
    if prev is not None:
        out["guess"] = {"top": np.round(box_to_view_obb(prev, views["top"].view), 3).tolist(),
                        "side": np.round(box_to_view_aabb(prev, views["side"].view), 3).tolist()}
    return out


#: length of the scale bar drawn in both cross views, metres
SCALE_BAR_M = 0.05


def view_cues(side_view) -> dict:
    """What the page draws over the cross views so the hidden extent is not guesswork: the
    table plane's line in the side view (``ground_v``, pixel row of table z = 0), where the
    camera is (``crossview``: the top view has far at the top, so the camera is below it; the
    side view has far to the right, so the camera is on its left), and a ``SCALE_BAR_M`` bar
    (``bar_px`` pixels at the views' ``scale_m`` metres per pixel; both views share the scale)."""
    c = np.asarray(side_view.center_table, float).copy()
    c[2] = 0.0
    uv, _ = side_view.table_to_px(c[None])
    return {"ground_v": round(float(uv[0, 1]), 3), "camera": {"top": "bottom", "side": "left"},
            "scale_m": float(side_view.scale_m), "bar_m": SCALE_BAR_M,
            "bar_px": round(SCALE_BAR_M / float(side_view.scale_m), 3)}


def _extent(filled: np.ndarray) -> list[int]:
    """``[u0, v0, u1, v1]`` of the filled pixels of a view (the whole canvas if none)."""
    rows, cols = np.flatnonzero(filled.any(1)), np.flatnonzero(filled.any(0))
    if len(rows) == 0:
        return [0, 0, filled.shape[1] - 1, filled.shape[0] - 1]
    return [int(cols[0]), int(rows[0]), int(cols[-1]), int(rows[-1])]


def final_box(table_from_cam: np.ndarray, obj: dict) -> Box3D | None:
    """The 3D box of a labelled object: its last level lifted (table frame, metres), or None."""
    return lift_level(obj["levels"][-1], table_from_cam) if obj.get("levels") else None


def label_category(det, classes) -> str:
    """The class a suggestion carries: the detection's class where it is one of the label
    ``classes``; else the shape class of its points by geometry alone, ``unknown:<shape_class>``
    (``rcv.passes.unknown``: the detector's own name for a blob no class explains), which the
    user turns into one of their classes with one key. ``classes`` None: every class is kept."""
    from goalgrasp_data.rcv.passes.unknown import shape_from_points, shape_of, unknown_name

    if classes is None or det.category in classes or shape_of(det.category) is not None:
        return det.category
    pts = det.points_table
    if det.box_table is None or pts is None or len(pts) < MIN_POINTS:
        return unknown_name("box")
    return unknown_name(shape_from_points(pts, det.box_table))


def suggestions(scene, table_from_cam: np.ndarray, model, min_score: float | None = None, progress=None,
                classes: list[str] | None = None) -> list[dict]:
    """Model pre-labels: RCV on the capture; each lifted detection scoring at least ``min_score``
    (default: the model's ``detect_conf``) becomes an object record with ``source = model``, its
    score (the front detection's confidence), class, front box, and the levels a person would draw
    if they agreed with the model's box (``levels_for_box``). Below the model's own proposal
    confidence (``PROPOSAL_CONF``) the point proposals run too, and the ``no_fragments`` pass is left
    out: a person judges every box lifted from points there (an object whose lower part is hidden
    behind another does not reach the table in its points, and that pass would drop it).
    ``classes``: the label classes; a detection of a model class outside them carries the shape
    class of its points instead (``label_category``), so a model trained on other classes still
    finds the objects. ``progress(step)`` is told what runs."""
    from goalgrasp_data.rcv.detect import PROPOSAL_CONF, detect_scene

    t = model.detect_conf if min_score is None else float(min_score)
    low = t <= PROPOSAL_CONF              # a person reviews each: every box lifted from points is shown,
    shapes = classes is not None and any(c not in classes for c in model.classes)
    dets = [d for d in detect_scene(scene, model, table_from_cam, conf=max(t, 1e-3), proposals=low,  # those
                                    without=("no_fragments",) if low else ())          # no_fragments drops too
            if d.box_table is not None and (d.confidence >= t or (shapes and _shown_blob(d)))]
    out = []
    for i, d in enumerate(dets):
        if progress:
            progress(f"levels of box {i + 1} of {len(dets)}")
        pts, cols = frustum_points(scene, d.front_box, table_from_cam)
        cat = label_category(d, classes)
        box = d.box_table
        if cat not in model.classes:          # a shape class: no class prior shaped the box, its points do
            box = points_box(pts, box)
        out.append({"category": cat, "source": "model", "score": round(float(d.confidence), 4),
                    "front": np.round(d.front_box, 2).tolist(),
                    "levels": levels_for_box(pts, cols, table_from_cam, box)})
    return out


#: a shape-class suggestion's box takes the frustum's points whose footprint is within this of
#: the detector's box (metres), at every height above the table
POINTS_BOX_GROW_M = 0.02


def points_box(points: np.ndarray, box: Box3D) -> Box3D:
    """The box of a shape-class suggestion (table frame, metres): fitted to the frustum's points
    (n, 3) that stand within ``POINTS_BOX_GROW_M`` of the detector's ``box`` footprint, from the
    table up (``rcv.passes.unknown.fit_blob_box``). A detector of other classes sizes its boxes
    by those classes (a mustard bottle's box cut at a jar's height); the points give the object's
    own extent. ``box`` itself where fewer than ``MIN_POINTS`` points are near it."""
    from goalgrasp_data.geometry.box3d import points_in_boxes
    from goalgrasp_data.rcv.passes.unknown import fit_blob_box

    tall = np.array([box.size[0], box.size[1], 10.0])                 # every height
    keep = points_in_boxes(points, [box.center], [tall], [box.R], margin=POINTS_BOX_GROW_M)[:, 0]
    if keep.sum() < MIN_POINTS:
        return box
    return fit_blob_box(points[keep])


#: a blob box (``rcv.passes.unknown``) shown as a shape-class suggestion at any threshold needs a
#: front box of at least this many pixels a side (smaller ones are depth fragments at the edges)
BLOB_MIN_PX = 24


def _shown_blob(d) -> bool:
    """Whether an ``unknown:`` blob box is suggested under a model of other classes whatever the
    threshold: the detector fitted it to points no class explains, which is what such a model
    finds of a user's objects."""
    b = np.asarray(d.front_box, float)
    return d.source == "blob" and min(b[2] - b[0], b[3] - b[1]) >= BLOB_MIN_PX


class SceneCache:
    """Read captures once: ``get(folder)`` -> (Scene, table_from_cam), keyed by the folder and its
    files' modification times, at most ``size`` scenes. Thread-safe."""

    def __init__(self, size: int = 8):
        self.size = size
        self._d: OrderedDict = OrderedDict()
        self._lock = threading.Lock()

    @staticmethod
    def _key(folder: Path):
        return (str(folder),) + tuple(p.stat().st_mtime_ns for p in sorted(folder.iterdir())
                                      if p.name in ("rgb.png", "rgb.jpg", "rgb.jpeg", "depth.png", "camera.json"))

    def get(self, folder: Path):
        from goalgrasp_data.scene.points import table_from_cam_of
        from goalgrasp_data.scene.capture_io import read_capture

        key = self._key(folder)
        with self._lock:
            if key in self._d:
                self._d.move_to_end(key)
                return self._d[key]
        scene = read_capture(folder)
        val = (scene, table_from_cam_of(scene))
        with self._lock:
            self._d[key] = val
            while len(self._d) > self.size:
                self._d.popitem(last=False)
        return val
