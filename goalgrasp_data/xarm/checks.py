"""Will a grasp execute on an xArm7 with the xArm Gripper? Kinematic and collision checks,
cheapest first, every failure recorded as a bit (``REASONS``). Vectorised over grasps.

Frames: ``base`` (robot base, z up), grasps given ``base_from_grasp`` (n, 4, 4), metres; the table
top is the plane z = ``table_z`` in the base frame; obstacle boxes are in the base frame.

Collision model (``envelope.py``, from UFACTORY's meshes): each link is covered by capsules fitted
to its mesh, each capsule by a chain of spheres (``envelope.SPHERE_R``, no waist below the
capsule's radius); the gripper is its housing, knuckles and fingers as boxes placed by the
linkage at the opening (``envelope.gripper_boxes_grasp``). The base and link 1 stand on the
table and are not tested against it. Obstacles are boxes, observed points and keep-out boxes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from goalgrasp_data.geometry.box3d import boxes_overlap, point_box_distance
from goalgrasp_data.xarm import envelope as E
from goalgrasp_data.grasp.gripper import GripperSpec
from goalgrasp_data.xarm.model import (DH_A, DH_D, N_JOINTS, Q_MAX, Q_MIN, Q_READY, STROKE_M, base_from_tcp_of_grasps,
                                       fk_tcp, ik, joint_frames, roll_twin, tcp_from_flange)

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
TRANSFER_COLLISION = 2048
HELD_COLLISION = 4096
COLLISION_POINTS = 8192
COLLISION_KEEPOUT = 16384
REASONS = {WIDTH: "width_beyond_stroke", REACH: "out_of_reach", IK_GRASP: "no_ik_grasp",
           JOINT_LIMITS: "joint_limit_margin", IK_PREGRASP: "no_ik_pregrasp", APPROACH_PATH: "approach_joint_jump",
           COLLISION_TABLE: "collision_table", COLLISION_OBJECTS: "collision_objects",
           TARGET_NOT_IN_GAP: "target_not_in_finger_gap", SELF_COLLISION: "self_collision",
           APPROACH_OFF_LINE: "approach_off_line", TRANSFER_COLLISION: "transfer_collision",
           HELD_COLLISION: "held_object_collision", COLLISION_POINTS: "collision_observed_points",
           COLLISION_KEEPOUT: "collision_keepout"}
#: what made a swept move fail (``sweep_check``'s ``cause``): observed points, keep-out boxes, the rest
CAUSE_POINTS, CAUSE_KEEPOUT, CAUSE_OTHER = 1, 2, 4

#: the arm's collision spheres (``envelope``): DH frame, radius (N,) metres
SPHERE_FRAME, SPHERE_R = E.SPHERE_FRAME, E.SPHERE_R
N_SPHERES = len(SPHERE_R)
#: sphere pairs of the self-collision test: links at least two DH frames apart (neighbours
#: share their joint's housing); none of these pairs overlaps at the ready pose
SELF_I, SELF_J = E.self_pairs(2)
#: a retreat direction whose cosine with the contact normal towards an overlapping neighbour is
#: above this (about 84 deg or less between them) moves the object into it
HELD_INTO_COS = 0.1
#: the gripper's boxes are tested against the spheres of DH frames below this (frames 0-5: all but
#: frame 6, whose pose to the flange only joint 7 turns, and which the housing is mounted against,
#: and the flange's own frame 7); the held object's box against frames below ``HELD_VS_FRAMES``
GRIPPER_VS_FRAMES = 6
HELD_VS_FRAMES = 7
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
    open_extra_m: float = 0.02          # the gripper opens to width + this (capped at the stroke) before the approach
    transfer_sweep_m: float = 0.004     # the most any point of the arm or gripper moves between transfer samples
    via_rise_m: float = 0.15            # the lift-first via pose: the pre-grasp TCP this much higher (base z)
    held_table_allow_m: float = 0.003   # the held object (its box) may stay this close to / touch the table on the way back
    seed: int = 0


def flange_boxes_link_gap(F: np.ndarray, S: np.ndarray, flange_boxes: tuple) -> np.ndarray:
    """The gripper against the arm's own links: (c,) metres, the smallest distance between the
    spheres of DH frames below ``GRIPPER_VS_FRAMES`` and the gripper's boxes riding on the flange
    (all B boxes where B is ``envelope.N_GRIPPER_BOXES``, else the first B - 1), and between the
    spheres below ``HELD_VS_FRAMES`` and the last box where B is larger (the held object, after
    the gripper open and closed), at c configurations. ``F`` (c, 8, 4, 4) the joint
    frames, ``S`` (c, N, 3) the sphere centres (base frame); ``flange_boxes`` (centres (c, B, 3),
    sizes (c, B, 3), Rs (c, B, 3, 3)) each configuration's boxes in the flange frame (metres).
    Negative where a sphere reaches into a box (by at most its radius)."""
    fc, fs, fR = flange_boxes
    R7, o7 = F[:, -1, :3, :3], F[:, -1, :3, 3]
    use = SPHERE_FRAME < HELD_VS_FRAMES
    local = np.einsum("cji,cpj->cpi", R7, S[:, use] - o7[:, None])                 # flange frame
    q = np.abs(np.einsum("cbji,cpbj->cpbi", fR, local[:, :, None] - fc[:, None])) - 0.5 * fs[:, None]
    d = np.linalg.norm(np.maximum(q, 0.0), axis=-1) - SPHERE_R[use][None, :, None]   # (c, N', B)
    B = fc.shape[1]
    grip = np.arange(B) < (B if B <= E.N_GRIPPER_BOXES else B - 1)
    d = np.where(grip[None, None] & (SPHERE_FRAME[use] >= GRIPPER_VS_FRAMES)[None, :, None], np.inf, d)
    return d.min(axis=(1, 2))


def link_spheres(q: np.ndarray) -> np.ndarray:
    """Sphere centres (n, N, 3) of the arm's envelope for joint vectors q (n, 7) radians, base frame, metres."""
    return _spheres_from_frames(joint_frames(q))


def _gripper_boxes_base(grasps_G: np.ndarray, width, depth, gripper):
    """The gripper's envelope boxes (``envelope.gripper_boxes_grasp``: housing, knuckles and
    fingers, the pads ``width`` (n,) metres apart) at each grasp pose ``grasps_G`` (n, 4, 4),
    base frame, metres: centres (n, 7, 3), sizes (n, 7, 3), Rs (n, 7, 3, 3), base frame."""
    c_loc, s_loc, R_loc = E.gripper_boxes_grasp(width, depth)
    R = grasps_G[:, :3, :3]
    centers = grasps_G[:, None, :3, 3] + np.einsum("nij,nkj->nki", R, c_loc)
    return centers, s_loc, np.einsum("nij,nkjl->nkil", R, R_loc)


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


#: joints whose range spans more than one turn (J1, J3, J5, J7: +-360 deg), so q and q -+ 2 pi
#: are the same pose and both reachable
WRAPPING_JOINTS = (Q_MAX - Q_MIN) > 2 * np.pi + 1e-9
#: distance between consecutive DH frame origins (link k joins frame k to frame k + 1), metres
LINK_LENGTHS_M = np.hypot(DH_A, DH_D)


def nearest_turn(traj: np.ndarray, q_ref: np.ndarray, margin: float) -> np.ndarray:
    """Joint trajectories ``traj`` (n, w, 7) radians shifted by whole turns on the joints that
    allow it (``WRAPPING_JOINTS``), so their first waypoint lies within pi of ``q_ref`` (7,)
    radians: the same physical path, and the shortest joint move from ``q_ref`` to it. A joint
    keeps its values where the shifted ones would come within ``margin`` radians of a limit."""
    k = np.where(WRAPPING_JOINTS, np.round((traj[:, :1] - q_ref) / (2 * np.pi)), 0.0)
    shifted = traj - 2 * np.pi * k
    fits = ((shifted >= Q_MIN + margin) & (shifted <= Q_MAX - margin)).all(axis=1, keepdims=True)
    return np.where(fits, shifted, traj)


def lever_arms(extent_m: np.ndarray) -> np.ndarray:
    """Per move (n, 7) metres: a bound on the distance of any point of the arm's collision
    spheres' centres and of the gripper from joint i's axis: the links from joint i's origin to
    the flange (triangle inequality along the chain) plus ``extent_m`` (n,), the farthest gripper
    point from the flange origin. A joint turning by dq moves no point more than dq times it."""
    return np.cumsum(LINK_LENGTHS_M[::-1])[::-1][None] + np.asarray(extent_m, float)[:, None]


def _sat_pairs(ca, sa, Ra, cb, sb, Rb):
    """The separating-axis test of paired oriented boxes (p of each, one frame, metres):
    ``L`` (p, 15, 3) the candidate axes (both boxes' axes and their cross products; zero where
    edges are parallel), ``sep`` (p, 15) the signed projection of b's centre minus a's on each,
    ``r`` (p, 15) the two boxes' projected half-extents summed, ``valid`` (p, 15) the non-zero axes."""
    A, B = np.swapaxes(Ra, 1, 2), np.swapaxes(Rb, 1, 2)                          # (p, 3 axes, 3)
    cross = np.cross(A[:, :, None, :], B[:, None, :, :]).reshape(len(ca), 9, 3)
    norm = np.linalg.norm(cross, axis=-1, keepdims=True)
    cross = np.where(norm > 1e-9, cross / np.maximum(norm, 1e-300), 0.0)          # parallel edges: no axis
    L = np.concatenate([A, B, cross], axis=1)                                    # (p, 15, 3) unit or zero
    sep = np.einsum("pkc,pc->pk", L, cb - ca)
    r = (np.einsum("pkj,pj->pk", np.abs(L @ np.swapaxes(A, 1, 2)), 0.5 * sa)
         + np.einsum("pkj,pj->pk", np.abs(L @ np.swapaxes(B, 1, 2)), 0.5 * sb))
    return L, sep, r, np.linalg.norm(L, axis=-1) > 0.5


def boxes_gap(a: tuple, b: tuple, near_m: float = 0.05) -> np.ndarray:
    """A lower bound (p, k) metres on the distance between each of the oriented boxes ``a``
    (centres (p, 3), sizes (p, 3), Rs (p, 3, 3)) and each of ``b`` (k boxes), one frame: the gap
    between their bounding spheres, and for pairs closer than ``near_m`` the largest gap between
    their projections on the 15 separating-axis candidates (a projection never lengthens a
    distance). Zero or negative where they may touch; positive exactly where the separating-axis
    test finds them apart."""
    ca, sa, Ra = (np.asarray(x, float) for x in a)
    cb, sb, Rb = (np.asarray(x, float) for x in b)
    ra, rb = 0.5 * np.linalg.norm(sa, axis=1), 0.5 * np.linalg.norm(sb, axis=1)
    out = np.linalg.norm(ca[:, None] - cb[None], axis=-1) - ra[:, None] - rb[None]
    i, j = np.nonzero(out < near_m)
    if len(i):
        _, sep, r, valid = _sat_pairs(ca[i], sa[i], Ra[i], cb[j], sb[j], Rb[j])
        gap = np.where(valid, np.abs(sep) - r, -np.inf).max(axis=1)
        out[i, j] = np.maximum(out[i, j], gap)
    return out


def boxes_in_flange(q: np.ndarray, boxes: tuple) -> tuple:
    """Boxes given in the base frame at configurations ``q`` (n, 7) radians: centres (n, B, 3),
    sizes (n, B, 3), Rs (n, B, 3, 3), metres, one set per configuration, expressed in that
    configuration's flange frame (what rides on the flange from there on)."""
    c, s, R = boxes
    F = joint_frames(np.asarray(q, float))[:, -1]
    R7, o7 = F[:, :3, :3], F[:, :3, 3]
    return np.einsum("nji,nkj->nki", R7, c - o7[:, None]), s, np.einsum("nji,nkjl->nkil", R7, R)


def contact_normals(a: tuple, b: tuple) -> np.ndarray:
    """For pairs of overlapping oriented boxes ``a`` and ``b`` (centres (p, 3), sizes (p, 3), Rs
    (p, 3, 3), one frame, metres): the unit separating-axis candidate along which they overlap
    least (the direction of the contact), oriented from a's centre towards b's: (p, 3)."""
    ca, sa, Ra = (np.asarray(x, float) for x in a)
    cb, sb, Rb = (np.asarray(x, float) for x in b)
    L, sep, r, valid = _sat_pairs(ca, sa, Ra, cb, sb, Rb)
    rows = np.arange(len(ca))
    k = np.argmax(np.where(valid, np.abs(sep) - r, -np.inf), axis=1)
    return L[rows, k] * np.where(sep[rows, k] < 0, -1.0, 1.0)[:, None]


def _sample_measures(Q, move, flange_boxes, boxes, mask, table_z, chunk: int = 4096,
                     z_allow: np.ndarray | None = None, gap_allow: np.ndarray | None = None,
                     world: dict | None = None) -> dict[str, np.ndarray]:
    """Distances metres at configurations ``Q`` (N, 7) radians, sample i belonging to move
    ``move[i]``: ``sphere`` (N, 7 * S) each arm sphere's distance to the table plane (links 2-7)
    or the nearest box that counts for the move (``mask`` (m, k)); and (N,): ``self`` the smallest gap
    between spheres of links at least 3 apart, and between the gripper boxes and the spheres of
    the links away from the wrist (``flange_boxes_link_gap``); ``gripper_z`` the gripper boxes' lowest point
    above the table; ``gripper_gap`` a lower bound on the gripper boxes' distance to the boxes
    that count (``boxes_gap``). ``flange_boxes`` (centres (m, 4, 3), sizes, Rs (m, 4, 3, 3)) are
    each move's gripper boxes in the flange frame; ``boxes`` and ``table_z`` (m,) base frame.
    ``z_allow`` (m, B) metres, optional: added to each flange box's lowest point before the table
    test (the held object may graze the table it was lifted from; 0 for the gripper's own boxes).
    ``gap_allow`` (m, B, k) metres, optional: added to each flange box's gap to each box (the held
    object's allowance for a neighbour its box already overlaps, ``check_held``; else 0).
    ``world`` (optional, ``_world``): ``points`` (``PointObstacles`` or None) gives ``points`` (N,)
    a lower bound on the flange boxes' distance to the observed points that count for the move
    (owner -1, or ``mask[move, owner]``); ``keepout`` boxes give ``keepout`` (N,) the smallest
    distance of the arm's spheres and (a lower bound) of the flange boxes to them; inf without."""
    fc, fs, fR = flange_boxes
    world = world or {}
    pts = world.get("points")
    kc, ks, kR = world.get("keepout", (np.zeros((0, 3)),) * 3)
    za = np.zeros(fc.shape[:2]) if z_allow is None else np.asarray(z_allow, float)
    bc, bs, bR = boxes
    out = {k: np.full(len(Q), np.inf) for k in ("self", "gripper_z", "gripper_gap", "points", "keepout")}
    out["sphere"] = np.empty((len(Q), N_SPHERES))
    r = SPHERE_R[None]
    rr = (SPHERE_R[SELF_I] + SPHERE_R[SELF_J])[None]
    for a in range(0, len(Q), chunk):                   # chunks of configurations, not grasps
        q, mv = Q[a:a + chunk], move[a:a + chunk]
        c = len(q)
        F = joint_frames(q)
        S = _spheres_from_frames(F)                                          # (c, N, 3)
        clear = S[..., 2] - table_z[mv, None] - r
        clear[:, ~E.SPHERE_VS_TABLE] = np.inf                                # the base and link 1 stand on the table
        R7, o7 = F[:, -1, :3, :3], F[:, -1, :3, 3]
        gc = (o7[:, None] + np.einsum("cij,ckj->cki", R7, fc[mv])).reshape(-1, 3)      # the gripper rides on the flange
        gR = np.einsum("cij,ckjl->ckil", R7, fR[mv]).reshape(-1, 3, 3)
        gs = fs[mv].reshape(-1, 3)
        gap = np.full(c, np.inf)
        if len(bc):
            d = point_box_distance(S.reshape(-1, 3), bc, bs, bR).reshape(c, N_SPHERES, -1)
            d = np.where(mask[mv][:, None], d - r[..., None], np.inf)
            clear = np.minimum(clear, d.min(axis=2))
            g = boxes_gap((gc, gs, gR), (bc, bs, bR)).reshape(c, -1, len(bc))
            if gap_allow is not None:
                g = g + gap_allow[mv]
            gap = np.where(mask[mv][:, None], g, np.inf).min(axis=(1, 2))
        out["sphere"][a:a + c] = clear.reshape(c, -1)
        own = flange_boxes_link_gap(F, S, (fc[mv], fs[mv], fR[mv]))
        out["self"][a:a + c] = np.minimum((np.linalg.norm(S[:, SELF_I] - S[:, SELF_J], axis=-1) - rr).min(axis=1), own)
        out["gripper_z"][a:a + c] = (_box_min_z(gc, gs, gR).reshape(c, -1) + za[mv]).min(axis=1) - table_z[mv]
        out["gripper_gap"][a:a + c] = gap
        nb = fc.shape[1]
        if pts is not None:
            out["points"][a:a + c] = pts.boxes_gap(gc, gs, gR, np.repeat(mv, nb), mask).reshape(c, nb).min(axis=1)
        if len(kc):
            ks_ = (point_box_distance(S.reshape(-1, 3), kc, ks, kR).reshape(c, N_SPHERES, -1)
                   - r[..., None]).min(axis=(1, 2))
            kg = boxes_gap((gc, gs, gR), (kc, ks, kR)).reshape(c, -1).min(axis=1)
            out["keepout"][a:a + c] = np.minimum(ks_, kg)
    return out


def _sphere_levers() -> np.ndarray:
    """(N, 7) metres: for each arm sphere centre, a bound on its distance from joint i's axis,
    by the chain from joint i's origin (DH frame i) along the frame origins to the sphere's frame,
    plus the centre's distance from that frame's origin; 0 for the joints that do not move it
    (joint i, 0-based, moves DH frames i + 1 ..)."""
    reach = np.linalg.norm(E.SPHERE_LOCAL, axis=1)
    out = np.zeros((N_SPHERES, N_JOINTS))
    for i in range(N_JOINTS):                           # 7 joints, vectorised over the spheres
        chain = np.concatenate([[0.0], np.cumsum(LINK_LENGTHS_M[i:])])      # frame i -> frame i + k
        moved = SPHERE_FRAME > i
        out[moved, i] = chain[SPHERE_FRAME[moved] - i] + reach[moved]
    return out


SPHERE_LEVERS_M = _sphere_levers()


def sweep_check(q_from: np.ndarray, q_to: np.ndarray, lever: np.ndarray, flange_boxes: tuple, boxes: tuple,
                mask: np.ndarray, table_z: np.ndarray, cfg: CheckConfig,
                z_allow: np.ndarray | None = None, gap_allow: np.ndarray | None = None,
                world: dict | None = None) -> dict[str, np.ndarray]:
    """Is the linear joint move ``q_from`` -> ``q_to`` (m, 7) radians (what a controller joint
    move does) clear everywhere, not only at samples? Geometry as in ``_sample_measures``.

    The bound that makes it continuous: a point of the arm or gripper moves at most
    sum_i |dq_i| * ``lever`` (m, 7) (``lever_arms``) over a part of the move where the joints
    change by dq, so over a segment whose bound is D, every configuration lies within D / 2 of
    one of the segment's end samples, point for point (each arm sphere within D_s / 2, its own
    bound from ``SPHERE_LEVERS_M``). A segment is certified when, at its two ends, each arm
    sphere keeps ``clearance_m`` - ``transfer_sweep_m`` / 2 + D_s / 2 from the table and the
    counted boxes, sphere pairs of links at least 3 apart keep D, and the gripper boxes
    keep D / 2 from the table and the counted boxes. Segments start at most 0.1 m (bound) long
    and are halved until certified; a move is refused when a segment no longer than
    ``transfer_sweep_m`` still fails, which needs a sampled configuration whose arm spheres come
    within ``clearance_m``, or a sphere pair, the gripper and the table, or the gripper and a box
    within ``transfer_sweep_m`` of touching; a sample closer than the guarantee below ends its
    move at once. So an accepted move keeps at least ``clearance_m``
    - ``transfer_sweep_m`` / 2 (arm spheres) and never touches (self, gripper) anywhere between
    its samples; the samples are dense only where the arm is near something.

    With ``world`` (``_sample_measures``), the flange boxes keep ``clearance_m`` from the observed
    points and the arm and flange boxes keep it from the keep-out boxes, certified the same way
    (each end keeps ``clearance_m`` - ``transfer_sweep_m`` / 2 + D / 2).

    Returns per move: ``ok`` (m,), ``samples`` (m,) configurations evaluated, ``clearance_m`` (m,)
    the arm spheres' certified smallest clearance over the whole move (accepted moves; refused
    ones: the smallest at a sample), ``cause`` (m,) int: for refused moves the bits
    ``CAUSE_POINTS`` / ``CAUSE_KEEPOUT`` / ``CAUSE_OTHER`` of what failed (0 where accepted)."""
    m = len(q_from)
    dq = q_to - q_from
    bound = np.einsum("mi,mi->m", np.abs(dq), lever)
    sbound = np.abs(dq) @ SPHERE_LEVERS_M.T                                  # (m, 7 S) per sphere
    seg0 = np.maximum(1, np.ceil(bound / 0.1)).astype(np.int64)
    move = np.repeat(np.arange(m), seg0 + 1)
    first = np.cumsum(seg0 + 1) - (seg0 + 1)
    t = (np.arange(len(move)) - first[move]) / seg0[move]
    ia = np.flatnonzero(np.diff(move, append=-1) == 0)                     # segment k joins samples ia, ia + 1
    seg_move, seg_a, seg_b = move[ia], ia, ia + 1
    seg_t = t[seg_b] - t[seg_a]
    Qs = q_from[move] + t[:, None] * dq[move]
    meas = _sample_measures(Qs, move, flange_boxes, boxes, mask, table_z, z_allow=z_allow, gap_allow=gap_allow,
                            world=world)
    samples_t, samples_move = [t], [move]
    failed = np.zeros(m, bool)
    cause = np.zeros(m, np.int64)
    lower = np.full(m, np.inf)                          # certified sphere clearance
    floor = cfg.clearance_m - cfg.transfer_sweep_m / 2

    def blame(mv, bad_pts, bad_ko, bad_other):
        for bit, bad in ((CAUSE_POINTS, bad_pts), (CAUSE_KEEPOUT, bad_ko), (CAUSE_OTHER, bad_other)):
            np.bitwise_or.at(cause, mv[bad], bit)

    def hard(ms, mv):                                   # a sample already past the guarantee
        other = (ms["sphere"].min(axis=1) < floor) | (ms["self"] < 0) | (ms["gripper_z"] < 0) | (ms["gripper_gap"] <= 0)
        bp, bk = ms["points"] < floor, ms["keepout"] < floor
        bad = other | bp | bk
        blame(mv, bp, bk, other)
        failed[mv[bad]] = True

    hard(meas, move)
    while len(seg_a):                                   # halvings, each vectorised over all open segments
        keep = ~failed[seg_move]
        seg_move, seg_a, seg_b, seg_t = seg_move[keep], seg_a[keep], seg_b[keep], seg_t[keep]
        D = bound[seg_move] * seg_t
        lo = {k: np.minimum(v[seg_a], v[seg_b]) for k, v in meas.items()}    # the worse end of each segment
        sph = (lo["sphere"] - sbound[seg_move] * seg_t[:, None] / 2).min(axis=1)
        g_other = (sph >= floor) & (lo["self"] >= D) & (lo["gripper_z"] >= D / 2) & (lo["gripper_gap"] > D / 2)
        g_pts, g_ko = lo["points"] >= floor + D / 2, lo["keepout"] >= floor + D / 2
        good = g_other & g_pts & g_ko
        np.minimum.at(lower, seg_move[good], sph[good])
        fine = D <= cfg.transfer_sweep_m + 1e-12
        blame(seg_move, ~g_pts & fine, ~g_ko & fine, ~g_other & fine)
        failed[seg_move[~good & fine]] = True
        keep = ~good & ~failed[seg_move]
        seg_move, seg_a, seg_b, seg_t = seg_move[keep], seg_a[keep], seg_b[keep], seg_t[keep]
        if not len(seg_a):
            break
        tm = np.concatenate(samples_t)
        t_mid = (tm[seg_a] + tm[seg_b]) / 2
        new = _sample_measures(q_from[seg_move] + t_mid[:, None] * dq[seg_move], seg_move, flange_boxes, boxes,
                               mask, table_z, z_allow=z_allow, gap_allow=gap_allow, world=world)
        hard(new, seg_move)
        base = sum(len(x) for x in samples_t)
        idx = base + np.arange(len(seg_a))
        meas = {k: np.concatenate([meas[k], new[k]]) for k in meas}
        samples_t.append(t_mid)
        samples_move.append(seg_move)
        seg_move = np.concatenate([seg_move, seg_move])
        seg_a, seg_b = np.concatenate([seg_a, idx]), np.concatenate([idx, seg_b])
        seg_t = np.concatenate([seg_t, seg_t]) / 2
    allmove = np.concatenate(samples_move)
    counts = np.bincount(allmove, minlength=m)
    sampled = np.full(m, np.inf)
    np.minimum.at(sampled, allmove, meas["sphere"].min(axis=1))
    return {"ok": ~failed, "samples": counts, "clearance_m": np.where(failed, sampled, lower),
            "cause": np.where(failed, cause, 0)}


def check_transfer(q_pregrasp: np.ndarray, gripper_at_pregrasp: tuple, boxes: tuple, mask: np.ndarray,
                   table_z, cfg: CheckConfig, q_ready: np.ndarray = Q_READY,
                   world: dict | None = None) -> dict[str, np.ndarray]:
    """The transfer between the ready pose ``q_ready`` (7,) radians and each pre-grasp
    ``q_pregrasp`` (n, 7) radians, as the controller moves it: linearly in joint space, there and
    (after the grasp) back along the same joint path. ``gripper_at_pregrasp`` (centres (n, 4, 3),
    sizes (n, 4, 3), Rs (n, 4, 3, 3)) the gripper's boxes at the pre-grasp, open at the approach
    width, base frame, metres; ``boxes`` (centres (k, 3), sizes, Rs) base frame, ``mask`` (n, k)
    bool which count for which grasp (the other objects and the grasp's own target: nothing may
    touch it before the approach); ``table_z`` the table plane (base frame z), metres.

    Each move goes through ``sweep_check`` (arm spheres vs table and boxes, self-collision, the
    gripper's boxes riding on the flange vs table and boxes, certified between samples). Where
    the direct move is not clear, a lift-first path is tried: ``q_ready`` -> a via pose (the
    pre-grasp TCP raised ``cfg.via_rise_m`` along base z, IK seeded from the pre-grasp, so on its
    branch) -> the pre-grasp, both legs checked the same way. Returns ``ok`` (n,), ``via`` (n, 7)
    radians (NaN where the direct move is used or none is clear), ``samples`` (n,) configurations
    evaluated, ``clearance_m`` (n,) the arm spheres' clearance (``sweep_check``) on the path
    used, or on the direct move where none is clear, ``cause`` (n,) the ``sweep_check`` cause
    bits of the direct move and the via path where neither is clear (0 where ok). ``world``:
    observed points and keep-out boxes (``_world``), as ``sweep_check``."""
    from goalgrasp_data.geometry.box3d import box_corners

    q_pregrasp = np.asarray(q_pregrasp, float)
    n = len(q_pregrasp)
    gc, gs, gR = gripper_at_pregrasp
    flange = boxes_in_flange(q_pregrasp, (gc, gs, gR))
    corners = box_corners(*(x.reshape((-1,) + x.shape[2:]) for x in flange)).reshape(n, -1, 3)
    lever = lever_arms(np.linalg.norm(corners, axis=-1).max(axis=1))
    bc, bs, bR = (np.asarray(x, float).reshape(shape) for x, shape in zip(boxes, ((-1, 3), (-1, 3), (-1, 3, 3)),
                                                                          strict=True))
    mask = np.asarray(mask, bool).reshape(n, len(bc))
    tz = np.broadcast_to(np.asarray(table_z, float), (n,)).copy()

    def legs(q_from, q_to, rows):
        sub = tuple(x[rows] for x in flange)
        return sweep_check(q_from, q_to, lever[rows], sub, (bc, bs, bR), mask[rows], tz[rows], cfg, world=world)

    ready = np.tile(np.asarray(q_ready, float), (n, 1))
    res = legs(ready, q_pregrasp, np.arange(n))
    ok, samples, clearance, cause = res["ok"], res["samples"], res["clearance_m"], res["cause"].copy()
    via = np.full((n, N_JOINTS), np.nan)
    redo = np.flatnonzero(~ok)
    if len(redo):
        T = fk_tcp(q_pregrasp[redo])
        T[:, 2, 3] += cfg.via_rise_m
        qv, ik_ok = ik(T, q_pregrasp[redo], iters=60)
        ik_ok &= np.minimum(qv - Q_MIN, Q_MAX - qv).min(axis=1) >= cfg.joint_margin_rad
        rows, qv = redo[ik_ok], qv[ik_ok]
        if len(rows):
            up = legs(ready[rows], qv, rows)
            down = legs(qv, q_pregrasp[rows], rows)
            good = up["ok"] & down["ok"]
            g = rows[good]
            ok[g], via[g] = True, qv[good]
            samples[rows] += up["samples"] + down["samples"]
            clearance[g] = np.minimum(up["clearance_m"], down["clearance_m"])[good]
            cause[rows] |= up["cause"] | down["cause"]
    return {"ok": ok, "via": via, "samples": samples, "clearance_m": clearance, "cause": np.where(ok, 0, cause)}


def check_held(base_from_grasp: np.ndarray, q_grasp: np.ndarray, q_pregrasp: np.ndarray, via: np.ndarray,
               gripper_at_pregrasp: tuple, held_box: tuple, boxes: tuple, mask: np.ndarray, table_z,
               cfg: CheckConfig, q_ready: np.ndarray = Q_READY, world: dict | None = None) -> dict[str, np.ndarray]:
    """The way back with the object in the gripper, as replay-xarm moves it: the retreat from the
    grasp back along the approach line to the pre-grasp (``cfg.pregrasp_m``, the orientation
    held), then the transfer path reversed, pre-grasp -> (``via``) -> ``q_ready``. The object is
    its box ``held_box`` (centres (n, 3), sizes, Rs, base frame, metres, where it stands before
    the grasp), rigidly attached to the flange at the grasp configuration ``q_grasp`` (n, 7)
    radians. ``base_from_grasp`` (n, 4, 4) base frame, metres (its x axis is the approach);
    ``q_pregrasp`` (n, 7) radians; ``via`` (n, 7) radians or NaN (the transfer's lift-first via
    pose); ``gripper_at_pregrasp`` the gripper's boxes at the pre-grasp (as ``check_transfer``);
    ``boxes`` (k) the obstacles, base frame; ``mask`` (n, k) which count for which grasp (the
    other objects: never the held one); ``table_z`` the table plane, base frame z, metres.

    Retreat: the object box translated along the line at samples at most ``transfer_sweep_m``
    apart, each box grown by that spacing (every point of the swept box lies inside a grown one)
    must be apart from every counted box (``boxes_gap`` > 0); its lowest point, linear along the
    line, may not go below the table by more than ``held_table_allow_m`` at either end. Transfer:
    ``sweep_check`` with the object's box riding on the flange next to the gripper's boxes (the
    gripper's open at the approach width, a bound on the closed fingers that hold the object), the
    same table allowance for the object's box only.

    A neighbour whose box the object's box already overlaps at rest (a box error: objects do not
    interpenetrate; detected boxes of touching objects do it) is not hit by being there: the
    retreat may slide along the contact or leave it (its direction within about 84 deg of the
    contact's normal towards the neighbour is refused, ``HELD_INTO_COS``, ``contact_normals``), and
    may not go deeper into it than at rest (its grown gap never below its value at the grasp); the
    transfer back no deeper than at the pre-grasp plus ``transfer_sweep_m`` (the certified sweep
    needs a margin over its finest step). Apart neighbours keep the strict rule.
    With ``world`` (``_world``): the grown retreat boxes keep ``clearance_m`` from the observed
    points that count (never the held object's: ``mask``), or, where points lie closer than
    that at rest (a box error), come no closer than at rest; and from the keep-out boxes; the
    transfer back as ``sweep_check``.
    Returns ``ok`` (n,), ``retreat_gap_m`` (n,) the smallest gap of the grown retreat boxes to
    the counted boxes (inf: none; negative where a neighbour overlapped at rest), ``samples`` (n,)
    configurations the transfer back evaluated, ``clearance_m`` (n,) the arm spheres' clearance on
    it, ``cause`` (n,) the cause bits (``sweep_check``; the retreat's included) where refused."""
    from goalgrasp_data.geometry.box3d import box_corners

    G = np.asarray(base_from_grasp, float).reshape(-1, 4, 4)
    n = len(G)
    hc, hs, hR = (np.asarray(x, float).reshape(shape) for x, shape in
                  zip(held_box, ((n, 3), (n, 3), (n, 3, 3)), strict=True))
    bc, bs, bR = (np.asarray(x, float).reshape(shape) for x, shape in zip(boxes, ((-1, 3), (-1, 3), (-1, 3, 3)),
                                                                          strict=True))
    mask = np.asarray(mask, bool).reshape(n, len(bc))
    tz = np.broadcast_to(np.asarray(table_z, float), (n,)).copy()
    ok = np.ones(n, bool)
    # the retreat: a pure translation by -pregrasp_m along the approach axis
    K = int(np.ceil(cfg.pregrasp_m / cfg.transfer_sweep_m)) + 1
    t = np.linspace(0.0, 1.0, K)
    spacing = cfg.pregrasp_m / (K - 1)
    rc = hc[:, None] - G[:, None, :3, 0] * (cfg.pregrasp_m * t)[None, :, None]         # (n, K, 3)
    gap = np.full(n, np.inf)
    at_pre = np.full((n, len(bc)), np.inf)               # the object's gap to each box at the pre-grasp
    if len(bc):
        g = boxes_gap((rc.reshape(-1, 3), np.repeat(hs + spacing, K, 0), np.repeat(hR, K, 0)),
                      (bc, bs, bR)).reshape(n, K, -1)
        floor = np.minimum(g[:, :1], 0.0)                # 0, or how deep a neighbour overlaps at rest
        bad = np.where(mask[:, None], g < floor - 1e-9, False) | np.where(mask[:, None], (floor == 0) & (g <= 0), False)
        # an overlapping neighbour the retreat moves towards (along the contact's normal) is hit
        i, j = np.nonzero(mask & (floor[:, 0] < 0))
        if len(i):
            nrm = contact_normals((hc[i], hs[i], hR[i]), (bc[j], bs[j], bR[j]))
            into = np.einsum("pc,pc->p", nrm, -G[i, :3, 0]) > HELD_INTO_COS
            bad[i[into], 0, j[into]] = True
        ok &= ~bad.any(axis=(1, 2))
        gap = np.where(mask[:, None], g, np.inf).min(axis=(1, 2))
        at_pre = boxes_gap((rc[:, -1], hs, hR), (bc, bs, bR))
    low = np.minimum(_box_min_z(rc[:, 0], hs, hR), _box_min_z(rc[:, -1], hs, hR)) - tz
    ok &= low >= -cfg.held_table_allow_m
    cause = np.where(ok, 0, CAUSE_OTHER)
    world = world or {}
    grown = (rc.reshape(-1, 3), np.repeat(hs + spacing, K, 0), np.repeat(hR, K, 0))
    if world.get("points") is not None:
        pg = world["points"].boxes_gap(*grown, np.repeat(np.arange(n), K), mask).reshape(n, K)
        bad = (pg[:, 1:] < np.minimum(cfg.clearance_m, pg[:, :1]) - 1e-9).any(axis=1)
        ok &= ~bad
        cause[bad] |= CAUSE_POINTS
    kc, ks, kR = world.get("keepout", (np.zeros((0, 3)),) * 3)
    if len(kc):
        bad = (boxes_gap(grown, (kc, ks, kR)).reshape(n, -1) < cfg.clearance_m).any(axis=1)
        ok &= ~bad
        cause[bad] |= CAUSE_KEEPOUT
    # the transfer back, the object on the flange (attached at the grasp configuration)
    obj_f = boxes_in_flange(q_grasp, (hc[:, None], hs[:, None], hR[:, None]))
    grip_f = boxes_in_flange(q_pregrasp, gripper_at_pregrasp)
    flange = tuple(np.concatenate([a, b], axis=1) for a, b in zip(grip_f, obj_f, strict=True))
    z_allow = np.zeros(flange[0].shape[:2])
    z_allow[:, -1] = cfg.held_table_allow_m
    # a neighbour the object's box still overlaps at the pre-grasp: no deeper than there (+ margin)
    gap_allow = np.zeros(flange[0].shape[:2] + (len(bc),))
    gap_allow[:, -1] = np.where(at_pre < 0, -at_pre + cfg.transfer_sweep_m, 0.0)
    # the farthest point of the gripper and the object from the flange origin (the sweep's lever)
    corners = box_corners(flange[0].reshape(-1, 3), flange[1].reshape(-1, 3), flange[2].reshape(-1, 3, 3))
    lever = lever_arms(np.linalg.norm(corners.reshape(n, -1, 3), axis=-1).max(axis=1))
    ready = np.tile(np.asarray(q_ready, float), (n, 1))
    via = np.asarray(via, float).reshape(n, N_JOINTS)
    direct = ~np.isfinite(via).all(axis=1)
    samples = np.zeros(n, np.int64)
    clearance = np.full(n, np.inf)
    legs = [(np.flatnonzero(direct), None, None)]
    v = np.flatnonzero(~direct)
    legs += [(v, "pre", "via"), (v, "via", "ready")] if len(v) else []
    at = {"pre": np.asarray(q_pregrasp, float), "via": via, "ready": ready}
    for rows, a, b in legs:
        if not len(rows):
            continue
        qa, qb = (at["pre"][rows], ready[rows]) if a is None else (at[a][rows], at[b][rows])
        sub = tuple(x[rows] for x in flange)
        res = sweep_check(qa, qb, lever[rows], sub, (bc, bs, bR), mask[rows], tz[rows], cfg, z_allow=z_allow[rows],
                          gap_allow=gap_allow[rows], world=world)
        ok[rows] &= res["ok"]
        cause[rows] |= res["cause"]
        samples[rows] += res["samples"]
        clearance[rows] = np.minimum(clearance[rows], res["clearance_m"])
    return {"ok": ok, "retreat_gap_m": gap, "samples": samples, "clearance_m": clearance,
            "cause": np.where(ok, 0, cause)}


def check_grasps(base_from_grasp: np.ndarray, width: np.ndarray, depth: np.ndarray, target_box: tuple,
                 other_boxes: tuple, table_z: float = 0.0, gripper: GripperSpec | None = None,
                 cfg: CheckConfig | None = None, obstacle_mask: np.ndarray | None = None,
                 obstacle_points: np.ndarray | None = None, point_owner: np.ndarray | None = None,
                 keepout: tuple | None = None) -> dict[str, np.ndarray]:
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

    The gripper's boxes are open at the approach width (width + ``open_extra_m``, capped at the
    stroke: what replay-xarm opens to). The trajectory is moved by whole turns on the joints that
    allow it (``nearest_turn``) so the transfer from ``Q_READY`` takes the short way round. Where
    the trajectory is solved, the transfer ``Q_READY`` <-> pre-grasp is checked (``check_transfer``,
    against the table, the other objects and the grasp's own target; reason
    ``transfer_collision``): ``transfer_via`` (n, 7) radians the lift-first via pose where one is
    used (else NaN), ``transfer_samples`` (n,) the configurations checked (0: not checked),
    ``transfer_clearance_m`` (n,) the arm spheres' clearance on it. Where the transfer is clear,
    the way back with the object in the gripper is checked (``check_held``: the retreat along the
    approach line and the transfer reversed, the target's box riding on the flange, against the
    table and the other objects; reason ``held_object_collision``): ``held_samples`` (n,) the
    configurations its transfer evaluated (0: not checked), ``held_retreat_gap_m`` (n,) the
    retreat's smallest gap to the other objects, ``held_clearance_m`` (n,) the arm spheres'
    clearance on the transfer back, ``held_via`` (n, 7) radians the via pose of the way back
    (NaN: straight back to the ready pose). The way back is the transfer path reversed; where
    that is not clear with the object and the way there was the direct move, the lift-first path
    back (pre-grasp -> via -> ready, the via as ``check_transfer`` makes it) is tried.

    ``obstacle_points`` (k, 3) base frame, metres: the capture's observed points above the table
    that are not the target's (the caller picks them; thinned to ``points.POINT_VOXEL_M``
    voxels). The gripper (its boxes on the flange, open at the approach width) keeps
    ``cfg.clearance_m`` from them at every configuration of the approach and of both transfers,
    and the held object's box on the retreat and the transfer back (reason
    ``collision_observed_points``). ``point_owner`` (k,) int, optional: the index into
    ``other_boxes`` of the object each point belongs to (-1: none); a point counts for a grasp
    where its owner is -1 or ``obstacle_mask`` counts that object, so one scene batch leaves
    each grasp's own target's points out. ``keepout`` (centres (b, 3), sizes (b, 3), Rs (b, 3,
    3)) base frame, metres: boxes nothing may come within ``cfg.clearance_m`` of (a camera, its
    stand, walls): the arm, the gripper and the held object on every move (reason
    ``collision_keepout``). A move of the transfers refused only for points or keep-out boxes
    carries those reasons, not ``transfer_collision`` / ``held_object_collision``.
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
    world = _world(obstacle_points, point_owner, keepout, len(oc))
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
        # whole turns off the joints that allow it: the same path, the shortest transfer from ready
        traj[act] = nearest_turn(traj[act], Q_READY, cfg.joint_margin_rad)
        q_g[act] = traj[act, -1]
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
        S = _spheres_from_frames(F).reshape(len(act), c, N_SPHERES, 3)
        r = SPHERE_R[None, None]
        z_clear = (S[..., 2] - table_z - r)[:, :, E.SPHERE_VS_TABLE].min(axis=(1, 2))   # links 2.. vs table
        clearance[act] = z_clear
        bits[act[z_clear < cfg.clearance_m]] |= COLLISION_TABLE
        if len(oc):
            dist = point_box_distance(S.reshape(-1, 3), oc, os_, oR).reshape(len(act), -1, len(oc))
            dist = np.where(mask[act][:, None, :], dist, np.inf).reshape(len(act), c, N_SPHERES, -1)
            obj_clear = (dist - r[..., None]).min(axis=(1, 2, 3))
            clearance[act] = np.minimum(clearance[act], obj_clear)
            bits[act[obj_clear < cfg.clearance_m]] |= COLLISION_OBJECTS
        # self-collision: spheres of links at least two frames apart, anywhere on the path
        Sf = S.reshape(-1, N_SPHERES, 3)
        dd = np.linalg.norm(Sf[:, SELF_I] - Sf[:, SELF_J], axis=-1) - (SPHERE_R[SELF_I] + SPHERE_R[SELF_J])[None]
        bits[act[dd.reshape(len(act), -1).min(axis=1) < 0]] |= SELF_COLLISION
        # and the gripper (open at the approach width, rigid on the flange) against the links away from the wrist
        w_app = np.minimum(w[act] + cfg.open_extra_m, STROKE_M[1])
        fl = boxes_in_flange(traj[act, -1], _gripper_boxes_base(G[act], w_app, d[act], gripper))
        own = flange_boxes_link_gap(F, Sf, tuple(np.repeat(x, c, axis=0) for x in fl)).reshape(len(act), c)
        bits[act[own.min(axis=1) < 0]] |= SELF_COLLISION
        # observed points and keep-out boxes at every configuration of the approach
        R7, o7 = F[:, -1, :3, :3], F[:, -1, :3, 3]
        fc = np.repeat(fl[0], c, axis=0)
        gcq = (o7[:, None] + np.einsum("cij,ckj->cki", R7, fc)).reshape(-1, 3)
        gRq = np.einsum("cij,ckjl->ckil", R7, np.repeat(fl[2], c, axis=0)).reshape(-1, 3, 3)
        gsq = np.repeat(fl[1], c, axis=0).reshape(-1, 3)
        nb = fl[0].shape[1]
        if world.get("points") is not None:
            pg = world["points"].boxes_gap(gcq, gsq, gRq, np.repeat(act, c * nb), mask).reshape(len(act), -1)
            bits[act[pg.min(axis=1) < cfg.clearance_m]] |= COLLISION_POINTS
        kc, ks, kR = world["keepout"]
        if len(kc):
            kd = (point_box_distance(S.reshape(-1, 3), kc, ks, kR).reshape(len(act), c, N_SPHERES, -1)
                  - r[..., None]).min(axis=(1, 2, 3))
            kg = boxes_gap((gcq, gsq, gRq), (kc, ks, kR)).reshape(len(act), -1).min(axis=1)
            bits[act[np.minimum(kd, kg) < cfg.clearance_m]] |= COLLISION_KEEPOUT
    # the gripper's boxes, open at the approach width (the width replay-xarm opens to), at every
    # waypoint of the approach (the grasp's own orientation, the TCP on the line) against the
    # table and the other objects
    w_open = np.minimum(w + cfg.open_extra_m, STROKE_M[1])
    Gw = np.repeat(G[:, None], P, axis=1)
    Gw[:, :, :3, 3] -= G[:, None, :3, 0] * (cfg.pregrasp_m * (1.0 - np.linspace(0.0, 1.0, P)))[None, :, None]
    gc, gs, gR = _gripper_boxes_base(Gw.reshape(-1, 4, 4), np.repeat(w_open, P), np.repeat(d, P), gripper)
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
    _, first, which = np.unique(np.round(np.concatenate([tc, ts], 1), 9), axis=0, return_index=True,
                                return_inverse=True)
    which = which.reshape(-1)
    # the transfer ready <-> pre-grasp (a joint move, there and back) where the approach is solved:
    # against the table, the other objects and the grasp's own target (untouched until the approach)
    full = ok_g & wp_ok.all(axis=1)
    tr = {"via": np.full((n, N_JOINTS), np.nan), "samples": np.zeros(n, np.int64),
          "clearance_m": np.full(n, np.nan)}
    rows = np.flatnonzero(full)
    tr_ok = np.zeros(n, bool)
    if len(rows):
        boxes = (np.concatenate([oc, tc[first]]), np.concatenate([os_, ts[first]]), np.concatenate([oR, tR[first]]))
        tmask = np.concatenate([mask[rows], which[rows, None] == np.arange(len(first))[None]], axis=1)
        at_pre = tuple(x.reshape((n, P) + x.shape[1:])[rows, 0] for x in (gc, gs, gR))
        res = check_transfer(traj[rows, 0], at_pre, boxes, tmask, table_z, cfg, world=world)
        bits[rows] |= _cause_bits(res["cause"], TRANSFER_COLLISION)
        tr_ok[rows] = res["ok"]
        for k in tr:
            tr[k][rows] = res[k]
    # the way back, the target in the gripper, where the way there is clear
    # (the transfer path reversed; where that is not clear and the way there was direct, the
    # lift-first path back through the via pose, as check_transfer builds it)
    held = {"samples": np.zeros(n, np.int64), "retreat_gap_m": np.full(n, np.nan), "clearance_m": np.full(n, np.nan),
            "via": tr["via"].copy()}
    hrows = np.flatnonzero(full & tr_ok)
    if len(hrows):
        # the gripper open at the approach width and closed to the grasp width (its linkage turns in)
        closed = _gripper_boxes_base(Gw[hrows, 0], w[hrows], d[hrows], gripper)
        at_pre = tuple(np.concatenate([x.reshape((n, P) + x.shape[1:])[hrows, 0], y[:, 1:]], axis=1)
                       for x, y in zip((gc, gs, gR), closed, strict=True))

        def back(sub, via):
            return check_held(G[hrows[sub]], traj[hrows[sub], -1], traj[hrows[sub], 0], via,
                              tuple(x[sub] for x in at_pre), (tc[hrows[sub]], ts[hrows[sub]], tR[hrows[sub]]),
                              (oc, os_, oR), mask[hrows[sub]], table_z, cfg, world=world)

        every = np.arange(len(hrows))
        res = back(every, tr["via"][hrows])
        ok_h = res["ok"].copy()
        cause_h = res["cause"].copy()
        for k in ("samples", "retreat_gap_m", "clearance_m"):
            held[k][hrows] = res[k]
        redo = np.flatnonzero(~ok_h & ~np.isfinite(tr["via"][hrows]).all(axis=1)
                              & (res["retreat_gap_m"] > 0))
        if len(redo):
            T = fk_tcp(traj[hrows[redo], 0])
            T[:, 2, 3] += cfg.via_rise_m
            qv, ik_ok = ik(T, traj[hrows[redo], 0], iters=60)
            ik_ok &= np.minimum(qv - Q_MIN, Q_MAX - qv).min(axis=1) >= cfg.joint_margin_rad
            redo, qv = redo[ik_ok], qv[ik_ok]
            if len(redo):
                r2 = back(redo, qv)
                good = redo[r2["ok"]]
                ok_h[good] = True
                held["via"][hrows[good]] = qv[r2["ok"]]
                held["samples"][hrows[redo]] += r2["samples"]
                held["clearance_m"][hrows[good]] = r2["clearance_m"][r2["ok"]]
                cause_h[redo] |= r2["cause"]
        bits[hrows] |= _cause_bits(np.where(ok_h, 0, cause_h), HELD_COLLISION)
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
            "clearance_m": clearance, "transfer_via": tr["via"], "transfer_samples": tr["samples"],
            "transfer_clearance_m": tr["clearance_m"], "held_samples": held["samples"],
            "held_retreat_gap_m": held["retreat_gap_m"], "held_clearance_m": held["clearance_m"],
            "held_via": held["via"]}


def _world(points, owner, keepout, n_boxes: int) -> dict:
    """The obstacles beyond the object boxes, for the checks: ``points`` a ``PointObstacles``
    (or None) from observed points (k, 3) base frame, metres, and their ``owner`` (k,) indices
    into the ``n_boxes`` obstacle boxes (-1: none); ``keepout`` boxes (base frame, metres)."""
    from goalgrasp_data.xarm.points import PointObstacles, as_boxes

    pts = None
    if points is not None:
        pts = PointObstacles.build(points, owner)
        if (pts.owner >= n_boxes).any():
            raise ValueError(f"point_owner indexes {n_boxes} obstacle boxes, got up to {int(pts.owner.max())}")
    return {"points": pts, "keepout": as_boxes(keepout, "keepout")}


def _cause_bits(cause: np.ndarray, other_bit: int) -> np.ndarray:
    """Reason bits (n,) from ``sweep_check`` cause bits (n,): points, keep-out, and ``other_bit``."""
    cause = np.asarray(cause, np.int64)
    return (np.where(cause & CAUSE_POINTS, COLLISION_POINTS, 0) | np.where(cause & CAUSE_KEEPOUT, COLLISION_KEEPOUT, 0)
            | np.where(cause & CAUSE_OTHER, other_bit, 0))


def _spheres_from_frames(F: np.ndarray) -> np.ndarray:
    """Sphere centres (k, N, 3) of the arm's envelope from joint frames F (k, 8, 4, 4), base frame, metres."""
    return E.sphere_centres(F)


def _box_min_z(c, s, R):
    from goalgrasp_data.geometry.box3d import box_corners

    return box_corners(c, s, R)[..., 2].min(axis=1)


def reason_names(bits: int) -> list[str]:
    return [name for b, name in REASONS.items() if bits & b]
