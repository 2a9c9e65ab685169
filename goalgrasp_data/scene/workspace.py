"""The workspace of a capture: where objects, boxes and grasps may be (layout:
``schemas/capture/README.md``, schema ``capture/workspace.v1``).

A workspace is a crop box in the table frame (``box_min`` / ``box_max`` (3,) metres, z up, origin on
the table; a coordinate may be unbounded), a mask image over the capture's pixels (nonzero =
inside), or both (then a point must be inside both). Everything outside it is clutter for the
boxes and the grasps (a robot arm, a bin's walls, the floor behind the table) but stays an
obstacle: callers use all observed points for the table plane and the collision checks.

Where a workspace comes from (``resolve_workspace``): ``--workspace FILE`` on the command line
wins over a pipeline's ``workspace:``, which wins over the capture's own (``workspace.json`` /
``workspace_mask.png`` in the capture folder, or ``Scene.workspace`` of a synthetic scene);
``none`` switches the capture's own off.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from goalgrasp_data.errors import CaptureError, ConfigError

WORKSPACE_JSON = "workspace.json"
WORKSPACE_MASK = "workspace_mask.png"
WORKSPACE_SCHEMA_VERSION = "1.0.0"
#: ``--workspace none`` / ``workspace: none``: ignore the capture's own workspace
NO_WORKSPACE = "none"


@dataclass(frozen=True, eq=False)
class Workspace:
    """A workspace. ``box_min`` / ``box_max`` (3,) float64 metres in the table frame (-inf / +inf
    where unbounded) or None; ``mask`` (H, W) bool over the capture's pixels (True = inside) or
    None; ``origin`` where it came from (for messages and records)."""

    box_min: np.ndarray | None = None
    box_max: np.ndarray | None = None
    mask: np.ndarray | None = None
    origin: str = ""

    @property
    def has_box(self) -> bool:
        return self.box_min is not None

    def check_size(self, width: int, height: int) -> None:
        """Refuse a mask of another size than the capture's (``width`` x ``height`` pixels)."""
        if self.mask is not None and self.mask.shape != (height, width):
            raise CaptureError(self.origin or WORKSPACE_MASK,
                               f"workspace mask is {self.mask.shape[1]}x{self.mask.shape[0]} but the capture's "
                               f"image is {width}x{height}; draw the mask over this capture's rgb image")

    def points_inside(self, points_table: np.ndarray, table_from_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
        """(n,) bool: which points (n, 3, table frame, metres) lie in the workspace: inside the
        crop box, and where the mask is given, projecting (``K``, ``table_from_cam`` (4, 4)) onto a
        mask pixel that is inside (a point projecting outside the image is outside). Vectorised."""
        P = np.asarray(points_table, dtype=np.float64).reshape(-1, 3)
        ok = np.all(np.isfinite(P), axis=1)
        if self.has_box:
            ok &= np.all((P >= self.box_min) & (P <= self.box_max), axis=1)
        if self.mask is not None and ok.any():
            from goalgrasp_data.geometry.transforms import invert_rigid

            cam_from_table = invert_rigid(np.asarray(table_from_cam, dtype=np.float64))
            pc = P[ok] @ cam_from_table[:3, :3].T + cam_from_table[:3, 3]
            z = pc[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                uv = pc @ np.asarray(K, dtype=np.float64).T
                u, v = uv[:, 0] / z, uv[:, 1] / z
            H, W = self.mask.shape
            ui, vi = np.round(np.nan_to_num(u, nan=-1.0, posinf=-1.0, neginf=-1.0)), \
                np.round(np.nan_to_num(v, nan=-1.0, posinf=-1.0, neginf=-1.0))
            inimg = (z > 0) & (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
            m = np.zeros(len(pc), bool)
            m[inimg] = self.mask[vi[inimg].astype(int), ui[inimg].astype(int)]
            ok[np.flatnonzero(ok)] = m
        return ok

    def pixels_inside(self, depth: np.ndarray, K: np.ndarray, table_from_cam: np.ndarray) -> np.ndarray:
        """(H, W) bool: the depth pixels (z-depth metres, 0 = no reading) whose point is in the
        workspace: inside the mask and, where the pixel has a reading, its point (camera frame ->
        table frame by ``table_from_cam``) inside the crop box. Vectorised over pixels."""
        H, W = depth.shape
        inside = np.ones((H, W), bool) if self.mask is None else self.mask.copy()
        if self.has_box:
            from goalgrasp_data.geometry.pointcloud import backproject
            from goalgrasp_data.geometry.transforms import transform_points

            pts, px = backproject(depth, K)
            if len(pts):
                P = transform_points(np.asarray(table_from_cam, dtype=np.float64), pts)
                out = ~np.all((P >= self.box_min) & (P <= self.box_max), axis=1)
                inside[px[out, 1], px[out, 0]] = False
        return inside

    def to_record(self) -> dict:
        """JSON-able summary for a dataset record: the box (metres, table frame; null where
        unbounded), the mask's share of pixels inside and its sha256, and where it came from."""
        box = None
        if self.has_box:
            box = {k: [None if not np.isfinite(x) else float(x) for x in v]
                   for k, v in (("min", self.box_min), ("max", self.box_max))}
        mask = None
        if self.mask is not None:
            m = np.ascontiguousarray(self.mask.astype(np.uint8))
            mask = {"width": int(m.shape[1]), "height": int(m.shape[0]), "inside_share": float(m.mean()),
                    "sha256": hashlib.sha256(m.tobytes()).hexdigest()}
        return {"box_table": box, "mask": mask, "origin": Path(self.origin).name if self.origin else ""}


def _box_from(d, path) -> tuple[np.ndarray, np.ndarray]:
    if not isinstance(d, dict) or set(d) - {"min", "max"} or not {"min", "max"} <= set(d):
        raise CaptureError(path, "box_table must be an object with min and max, each [x, y, z] metres in the "
                                 "table frame (null for an unbounded coordinate)")
    out = []
    for key in ("min", "max"):
        v = d[key]
        if not isinstance(v, list) or len(v) != 3:
            raise CaptureError(path, f"box_table.{key} must be [x, y, z] metres, got {v!r}")
        row = []
        for i, x in enumerate(v):
            if x is None:
                row.append(-np.inf if key == "min" else np.inf)
            elif isinstance(x, bool) or not isinstance(x, (int, float)) or not np.isfinite(x):
                raise CaptureError(path, f"box_table.{key}[{i}] ({'xyz'[i]}) must be a finite number of metres "
                                         f"or null (unbounded), got {x!r}")
            else:
                row.append(float(x))
        out.append(np.array(row))
    lo, hi = out
    bad = [f"{'xyz'[i]}: min {lo[i]:g} >= max {hi[i]:g}" for i in range(3) if not lo[i] < hi[i]]
    if bad:
        raise CaptureError(path, "box_table: each min must be below its max (" + "; ".join(bad) + ")")
    return lo, hi


def read_mask(path: str | Path, size: tuple[int, int] | None = None) -> np.ndarray:
    """A workspace mask PNG as (H, W) bool (nonzero = inside; a colour image is inside where any
    channel is nonzero). ``size`` (width, height), if given, must match."""
    from goalgrasp_data.safe_read import read_image

    path = Path(path)
    if not path.is_file():
        what = "is not a regular file (a FIFO, device or link to nothing)" if os.path.lexists(path) else "is missing"
        raise CaptureError(path, f"workspace mask file {what}; give an 8-bit PNG, nonzero = inside")
    m = read_image(path, what="workspace mask")     # any bytes in the path; size checked from the header
    if m is None:
        raise CaptureError(path, "workspace mask cannot be decoded as an image (write an 8-bit PNG, nonzero = inside)")
    if m.ndim == 3:
        m = m.any(axis=2)
    m = m != 0
    if size is not None and (m.shape[1], m.shape[0]) != tuple(size):
        raise CaptureError(path, f"workspace mask is {m.shape[1]}x{m.shape[0]} but the capture's image is "
                                 f"{size[0]}x{size[1]}; draw the mask over this capture's rgb image")
    if not m.any():
        raise CaptureError(path, "workspace mask is zero everywhere: nothing would be inside (nonzero = inside)")
    return m


def workspace_from_dict(d, path, size: tuple[int, int] | None = None) -> Workspace:
    """A workspace from the content of a ``workspace.json`` (schema ``capture/workspace.v1``) or a
    pipeline's ``workspace:`` mapping; ``path`` names it in errors and anchors a relative ``mask``."""
    from goalgrasp_data.schemas import validate_json

    path = Path(path)
    if not isinstance(d, dict):
        raise CaptureError(path, f"a workspace must be a JSON object with box_table and/or mask, got "
                                 f"{type(d).__name__}")
    if "box_table" in d and d["box_table"] is not None:
        lo, hi = _box_from(d["box_table"], path)          # first: its messages name the coordinate
    else:
        lo = hi = None
    if lo is None and not d.get("mask"):
        raise CaptureError(path, "a workspace needs box_table (table frame, metres) and/or mask (a PNG beside it)")
    problems = validate_json(d, "capture/workspace.v1")
    if problems:
        raise CaptureError(path, "does not match schema capture/workspace.v1: " + "; ".join(problems))
    mask = None
    if d.get("mask"):
        mp = Path(d["mask"])
        mask = read_mask(mp if mp.is_absolute() else path.parent / mp, size)
    return Workspace(lo, hi, mask, str(path))


def read_workspace(path: str | Path, size: tuple[int, int] | None = None) -> Workspace:
    """A workspace file: a ``workspace.json`` (box and/or mask, schema ``capture/workspace.v1``)
    or a mask image itself (``.png``, nonzero = inside). ``size`` (width, height) checks a mask."""
    from goalgrasp_data.config_io import load_json_file

    path = Path(path)
    if not path.is_file():
        raise CaptureError(path, "workspace file is missing (give a workspace.json or a mask PNG)")
    if path.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"):
        return Workspace(mask=read_mask(path, size), origin=str(path))
    try:
        d = load_json_file(path)
    except ConfigError as e:
        raise CaptureError(path, str(e).removeprefix(f"{path}: ")) from None
    return workspace_from_dict(d, path, size)


def capture_workspace(folder: str | Path, size: tuple[int, int] | None = None) -> Workspace | None:
    """The capture's own workspace: its ``workspace.json`` and/or ``workspace_mask.png`` (both:
    a point must be inside both), or None when it has neither."""
    folder = Path(folder)
    js, mk = folder / WORKSPACE_JSON, folder / WORKSPACE_MASK
    ws = read_workspace(js, size) if js.is_file() else None
    if mk.is_file() and not (ws is not None and ws.mask is not None):
        m = read_mask(mk, size)
        ws = Workspace(mask=m, origin=str(mk)) if ws is None else replace(ws, mask=m)
    return ws


def workspace_to_json(ws: Workspace) -> dict:
    """``workspace.json`` content of a box workspace (the mask, if any, is written beside it)."""
    d = {"schema_version": WORKSPACE_SCHEMA_VERSION}
    if ws.has_box:
        d["box_table"] = {k: [None if not np.isfinite(x) else float(x) for x in v]
                          for k, v in (("min", ws.box_min), ("max", ws.box_max))}
    if ws.mask is not None:
        d["mask"] = WORKSPACE_MASK
    return d


def resolve_workspace(scene, given=None, pipeline=None) -> Workspace | None:
    """The workspace that holds for ``scene``: ``given`` (the command line's ``--workspace``: a
    path, a Workspace or ``"none"``) wins over ``pipeline`` (the pipeline's), which wins over the
    scene's own (``scene.workspace``). ``"none"`` means no workspace at all. A mask of another
    size than the scene's image is refused."""
    for w in (given, pipeline):
        if w is None:
            continue
        if isinstance(w, str) and w == NO_WORKSPACE:
            return None
        ws = w if isinstance(w, Workspace) else read_workspace(w, (scene.camera.width, scene.camera.height))
        ws.check_size(scene.camera.width, scene.camera.height)
        return ws
    ws = getattr(scene, "workspace", None)
    if ws is not None:
        ws.check_size(scene.camera.width, scene.camera.height)
    return ws


def restrict_scene(scene, ws: Workspace | None, table_from_cam: np.ndarray):
    """``scene`` with no depth reading outside the workspace (those pixels set to 0, as if the
    sensor saw nothing there) and ``table_from_cam`` (4, 4) as its camera's plane, so the stages
    that make boxes never see those points and do not fit the plane again to what is left. The
    scene itself (all its points) is what obstacle checks use. ``ws`` None: ``scene`` as it is."""
    if ws is None:
        return scene
    inside = ws.pixels_inside(scene.depth, scene.camera.K, table_from_cam)
    depth = np.where(inside, scene.depth, np.float32(0.0)).astype(np.float32)
    return replace(scene, depth=depth, camera=scene.camera.with_table(np.asarray(table_from_cam, float)))
