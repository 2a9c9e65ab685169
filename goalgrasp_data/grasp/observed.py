"""Grasp checks against what the camera saw (beyond the paper; Eq. 2-5 see only boxes).

Pure array functions over all grasps of an object at once (no loop per grasp or per point):

* ``collision_hits``: the gripper model (both fingers at the opening, the palm, and the
  volume both sweep on the approach from the pre-grasp pose ``T - sweep * X``) against every
  observed point above the table, grown by a stated margin. The points inside the bounding box
  of a block of grasps are put in every grasp's frame with one matrix product per axis (BLAS),
  where the exact test against the axis-aligned parts is a few comparisons (``_frame_blocks``).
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
    D = np.asarray(depth)
    K = np.asarray(K, float)
    a, a0 = np.asarray(table_from_cam, float)[2, :3], float(table_from_cam[2, 3])
    # the height over the table of pixel (u, v)'s point is z * ray(u, v) + a0 (the back-projection
    # is linear in z): only the pixels above the table are back-projected
    H, W = D.shape
    ray = (a[1] * (np.arange(H) - K[1, 2]) / K[1, 1])[:, None] + (a[0] * (np.arange(W) - K[0, 2]) / K[0, 0]) + a[2]
    with np.errstate(invalid="ignore"):
        above = np.isfinite(D) & (D > 0) & (D * ray + a0 > above_table_m)
    P, _ = backproject(D, K, mask=above)
    return Observation(thin_points(P, voxel_m), np.asarray(depth, np.float32), K)


def observation_from_scene(scene, table_from_cam: np.ndarray, above_table_m: float = 0.004) -> Observation:
    """An ``Observation`` of a ``Scene``'s depth image (see ``observation_from_depth``)."""
    return observation_from_depth(scene.depth, scene.camera.K, table_from_cam, above_table_m)


#: frames x points per block of the dense box test (three float64 arrays of this many entries)
BLOCK_ENTRIES = 1 << 20


def _frame_blocks(points: np.ndarray, origins, Rs, lo_loc, hi_loc):
    """The points each block of frames may hold, rotated into those frames.

    points (p, 3); frames ``origins`` (m, 3) and ``Rs`` (m, 3, 3) (axes as columns), in the frame
    of ``points``, metres; ``lo_loc``, ``hi_loc`` (m, k, 3): k axis-aligned boxes per frame, in
    frame coordinates. Yields ``(sl, Q, off)`` per block of frames: ``Q`` (3, mb, pb) the block's
    candidate points rotated into each of its frames (``Q[a] = R[:, a] . p``, one BLAS product
    per axis; the frame coordinates are ``Q - off[..., None]``), ``off`` (mb, 3) ``R^T o``.
    Candidates are the points inside the block's boxes' axis-aligned bounding box, so none inside
    a box is left out."""
    m = len(origins)
    if m == 0 or len(points) == 0:
        return
    c_loc = 0.5 * (lo_loc + hi_loc)
    h_loc = 0.5 * (hi_loc - lo_loc)
    centers = origins[:, None] + np.einsum("mij,mkj->mki", Rs, c_loc)
    ext = np.einsum("mij,mkj->mki", np.abs(Rs), h_loc) + 1e-9
    box_lo, box_hi = (centers - ext).min(axis=1), (centers + ext).max(axis=1)            # (m, 3)
    near = np.flatnonzero(np.all((points >= box_lo.min(axis=0)) & (points <= box_hi.max(axis=0)), axis=1))
    if len(near) == 0:
        return
    P = points[near]
    off = np.einsum("mia,mi->ma", Rs, origins)                                          # (m, 3): R^T o
    step = max(1, BLOCK_ENTRIES // len(P))
    for s0 in range(0, m, step):
        sl = slice(s0, min(s0 + step, m))
        sel = np.all((P >= box_lo[sl].min(axis=0)) & (P <= box_hi[sl].max(axis=0)), axis=1)
        PT = np.ascontiguousarray(P[sel].T)                                             # (3, pb)
        Q = np.empty((3, sl.stop - sl.start, PT.shape[1]))
        for a in range(3):
            np.matmul(Rs[sl, :, a], PT, out=Q[a])
        yield sl, Q, off[sl]


def _inside(Q, lo, hi, off) -> np.ndarray:
    """(mb, pb) bool: rotated points ``Q`` (3, mb, pb) whose frame coordinates ``Q - off`` lie
    within [lo, hi] (mb, 3), closed, with 1e-12 m of slack (as ``geometry.box3d.points_in_boxes``)."""
    lo = lo + off - 1e-12
    hi = hi + off + 1e-12
    ok = (Q[0] >= lo[:, 0, None]) & (Q[0] <= hi[:, 0, None])
    for a in (1, 2):
        ok &= (Q[a] >= lo[:, a, None]) & (Q[a] <= hi[:, a, None])
    return ok


def points_in_boxes_any(points: np.ndarray, centers, sizes, Rs, margin_m: float = 0.0,
                        count: bool = False) -> np.ndarray:
    """For oriented boxes (m, 3) centres, (m, 3) sizes, (m, 3, 3) rotations (box axes as columns),
    in the frame of ``points`` (n, 3) metres: whether (or with ``count`` how many) points lie
    within the box grown by ``margin_m`` on every side (dense test in blocks, ``_frame_blocks``)."""
    centers = np.asarray(centers, float).reshape(-1, 3)
    m = len(centers)
    n_in = np.zeros(m, int)
    h = 0.5 * np.asarray(sizes, float).reshape(-1, 3) + margin_m
    Rs = np.asarray(Rs, float).reshape(-1, 3, 3)
    for sl, Q, off in _frame_blocks(np.asarray(points, float), centers, Rs, -h[:, None], h[:, None]):
        n_in[sl] = _inside(Q, -h[sl], h[sl], off).sum(axis=1)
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
    the three parts, each grown by ``margin_m``; a point in two parts counts twice). Each
    candidate point is put in the grasp frame once and tested against the three parts there."""
    n = len(T)
    if n == 0 or len(obs.points_cam) == 0:
        return np.zeros(n, bool)
    c_loc, s_loc = gripper_sweep_boxes(width, depth, gripper, sweep_m)              # (n, 3, 3) grasp frame
    lo, hi = c_loc - 0.5 * s_loc - margin_m, c_loc + 0.5 * s_loc + margin_m
    total = np.zeros(n, int)
    for sl, Q, off in _frame_blocks(obs.points_cam, np.asarray(T, float), np.asarray(R, float), lo, hi):
        for k in range(3):
            total[sl] += _inside(Q, lo[sl, k], hi[sl, k], off).sum(axis=1)
    return total >= max(int(min_points), 1)


def closing_region(width, depth, gripper):
    """The volume between the pads in each grasp frame: centre (n, 3), size (n, 3), metres:
    X over the fingers' length up to the tips, Y the opening, Z the finger width."""
    w = np.asarray(width, float).reshape(-1)
    d = np.asarray(depth, float).reshape(-1)
    L = gripper.finger_length_m
    c = np.stack([d - L / 2, np.zeros_like(w), np.zeros_like(w)], 1)
    s = np.stack([np.full_like(w, L), w, np.full_like(w, gripper.finger_width_m)], 1)
    return c, s


def points_between_pads(R, T, width, depth, gripper, points_cam: np.ndarray) -> np.ndarray:
    """(n,) int: how many of ``points_cam`` (the target's observed points, camera frame, metres)
    lie between the pads of each grasp (``closing_region``; ``R`` (n, 3, 3), ``T`` (n, 3) camera frame)."""
    n = len(T)
    if n == 0 or points_cam is None or len(points_cam) == 0:
        return np.zeros(n, int)
    c_loc, s_loc = closing_region(width, depth, gripper)
    centers = T + np.einsum("nij,nj->ni", R, c_loc)
    return points_in_boxes_any(points_cam, centers, s_loc, R, 0.0, count=True)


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


def refine_openings(R, T, width, depth, gripper, points_cam: np.ndarray, cfg, min_points: int):
    """Widen openings to the target's observed points (before filtering).

    Where at least ``min_points`` of the target's points (camera frame, metres) lie in the
    volume the open fingers could close on (the closing region at the largest usable opening),
    the finger interval along Y becomes the union of the current one and the points' extent
    opened by ``generators.opening_for`` (plus ``cfg.clearance_m``, but no wider than Eq. 4
    lets through), and the grasp point moves along Y to its middle. Where that union is too wide
    but the points' own opening fits, the interval is the points' opening alone (a standing box
    66 mm thick, boxed at 67 mm: its fingers were left at 67 mm and touched it). Openings only
    grow (one-sided views hide the far side); grasps whose points need more than Eq. 4 allows
    stay as they are.
    Returns ``(T (n, 3), width (n,), refined (n,) bool, between (n,) int)``, camera frame,
    metres; ``between`` counts the target points between the pads of the returned grasps (those
    within the largest usable opening's region, the one queried)."""
    from goalgrasp_data.grasp.generators import OPENING_SPARE_M, opening_for

    n = len(T)
    T = np.array(T, float, copy=True)
    width = np.array(width, float, copy=True)
    refined = np.zeros(n, bool)
    between = np.zeros(n, int)
    if n == 0 or points_cam is None or len(points_cam) == 0:
        return T, width, refined, between
    w_lim = gripper.w_max_m - OPENING_SPARE_M
    c_loc, s_loc = closing_region(np.full(n, w_lim), depth, gripper)              # grasp frame
    lo_box, hi_box = c_loc - 0.5 * s_loc, c_loc + 0.5 * s_loc
    for sl, Q, off in _frame_blocks(np.asarray(points_cam, float), T, np.asarray(R, float),
                                    lo_box[:, None], hi_box[:, None]):
        inside = _inside(Q, lo_box[sl], hi_box[sl], off)
        cnt = inside.sum(axis=1)
        qy = Q[1]                                           # Y about the grasp point: qy - off[:, 1]
        oy = off[:, 1]
        lo = np.where(inside, qy, np.inf).min(axis=1) - oy
        hi = np.where(inside, qy, -np.inf).max(axis=1) - oy
        w = width[sl]
        with np.errstate(invalid="ignore"):                # no points inside: inf - inf
            op = opening_for(hi - lo, gripper, cfg)
            need_lo, need_hi = 0.5 * (lo + hi) - 0.5 * op, 0.5 * (lo + hi) + 0.5 * op
        new_lo = np.minimum(-0.5 * w, need_lo)
        new_hi = np.maximum(0.5 * w, need_hi)
        alone = new_hi - new_lo > w_lim + 1e-9              # the union does not fit: the points' opening
        new_lo, new_hi = np.where(alone, need_lo, new_lo), np.where(alone, need_hi, new_hi)
        new_w = new_hi - new_lo
        ok = (cnt >= min_points) & (new_w > w + 1e-6) & (new_w <= w_lim + 1e-9)
        mid = np.where(ok, 0.5 * (new_lo + new_hi), 0.0)
        w_out = np.where(ok, new_w, w)
        between[sl] = (inside & (np.abs(qy - (oy + mid)[:, None]) <= 0.5 * w_out[:, None])).sum(axis=1)
        T[sl] += mid[:, None] * R[sl, :, 1]
        width[sl] = w_out
        refined[sl] = ok
    return T, width, refined, between
