"""``gg-data replay-xarm``: execute one checked grasp on a real xArm7 through ``xarm-python-sdk``.

Joint space from our IK (the report's ``q_pregrasp`` and ``q_grasp``), never Cartesian moves the
controller would solve differently. The default is a dry run: the exact command sequence is
printed and nothing is sent. ``--move`` connects, checks the controller's FK of our joint
solutions against ours (refuses on a mismatch over ``FK_TOL_MM``), and moves at reduced speed:
ready -> pre-grasp (gripper open) -> grasp -> close -> lift (pre-grasp) -> stop. A safety
boundary: the planned TCP must stay ``MIN_TCP_Z_M`` above the table in every pose.

Units at the SDK edge: degrees and millimetres (``is_radian=False``), gripper positions 0-850.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from goalgrasp_data.errors import ConfigError, GGDataError
from goalgrasp_data.xarm.model import Q_READY, STROKE_M, fk_tcp

SPEED_DEG_S = 15.0            # reduced joint speed
MVACC_DEG_S2 = 200.0
FK_TOL_MM = 1.0               # controller FK vs ours
MIN_TCP_Z_M = 0.01            # safety boundary above the table plane (base frame z of the table + this)
GRIPPER_OPEN = 850            # SDK range -10..850 maps the 0-84 mm stroke (STACK.md)


def gripper_command(width_m: float) -> int:
    """SDK gripper position for an opening in metres (0..84 mm -> 0..850)."""
    return int(round(np.clip(width_m / STROKE_M[1], 0, 1) * GRIPPER_OPEN))


def find_grasp(report: dict, grasp_id: str) -> tuple[dict, dict]:
    for s in report.get("scenes", []):
        for g in s["grasps"]:
            if g.get("id") == grasp_id:
                return s, g
    ids = [g["id"] for s in report.get("scenes", []) for g in s["grasps"] if g.get("ok")][:5]
    raise ConfigError(f"--grasp {grasp_id!r} is not in the report; executable ones are e.g. {ids}")


def plan(report: dict, grasp_id: str, width_m: float, table_z_m: float = 0.0) -> list[tuple]:
    """The command sequence for one grasp: [(sdk method, kwargs)], degrees / SDK units."""
    scene, g = find_grasp(report, grasp_id)
    if not g["ok"]:
        raise ConfigError(f"grasp {grasp_id} failed the checks ({', '.join(g['reasons'])}); only executable "
                          "grasps are replayed")
    qg, qp = np.asarray(g["q_grasp"]), np.asarray(g["q_pregrasp"])
    for name, q in (("grasp", qg), ("pre-grasp", qp)):
        z = fk_tcp(q)[0, 2, 3]
        if z < table_z_m + MIN_TCP_Z_M:
            raise ConfigError(f"grasp {grasp_id}: the {name} TCP is {1000 * (z - table_z_m):.0f} mm above the table, "
                              f"below the {1000 * MIN_TCP_Z_M:.0f} mm safety boundary")
    deg = lambda q: [round(float(x), 4) for x in np.rad2deg(q)]      # noqa: E731
    mv = {"speed": SPEED_DEG_S, "mvacc": MVACC_DEG_S2, "is_radian": False, "wait": True}
    return [("clean_error", {}), ("motion_enable", {"enable": True}), ("set_mode", {"mode": 0}),
            ("set_state", {"state": 0}), ("set_reduced_mode", {"on": True}),
            ("set_reduced_max_joint_speed", {"speed": SPEED_DEG_S, "is_radian": False}),
            ("set_tcp_offset", {"offset": [0, 0, 172, 0, 0, 0]}),
            ("set_gripper_mode", {"mode": 0}), ("set_gripper_enable", {"enable": True}),
            ("set_servo_angle", {"angle": deg(Q_READY), **mv}),
            ("set_gripper_position", {"pos": gripper_command(min(width_m + 0.02, STROKE_M[1])), "wait": True}),
            ("set_servo_angle", {"angle": deg(qp), **mv}),
            ("set_servo_angle", {"angle": deg(qg), **mv}),
            ("set_gripper_position", {"pos": 0, "wait": True}),
            ("set_servo_angle", {"angle": deg(qp), **mv}),
            ("set_servo_angle", {"angle": deg(Q_READY), **mv})]


def check_controller_fk(arm, q_list: list[np.ndarray]):
    """Refuse to move when the controller's FK of our joint solutions differs from ours."""
    for q in q_list:
        code, pose = arm.get_forward_kinematics([float(x) for x in np.rad2deg(q)], input_is_radian=False,
                                                return_is_radian=False)
        if code != 0:
            raise GGDataError(f"the controller's get_forward_kinematics failed (code {code}); not moving")
        ours = fk_tcp(q)[0, :3, 3] * 1000
        err = float(np.linalg.norm(np.asarray(pose[:3]) - ours))
        if err > FK_TOL_MM:
            raise GGDataError(f"controller FK differs from ours by {err:.1f} mm (> {FK_TOL_MM} mm): check the "
                              "TCP offset and the robot model before any motion; not moving")


def replay(report_path: str | Path, grasp_id: str, robot: str | None, move: bool = False, api_factory=None,
           echo=print) -> list[tuple]:
    """Dry run (default): print the plan. ``move``: connect to ``robot`` through ``api_factory``
    (default ``xarm.wrapper.XArmAPI``), check FK, then send the plan. Returns the plan."""
    path = Path(report_path)
    from goalgrasp_data.config_io import REPORT_MAX_BYTES, load_json_file

    try:
        report = load_json_file(path, limit=REPORT_MAX_BYTES)
    except ConfigError as e:
        raise ConfigError(f"cannot read the report: {e}") from None
    scene, g = find_grasp(report, grasp_id)
    steps = plan(report, grasp_id, float(g["width_m"]), float(g.get("table_z_m", 0.0)))
    for name, kw in steps:
        echo(f"arm.{name}({', '.join(f'{k}={v!r}' for k, v in kw.items())})")
    if not move:
        echo("dry run: nothing was sent (add --move to execute)")
        return steps
    if not robot:
        raise ConfigError("--move needs --robot IP")
    if api_factory is None:
        from xarm.wrapper import XArmAPI as api_factory
    arm = api_factory(robot)
    try:
        check_controller_fk(arm, [np.asarray(g["q_grasp"]), np.asarray(g["q_pregrasp"])])
        for name, kw in steps:
            code = getattr(arm, name)(**kw)
            code = code[0] if isinstance(code, tuple) else code
            if code not in (0, None):
                raise GGDataError(f"arm.{name} returned code {code}; stopped (the arm holds its last pose)")
    finally:
        arm.disconnect()
    return steps
