"""A kinematic model of the UFactory xArm7 with the xArm Gripper, from public facts (STACK.md):
the standard DH table, joint limits, the 172 mm TCP offset and the 0-84 mm stroke.

Frames: ``base`` is the robot base (z up, at the bottom of joint 1); ``flange`` the tool flange;
``tcp`` the gripper's tool centre point, 172 mm along the flange z (between the finger pads).
All poses ``base_from_*`` (4, 4) float64, metres. Everything is vectorised over configurations.

TCP from a grasp (GraspNet convention: X approach, Y closing, Z = X x Y, origin the grasp point T):
tool z = X (approach), tool y = Y (closing), tool x = -Z; the TCP sits ``depth - PAD_CENTRE_M``
along X from T, so the pads' centres meet the surface band the grasp's depth reaches.
"""

from __future__ import annotations

import numpy as np

#: xArm7 standard DH (UFactory user manual; STACK.md): a, d in metres, alpha in radians
DH_A = np.array([0.0, 0.0, 0.0525, 0.0775, 0.0, 0.076, 0.0])
DH_D = np.array([0.267, 0.0, 0.293, 0.0, 0.3425, 0.0, 0.097])
DH_ALPHA = np.array([-np.pi / 2, np.pi / 2, np.pi / 2, np.pi / 2, np.pi / 2, -np.pi / 2, 0.0])
#: joint limits (degrees in the datasheet): J2 -118..120, J4 -11..225, J6 -97..180, others +-360.
#: The same values, in radians, are xarm-python-sdk 1.18.4's ``core/config/x_config.py``
#: ``JOINT_LIMITS[XARM7][XARM7_X4]`` (J2 -2.059488 rad = -118.000 deg); MuJoCo Menagerie's
#: ``ufactory_xarm7`` writes J2's lower limit as -2.059 rad (-117.97 deg), that value rounded to
#: three decimals, so ours stays at the datasheet's -118 deg.
Q_MIN = np.deg2rad([-360.0, -118.0, -360.0, -11.0, -360.0, -97.0, -360.0])
Q_MAX = np.deg2rad([360.0, 120.0, 360.0, 225.0, 360.0, 180.0, 360.0])
TCP_OFFSET_M = 0.172          # xArm Gripper TCP along the flange z (UFactory datasheet)
STROKE_M = (0.0, 0.084)       # xArm Gripper opening (UFactory datasheet)
PAD_CENTRE_M = 0.010          # our assumption: pad centre 10 mm behind the fingertip
N_JOINTS = 7


def dh_transforms(q: np.ndarray) -> np.ndarray:
    """Per-joint standard DH transforms ``frame_{i-1}_from_frame_i``: (n, 7, 4, 4).
    q : (n, 7) or (7,) radians."""
    q = np.atleast_2d(np.asarray(q, np.float64))
    n = len(q)
    ct, st = np.cos(q), np.sin(q)
    ca, sa = np.cos(DH_ALPHA), np.sin(DH_ALPHA)
    T = np.zeros((n, N_JOINTS, 4, 4))
    T[..., 0, 0] = ct
    T[..., 0, 1] = -st * ca
    T[..., 0, 2] = st * sa
    T[..., 0, 3] = DH_A * ct
    T[..., 1, 0] = st
    T[..., 1, 1] = ct * ca
    T[..., 1, 2] = -ct * sa
    T[..., 1, 3] = DH_A * st
    T[..., 2, 1] = sa
    T[..., 2, 2] = ca
    T[..., 2, 3] = DH_D
    T[..., 3, 3] = 1.0
    return T


def joint_frames(q: np.ndarray) -> np.ndarray:
    """``base_from_frame_i`` for i = 0..7 (frame 0 = base, 7 = flange): (n, 8, 4, 4)."""
    T = dh_transforms(q)
    n = len(T)
    out = np.zeros((n, N_JOINTS + 1, 4, 4))
    out[:, 0] = np.eye(4)
    for i in range(N_JOINTS):                    # the 7 joints of the chain, vectorised over n
        out[:, i + 1] = out[:, i] @ T[:, i]
    return out


def tcp_from_flange() -> np.ndarray:
    T = np.eye(4)
    T[2, 3] = TCP_OFFSET_M
    return T


def fk_tcp(q: np.ndarray) -> np.ndarray:
    """``base_from_tcp`` (n, 4, 4) for joint vectors q (n, 7) radians."""
    return joint_frames(q)[:, -1] @ tcp_from_flange()


def jacobian_tcp(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(base_from_tcp (n, 4, 4), geometric Jacobian (n, 6, 7): rows linear velocity then angular
    velocity of the TCP in the base frame, per unit joint rate)."""
    F = joint_frames(q)
    tcp = F[:, -1] @ tcp_from_flange()
    z = F[:, :-1, :3, 2]                          # joint i rotates about z of frame i-1
    o = F[:, :-1, :3, 3]
    p = tcp[:, None, :3, 3]
    r = p - o
    lin = np.stack([z[..., 1] * r[..., 2] - z[..., 2] * r[..., 1], z[..., 2] * r[..., 0] - z[..., 0] * r[..., 2],
                    z[..., 0] * r[..., 1] - z[..., 1] * r[..., 0]], axis=2)          # z x (p - o)
    J = np.concatenate([lin, z], axis=2).transpose(0, 2, 1)
    return tcp, J


def base_from_tcp_of_grasps(base_from_grasp: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """TCP targets (n, 4, 4) in the base frame for grasps ``base_from_grasp`` (n, 4, 4), metres."""
    G = np.asarray(base_from_grasp, np.float64).reshape(-1, 4, 4)
    X, Y, Z = G[:, :3, 0], G[:, :3, 1], G[:, :3, 2]
    out = np.zeros_like(G)
    out[:, :3, 0], out[:, :3, 1], out[:, :3, 2] = -Z, Y, X
    out[:, :3, 3] = G[:, :3, 3] + X * (np.asarray(depth, float) - PAD_CENTRE_M)[:, None]
    out[:, 3, 3] = 1.0
    return out


def roll_twin(base_from_tcp: np.ndarray) -> np.ndarray:
    """The same parallel-jaw grasp turned 180 degrees about the approach (tool z)."""
    out = np.array(base_from_tcp, copy=True)
    out[:, :3, 0] *= -1
    out[:, :3, 1] *= -1
    return out


def rotvec_of(R: np.ndarray) -> np.ndarray:
    """Axis * angle (n, 3) radians of rotation matrices R (n, 3, 3), angle in [0, pi]: through
    the unit quaternion (Shepperd's method: the largest of w, x, y, z computed first), so it
    stays exact near 0 and near pi. The same result as scipy's ``Rotation.as_rotvec`` for a
    proper rotation, without its per-call cost."""
    R = np.asarray(R, np.float64).reshape(-1, 3, 3)
    tr = R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2]
    d = np.stack([tr, R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]], 1)
    k = d.argmax(axis=1)
    quat = np.empty((len(R), 4))                      # (w, x, y, z); each case uses its own pivot
    for case in range(4):                             # the four pivots, vectorised over matrices
        m = k == case
        if not m.any():
            continue
        Rm = R[m]
        if case == 0:
            s = np.sqrt(1.0 + tr[m]) * 2
            quat[m] = np.stack([s / 4, (Rm[:, 2, 1] - Rm[:, 1, 2]) / s, (Rm[:, 0, 2] - Rm[:, 2, 0]) / s,
                                (Rm[:, 1, 0] - Rm[:, 0, 1]) / s], 1)
        else:
            i = case - 1
            j, h = (i + 1) % 3, (i + 2) % 3
            s = np.sqrt(np.maximum(1.0 + Rm[:, i, i] - Rm[:, j, j] - Rm[:, h, h], 1e-300)) * 2
            v = np.empty((m.sum(), 4))
            v[:, 0] = (Rm[:, h, j] - Rm[:, j, h]) / s
            v[:, 1 + i] = s / 4
            v[:, 1 + j] = (Rm[:, j, i] + Rm[:, i, j]) / s
            v[:, 1 + h] = (Rm[:, h, i] + Rm[:, i, h]) / s
            quat[m] = v
    quat[quat[:, 0] < 0] *= -1                        # w >= 0: the angle in [0, pi]
    vn = np.linalg.norm(quat[:, 1:], axis=1)
    angle = 2 * np.arctan2(vn, quat[:, 0])
    scale = np.where(vn > 1e-12, angle / np.maximum(vn, 1e-300), 2.0)   # small angles: rotvec ~ 2 v
    return quat[:, 1:] * scale[:, None]


def _rotvec_fast(R: np.ndarray) -> np.ndarray:
    """``rotvec_of`` for rotation matrices (n, 3, 3): angle from the trace and axis from the skew
    part, which is exact but ill-conditioned within 1e-3 rad of pi; those rows go through
    ``rotvec_of`` (the quaternion route)."""
    cos = np.clip((R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2] - 1.0) / 2, -1.0, 1.0)
    angle = np.arccos(cos)
    v = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], 1)   # 2 sin(a) axis
    sin = np.sin(angle)
    out = v * np.where(angle > 1e-6, angle / np.maximum(2 * sin, 1e-300), 0.5)[:, None]
    near_pi = angle > np.pi - 1e-3
    if near_pi.any():
        out[near_pi] = rotvec_of(R[near_pi])
    return out


def pose_error(current: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(n, 6) [position error (m), rotation error (axis * angle, rad)] of target vs current, base frame."""
    dp = target[:, :3, 3] - current[:, :3, 3]
    dR = target[:, :3, :3] @ current[:, :3, :3].transpose(0, 2, 1)
    return np.concatenate([dp, _rotvec_fast(dR)], axis=1)


def ik(target: np.ndarray, seeds: np.ndarray, iters: int = 80, damping: float = 0.05,
       tol_pos: float = 1e-4, tol_rot: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Damped least-squares IK for TCP poses, batched over targets.

    target : (n, 4, 4) ``base_from_tcp``. seeds : (n, 7) radians, one start per target.
    Returns (q (n, 7), converged (n,) bool): within ``tol_pos`` m and ``tol_rot`` rad, and
    within the joint limits (the iterate is clipped to them every step). A target whose error is
    already 10 times below the tolerances stops iterating (the others go on), so a batch costs
    what its slowest members need, not ``iters`` for all.
    """
    target = np.asarray(target, np.float64)
    q = np.clip(np.asarray(seeds, np.float64).copy(), Q_MIN, Q_MAX)
    lam2 = damping ** 2
    eye6 = np.eye(6)
    active = np.arange(len(q))
    for _ in range(iters):                        # iterations, each vectorised over the unconverged targets
        tcp, J = jacobian_tcp(q[active])
        e = pose_error(tcp, target[active])
        e2 = e * e
        done = (e2[:, :3].sum(axis=1) < (tol_pos / 10) ** 2) & (e2[:, 3:].sum(axis=1) < (tol_rot / 10) ** 2)
        if done.any():
            keep = ~done
            active, J, e = active[keep], J[keep], e[keep]
            if not len(active):
                break
        JJt = J @ J.transpose(0, 2, 1) + lam2 * eye6
        dq = (J.transpose(0, 2, 1) @ np.linalg.solve(JJt, e[..., None]))[..., 0]
        q[active] = np.clip(q[active] + dq, Q_MIN, Q_MAX)
    e = pose_error(fk_tcp(q), target)
    ok = (np.linalg.norm(e[:, :3], axis=1) < tol_pos) & (np.linalg.norm(e[:, 3:], axis=1) < tol_rot)
    return q, ok


#: a ready pose (joint 4 bent, tool pointing down in front of the base), radians
Q_READY = np.deg2rad([0.0, -20.0, 0.0, 60.0, 0.0, 80.0, 0.0])
