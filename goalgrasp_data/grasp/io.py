"""I/O edge of the grasp stage: the pipeline YAML and the ``.npz`` that ``gg-data grasps`` writes."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from goalgrasp_data.errors import ConfigError
from goalgrasp_data.grasp.generators import GraspConfig
from goalgrasp_data.grasp.gripper import GripperSpec
from goalgrasp_data.resources import data_dir

DEFAULT_GRASP_YAML = data_dir("pipelines") / "grasp.yaml"


def load_grasp_config(path: str | Path | None = None) -> tuple[GripperSpec, GraspConfig]:
    """Read ``gripper`` and ``grasp`` sections (``config_io.load_yaml_file``); unknown keys, values
    of the wrong type and out-of-range values are ``ConfigError`` naming the file and the field."""
    from goalgrasp_data.config_io import dataclass_kwargs, load_yaml_file

    path = Path(path) if path else DEFAULT_GRASP_YAML
    if not path.is_file():
        raise ConfigError(f"{path}: grasp config file is missing")
    data = load_yaml_file(path) or {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping with gripper and grasp sections, got {type(data).__name__}")
    unknown = set(data) - {"gripper", "grasp"}
    if unknown:
        raise ConfigError(f"{path}: unknown sections {sorted(map(str, unknown))}; expected gripper, grasp")
    gripper = GripperSpec.from_dict(data.get("gripper") or {}, where=f"{path}: gripper")
    kwargs = dataclass_kwargs(GraspConfig, data.get("grasp") or {}, where=f"{path}: grasp")
    try:
        return gripper, GraspConfig(**kwargs)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


def write_grasps_npz(path: str | Path, res, camera, source: str, table_from_cam: np.ndarray | None = None) -> Path:
    """Write a ``SceneGrasps`` atomically. Poses are ``cam_from_grasp`` (N, 4, 4), metres.

    The objects' boxes (``res.objects[j].box_table``, table frame) are stored in the OpenCV camera
    frame (``objects_box_center_cam`` metres, ``objects_box_R_cam`` cam_from_box rotation) through
    ``table_from_cam`` (4, 4, metres: the transform the grasps were generated with; default the
    calibrated ``camera.table_from_cam``), which is stored too (``table_from_cam``), so a reader
    maps the boxes back to the same table frame even when that transform was estimated.
    """
    from goalgrasp_data.geometry.transforms import invert_rigid

    path = Path(path)
    g = res.grasps
    T = table_from_cam if table_from_cam is not None else camera.table_from_cam
    if T is None:
        raise ValueError(f"{path}: no table_from_cam to store the boxes in the camera frame with; pass the "
                         "transform the grasps were generated with")
    T = np.asarray(T, float)
    cam_from_table = invert_rigid(T)
    boxes = [o.box_table.transformed(cam_from_table) for o in res.objects]
    arrays = dict(
        poses=g.poses, width=g.width, depth=g.depth, kind=g.kind,
        score=g.extra.get("score", np.zeros(len(g))), stability=g.extra.get("stability", np.zeros(len(g))),
        d1=g.extra.get("d1", np.zeros(len(g))), d2=g.extra.get("d2", np.zeros(len(g))),
        filter_bits=g.extra.get("filter_bits", np.zeros(len(g), np.uint8)),
        object_id=g.extra.get("object_id", np.zeros(len(g), np.int32)),
        object_offsets=res.offsets,
        objects_id=np.array([o.object_id for o in res.objects], np.int32),
        objects_category=np.array([o.category for o in res.objects], dtype="U32"),
        objects_confidence=np.array([o.confidence for o in res.objects]),
        objects_box_center_cam=np.array([b.center for b in boxes]).reshape(-1, 3),
        objects_box_size=np.array([b.size for b in boxes]).reshape(-1, 3),
        objects_box_R_cam=np.array([b.R for b in boxes]).reshape(-1, 3, 3),
        table_from_cam=T, box_source=np.array(source), frame=np.array("cam"),
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)
    return path


def to_graspnet_rows(grasps, height_m: float = 0.02) -> np.ndarray:
    """GraspNet-1Billion rows (n, 17) float32 ``[score, width, height, depth, R (9, row-major),
    T (3), object_id]`` from a GraspSet in the camera frame (graspnetAPI ``GraspGroup`` layout)."""
    n = len(grasps)
    rows = np.zeros((n, 17), np.float32)
    rows[:, 0] = grasps.extra.get("score", np.ones(n))
    rows[:, 1] = grasps.width
    rows[:, 2] = height_m
    rows[:, 3] = grasps.depth
    rows[:, 4:13] = grasps.R.reshape(n, 9)
    rows[:, 13:16] = grasps.T
    rows[:, 16] = grasps.extra.get("object_id", np.full(n, -1))
    return rows
