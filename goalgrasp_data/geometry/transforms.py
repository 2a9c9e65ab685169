"""Rigid transforms. A transform ``a_from_b`` is (4, 4) float64 with ``p_a = a_from_b @ p_b``.

All lengths in metres, angles in radians.
"""

from __future__ import annotations

import numpy as np

from goalgrasp_data.errors import GeometryError


def check_rigid(a_from_b: np.ndarray, name: str = "transform", tol: float = 1e-5) -> np.ndarray:
    """Return ``a_from_b`` as (4, 4) float64 after checking that it is a proper rigid transform.

    Raises ``GeometryError`` naming ``name`` if the shape is wrong, the rotation block is not
    orthonormal with determinant +1 (within ``tol``), the last row is not [0, 0, 0, 1], or any
    entry is not finite.
    """
    T = np.asarray(a_from_b, dtype=np.float64)
    if T.shape != (4, 4):
        raise GeometryError(f"{name} must be a 4x4 matrix, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise GeometryError(f"{name} contains NaN or inf")
    R = T[:3, :3]
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > tol or np.linalg.det(R) < 0:
        raise GeometryError(
            f"{name} is not a rigid transform: rotation block deviates from orthonormal by "
            f"{err:.2e} (det {np.linalg.det(R):+.3f}); give a rotation with det +1, translation in metres"
        )
    if np.abs(T[3] - [0, 0, 0, 1]).max() > tol:
        raise GeometryError(f"{name} last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    return T


def invert_rigid(a_from_b: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform: returns ``b_from_a`` (4, 4) float64. Batched over leading axes."""
    T = np.asarray(a_from_b, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def transform_points(a_from_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Map points from frame b to frame a.

    a_from_b : (4, 4) float64.  points_b : (n, 3) metres in frame b.  Returns (n, 3) float64 in frame a.
    """
    P = np.asarray(points_b, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"points_b must be (n, 3), got {P.shape}")
    T = np.asarray(a_from_b, dtype=np.float64)
    return P @ T[:3, :3].T + T[:3, 3]


def _rot(axis: int, angle) -> np.ndarray:
    a = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R[..., axis, axis] = 1.0
    R[..., i, i] = c
    R[..., j, j] = c
    R[..., i, j] = -s
    R[..., j, i] = s
    return R


def rot_x(angle) -> np.ndarray:
    """Rotation matrices about x by ``angle`` radians; shape angle.shape + (3, 3)."""
    return _rot(0, angle)


def rot_y(angle) -> np.ndarray:
    """Rotation matrices about y by ``angle`` radians; shape angle.shape + (3, 3)."""
    return _rot(1, angle)


def rot_z(angle) -> np.ndarray:
    """Rotation matrices about z by ``angle`` radians (counter-clockwise seen from +z)."""
    return _rot(2, angle)


def look_at_cam(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Pose of an OpenCV camera (x right, y down, z forward) at ``eye`` looking at ``target``.

    eye, target : (3,) metres in a world frame W whose ``up`` is the scene's up direction
    (the table frame: up = +z). Returns ``world_from_cam`` (4, 4) float64: its z axis points from
    eye to target, its x axis is horizontal (perpendicular to ``up``), its y axis points down.
    """
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    n = np.linalg.norm(z)
    if n < 1e-9:
        raise GeometryError("look_at_cam: eye and target coincide")
    z /= n
    up = np.asarray(up, dtype=np.float64)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise GeometryError("look_at_cam: viewing direction is parallel to up; tilt the camera")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T
