"""Will a grasp execute on an xArm7 with the xArm Gripper? Kinematic and collision checks,
cheapest first, every failure recorded as a bit (``REASONS``). Vectorised over grasps.

Frames: ``base`` (robot base, z up), grasps given ``base_from_grasp`` (n, 4, 4), metres; the table
top is the plane z = ``table_z`` in the base frame; obstacle boxes are in the base frame.

Collision model (ours, from the xArm7 drawings, rounded up): each link between consecutive DH
frame origins is a chain of spheres of radius ``LINK_RADII_M``; the gripper is its finger and palm
boxes (``grasp.gripper.gripper_boxes``) plus a box for the gripper's body up to the flange. The
base links (0-1) stand on the table and are not tested against it. Obstacles are boxes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from goalgrasp_data.geometry.box3d import boxes_overlap, point_box_distance
from goalgrasp_data.grasp.gripper import GripperSpec, gripper_boxes
from goalgrasp_data.xarm.model import (N_JOINTS, Q_MAX, Q_MIN, Q_READY, STROKE_M, base_from_tcp_of_grasps, ik,
                                       joint_frames, roll_twin)

WIDTH = 1
REACH = 2
IK_GRASP = 4
JOINT_LIMITS = 8
IK_PREGRASP = 16
APPROACH_PATH = 32
COLLISION_TABLE = 64
COLLISION_OBJECTS = 128
TARGET_NOT_IN_GAP = 256
SELF_COLLISION = 512
REASONS = {WIDTH: "width_beyond_stroke", REACH: "out_of_reach", IK_GRASP: "no_ik_grasp",
           JOINT_LIMITS: "joint_limit_margin", IK_PREGRASP: "no_ik_pregrasp", APPROACH_PATH: "approach_joint_jump",
           COLLISION_TABLE: "collision_table", COLLISION_OBJECTS: "collision_objects",
           TARGET_NOT_IN_GAP: "target_not_in_finger_gap", SELF_COLLISION: "self_collision"}

#: sphere radius per link (link i joins DH frame i to frame i+1), metres
LINK_RADII_M = np.array([0.06, 0.06, 0.055, 0.055, 0.05, 0.05, 0.045])
SPHERES_PER_LINK = 4
#: shoulder (joint 2 axis) to TCP at full stretch: d3 + d5 + d7 + TCP + the a offsets, rounded up
MAX_REACH_M = 0.293 + 0.3425 + 0.097 + 0.172 + 0.0775 + 0.076 + 0.0525


@dataclass(frozen=True)
class CheckConfig:
    """Margins (metres / radians) and the approach. Defaults are our choices (docs/xarm.md)."""

    pregrasp_m: float = 0.10            # pre-grasp backed off along the approach
    path_steps: int = 6                 # poses on the straight approach, pre-grasp to grasp
    max_joint_step_rad: float = 0.35    # a larger change between path steps is a jump
    joint_margin_rad: float = np.deg2rad(2.0)
    clearance_m: float = 0.005          # arm and gripper to table and other objects
    ik_seeds: int = 3                   # starts per pose (ready pose, then random), each with the roll twin
    seed: int = 0


def link_spheres(q: np.ndarray) -> np.ndarray:
    """Sphere centres (n, 7, S, 3) along each link, base frame, metres."""
    F = joint_frames(q)[:, :, :3, 3]                                  # (n, 8, 3)
    t = (np.arange(SPHERES_PER_LINK) + 0.5) / SPHERES_PER_LINK
    a, b = F[:, :-1], F[:, 1:]
    return a[:, :, None] + (b - a)[:, :, None] * t[None, None, :, None]


#: the gripper's body between the palm and the flange, extents across (Y, Z), metres: our estimate
#: from the xArm Gripper drawing, rounded up
GRIPPER_BODY_YZ_M = (0.09, 0.06)


def _gripper_boxes_base(base_from_tcp: np.ndarray, grasps_G: np.ndarray, width, depth, gripper):
    """Finger, palm and gripper-body boxes (n, 4) in the base frame at each grasp (grasp frame G).
    The body fills the grasp-frame X range from the flange (``TCP_OFFSET_M`` behind the TCP) to
    the palm's back face."""
    from goalgrasp_data.xarm.model import PAD_CENTRE_M, TCP_OFFSET_M

    c_loc, s_loc = gripper_boxes(width, depth, gripper)
    d = np.asarray(depth, float)
    back = d - gripper.finger_length_m - gripper.palm_depth_m
    flange = d - PAD_CENTRE_M - TCP_OFFSET_M
    n = len(d)
    cb = np.stack([(back + flange) / 2, np.zeros(n), np.zeros(n)], 1)[:, None]
    sb = np.stack([np.maximum(back - flange, 1e-4), np.full(n, GRIPPER_BODY_YZ_M[0]),
                   np.full(n, GRIPPER_BODY_YZ_M[1])], 1)[:, None]
    c_loc, s_loc = np.concatenate([c_loc, cb], 1), np.concatenate([s_loc, sb], 1)
    R = grasps_G[:, :3, :3]
    centers = grasps_G[:, None, :3, 3] + np.einsum("nij,nkj->nki", R, c_loc)
    return centers, s_loc, np.repeat(R[:, None], 4, axis=1)


def _solve(targets: np.ndarray, cfg: CheckConfig, rng) -> tuple[np.ndarray, np.ndarray]:
    """Best IK over seeds and the roll twin: (q (n, 7), ok (n,)), preferring the solution with
    the largest joint-limit margin."""
    n = len(targets)
    best_q = np.zeros((n, N_JOINTS))
    best_m = np.full(n, -np.inf)
    ok_any = np.zeros(n, bool)
    for s in range(cfg.ik_seeds):                          # a few seeds, each vectorised over grasps
        seed = np.tile(Q_READY, (n, 1)) if s == 0 else rng.uniform(np.maximum(Q_MIN, -np.pi),
                                                                     np.minimum(Q_MAX, np.pi), (n, N_JOINTS))
        for T in (targets, roll_twin(targets)):
            q, ok = ik(T, seed)
            m = np.minimum(q - Q_MIN, Q_MAX - q).min(axis=1)
            better = ok & (m > best_m)
            best_q[better], best_m[better] = q[better], m[better]
            ok_any |= ok
    return best_q, ok_any


def check_grasps(base_from_grasp: np.ndarray, width: np.ndarray, depth: np.ndarray, target_box: tuple,
                 other_boxes: tuple, table_z: float = 0.0, gripper: GripperSpec | None = None,
                 cfg: CheckConfig | None = None) -> dict[str, np.ndarray]:
    """Check n grasps. target_box : (center (n,3), size (n,3), R (n,3,3)) each grasp's own object
    box (base frame); other_boxes : (centers (m,3), sizes (m,3), Rs (m,3,3)) obstacles.

    Returns ``reasons`` (n,) int bitmask (0 = executable), ``q_grasp`` / ``q_pregrasp`` (n, 7)
    radians (NaN where no IK), ``joint_margin_rad`` (n,), ``clearance_m`` (n,) smallest distance
    of the arm spheres to the table and obstacles along the path.
    """
    gripper = gripper or GripperSpec()
    cfg = cfg or CheckConfig()
    rng = np.random.default_rng(cfg.seed)
    G = np.asarray(base_from_grasp, np.float64).reshape(-1, 4, 4)
    w, d = np.asarray(width, float), np.asarray(depth, float)
    n = len(G)
    bits = np.zeros(n, np.int64)
    bits[(w < STROKE_M[0]) | (w > STROKE_M[1])] |= WIDTH
    tcp = base_from_tcp_of_grasps(G, d)
    shoulder = np.array([0.0, 0.0, 0.267])
    bits[np.linalg.norm(tcp[:, :3, 3] - shoulder, axis=1) > MAX_REACH_M] |= REACH
    q_g, ok_g = _solve(tcp, cfg, rng)
    bits[~ok_g] |= IK_GRASP
    margin = np.minimum(q_g - Q_MIN, Q_MAX - q_g).min(axis=1)
    bits[ok_g & (margin < cfg.joint_margin_rad)] |= JOINT_LIMITS
    # the straight approach: pre-grasp back along X, IK from the grasp solution step by step
    X = G[:, :3, 0]
    steps = np.linspace(1.0, 0.0, cfg.path_steps)
    q_path = np.zeros((cfg.path_steps, n, N_JOINTS))
    q_prev = q_g.copy()
    path_ok = ok_g.copy()
    for k, s in enumerate(steps[::-1]):                  # grasp -> pre-grasp, a few steps
        T = tcp.copy()
        T[:, :3, 3] -= X * (s * cfg.pregrasp_m)
        q, ok = ik(T, q_prev, iters=30)
        jump = np.abs(q - q_prev).max(axis=1) > cfg.max_joint_step_rad
        if k == 0:
            jump[:] = False
        path_ok &= ok & ~jump
        q_path[k] = q
        q_prev = q
    q_pre = q_path[-1]
    pre_fail = ok_g & ~ik(_pre(tcp, X, cfg.pregrasp_m), q_pre, iters=30)[1]
    bits[pre_fail] |= IK_PREGRASP
    bits[ok_g & ~pre_fail & ~path_ok] |= APPROACH_PATH
    # collisions along the path (arm spheres) and at the grasp (gripper boxes)
    S = link_spheres(q_path.reshape(-1, N_JOINTS)).reshape(cfg.path_steps, n, N_JOINTS, SPHERES_PER_LINK, 3)
    r = LINK_RADII_M[None, None, :, None]
    z_clear = (S[..., 2] - table_z - r)[:, :, 2:].min(axis=(0, 2, 3))            # links 2.. vs table
    clearance = z_clear.copy()
    bits[ok_g & (z_clear < cfg.clearance_m)] |= COLLISION_TABLE
    oc, os_, oR = other_boxes
    if len(oc):
        dist = point_box_distance(S.reshape(-1, 3), np.asarray(oc), np.asarray(os_), np.asarray(oR))
        dist = dist.reshape(cfg.path_steps, n, N_JOINTS, SPHERES_PER_LINK, -1) - r[..., None]
        obj_clear = dist.min(axis=(0, 2, 3, 4))
        clearance = np.minimum(clearance, obj_clear)
        bits[ok_g & (obj_clear < cfg.clearance_m)] |= COLLISION_OBJECTS
    gc, gs, gR = _gripper_boxes_base(tcp, G, w, d, gripper)
    corners_z = _box_min_z(gc.reshape(-1, 3), gs.reshape(-1, 3), gR.reshape(-1, 3, 3)).reshape(n, 4)
    bits[corners_z.min(axis=1) < table_z - 1e-4] |= COLLISION_TABLE
    if len(oc):
        hit = boxes_overlap((gc.reshape(-1, 3), gs.reshape(-1, 3), gR.reshape(-1, 3, 3)),
                            (np.asarray(oc), np.asarray(os_), np.asarray(oR)))
        bits[hit.reshape(n, 4, -1).any(axis=(1, 2))] |= COLLISION_OBJECTS
    # the target must lie in the finger gap: the region the pads sweep when closing from the width
    tc, ts, tR = (np.asarray(x, float).reshape(shape) for x, shape in
                  zip(target_box, ((n, 3), (n, 3), (n, 3, 3)), strict=True))
    gap_c = G[:, :3, 3] + G[:, :3, 0] * (d - gripper.finger_length_m / 2)[:, None]
    gap_s = np.stack([np.full(n, gripper.finger_length_m), np.maximum(w, 1e-4), np.full(n, gripper.finger_width_m)], 1)
    _, which = np.unique(np.round(np.concatenate([tc, ts], 1), 9), axis=0, return_inverse=True)
    for u in np.unique(which):                          # per target object, not per grasp
        sel = np.flatnonzero(which == u)
        inside = boxes_overlap((gap_c[sel], gap_s[sel], G[sel, :3, :3]), (tc[sel[:1]], ts[sel[:1]], tR[sel[:1]]))
        bits[sel[~inside[:, 0]]] |= TARGET_NOT_IN_GAP
    # self-collision: spheres of links at least 3 apart, at the grasp
    Sg = link_spheres(q_g)
    i, j = np.triu_indices(N_JOINTS, 3)
    dd = np.linalg.norm(Sg[:, i, :, None] - Sg[:, j, None], axis=-1) - (LINK_RADII_M[i] + LINK_RADII_M[j])[None, :, None, None]
    bits[ok_g & (dd.min(axis=(1, 2, 3)) < 0)] |= SELF_COLLISION
    nan = np.full((n, N_JOINTS), np.nan)
    return {"reasons": bits, "q_grasp": np.where(ok_g[:, None], q_g, nan),
            "q_pregrasp": np.where((ok_g & ~pre_fail)[:, None], q_pre, nan),
            "joint_margin_rad": np.where(ok_g, margin, np.nan), "clearance_m": np.where(ok_g, clearance, np.nan)}


def _pre(tcp: np.ndarray, X: np.ndarray, back: float) -> np.ndarray:
    T = tcp.copy()
    T[:, :3, 3] -= X * back
    return T


def _box_min_z(c, s, R):
    from goalgrasp_data.geometry.box3d import box_corners

    return box_corners(c, s, R)[..., 2].min(axis=1)


def reason_names(bits: int) -> list[str]:
    return [name for b, name in REASONS.items() if bits & b]
