"""Observed points and keep-out boxes as obstacles of the xArm checks (``checks.check_grasps``).

Frames: everything in the robot ``base`` frame (z up), metres. Points are the capture's observed
points above the table that are not the grasp's target (the caller picks them); boxes are
oriented boxes ``(centres (b, 3), sizes (b, 3), Rs (b, 3, 3))``, columns of R the box axes.

Cost is bounded: the points are reduced to one per ``POINT_VOXEL_M`` voxel (the voxel's centre,
and every distance is lowered by the voxel's half-diagonal, so a distance here never exceeds the
distance to the original points), and a box's exact distance is computed only against points
within its bounding sphere plus ``NEAR_M``; farther, the bound ``|c - p| - r`` of the nearest
point is returned (a lower bound as well).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

#: voxel edge for thinning observed points (our choice: a few sensor-noise widths)
POINT_VOXEL_M = 0.003
#: exact box-to-point distances are computed within this of a box's bounding sphere
NEAR_M = 0.02


@dataclass(frozen=True)
class PointObstacles:
    """Thinned observed points: ``points`` (k, 3) voxel centres, base frame, metres; ``owner``
    (k,) int the index of the obstacle box whose object the points belong to (-1: none), used
    with an obstacle mask to leave out a grasp's own target; ``pad_m`` subtracted from every
    distance (the voxel's half-diagonal); ``tree`` a KD-tree over ``points``."""

    points: np.ndarray
    owner: np.ndarray
    pad_m: float
    tree: cKDTree

    @classmethod
    def build(cls, points: np.ndarray, owner: np.ndarray | None = None,
              voxel_m: float = POINT_VOXEL_M) -> "PointObstacles":
        """From observed points (k, 3), base frame, metres; ``owner`` (k,) int as above (default
        -1 for all). Points of different owners falling in one voxel are kept apart. Raises
        ValueError naming the argument on a bad shape or non-finite value."""
        p = np.asarray(points, float)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"obstacle_points must be (k, 3) metres in the base frame, got shape {p.shape}")
        if not np.isfinite(p).all():
            raise ValueError("obstacle_points must be finite")
        o = np.full(len(p), -1, np.int64) if owner is None else np.asarray(owner, np.int64).reshape(-1)
        if len(o) != len(p):
            raise ValueError(f"point_owner must have one entry per obstacle point ({len(p)}), got {len(o)}")
        key = np.concatenate([np.floor(p / voxel_m).astype(np.int64), o[:, None]], axis=1)
        uk = np.unique(key, axis=0)
        centres = (uk[:, :3] + 0.5) * voxel_m
        return cls(centres, uk[:, 3].copy(), 0.5 * np.sqrt(3.0) * voxel_m, cKDTree(centres))

    def boxes_gap(self, centres: np.ndarray, sizes: np.ndarray, Rs: np.ndarray, rows: np.ndarray | None = None,
                  mask: np.ndarray | None = None) -> np.ndarray:
        """A lower bound (b,) metres on each box's distance to the points that count for it:
        exact (less ``pad_m``) within ``NEAR_M`` of the box's bounding sphere, else the bounding
        sphere's gap to the nearest point. Boxes (b, 3), (b, 3), (b, 3, 3) base frame. A point
        counts for box i where its owner is -1 or ``mask[rows[i], owner]`` (``mask`` (n, m)
        bool, ``rows`` (b,) int); all count without a mask. Negative inside a box."""
        c, s, R = (np.asarray(x, float) for x in (centres, sizes, Rs))
        b = len(c)
        out = np.full(b, np.inf)
        if not len(self.points) or not b:
            return out
        rad = 0.5 * np.linalg.norm(s, axis=1)
        d0, _ = self.tree.query(c, k=1)
        out = d0 - rad - self.pad_m
        near = np.flatnonzero(d0 <= rad + NEAR_M)
        if not len(near):
            return out
        out[near] = NEAR_M - self.pad_m                 # no counted point within rad + NEAR_M
        hits = self.tree.query_ball_point(c[near], rad[near] + NEAR_M, return_sorted=False)
        lens = np.fromiter(map(len, hits), np.int64, len(hits))
        j = np.fromiter(itertools.chain.from_iterable(hits), np.int64, int(lens.sum()))
        i = np.repeat(near, lens)
        own = self.owner[j]
        if mask is not None and (own >= 0).any():
            m = np.asarray(mask, bool)
            keep = own < 0
            owned = np.flatnonzero(~keep)
            keep[owned] = m[np.asarray(rows)[i[owned]], own[owned]]
            i, j = i[keep], j[keep]
        if len(i):
            local = np.einsum("pji,pj->pi", R[i], self.points[j] - c[i])
            q = np.abs(local) - 0.5 * s[i]
            d = np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0) - self.pad_m
            np.minimum.at(out, i, d)
        return out


def as_boxes(boxes, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(centres (m, 3), sizes (m, 3), Rs (m, 3, 3))`` float64 from a box tuple, base frame,
    metres; None gives no boxes. Raises ValueError naming ``name`` on a bad shape."""
    if boxes is None:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3, 3))
    try:
        c, s, R = (np.asarray(x, float) for x in boxes)
        c, s, R = c.reshape(-1, 3), s.reshape(-1, 3), R.reshape(-1, 3, 3)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name} must be (centres (m, 3), sizes (m, 3), Rs (m, 3, 3)) metres, base frame: {e}") from None
    if not (len(c) == len(s) == len(R)):
        raise ValueError(f"{name}: {len(c)} centres, {len(s)} sizes and {len(R)} rotations")
    if not (np.isfinite(c).all() and np.isfinite(s).all() and np.isfinite(R).all()) or (s < 0).any():
        raise ValueError(f"{name}: boxes must be finite with sizes >= 0")
    return c, s, R
