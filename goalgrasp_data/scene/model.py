"""Typed containers for a tabletop RGB-D scene.

Frames (docs/frames.md): ``cam`` is the OpenCV camera frame (x right, y down, z forward);
``table`` is gravity-aligned, z up, origin on the table plane; ``obj`` is an object's own frame.
All lengths in metres. Transforms are (4, 4) float64 named ``a_from_b``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from goalgrasp_data.geometry.box3d import Box3D
from goalgrasp_data.geometry.transforms import check_rigid, invert_rigid


class ShapeClass(StrEnum):
    """The paper's seven shape classes, each with its own grasp generator."""

    BOX = "box"
    SPHERE = "sphere"
    CYLINDER = "cylinder"
    CONTAINER = "container"
    CURVED = "curved"
    TOOL = "tool"
    RING = "ring"


@dataclass(frozen=True)
class Camera:
    """A pinhole RGB-D camera with registered colour and depth.

    K : (3, 3) float64 intrinsics in pixels (fx, fy, cx, cy; pixel centres at integer coordinates).
    width, height : image size in pixels. depth_scale : depth-PNG units per metre (1000 = mm).
    table_from_cam : (4, 4) float64 rigid transform, cam frame -> table frame, or None when the
    capture is not calibrated (then estimate it with ``geometry.estimate_table_from_cam``).
    base_from_cam : optional (4, 4) robot base <- cam extrinsic (hand-eye calibration).
    """

    K: np.ndarray
    width: int
    height: int
    depth_scale: float = 1000.0
    table_from_cam: np.ndarray | None = None
    base_from_cam: np.ndarray | None = None

    def __post_init__(self):
        K = np.asarray(self.K, dtype=np.float64)
        problems = []
        if K.shape != (3, 3):
            problems.append(f"K must be 3x3, got shape {K.shape}")
        elif not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            problems.append(f"K must have finite, positive focal lengths, got fx={K[0, 0]}, fy={K[1, 1]}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            problems.append(f"image size must be positive, got {self.width}x{self.height}")
        elif K.shape == (3, 3) and not (0 <= K[0, 2] <= self.width and 0 <= K[1, 2] <= self.height):
            problems.append(f"principal point ({K[0, 2]:.1f}, {K[1, 2]:.1f}) lies outside the "
                            f"{self.width}x{self.height} image: intrinsics do not fit the image")
        if not float(self.depth_scale) > 0:
            problems.append(f"depth_scale must be > 0 (units per metre), got {self.depth_scale}")
        if problems:
            raise ValueError("; ".join(problems))
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "depth_scale", float(self.depth_scale))
        for name in ("table_from_cam", "base_from_cam"):
            T = getattr(self, name)
            if T is not None:
                object.__setattr__(self, name, check_rigid(T, name))

    @property
    def cam_from_table(self) -> np.ndarray:
        if self.table_from_cam is None:
            raise ValueError("camera has no table_from_cam; estimate it first")
        return invert_rigid(self.table_from_cam)

    @property
    def gravity_cam(self) -> np.ndarray:
        """Unit gravity direction (3,) in the cam frame: ``cam_from_table[:3,:3] @ [0, 0, -1]``."""
        return self.cam_from_table[:3, :3] @ np.array([0.0, 0.0, -1.0])

    def with_table(self, table_from_cam: np.ndarray) -> "Camera":
        return Camera(self.K, self.width, self.height, self.depth_scale, table_from_cam, self.base_from_cam)


@dataclass(frozen=True)
class ObjectGT:
    """Ground truth of one object (synthetic scenes, or hand-made truth of a real capture).

    object_id : value of this object in the instance mask (1, 2, ...; 0 is background).
    category, shape_class : catalogue names (``pipelines/categories.yaml``).
    box_table : amodal Box3D in the table frame, yaw-only (one axis is table +z).
    table_from_obj : (4, 4) pose of the mesh frame in the table frame.
    mesh : path of the mesh file relative to the capture folder (PLY, metres, obj frame) or None.
    visible_fraction : visible pixels / pixels the object would cover unoccluded, in [0, 1].
    """

    object_id: int
    category: str
    shape_class: ShapeClass
    box_table: Box3D
    table_from_obj: np.ndarray
    mesh: str | None = None
    visible_fraction: float = 1.0
    visible_px: int = 0
    amodal_px: int = 0

    def box_cam(self, cam_from_table: np.ndarray) -> Box3D:
        """The amodal box in the camera frame."""
        return self.box_table.transformed(cam_from_table)


@dataclass(frozen=True)
class SceneGT:
    """Ground truth of a scene: its objects and, for synthetic scenes, how it was made."""

    objects: tuple[ObjectGT, ...]
    mix: str | None = None            # single | multi | occluded
    seed: int | None = None
    index: int | None = None
    target_id: int | None = None      # the half-hidden object of an occluded scene
    extra: dict = field(default_factory=dict)

    def by_id(self, object_id: int) -> ObjectGT:
        for o in self.objects:
            if o.object_id == object_id:
                return o
        raise KeyError(f"no object with id {object_id}; ids are {[o.object_id for o in self.objects]}")


@dataclass(frozen=True)
class Scene:
    """One RGB-D capture.

    rgb : (H, W, 3) uint8. depth : (H, W) float32 z-depth in metres, 0 = no reading.
    camera : Camera. instance_mask : optional (H, W) int32, 0 = background, k = object id k.
    gt : optional SceneGT. name : a label for messages (usually the folder name).
    workspace : optional ``scene.workspace.Workspace``, the capture's own (``workspace.json`` /
    ``workspace_mask.png``, or a synthetic scene's); None = the whole scene.
    """

    rgb: np.ndarray
    depth: np.ndarray
    camera: Camera
    instance_mask: np.ndarray | None = None
    gt: SceneGT | None = None
    name: str = ""
    workspace: object | None = None

    def __post_init__(self):
        H, W = self.camera.height, self.camera.width
        problems = []
        if self.rgb.shape != (H, W, 3) or self.rgb.dtype != np.uint8:
            problems.append(f"rgb must be ({H}, {W}, 3) uint8, got {self.rgb.shape} {self.rgb.dtype}")
        if self.depth.shape != (H, W) or self.depth.dtype != np.float32:
            problems.append(f"depth must be ({H}, {W}) float32 metres, got {self.depth.shape} {self.depth.dtype}")
        if self.instance_mask is not None and self.instance_mask.shape != (H, W):
            problems.append(f"instance_mask must be ({H}, {W}), got {self.instance_mask.shape}")
        if problems:
            raise ValueError(f"scene {self.name!r}: " + "; ".join(problems))
