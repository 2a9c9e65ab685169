"""Parallel-jaw gripper model (default: UFactory xArm Gripper) and its collision geometry.

Grasp frame (DESIGN.md, GraspNet convention): origin ``T`` = the grasp point on the object
surface; X approach (into the object), Y closing (finger motion), Z = X x Y. The fingertips reach
``T + depth * X``; the fingers' inner faces are ``width / 2`` either side of the X-Z plane.
All lengths in metres.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from goalgrasp_data.errors import ConfigError


@dataclass(frozen=True)
class GripperSpec:
    """Gripper dimensions, metres.

    stroke_m : (min, max) opening. The xArm Gripper opens 0-84 mm (UFactory datasheet).
    w_max_m : largest usable grasp width (Eq. 4); 80 mm leaves a 4 mm margin on the stroke.
    finger_depth_m : ``gd``, the deepest the fingertips go past the grasp point (Alg. 1).
    finger_length_m : finger length from the palm face to the tip (>= finger_depth_m).
    finger_width_m : finger extent along Z. finger_thickness_m : finger extent along Y.
    palm_depth_m, palm_height_m : palm box extents along X and Z; its Y extent spans the open
    fingers. height_m : GraspNet's grasp "height" field (0.02 in graspnetAPI).
    Finger and palm sizes are approximate measurements of the xArm Gripper, rounded up.
    """

    name: str = "xarm_gripper"
    stroke_m: tuple[float, float] = (0.0, 0.084)
    w_max_m: float = 0.080
    finger_depth_m: float = 0.03
    finger_length_m: float = 0.05
    finger_width_m: float = 0.02
    finger_thickness_m: float = 0.01
    palm_depth_m: float = 0.03
    palm_height_m: float = 0.06
    height_m: float = 0.02

    def __post_init__(self):
        problems = []
        lo, hi = self.stroke_m
        if not 0 <= lo < hi:
            problems.append(f"stroke_m must be (min, max) with 0 <= min < max, got {self.stroke_m}")
        if not 0 < self.w_max_m <= hi:
            problems.append(f"w_max_m must be in (0, stroke max {hi}], got {self.w_max_m}")
        for f in ("finger_depth_m", "finger_length_m", "finger_width_m", "finger_thickness_m",
                  "palm_depth_m", "palm_height_m", "height_m"):
            if not getattr(self, f) > 0:
                problems.append(f"{f} must be > 0 metres, got {getattr(self, f)}")
        if self.finger_length_m < self.finger_depth_m:
            problems.append("finger_length_m must be >= finger_depth_m")
        if problems:
            raise ConfigError("gripper: " + "; ".join(problems))

    @classmethod
    def from_dict(cls, d: dict, where: str = "gripper") -> "GripperSpec":
        """A spec from a config mapping; ``where`` ("FILE: gripper") starts every error, which
        names the field: unknown keys, wrong types and out-of-range values alike."""
        from goalgrasp_data.config_io import dataclass_kwargs

        kwargs = dataclass_kwargs(cls, d, where)
        try:
            return cls(**kwargs)
        except ConfigError as e:
            raise ConfigError(f"{where}: {str(e).removeprefix('gripper: ')}") from None

    @classmethod
    def from_yaml(cls, path: str | Path) -> "GripperSpec":
        from goalgrasp_data.config_io import load_yaml_file

        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"{path}: gripper file is missing")
        data = load_yaml_file(path) or {}
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: expected a mapping with a 'gripper' section")
        return cls.from_dict(data.get("gripper", data), where=f"{path}: gripper")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["stroke_m"] = list(self.stroke_m)
        return d


def gripper_boxes(width: np.ndarray, depth: np.ndarray, spec: GripperSpec):
    """Collision boxes of the gripper in each grasp frame: left finger, right finger, palm.

    width, depth : (n,) metres. Returns ``centers (n, 3, 3)`` and ``sizes (n, 3, 3)`` (box k of
    grasp i), axis-aligned in the grasp frame (X approach, Y closing, Z = X x Y).
    Fingers span X in [depth - finger_length, depth], Y in [w/2, w/2 + thickness] (and mirrored);
    the palm spans X in [depth - finger_length - palm_depth, depth - finger_length] and Y over
    both fingers.
    """
    w = np.asarray(width, dtype=np.float64).reshape(-1)
    d = np.asarray(depth, dtype=np.float64).reshape(-1)
    n = len(w)
    L, t, fw = spec.finger_length_m, spec.finger_thickness_m, spec.finger_width_m
    cx_f = d - L / 2
    cy_f = w / 2 + t / 2
    centers = np.zeros((n, 3, 3))
    sizes = np.zeros((n, 3, 3))
    centers[:, 0] = np.stack([cx_f, cy_f, np.zeros(n)], 1)
    centers[:, 1] = np.stack([cx_f, -cy_f, np.zeros(n)], 1)
    sizes[:, 0] = sizes[:, 1] = np.stack([np.full(n, L), np.full(n, t), np.full(n, fw)], 1)
    centers[:, 2] = np.stack([d - L - spec.palm_depth_m / 2, np.zeros(n), np.zeros(n)], 1)
    sizes[:, 2] = np.stack([np.full(n, spec.palm_depth_m), w + 2 * t, np.full(n, spec.palm_height_m)], 1)
    return centers, sizes
