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
#: joint limits (degrees in the datasheet): J2 -118..120, J4 -11..225, J6 -97..180, others +-360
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
    J = np.concatenate([np.cross(z, p - o), z], axis=2).transpose(0, 2, 1)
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


def pose_error(current: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(n, 6) [position error (m), rotation error (axis * angle, rad)] of target vs current, base frame."""
    from scipy.spatial.transform import Rotation

    dp = target[:, :3, 3] - current[:, :3, 3]
    dR = target[:, :3, :3] @ current[:, :3, :3].transpose(0, 2, 1)
    return np.concatenate([dp, Rotation.from_matrix(dR).as_rotvec()], axis=1)


def ik(target: np.ndarray, seeds: np.ndarray, iters: int = 80, damping: float = 0.05,
       tol_pos: float = 1e-4, tol_rot: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Damped least-squares IK for TCP poses, batched over targets.

    target : (n, 4, 4) ``base_from_tcp``. seeds : (n, 7) radians, one start per target.
    Returns (q (n, 7), converged (n,) bool): within ``tol_pos`` m and ``tol_rot`` rad, and
    within the joint limits (the iterate is clipped to them every step).
    """
    q = np.clip(np.asarray(seeds, np.float64).copy(), Q_MIN, Q_MAX)
    lam2 = damping ** 2
    eye6 = np.eye(6)
    for _ in range(iters):                        # iterations, each vectorised over n targets
        tcp, J = jacobian_tcp(q)
        e = pose_error(tcp, target)
        JJt = J @ J.transpose(0, 2, 1) + lam2 * eye6
        dq = (J.transpose(0, 2, 1) @ np.linalg.solve(JJt, e[..., None]))[..., 0]
        q = np.clip(q + dq, Q_MIN, Q_MAX)
    e = pose_error(fk_tcp(q), target)
    ok = (np.linalg.norm(e[:, :3], axis=1) < tol_pos) & (np.linalg.norm(e[:, 3:], axis=1) < tol_rot)
    return q, ok


#: a ready pose (joint 4 bent, tool pointing down in front of the base), radians
Q_READY = np.deg2rad([0.0, -20.0, 0.0, 60.0, 0.0, 80.0, 0.0])
