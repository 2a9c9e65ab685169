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
                                       joint_frames, roll_twin, tcp_from_flange)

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
APPROACH_OFF_LINE = 1024
REASONS = {WIDTH: "width_beyond_stroke", REACH: "out_of_reach", IK_GRASP: "no_ik_grasp",
           JOINT_LIMITS: "joint_limit_margin", IK_PREGRASP: "no_ik_pregrasp", APPROACH_PATH: "approach_joint_jump",
           COLLISION_TABLE: "collision_table", COLLISION_OBJECTS: "collision_objects",
           TARGET_NOT_IN_GAP: "target_not_in_finger_gap", SELF_COLLISION: "self_collision",
           APPROACH_OFF_LINE: "approach_off_line"}

#: sphere radius per link (link i joins DH frame i to frame i+1), metres
LINK_RADII_M = np.array([0.06, 0.06, 0.055, 0.055, 0.05, 0.05, 0.045])
SPHERES_PER_LINK = 4
#: shoulder (joint 2 axis) to TCP at full stretch: d3 + d5 + d7 + TCP + the a offsets, rounded up
MAX_REACH_M = 0.293 + 0.3425 + 0.097 + 0.172 + 0.0775 + 0.076 + 0.0525


@dataclass(frozen=True)
class CheckConfig:
    """Margins (metres / radians) and the approach. Defaults are our choices (docs/xarm.md)."""

    pregrasp_m: float = 0.10            # pre-grasp backed off along the approach
    path_steps: int = 6                 # waypoints on the straight approach, pre-grasp to grasp (2 cm apart)
    max_joint_step_rad: float = 0.35    # a larger change between consecutive waypoints is a jump
    line_substeps: int = 8              # FK points per segment when checking the joint-space move
    max_line_dev_m: float = 0.002       # the TCP may leave the approach line by this much between waypoints
    joint_margin_rad: float = np.deg2rad(2.0)
    clearance_m: float = 0.005          # arm and gripper to table and other objects
    ik_seeds: int = 3                   # starts per pose (ready pose, then random), each with the roll twin
    seed: int = 0


def link_spheres(q: np.ndarray) -> np.ndarray:
    """Sphere centres (n, 7, S, 3) along each link for joint vectors q (n, 7) radians, base frame, metres."""
    return _spheres_from_frames(joint_frames(q))


#: the gripper's body between the palm and the flange, extents across (Y, Z), metres: our estimate
#: from the xArm Gripper drawing, rounded up
GRIPPER_BODY_YZ_M = (0.09, 0.06)


def _gripper_boxes_base(grasps_G: np.ndarray, width, depth, gripper):
    """Finger, palm and gripper-body boxes (n, 4) in the base frame at each grasp pose
    ``grasps_G`` (n, 4, 4), base frame, metres.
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


def _solve(targets: np.ndarray, cfg: CheckConfig, rng) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Best IK over seeds and the roll twin for TCP poses ``targets`` (n, 4, 4), base frame,
    metres: (q (n, 7) radians, ok (n,), twin (n,) bool: the solution reaches ``roll_twin`` of
    the target), preferring the solution with the largest joint-limit margin. All seeds and both
    twins go through one batched IK call."""
    n = len(targets)
    seeds = [np.tile(Q_READY, (n, 1))] + [rng.uniform(np.maximum(Q_MIN, -np.pi), np.minimum(Q_MAX, np.pi), (n, N_JOINTS))
                                          for _ in range(cfg.ik_seeds - 1)]
    tw = roll_twin(targets)
    T = np.concatenate([x for _ in seeds for x in (targets, tw)])            # (seed, twin, n) stacked
    S = np.concatenate([x for x in seeds for _ in range(2)])
    q, ok = ik(T, S)
    q, ok = q.reshape(-1, n, N_JOINTS), ok.reshape(-1, n)
    m = np.where(ok, np.minimum(q - Q_MIN, Q_MAX - q).min(axis=2), -np.inf)
    best = m.argmax(axis=0)                                 # first of equal margins, as a loop would keep
    cols = np.arange(n)
    return q[best, cols], ok.any(axis=0), (best % 2 == 1) & ok.any(axis=0)


def approach_waypoints(tcp: np.ndarray, back_m: float, steps: int) -> np.ndarray:
    """TCP poses (n, steps, 4, 4), base frame, metres, on the straight approach: waypoint 0 is
    the pre-grasp ``back_m`` back along the approach (tool z), the last is ``tcp`` itself; equal
    spacing, the orientation of ``tcp`` throughout."""
    s = back_m * (1.0 - np.linspace(0.0, 1.0, steps))                        # pre-grasp -> grasp
    W = np.repeat(np.asarray(tcp, np.float64)[:, None], steps, axis=1)
    W[:, :, :3, 3] -= tcp[:, None, :3, 2] * s[None, :, None]
    return W


def solve_approach(tcp_branch: np.ndarray, q_grasp: np.ndarray, cfg: CheckConfig) -> tuple[np.ndarray, np.ndarray]:
    """Joint trajectory (n, path_steps, 7) radians from the pre-grasp (waypoint 0) to the grasp
    (the last, ``q_grasp``) along the straight approach of ``tcp_branch`` (n, 4, 4) base frame,
    metres: the grasp's TCP pose on the branch of the chosen solution (``roll_twin`` already
    applied where the grasp solution is the twin), so every waypoint is solved for the same
    physical gripper orientation. IK at each waypoint is seeded from the next one towards the
    grasp. Returns (trajectory, ik_ok (n, path_steps) bool)."""
    n = len(tcp_branch)
    W = approach_waypoints(tcp_branch, cfg.pregrasp_m, cfg.path_steps)
    traj = np.zeros((n, cfg.path_steps, N_JOINTS))
    ok = np.ones((n, cfg.path_steps), bool)
    traj[:, -1] = q_grasp
    for k in range(cfg.path_steps - 2, -1, -1):          # grasp -> pre-grasp: each waypoint seeds the next
        traj[:, k], ok[:, k] = ik(W[:, k], traj[:, k + 1], iters=30)
    return traj, ok


def interpolate_joints(traj: np.ndarray, substeps: int) -> np.ndarray:
    """Configurations (n, (w - 1) * substeps + 1, 7) radians the arm passes through when it moves
    linearly in joint space between consecutive waypoints of ``traj`` (n, w, 7), as a joint move
    of the controller does: the waypoints themselves and ``substeps - 1`` points between each."""
    n, w, _ = traj.shape
    t = np.arange(substeps) / substeps
    seg = traj[:, :-1, None] + (traj[:, 1:] - traj[:, :-1])[:, :, None] * t[None, None, :, None]
    return np.concatenate([seg.reshape(n, (w - 1) * substeps, N_JOINTS), traj[:, -1:]], axis=1)


def line_deviation(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance (n, c) metres of points (n, c, 3) from the segments a -> b (n, 3) each, one frame."""
    ab = b - a
    u = np.einsum("nci,ni->nc", points - a[:, None], ab) / np.maximum(np.einsum("ni,ni->n", ab, ab), 1e-18)[:, None]
    foot = a[:, None] + np.clip(u, 0.0, 1.0)[..., None] * ab[:, None]
    return np.linalg.norm(points - foot, axis=-1)


def check_grasps(base_from_grasp: np.ndarray, width: np.ndarray, depth: np.ndarray, target_box: tuple,
                 other_boxes: tuple, table_z: float = 0.0, gripper: GripperSpec | None = None,
                 cfg: CheckConfig | None = None, obstacle_mask: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Check n grasps ``base_from_grasp`` (n, 4, 4), base frame, metres. target_box : (center
    (n,3), size (n,3), R (n,3,3)) each grasp's own object box (base frame); other_boxes :
    (centers (m,3), sizes (m,3), Rs (m,3,3)) obstacles; ``obstacle_mask`` (n, m) bool says which
    obstacles count for which grasp (default: all for all; ``check_scene`` passes every object of
    the scene but the grasp's own, so a whole scene is one batch).

    The approach is one joint trajectory on one branch: the grasp's IK solution picks the roll
    twin once, then ``path_steps`` Cartesian waypoints on the straight line from the pre-grasp to
    the grasp are solved on that branch, each seeded from its neighbour. The path is executable
    when every waypoint has IK, no joint changes by more than ``max_joint_step_rad`` between any
    two consecutive waypoints (the first step included), and, moving linearly in joint space
    between waypoints (``line_substeps`` points per segment), the TCP stays within
    ``max_line_dev_m`` of the straight line. The arm's collision checks cover the same
    configurations (waypoints and the points between them), the gripper's every waypoint.

    Returns ``reasons`` (n,) int bitmask (0 = executable), ``q_grasp`` / ``q_pregrasp`` (n, 7)
    radians (NaN where no IK), ``trajectory`` (n, path_steps, 7) radians, pre-grasp first and the
    grasp last (NaN where a waypoint has no IK), ``twin`` (n,) bool (the grasp solution reaches
    the roll twin of the grasp's TCP pose), ``joint_margin_rad`` (n,) the smallest distance of
    any joint to its limit along the trajectory, ``max_joint_step_rad``
    (n,) the largest joint change between consecutive waypoints, ``line_dev_m`` (n,) the TCP's
    largest distance from the approach line, and ``clearance_m`` (n,) the smallest distance of
    the arm spheres to the table and obstacles along the path.
    """
    gripper = gripper or GripperSpec()
    cfg = cfg or CheckConfig()
    rng = np.random.default_rng(cfg.seed)
    G = np.asarray(base_from_grasp, np.float64).reshape(-1, 4, 4)
    w, d = np.asarray(width, float), np.asarray(depth, float)
    n = len(G)
    oc, os_, oR = (np.asarray(x, float) for x in other_boxes)
    oc, os_, oR = oc.reshape(-1, 3), os_.reshape(-1, 3), oR.reshape(-1, 3, 3)
    mask = np.ones((n, len(oc)), bool) if obstacle_mask is None else np.asarray(obstacle_mask, bool).reshape(n, len(oc))
    bits = np.zeros(n, np.int64)
    bits[(w < STROKE_M[0]) | (w > STROKE_M[1])] |= WIDTH
    tcp = base_from_tcp_of_grasps(G, d)
    shoulder = np.array([0.0, 0.0, 0.267])
    far = np.linalg.norm(tcp[:, :3, 3] - shoulder, axis=1) > MAX_REACH_M
    bits[far] |= REACH
    # IK for the grasp (beyond the stretched arm there is none: not searched)
    q_g, ok_g, twin = np.zeros((n, N_JOINTS)), np.zeros(n, bool), np.zeros(n, bool)
    near = np.flatnonzero(~far)
    if len(near):
        q_g[near], ok_g[near], twin[near] = _solve(tcp[near], cfg, rng)
    bits[~ok_g] |= IK_GRASP
    margin = np.minimum(q_g - Q_MIN, Q_MAX - q_g).min(axis=1)
    bits[ok_g & (margin < cfg.joint_margin_rad)] |= JOINT_LIMITS
    # the approach on the grasp solution's branch: one twin choice for the whole path
    P = cfg.path_steps
    traj = np.full((n, P, N_JOINTS), np.nan)
    wp_ok = np.zeros((n, P), bool)
    tcp_branch = np.where(twin[:, None, None], roll_twin(tcp), tcp)
    act = np.flatnonzero(ok_g)
    step = np.full(n, np.nan)
    dev = np.full(n, np.nan)
    clearance = np.full(n, np.nan)
    if len(act):
        traj[act], wp_ok[act] = solve_approach(tcp_branch[act], q_g[act], cfg)
        ta = traj[act]
        solved = wp_ok[act].all(axis=1)                  # jump and line tests mean something where IK held
        bits[act[~wp_ok[act, 0]]] |= IK_PREGRASP
        margin[act] = np.minimum(ta - Q_MIN, Q_MAX - ta).min(axis=(1, 2))      # the whole path keeps the margin
        bits[act[solved & (margin[act] < cfg.joint_margin_rad)]] |= JOINT_LIMITS
        step[act] = np.abs(np.diff(ta, axis=1)).max(axis=(1, 2))             # every step, the first included
        bits[act[~wp_ok[act, 1:-1].all(axis=1) | (solved & (step[act] > cfg.max_joint_step_rad))]] |= APPROACH_PATH
        # what the arm passes through: waypoints and linear joint interpolation between them
        Q = interpolate_joints(ta, cfg.line_substeps)                           # (a, c, 7)
        c = Q.shape[1]
        F = joint_frames(Q.reshape(-1, N_JOINTS))                                # (a c, 8, 4, 4)
        p_tcp = (F[:, -1] @ tcp_from_flange())[:, :3, 3].reshape(len(act), c, 3)
        W = approach_waypoints(tcp_branch[act], cfg.pregrasp_m, P)
        dev[act] = line_deviation(p_tcp, W[:, 0, :3, 3], W[:, -1, :3, 3]).max(axis=1)
        bits[act[solved & (dev[act] > cfg.max_line_dev_m)]] |= APPROACH_OFF_LINE
        # collisions of the arm spheres along the path
        S = _spheres_from_frames(F).reshape(len(act), c, N_JOINTS, SPHERES_PER_LINK, 3)
        r = LINK_RADII_M[None, None, :, None]
        z_clear = (S[..., 2] - table_z - r)[:, :, 2:].min(axis=(1, 2, 3))        # links 2.. vs table
        clearance[act] = z_clear
        bits[act[z_clear < cfg.clearance_m]] |= COLLISION_TABLE
        if len(oc):
            dist = point_box_distance(S.reshape(-1, 3), oc, os_, oR).reshape(len(act), -1, len(oc))
            dist = np.where(mask[act][:, None, :], dist, np.inf).reshape(len(act), c, N_JOINTS, SPHERES_PER_LINK, -1)
            obj_clear = (dist - r[..., None]).min(axis=(1, 2, 3, 4))
            clearance[act] = np.minimum(clearance[act], obj_clear)
            bits[act[obj_clear < cfg.clearance_m]] |= COLLISION_OBJECTS
        # self-collision: spheres of links at least 3 apart, anywhere on the path
        i, j = np.triu_indices(N_JOINTS, 3)
        Sf = S.reshape(-1, N_JOINTS, SPHERES_PER_LINK, 3)
        dd = np.linalg.norm(Sf[:, i, :, None] - Sf[:, j, None], axis=-1) - (LINK_RADII_M[i] + LINK_RADII_M[j])[None, :, None, None]
        bits[act[dd.reshape(len(act), -1).min(axis=1) < 0]] |= SELF_COLLISION
    # the gripper's boxes at every waypoint of the approach (the grasp's own orientation, the
    # TCP on the line) against the table and the other objects
    Gw = np.repeat(G[:, None], P, axis=1)
    Gw[:, :, :3, 3] -= G[:, None, :3, 0] * (cfg.pregrasp_m * (1.0 - np.linspace(0.0, 1.0, P)))[None, :, None]
    gc, gs, gR = _gripper_boxes_base(Gw.reshape(-1, 4, 4), np.repeat(w, P), np.repeat(d, P), gripper)
    corners_z = _box_min_z(gc.reshape(-1, 3), gs.reshape(-1, 3), gR.reshape(-1, 3, 3)).reshape(n, -1)
    bits[corners_z.min(axis=1) < table_z - 1e-4] |= COLLISION_TABLE
    if len(oc):
        hit = boxes_overlap((gc.reshape(-1, 3), gs.reshape(-1, 3), gR.reshape(-1, 3, 3)), (oc, os_, oR))
        hit = hit.reshape(n, -1, len(oc)) & mask[:, None, :]
        bits[hit.any(axis=(1, 2))] |= COLLISION_OBJECTS
    # the target must lie in the finger gap: the region the pads sweep when closing from the width
    tc, ts, tR = (np.asarray(x, float).reshape(shape) for x, shape in
                  zip(target_box, ((n, 3), (n, 3), (n, 3, 3)), strict=True))
    gap_c = G[:, :3, 3] + G[:, :3, 0] * (d - gripper.finger_length_m / 2)[:, None]
    gap_s = np.stack([np.full(n, gripper.finger_length_m), np.maximum(w, 1e-4), np.full(n, gripper.finger_width_m)], 1)
    _, which = np.unique(np.round(np.concatenate([tc, ts], 1), 9), axis=0, return_inverse=True)
    which = which.reshape(-1)
    for u in np.unique(which):                          # per target object, not per grasp
        sel = np.flatnonzero(which == u)
        inside = boxes_overlap((gap_c[sel], gap_s[sel], G[sel, :3, :3]), (tc[sel[:1]], ts[sel[:1]], tR[sel[:1]]))
        bits[sel[~inside[:, 0]]] |= TARGET_NOT_IN_GAP
    nan = np.full((n, N_JOINTS), np.nan)
    full = ok_g & wp_ok.all(axis=1)
    return {"reasons": bits, "q_grasp": np.where(ok_g[:, None], q_g, nan),
            "q_pregrasp": np.where((ok_g & wp_ok[:, 0])[:, None], traj[:, 0], nan),
            "trajectory": np.where(full[:, None, None], traj, np.nan), "twin": twin & ok_g,
            "joint_margin_rad": np.where(ok_g, margin, np.nan), "max_joint_step_rad": step, "line_dev_m": dev,
            "clearance_m": clearance}


def _spheres_from_frames(F: np.ndarray) -> np.ndarray:
    """Sphere centres (k, 7, S, 3) along each link from joint frames F (k, 8, 4, 4), base frame, metres."""
    P = F[:, :, :3, 3]
    t = (np.arange(SPHERES_PER_LINK) + 0.5) / SPHERES_PER_LINK
    a, b = P[:, :-1], P[:, 1:]
    return a[:, :, None] + (b - a)[:, :, None] * t[None, None, :, None]


def _box_min_z(c, s, R):
    from goalgrasp_data.geometry.box3d import box_corners

    return box_corners(c, s, R)[..., 2].min(axis=1)


def reason_names(bits: int) -> list[str]:
    return [name for b, name in REASONS.items() if bits & b]
