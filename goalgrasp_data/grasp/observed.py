"""Grasp checks against what the camera saw (beyond the paper; Eq. 2-5 see only boxes).

Pure array functions over all grasps of an object at once (no loop per grasp or per point):

* ``collision_hits``: the gripper model (both fingers at the opening, the palm, and the
  volume both sweep on the approach from the pre-grasp pose ``T - sweep * X``) against every
  observed point above the table, grown by a stated margin. A cKDTree over the points answers
  ball queries around fixed sub-cells of each part; an exact oriented-box test decides.
* ``points_between_pads``: how many of the target's observed points lie in the closing region.
* ``unknown_share``: finger volumes sampled on a grid and projected into the depth image; a
  sample in front of the observed surface is known free space (the camera looked through it),
  one behind it (or outside the image, or on a pixel with no reading) is unknown.

Frames: grasps, points and boxes all in the camera frame (OpenCV: x right, y down, z forward),
metres; the grasp frame is GraspNet's (X approach, Y closing, Z = X x Y, origin at the grasp point).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from goalgrasp_data.geometry.pointcloud import backproject


#: observed points are thinned to one per cube of this size (metres) before any check, so
#: ``empty_min_points`` counts occupied 3 mm cubes; the gaps it leaves are far under a finger's 10 mm
VOXEL_M = 0.003


@dataclass(frozen=True)
class Observation:
    """What the camera saw of a scene.

    points_cam : (n, 3) metres, OpenCV camera frame: every depth reading higher than
    ``above_table_m`` over the table plane (all objects' points and the points no box explains).
    depth : (H, W) z-depth metres (0 = no reading). K : (3, 3) intrinsics, pixels.
    """

    points_cam: np.ndarray
    depth: np.ndarray
    K: np.ndarray

    _tree = None

    @property
    def tree(self):
        """A cKDTree over ``points_cam``, built once."""
        if self._tree is None:
            from scipy.spatial import cKDTree

            object.__setattr__(self, "_tree", cKDTree(self.points_cam))
        return self._tree


def thin_points(P: np.ndarray, voxel_m: float) -> np.ndarray:
    """One point per ``voxel_m`` cube (the first of each, unmoved): (m, 3), same frame. The
    gaps it leaves are under a voxel's diagonal, far thinner than a finger (10 mm)."""
    if voxel_m <= 0 or len(P) == 0:
        return P
    v = np.floor(P / voxel_m).astype(np.int64)
    v -= v.min(axis=0)
    span = v.max(axis=0) + 1
    key = (v[:, 0] * span[1] + v[:, 1]) * span[2] + v[:, 2]              # one int64 per cube
    _, first = np.unique(key, return_index=True)
    return P[np.sort(first)]


def observation_from_depth(depth: np.ndarray, K: np.ndarray, table_from_cam: np.ndarray,
                           above_table_m: float = 0.004, voxel_m: float = VOXEL_M) -> Observation:
    """An ``Observation`` from a z-depth image (H, W, metres) and intrinsics ``K``: the points
    more than ``above_table_m`` above the table plane (``table_from_cam`` (4, 4), the table frame
    z up, origin on the plane), thinned to one per ``voxel_m`` cube, kept in the camera frame."""
    P, _ = backproject(depth, K)
    z = P @ table_from_cam[2, :3] + table_from_cam[2, 3]
    return Observation(thin_points(P[z > above_table_m], voxel_m), np.asarray(depth, np.float32),
                       np.asarray(K, float))


def observation_from_scene(scene, table_from_cam: np.ndarray, above_table_m: float = 0.004) -> Observation:
    """An ``Observation`` of a ``Scene``'s depth image (see ``observation_from_depth``)."""
    return observation_from_depth(scene.depth, scene.camera.K, table_from_cam, above_table_m)


def _split(centers, sizes, Rs, cell_m: float):
    """Split boxes (m, 3) / (m, 3) / (m, 3, 3) into a fixed grid of equal sub-boxes no longer than
    ``cell_m`` along any axis (the grid from the largest box): returns sub-centres (m, c, 3),
    sub-sizes (m, 3) and the grid's cells per axis (3,), cells ordered row-major."""
    k = np.maximum(np.ceil(sizes.max(axis=0) / cell_m), 1).astype(int)          # (3,) cells per axis
    grid = np.stack(np.meshgrid(*[(np.arange(n) + 0.5) / n - 0.5 for n in k], indexing="ij"), -1).reshape(-1, 3)
    local = grid[None] * sizes[:, None]                                            # (m, c, 3)
    return centers[:, None] + np.einsum("mij,mcj->mci", Rs, local), sizes / k, k


def _pairs_in_boxes(tree, points: np.ndarray, centers, sizes, Rs, cell_m: float = 0.02):
    """(box index, point index, point in the box frame) for every point inside every oriented box
    (``centers`` (m, 3), ``sizes`` (m, 3), ``Rs`` (m, 3, 3) box axes as columns, frame of
    ``points``), each pair once. Each box is cut into sub-cells no longer than ``cell_m``, one
    ball query per cell gathers the candidates, an exact test in the box frame decides."""
    from scipy.spatial import cKDTree

    sub_c, sub_s, k = _split(centers, sizes, Rs, cell_m)
    c = sub_c.shape[1]
    radius = 0.5 * float(np.linalg.norm(sub_s, axis=1).max()) + 1e-9
    # all (cell, point) pairs within the radius in one call, as arrays (no per-cell lists)
    pairs = cKDTree(sub_c.reshape(-1, 3)).sparse_distance_matrix(tree, radius, output_type="ndarray")
    if len(pairs) == 0:
        return np.zeros(0, int), np.zeros(0, int), np.zeros((0, 3))
    cell = pairs["i"].astype(np.int64)
    box = cell // c
    idx = pairs["j"].astype(np.int64)
    d = points[idx] - centers[box]
    Rb = Rs[box]
    q = d[:, 0, None] * Rb[:, 0, :] + d[:, 1, None] * Rb[:, 1, :] + d[:, 2, None] * Rb[:, 2, :]   # R^T d
    half = 0.5 * sizes[box]
    inside = np.all(np.abs(q) <= half + 1e-12, axis=1)
    # a point gathered by several cells of its box is kept by the one cell it lies in
    ijk = np.clip(np.floor((q / (2 * half) + 0.5) * k), 0, k - 1).astype(np.int64)
    own = (ijk[:, 0] * k[1] + ijk[:, 1]) * k[2] + ijk[:, 2] == cell % c
    keep = inside & own
    return box[keep], idx[keep], q[keep]


def points_in_boxes_any(tree, points: np.ndarray, centers, sizes, Rs, margin_m: float = 0.0,
                        cell_m: float = 0.02, count: bool = False) -> np.ndarray:
    """For oriented boxes (m, 3) centres, (m, 3) sizes, (m, 3, 3) rotations (box axes as columns),
    in the frame of ``points`` (n, 3) metres: whether (or with ``count`` how many) points lie
    within the box grown by ``margin_m`` on every side. ``tree`` is a cKDTree over ``points``."""
    centers = np.asarray(centers, float).reshape(-1, 3)
    m = len(centers)
    if m == 0 or len(points) == 0:
        return np.zeros(m, int if count else bool)
    sizes = np.asarray(sizes, float).reshape(-1, 3) + 2 * margin_m
    Rs = np.asarray(Rs, float).reshape(-1, 3, 3)
    box, _, _ = _pairs_in_boxes(tree, points, centers, sizes, Rs, cell_m)
    n_in = np.bincount(box, minlength=m)
    return n_in if count else n_in > 0


def gripper_sweep_boxes(width, depth, gripper, sweep_m: float):
    """The gripper's collision boxes in each grasp frame, with the approach sweep: left finger,
    right finger, palm, each extended backwards along -X by ``sweep_m`` (the volume the part
    passes through from the pre-grasp pose ``T - sweep_m X`` to the grasp). Returns centres
    (n, 3, 3) and sizes (n, 3, 3), metres, axis-aligned in the grasp frame."""
    from goalgrasp_data.grasp.gripper import gripper_boxes

    c, s = gripper_boxes(width, depth, gripper)
    c = c.copy()
    s = s.copy()
    c[:, :, 0] -= 0.5 * sweep_m
    s[:, :, 0] += sweep_m
    return c, s


def collision_hits(R, T, width, depth, gripper, obs: Observation, margin_m: float, sweep_m: float,
                   min_points: int = 1) -> np.ndarray:
    """(n,) bool: grasps (``R`` (n, 3, 3) columns X, Y, Z; ``T`` (n, 3) camera frame, metres) whose
    fingers, palm or approach sweep hold at least ``min_points`` observed points (counted over
    the three parts, each grown by ``margin_m``)."""
    n = len(T)
    if n == 0 or len(obs.points_cam) == 0:
        return np.zeros(n, bool)
    c_loc, s_loc = gripper_sweep_boxes(width, depth, gripper, sweep_m)
    centers = T[:, None] + np.einsum("nij,nkj->nki", R, c_loc)
    Rs = np.repeat(R[:, None], 3, axis=1)
    # fingers and palm apart: each group's sub-cell grid follows its own size
    fing = points_in_boxes_any(obs.tree, obs.points_cam, centers[:, :2].reshape(-1, 3), s_loc[:, :2].reshape(-1, 3),
                               Rs[:, :2].reshape(-1, 3, 3), margin_m, count=True)
    palm = points_in_boxes_any(obs.tree, obs.points_cam, centers[:, 2], s_loc[:, 2], R, margin_m, count=True)
    return fing.reshape(n, 2).sum(axis=1) + palm >= max(int(min_points), 1)


def closing_region(width, depth, gripper):
    """The volume between the pads in each grasp frame: centre (n, 3), size (n, 3), metres:
    X over the fingers' length up to the tips, Y the opening, Z the finger width."""
    w = np.asarray(width, float).reshape(-1)
    d = np.asarray(depth, float).reshape(-1)
    L = gripper.finger_length_m
    c = np.stack([d - L / 2, np.zeros_like(w), np.zeros_like(w)], 1)
    s = np.stack([np.full_like(w, L), w, np.full_like(w, gripper.finger_width_m)], 1)
    return c, s


def points_between_pads(R, T, width, depth, gripper, points_cam: np.ndarray, tree=None) -> np.ndarray:
    """(n,) int: how many of ``points_cam`` (the target's observed points, camera frame) lie
    between the pads of each grasp (``closing_region``)."""
    n = len(T)
    if n == 0 or points_cam is None or len(points_cam) == 0:
        return np.zeros(n, int)
    if tree is None:
        from scipy.spatial import cKDTree

        tree = cKDTree(points_cam)
    c_loc, s_loc = closing_region(width, depth, gripper)
    centers = T + np.einsum("nij,nj->ni", R, c_loc)
    return points_in_boxes_any(tree, points_cam, centers, s_loc, R, 0.0, count=True)


def unknown_share(R, T, width, depth, gripper, obs: Observation, tol_m: float = 0.005,
                  grid: tuple[int, int, int] = (4, 2, 3)) -> np.ndarray:
    """(n,) float in [0, 1]: the larger of the two fingers' shares of volume samples the camera
    did not see as free. Each finger (``gripper_boxes``) is sampled on ``grid`` points (X, Y, Z)
    and projected with ``obs.K``; a sample nearer than the observed depth minus ``tol_m`` is free,
    every other one (behind the surface, off the image, no reading) unknown."""
    from goalgrasp_data.grasp.gripper import gripper_boxes

    n = len(T)
    if n == 0:
        return np.zeros(0)
    c, s = gripper_boxes(width, depth, gripper)
    c, s = c[:, :2], s[:, :2]                                                    # the two fingers
    g = np.stack(np.meshgrid(*[(np.arange(k) + 0.5) / k - 0.5 for k in grid], indexing="ij"), -1).reshape(-1, 3)
    loc = c[:, :, None] + g[None, None] * s[:, :, None]                           # (n, 2, p, 3)
    P = T[:, None, None] + np.einsum("nij,nfpj->nfpi", R, loc)
    z = P[..., 2]
    K = obs.K
    H, W = obs.depth.shape
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.rint(K[0, 0] * P[..., 0] / z + K[0, 2])
        v = np.rint(K[1, 1] * P[..., 1] / z + K[1, 2])
    ok = (z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    ui = np.where(ok, u, 0).astype(int)
    vi = np.where(ok, v, 0).astype(int)
    D = obs.depth[vi, ui]
    free = ok & (D > 0) & (z < D - tol_m)
    return (1.0 - free.mean(axis=2)).max(axis=1)


def refine_openings(R, T, width, depth, gripper, points_cam: np.ndarray, cfg, min_points: int, tree=None):
    """Widen openings to the target's observed points (before filtering).

    Where at least ``min_points`` of the target's points (camera frame, metres) lie in the
    volume the open fingers could close on (the closing region at the largest usable opening),
    the finger interval along Y becomes the union of the current one and the points' extent plus
    ``cfg.clearance_m`` (``generators.opening_for``), and the grasp point moves along Y to its
    middle. Openings only grow (one-sided views hide the far side) and never past what Eq. 4
    lets through; grasps that would need more stay as they are.
    Returns ``(T (n, 3), width (n,), refined (n,) bool, between (n,) int)``, camera frame,
    metres; ``between`` counts the target points between the pads of the returned grasps (those
    within the largest usable opening's region, the one queried)."""
    from goalgrasp_data.grasp.generators import OPENING_SPARE_M

    n = len(T)
    T = np.array(T, float, copy=True)
    width = np.array(width, float, copy=True)
    refined = np.zeros(n, bool)
    if n == 0 or points_cam is None or len(points_cam) == 0:
        return T, width, refined, np.zeros(n, int)
    if tree is None:
        from scipy.spatial import cKDTree

        tree = cKDTree(points_cam)
    w_lim = gripper.w_max_m - OPENING_SPARE_M
    c_loc, s_loc = closing_region(np.full(n, w_lim), depth, gripper)
    centers = T + np.einsum("nij,nj->ni", R, c_loc)
    box, _, q = _pairs_in_boxes(tree, points_cam, centers, s_loc, R)
    cnt = np.bincount(box, minlength=n)
    lo = np.full(n, np.inf)
    hi = np.full(n, -np.inf)
    np.minimum.at(lo, box, q[:, 1])
    np.maximum.at(hi, box, q[:, 1])
    half_c = 0.5 * cfg.clearance_m
    new_lo = np.minimum(-0.5 * width, lo - half_c)
    new_hi = np.maximum(0.5 * width, hi + half_c)
    new_w = new_hi - new_lo
    ok = (cnt >= min_points) & (new_w > width + 1e-6) & (new_w <= w_lim)
    mid = 0.5 * (new_lo + new_hi)
    T[ok] += mid[ok, None] * R[ok, :, 1]
    width[ok] = new_w[ok]
    refined[ok] = True
    y0 = np.where(ok, mid, 0.0)[box]                     # the points' Y about the returned grasp point
    between = np.bincount(box[np.abs(q[:, 1] - y0) <= 0.5 * width[box]], minlength=n)
    return T, width, refined, between
