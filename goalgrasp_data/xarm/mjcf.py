"""MuJoCo models built by our code: the xArm7 arm from its DH table (for checking our
kinematics against an independent engine) and a free-floating xArm Gripper for physics replay.

Arm (``arm_mjcf``): body ``j{i}`` is DH frame i-1, its hinge about its own z is joint i, and
body ``j{i+1}`` sits at ``Tz(d_i) Tx(a_i) Rx(alpha_i)`` inside it; site ``flange`` and site
``tcp`` (172 mm further along z) end the chain; capsules join consecutive frame origins with the
radii of the collision model (``checks.LINK_RADII_M``). Units: metres, radians.
"""

from __future__ import annotations

import numpy as np

from goalgrasp_data.xarm.checks import LINK_RADII_M
from goalgrasp_data.xarm.model import DH_A, DH_ALPHA, DH_D, N_JOINTS, Q_MAX, Q_MIN, TCP_OFFSET_M


def _quat_rx(alpha: float) -> str:
    return f"{np.cos(alpha / 2):.12f} {np.sin(alpha / 2):.12f} 0 0"


def arm_mjcf() -> str:
    """MJCF of the xArm7 (kinematic chain with capsule links)."""
    def body(i: int) -> str:
        a, d, al = DH_A[i], DH_D[i], DH_ALPHA[i]
        inner = body(i + 1) if i + 1 < N_JOINTS else (
            f'<site name="flange" pos="{a} 0 {d}" quat="{_quat_rx(al)}"/>'
            f'<body name="tool" pos="{a} 0 {d}" quat="{_quat_rx(al)}"><site name="tcp" pos="0 0 {TCP_OFFSET_M}"/></body>')
        geom = (f'<geom type="capsule" fromto="0 0 0 {a} 0 {d}" size="{LINK_RADII_M[i]}" mass="1"/>'
                if np.hypot(a, d) > 1e-9 else f'<geom type="sphere" size="{LINK_RADII_M[i]}" mass="1"/>')
        return (f'<body name="j{i + 1}">'
                f'<joint name="q{i + 1}" type="hinge" axis="0 0 1" range="{Q_MIN[i]} {Q_MAX[i]}" limited="true"/>'
                + geom
                + (f'<body name="f{i + 1}" pos="{a} 0 {d}" quat="{_quat_rx(al)}">{inner}</body>' if i + 1 < N_JOINTS
                   else inner) + "</body>")
    return (f'<mujoco model="xarm7"><compiler angle="radian"/><option gravity="0 0 0"/>'
            f'<worldbody>{body(0)}</worldbody></mujoco>')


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
