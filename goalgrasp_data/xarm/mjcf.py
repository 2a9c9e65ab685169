"""MuJoCo models built by our code: the xArm7 arm from its DH table (for checking our
kinematics against an independent engine) and a free-floating xArm Gripper for physics replay.

Arm (``arm_mjcf``): body ``j{i}`` is DH frame i-1, its hinge about its own z is joint i, and
body ``j{i+1}`` sits at ``Tz(d_i) Tx(a_i) Rx(alpha_i)`` inside it; site ``flange`` and site
``tcp`` (172 mm further along z) end the chain; each DH frame carries the capsules of the arm's
envelope (``envelope.LINK_CAPSULES``; frame 0's in the world body). Units: metres, radians.
"""

from __future__ import annotations

import numpy as np

from goalgrasp_data.xarm.envelope import LINK_CAPSULES
from goalgrasp_data.xarm.model import DH_A, DH_ALPHA, DH_D, N_JOINTS, Q_MAX, Q_MIN, TCP_OFFSET_M


def _quat_rx(alpha: float) -> str:
    return f"{np.cos(alpha / 2):.12f} {np.sin(alpha / 2):.12f} 0 0"


def _capsules(frame: int) -> str:
    return "".join(f'<geom type="capsule" fromto="{a[0]} {a[1]} {a[2]} {b[0]} {b[1]} {b[2]}" size="{r}" mass="1"/>'
                   for k, a, b, r in LINK_CAPSULES if k == frame)


def arm_mjcf() -> str:
    """MJCF of the xArm7 (kinematic chain with the envelope's capsules)."""
    def body(i: int) -> str:
        a, d, al = DH_A[i], DH_D[i], DH_ALPHA[i]
        inner = body(i + 1) if i + 1 < N_JOINTS else (
            f'<site name="flange" pos="{a} 0 {d}" quat="{_quat_rx(al)}"/>'
            f'<body name="tool" pos="{a} 0 {d}" quat="{_quat_rx(al)}">{_capsules(N_JOINTS)}'
            f'<site name="tcp" pos="0 0 {TCP_OFFSET_M}"/></body>')
        return (f'<body name="j{i + 1}">'
                f'<joint name="q{i + 1}" type="hinge" axis="0 0 1" range="{Q_MIN[i]} {Q_MAX[i]}" limited="true"/>'
                '<geom type="sphere" size="0.001" mass="1"/>'
                + (f'<body name="f{i + 1}" pos="{a} 0 {d}" quat="{_quat_rx(al)}">{_capsules(i + 1)}{inner}</body>'
                   if i + 1 < N_JOINTS else inner) + "</body>")
    return (f'<mujoco model="xarm7"><compiler angle="radian"/><option gravity="0 0 0"/>'
            f'<worldbody>{_capsules(0)}{body(0)}</worldbody></mujoco>')


def mujoco_fk_tcp(q: np.ndarray) -> np.ndarray:
    """``base_from_tcp`` (n, 4, 4) from MuJoCo's kinematics of ``arm_mjcf`` (one mj_kinematics per q)."""
    import mujoco

    m = mujoco.MjModel.from_xml_string(arm_mjcf())
    d = mujoco.MjData(m)
    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tcp")
    q = np.atleast_2d(q)
    out = np.zeros((len(q), 4, 4))
    for k, qk in enumerate(q):                     # MuJoCo evaluates one configuration at a time
        d.qpos[:] = qk
        mujoco.mj_kinematics(m, d)
        out[k, :3, :3] = d.site_xmat[sid].reshape(3, 3)
        out[k, :3, 3] = d.site_xpos[sid]
        out[k, 3, 3] = 1.0
    return out
