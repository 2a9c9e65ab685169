"""Pinhole back-projection and projection (OpenCV camera frame: x right, y down, z forward)."""

from __future__ import annotations

import numpy as np


def backproject(depth_m: np.ndarray, K: np.ndarray, mask: np.ndarray | None = None,
                stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Back-project a z-depth image to points in the camera frame.

    depth_m : (H, W) float, metres of z-depth (not ray length); 0 or non-finite = no reading.
    K : (3, 3) intrinsics in pixels. mask : optional (H, W) bool, pixels to keep.
    stride : keep every ``stride``-th row and column (a cheap uniform subsample).
    Returns ``points_cam (n, 3) float64`` metres in the OpenCV camera frame, and
    ``pixels (n, 2) int64`` as (u = column, v = row) of each point.
    """
    D = np.asarray(depth_m)
    if D.ndim != 2:
        raise ValueError(f"depth_m must be (H, W), got {D.shape}")
    K = np.asarray(K, dtype=np.float64)
    r0 = c0 = 0
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != D.shape:
            raise ValueError(f"mask shape {mask.shape} differs from depth shape {D.shape}")
        # only the mask's bounding rows and columns are looked at (a front box of a 1280x720
        # image is a small part of it); the points and their order are the same
        rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
        if len(rows) == 0:
            return np.zeros((0, 3)), np.zeros((0, 2), np.int64)
        r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
        if stride > 1:                                   # the window starts on the stride's grid
            r0, c0 = r0 - r0 % stride, c0 - c0 % stride
        D, mask = D[r0:r1, c0:c1], mask[r0:r1, c0:c1]
    sel = np.isfinite(D) & (D > 0)
    if mask is not None:
        sel &= mask
    if stride > 1:
        keep = np.zeros_like(sel)
        keep[::stride, ::stride] = True
        sel &= keep
    v, u = np.nonzero(sel)
    z = D[v, u].astype(np.float64)
    v, u = v + r0, u + c0
    x = (u - K[0, 2]) * z / K[0, 0]
    y = (v - K[1, 2]) * z / K[1, 1]
    return np.stack([x, y, z], axis=1), np.stack([u, v], axis=1).astype(np.int64)


def project_points(points_cam: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project camera-frame points (n, 3) metres to pixels.

    Returns ``uv (n, 2) float64`` (column, row; pixel centres at integers) and ``z (n,)`` metres.
    Points with z <= 0 get uv = nan.
    """
    P = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    K = np.asarray(K, dtype=np.float64)
    z = P[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * P[:, 0] / z + K[0, 2]
        v = K[1, 1] * P[:, 1] / z + K[1, 2]
    uv = np.stack([u, v], 1)
    uv[z <= 0] = np.nan
    return uv, z
