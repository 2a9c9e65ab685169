"""Table-plane estimation by RANSAC, giving ``table_from_cam`` when no calibration is supplied."""

from __future__ import annotations

import numpy as np

from goalgrasp_data.errors import GeometryError


def fit_plane_ransac(points: np.ndarray, rng: np.random.Generator, threshold: float = 0.006,
                     iterations: int = 256, sample: int = 4000,
                     normal_hint: np.ndarray | None = None, max_angle_deg: float = 60.0,
                     min_inlier_fraction: float = 0.15, min_inliers: int = 300):
    """Fit the dominant plane to points with RANSAC, vectorised over all hypotheses.

    points : (n, 3) metres, any frame. ``threshold`` metres is the inlier distance. When
    ``normal_hint`` (3,) is given, planes whose normal is more than ``max_angle_deg`` from it
    (either sign) are ignored, so a wall is not taken for the table.
    Returns ``(normal (3,), offset, inliers (n,) bool)`` with ``normal . p + offset = 0`` on the
    plane and the normal flipped to agree with the hint (or to face the frame origin).
    Raises ``GeometryError`` if fewer than ``max(min_inliers, min_inlier_fraction * n)`` points fit.
    """
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    P = P[np.all(np.isfinite(P), axis=1)]
    n = len(P)
    if n < 3:
        raise GeometryError(f"no table plane found: only {n} valid points (need depth readings on the table)")
    sub = P[rng.choice(n, size=min(sample, n), replace=False)]
    tri = P[rng.integers(0, n, size=(iterations, 3))]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(normals, axis=1)
    ok = norm > 1e-12
    normals = normals / np.where(ok, norm, 1.0)[:, None]
    offsets = -np.einsum("hc,hc->h", normals, tri[:, 0])
    if normal_hint is not None:
        hint = np.asarray(normal_hint, dtype=np.float64)
        hint = hint / np.linalg.norm(hint)
        ok &= np.abs(normals @ hint) >= np.cos(np.deg2rad(max_angle_deg))
    counts = (np.abs(sub @ normals.T + offsets) < threshold).sum(0)
    counts = np.where(ok, counts, -1)
    best = int(np.argmax(counts))
    need = max(min_inliers, int(min_inlier_fraction * n))
    inl = np.abs(P @ normals[best] + offsets[best]) < threshold
    if counts[best] <= 0 or inl.sum() < need:
        raise GeometryError(
            f"no table plane found: best plane holds {int(inl.sum())} of {n} points, need {need}; "
            "make sure the table is in view, or supply table_from_cam in camera.json")
    # least-squares refinement on the inliers (smallest singular vector), twice
    for _ in range(2):
        Q = P[inl]
        centroid = Q.mean(0)
        normal = np.linalg.svd(Q - centroid, full_matrices=False)[2][-1]
        offset = -normal @ centroid
        inl = np.abs(P @ normal + offset) < threshold
    ref = (np.asarray(normal_hint, dtype=np.float64) if normal_hint is not None else -centroid)
    if normal @ ref < 0:
        normal, offset = -normal, -offset
    return normal, float(offset), inl


def estimate_table_from_cam(points_cam: np.ndarray, rng: np.random.Generator,
                            threshold: float = 0.006) -> np.ndarray:
    """Estimate ``table_from_cam`` (4, 4) float64 from camera-frame points (n, 3) metres.

    The table frame (docs/frames.md): +z is the plane normal facing the camera (against gravity
    for a camera above the table), the origin is where the camera's optical axis meets the plane
    (or the inliers' centroid if the axis misses it), +x is the camera's x axis projected onto the
    plane. Raises ``GeometryError`` when no plane is found.
    """
    normal, offset, inl = fit_plane_ransac(points_cam, rng, threshold=threshold,
                                           normal_hint=np.array([0.0, -1.0, 0.0]), max_angle_deg=80.0)
    z_dir = np.array([0.0, 0.0, 1.0])
    denom = normal @ z_dir
    if abs(denom) > 1e-6 and -offset / denom > 0:
        origin = z_dir * (-offset / denom)
    else:
        c = points_cam[inl].mean(0)
        origin = c - (normal @ c + offset) * normal
    x = np.array([1.0, 0.0, 0.0]) - normal[0] * normal
    if np.linalg.norm(x) < 1e-6:
        x = np.array([0.0, 0.0, 1.0]) - normal[2] * normal
    x /= np.linalg.norm(x)
    y = np.cross(normal, x)
    cam_from_table = np.eye(4)
    cam_from_table[:3, 0], cam_from_table[:3, 1], cam_from_table[:3, 2] = x, y, normal
    cam_from_table[:3, 3] = origin
    R = cam_from_table[:3, :3]
    table_from_cam = np.eye(4)
    table_from_cam[:3, :3] = R.T
    table_from_cam[:3, 3] = -R.T @ origin
    return table_from_cam
