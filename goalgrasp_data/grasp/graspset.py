"""``GraspSet``: a flat, vectorised set of parallel-jaw grasps.

Frame convention (DESIGN.md, GraspNet): ``R[:, :, 0]`` = X approach into the object,
``R[:, :, 1]`` = Y closing direction, ``R[:, :, 2]`` = Z = X x Y; ``T`` the grasp point on the
object surface; fingertips at ``T + depth * X``; ``width`` the finger opening at the grasp.
The frame the arrays are expressed in is recorded in ``frame`` ("obj", "table" or "cam").
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

#: kinds of heuristic grasp (stored per grasp so consumers can tell them apart)
KINDS = ("box_face", "sphere", "sphere_fingertip", "cylinder_side", "cylinder_cap", "cylinder_axial",
         "container_rim", "container_body", "container_handle", "container_lid", "curved_top",
         "tool_top", "ring_rim", "ring_across", "external", "tool_side")


def kind_code(name: str) -> int:
    return KINDS.index(name)


@dataclass
class GraspSet:
    """n grasps. R (n, 3, 3), T (n, 3) metres, width (n,) m, depth (n,) m, kind (n,) int16
    (index into ``KINDS``), all in ``frame``. ``extra`` holds per-grasp arrays added by later
    stages (score, stability, d1, d2, filter_bits, object_id, ...), each of length n."""

    R: np.ndarray
    T: np.ndarray
    width: np.ndarray
    depth: np.ndarray
    kind: np.ndarray
    frame: str = "obj"
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        n = len(self.T)
        for name in ("R", "width", "depth", "kind"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"GraspSet.{name} has length {len(getattr(self, name))}, expected {n}")

    def __len__(self) -> int:
        return len(self.T)

    @classmethod
    def empty(cls, frame: str = "obj") -> "GraspSet":
        return cls(np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0), np.zeros(0, np.int16), frame)

    @classmethod
    def concat(cls, sets: list["GraspSet"]) -> "GraspSet":
        sets = [s for s in sets if s is not None]
        if not sets:
            return cls.empty()
        frames = {s.frame for s in sets}
        if len(frames) != 1:
            raise ValueError(f"cannot concatenate grasp sets in different frames {frames}")
        keys = set.intersection(*[set(s.extra) for s in sets]) if sets else set()
        return cls(np.concatenate([s.R for s in sets]), np.concatenate([s.T for s in sets]),
                   np.concatenate([s.width for s in sets]), np.concatenate([s.depth for s in sets]),
                   np.concatenate([s.kind for s in sets]).astype(np.int16), sets[0].frame,
                   {k: np.concatenate([s.extra[k] for s in sets]) for k in keys})

    def select(self, idx) -> "GraspSet":
        return GraspSet(self.R[idx], self.T[idx], self.width[idx], self.depth[idx], self.kind[idx],
                        self.frame, {k: v[idx] for k, v in self.extra.items()})

    def transformed(self, a_from_f: np.ndarray, frame: str) -> "GraspSet":
        """Express the grasps in frame ``frame`` given ``a_from_f`` (4, 4) from the current frame."""
        M = np.asarray(a_from_f, dtype=np.float64)
        return replace(self, R=np.einsum("ij,njk->nik", M[:3, :3], self.R), T=self.T @ M[:3, :3].T + M[:3, 3],
                       frame=frame, extra=dict(self.extra))

    @property
    def poses(self) -> np.ndarray:
        """(n, 4, 4) float64 grasp poses ``frame_from_grasp``."""
        P = np.zeros((len(self), 4, 4))
        P[:, :3, :3] = self.R
        P[:, :3, 3] = self.T
        P[:, 3, 3] = 1.0
        return P

    @property
    def approach(self) -> np.ndarray:
        return self.R[:, :, 0]

    @property
    def closing(self) -> np.ndarray:
        return self.R[:, :, 1]


def frames_from_xy(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """Right-handed rotations (n, 3, 3) with columns [X, Y, X x Y] from approach X and a closing
    hint Y (n, 3); Y is re-orthogonalised against X (Gram-Schmidt)."""
    X = X / np.linalg.norm(X, axis=1, keepdims=True)
    Y = Y - np.einsum("ij,ij->i", Y, X)[:, None] * X
    Y = Y / np.linalg.norm(Y, axis=1, keepdims=True)
    return np.stack([X, Y, np.cross(X, Y)], axis=2)


def rotate_about_closing(R: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Rotate each grasp frame about its own Y (closing) axis by ``angles`` (n,) radians:
    ``R' = R @ Ry(angle)``; Y is unchanged, X and Z tilt (Alg. 1, line 'rotate R along Y')."""
    from goalgrasp_data.geometry.transforms import rot_y

    return np.einsum("nij,njk->nik", R, rot_y(angles))
