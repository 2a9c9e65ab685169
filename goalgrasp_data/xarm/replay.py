"""``gg-data replay-xarm``: execute one checked grasp on a real xArm7 through ``xarm-python-sdk``.

Joint space from our IK, never Cartesian moves the controller would solve differently: the
report's ``transfer`` path (the ready pose, a lift-first via pose where the check needed one, the
pre-grasp) and its ``trajectory`` (joint waypoints on one branch from the pre-grasp to the
grasp). The default is a dry run: the exact command sequence is printed and nothing is sent;
with ``--move`` the same sequence is printed and sent. ``--move`` connects, first reads the
controller's joint angles and refuses unless the arm stands within ``READY_TOL_DEG`` of the
ready pose on every joint (so the first move, to the ready pose, is one no check needs), checks
the controller's FK of every configuration against ours (refuses on a mismatch over
``FK_TOL_MM``), and moves at reduced speed: ready (gripper open) -> (via) -> pre-grasp -> each
waypoint to the grasp -> close -> the waypoints back to the pre-grasp (lift) -> (the way back's
via) -> ready. Each is one joint move (the controller interpolates linearly in joint space, the
motion the checks swept) that ends before the next starts; every consecutive pair of targets is
a move the checks swept in that direction with what the gripper then holds: the ``transfer``
path and ``trajectory`` forward, the trajectory back, the ``held`` path (``covered_moves``).

Refused before anything is printed or sent: reports older than schema 1.4.0 (1.0: the pre-grasp
and grasp may lie on opposite roll twins; 1.1: the transfer ready <-> pre-grasp was never
checked; 1.2: the way back with the object in the gripper was never checked; 1.3: no digest, no
collision world to re-check with), grasps that failed a check, a transfer path that does not start at this version's
ready pose or does not end at the trajectory's first waypoint, and trajectories that break the
report's own limits: a joint change over ``max_joint_step_rad`` between consecutive waypoints, a
TCP off the straight approach by more than ``max_line_dev_m``, or a TCP less than
``MIN_TCP_Z_M`` above the table. Then the plan is checked twice (``verify_plan``): the record's
digests (sha256 over a canonical serialisation of the run's parameters, the scene's checked
inputs and the record) must match, the report must come from this robot model and check code,
and the checks are re-run on the dataset (``report.recheck``: the scene's content hash, the
collision world rebuilt and compared, the grasp's batch checked again); any difference in
``ok``, reasons or a joint configuration sent (over ``RECHECK_TOL_RAD``) is refused.

Units at the SDK edge: degrees and millimetres (``is_radian=False``), gripper positions 0-850.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from goalgrasp_data.errors import ConfigError, GGDataError
from goalgrasp_data.xarm.checks import CheckConfig
from goalgrasp_data.xarm.model import Q_READY, STROKE_M, fk_tcp

SPEED_DEG_S = 15.0            # reduced joint speed
MVACC_DEG_S2 = 200.0
FK_TOL_MM = 1.0               # controller FK vs ours
MIN_TCP_Z_M = 0.01            # safety boundary above the table plane (base frame z of the table + this)
GRIPPER_OPEN = 850            # SDK range -10..850 maps the 0-84 mm stroke (STACK.md)
#: the arm must stand this close to the ready pose, every joint, before --move sends anything;
#: at the ready pose 0.2 deg on every joint moves the TCP at most 5 mm (FK over that box's corners)
READY_TOL_DEG = 0.2


def gripper_command(width_m: float) -> int:
    """SDK gripper position for an opening in metres (0..84 mm -> 0..850)."""
    return int(round(np.clip(width_m / STROKE_M[1], 0, 1) * GRIPPER_OPEN))


def check_report_version(report: dict, where: str = "report"):
    """Refuse reports older than ``report.MIN_REPLAY_VERSION``: before 1.1.0 their approach may
    flip the wrist, before 1.2.0 the move from the ready pose to the pre-grasp was never checked,
    before 1.3.0 the way back with the object in the gripper was never checked, before 1.4.0 they
    carry no digest nor collision world to re-run the checks with."""
    from goalgrasp_data.xarm.report import MIN_REPLAY_VERSION, SCHEMA_VERSION

    v = str(report.get("schema_version", "0.0.0"))
    try:
        parts = tuple(int(x) for x in v.split("."))
    except ValueError:
        parts = (0,)
    if parts < MIN_REPLAY_VERSION or parts[:1] != MIN_REPLAY_VERSION[:1]:
        raise ConfigError(f"{where}: check-xarm report schema {v}, replay-xarm needs "
                          f"{'.'.join(map(str, MIN_REPLAY_VERSION))} or later (this version writes {SCHEMA_VERSION}): "
                          "reports before 1.1.0 hold a pre-grasp and a grasp that may lie on opposite roll twins "
                          "(a wrist flip on the approach), reports before 1.2.0 a move from the ready pose to the "
                          "pre-grasp that no collision check covered, reports before 1.3.0 a way back with the "
                          "object in the gripper that no collision check covered, reports before 1.4.0 no digest and "
                          "no record of the collision world, so the checks cannot be re-run on the plan. Rerun "
                          "check-xarm on the dataset and replay from the new report.")


def find_grasp(report: dict, grasp_id: str) -> tuple[dict, dict]:
    for s in report.get("scenes", []):
        for g in s["grasps"]:
            if g.get("id") == grasp_id:
                return s, g
    ids = [g["id"] for s in report.get("scenes", []) for g in s["grasps"] if g.get("ok")][:5]
    raise ConfigError(f"--grasp {grasp_id!r} is not in the report; executable ones are e.g. {ids}")


def approach_trajectory(report: dict, g: dict) -> np.ndarray:
    """The grasp's joint waypoints (w, 7) radians, pre-grasp first, after checking them against
    the report's own limits (``config``: ``max_joint_step_rad``, ``max_line_dev_m``,
    ``line_substeps``) and the table boundary. Raises ConfigError naming the grasp and the value."""
    from goalgrasp_data.xarm.checks import CheckConfig, interpolate_joints, line_deviation

    gid = g.get("id")
    traj = g.get("trajectory")
    W = np.asarray(traj if traj is not None else [], float)
    if W.ndim != 2 or W.shape[0] < 2 or W.shape[1] != 7 or not np.all(np.isfinite(W)):
        raise ConfigError(f"grasp {gid}: no usable trajectory in the report (shape {W.shape}); rerun check-xarm")
    if np.abs(W[-1] - np.asarray(g["q_grasp"], float)).max() > 1e-5:
        raise ConfigError(f"grasp {gid}: the trajectory does not end at q_grasp; the report was edited, rerun check-xarm")
    cfg = {**CheckConfig().__dict__, **report.get("config", {})}
    step = float(np.abs(np.diff(W, axis=0)).max())
    if step > cfg["max_joint_step_rad"] + 1e-9:
        raise ConfigError(f"grasp {gid}: a joint changes by {step:.3f} rad between consecutive waypoints, over "
                          f"max_joint_step_rad {cfg['max_joint_step_rad']}; not moving")
    T = fk_tcp(W)
    p = fk_tcp(interpolate_joints(W[None], int(cfg["line_substeps"]))[0])[:, :3, 3]
    dev = float(line_deviation(p[None], T[:1, :3, 3], T[-1:, :3, 3]).max())
    if dev > cfg["max_line_dev_m"] + 1e-6:
        raise ConfigError(f"grasp {gid}: the TCP leaves the straight approach by {1000 * dev:.1f} mm between "
                          f"waypoints, over max_line_dev_m {1000 * cfg['max_line_dev_m']:.1f} mm; not moving")
    return W


def transfer_path(g: dict, W: np.ndarray) -> np.ndarray:
    """The grasp's checked transfer (p, 7) radians: the ready pose, the via pose if any, the
    pre-grasp. Raises ConfigError unless it starts at ``Q_READY`` and ends at the trajectory's
    first waypoint ``W[0]`` (the moves the checks swept are the moves sent)."""
    gid = g.get("id")
    tr = g.get("transfer") or {}
    P = np.asarray(tr.get("path") or [], float)
    if not tr.get("ok") or P.ndim != 2 or not 2 <= len(P) <= 3 or P.shape[1] != 7 or not np.all(np.isfinite(P)):
        raise ConfigError(f"grasp {gid}: no checked transfer from the ready pose in the report; rerun check-xarm")
    if np.abs(P[0] - Q_READY).max() > 1e-5:
        raise ConfigError(f"grasp {gid}: the report's transfer starts at {np.rad2deg(P[0]).round(3).tolist()} deg, "
                          f"not this version's ready pose {np.rad2deg(Q_READY).round(3).tolist()} deg; rerun check-xarm")
    if np.abs(P[-1] - W[0]).max() > 1e-5:
        raise ConfigError(f"grasp {gid}: the transfer does not end at the trajectory's pre-grasp; the report was "
                          "edited, rerun check-xarm")
    return P


def held_path(g: dict, W: np.ndarray) -> np.ndarray:
    """The grasp's checked way back with the object (p, 7) radians: the pre-grasp, the via pose
    if any, the ready pose. Raises ConfigError unless ``held`` is ok and the path starts at the
    trajectory's first waypoint ``W[0]`` and ends at ``Q_READY``."""
    gid = g.get("id")
    h = g.get("held") or {}
    H = np.asarray(h.get("path") or [], float)
    if not h.get("ok") or H.ndim != 2 or not 2 <= len(H) <= 3 or H.shape[1] != 7 or not np.all(np.isfinite(H)):
        raise ConfigError(f"grasp {gid}: the way back with the object in the gripper is not checked clear in the "
                          "report (held); pick another grasp or rerun check-xarm")
    if np.abs(H[0] - W[0]).max() > 1e-5 or np.abs(H[-1] - Q_READY).max() > 1e-5:
        raise ConfigError(f"grasp {gid}: the way back does not run from the trajectory's pre-grasp to this version's "
                          "ready pose; the report was edited or is from another version, rerun check-xarm")
    return H


def covered_moves(report: dict, g: dict) -> list[tuple[np.ndarray, np.ndarray]]:
    """The joint moves (from, to) radians the report's checks swept for grasp ``g``, each in the
    direction it was checked with what the gripper holds then: the transfer path and the
    trajectory forward (empty gripper), the trajectory backward (the retreat, with the object)
    and the way back ``held.path`` (with the object)."""
    W = approach_trajectory(report, g)
    there = np.concatenate([transfer_path(g, W), W[1:]])
    H = held_path(g, W)
    pairs = lambda Q: list(zip(Q[:-1], Q[1:], strict=True))      # noqa: E731
    return pairs(there) + pairs(W[::-1]) + pairs(H)


def plan(report: dict, grasp_id: str, width_m: float, table_z_m: float = 0.0,
         dataset: str | Path | None = None) -> list[tuple]:
    """The command sequence for one grasp: [(sdk method, kwargs)], degrees / SDK units, after
    ``verify_plan`` re-ran the checks on it (``dataset``: the dataset folder, default the
    report's ``dataset_path``)."""
    check_report_version(report)
    scene, g = find_grasp(report, grasp_id)
    if not g["ok"]:
        raise ConfigError(f"grasp {grasp_id} failed the checks ({', '.join(g['reasons'])}); only executable "
                          "grasps are replayed")
    W = approach_trajectory(report, g)
    P = transfer_path(g, W)
    H = held_path(g, W)
    z = fk_tcp(W)[:, 2, 3]
    low = int(np.argmin(z))
    if z[low] < table_z_m + MIN_TCP_Z_M:
        raise ConfigError(f"grasp {grasp_id}: the TCP at waypoint {low} of {len(W)} is "
                          f"{1000 * (z[low] - table_z_m):.0f} mm above the table, below the "
                          f"{1000 * MIN_TCP_Z_M:.0f} mm safety boundary")
    deg = lambda q: [round(float(x), 4) for x in np.rad2deg(q)]      # noqa: E731
    mv = {"speed": SPEED_DEG_S, "mvacc": MVACC_DEG_S2, "is_radian": False, "wait": True}
    cfg = {**CheckConfig().__dict__, **report.get("config", {})}
    opened = gripper_command(min(width_m + float(cfg["open_extra_m"]), STROKE_M[1]))   # the width the checks used
    go = lambda Q: [("set_servo_angle", {"angle": deg(q), **mv}) for q in Q]  # noqa: E731
    approach = go(P[1:-1]) + go(W)                   # (via), pre-grasp ... grasp
    lift = go(W[-2::-1]) + go(H[1:-1])               # back along the same line to the pre-grasp, (held via)
    steps = [("clean_error", {}), ("motion_enable", {"enable": True}), ("set_mode", {"mode": 0}),
            ("set_state", {"state": 0}), ("set_reduced_mode", {"on": True}),
            ("set_reduced_max_joint_speed", {"speed": SPEED_DEG_S, "is_radian": False}),
            ("set_tcp_offset", {"offset": [0, 0, 172, 0, 0, 0]}),
            ("set_gripper_mode", {"mode": 0}), ("set_gripper_enable", {"enable": True}),
            ("set_servo_angle", {"angle": deg(P[0]), **mv}),
            ("set_gripper_position", {"pos": opened, "wait": True}),
            *approach,
            ("set_gripper_position", {"pos": 0, "wait": True}),
            *lift,
            ("set_servo_angle", {"angle": deg(H[-1]), **mv})]
    # every joint move after the first (to the ready pose, where --move finds the arm) is one the checks swept
    targets = [np.deg2rad(kw["angle"]) for name, kw in steps if name == "set_servo_angle"]
    moves = covered_moves(report, g)
    for a, b in zip(targets[:-1], targets[1:], strict=True):
        if not any(np.abs(a - x).max() < 1e-5 and np.abs(b - y).max() < 1e-5 for x, y in moves):
            raise GGDataError(f"grasp {grasp_id}: the plan holds a joint move no check covered; not moving")
    verify_plan(report, scene, g, dataset)
    return steps


#: the re-check's joint values may differ from the report's by this (radians): the report rounds
#: to 1e-6 rad, and the same code on the same inputs repeats its numbers
RECHECK_TOL_RAD = 1e-5
#: what ``verify_plan`` compares, and how it names each
_DIGEST_PARTS = (("run", "the run's parameters (config, world, gripper, robot model, placement)"),
                 ("scene", "the scene's checked inputs (scene hash, boxes, targets, points, room)"),
                 ("record", "the grasp's record (ok, reasons, joint solutions, paths)"),
                 ("all", "the record's combined digest"))


def verify_plan(report: dict, scene: dict, g: dict, dataset: str | Path | None = None):
    """Refuse (ConfigError) unless the report's digests of grasp ``g`` match its content, the
    report was made by this robot model (``report.robot_model_version``), and the checks, re-run
    on the dataset (``report.recheck``), give the record again: the same ``ok`` and reasons, and
    every joint configuration sent (``q_grasp``, ``q_pregrasp``, the trajectory, the transfer
    and way-back paths) within ``RECHECK_TOL_RAD``."""
    from goalgrasp_data.xarm.report import recheck, record_digests, robot_model_version

    gid = g.get("id")
    d = g.get("digests") or {}
    now = record_digests(report, scene, g)
    for part, what in _DIGEST_PARTS:
        if d.get(part) != now[part]:
            raise ConfigError(f"grasp {gid}: {what} differ from the digest check-xarm wrote ({part}); the report was "
                              "edited after the checks; rerun check-xarm; not moving")
    mine = robot_model_version(str(report.get("device", "xarm7")))
    if report.get("robot_model") != mine:
        raise ConfigError(f"grasp {gid}: the report was made with another robot model or checks (code sha256 "
                          f"{str((report.get('robot_model') or {}).get('code_sha256'))[:12]}..., this version "
                          f"{mine['code_sha256'][:12]}...); rerun check-xarm; not moving")
    fresh = recheck(report, scene, g, dataset)
    diff = _record_difference(g, fresh)
    if diff:
        raise ConfigError(f"grasp {gid}: the checks re-run on the dataset differ from the report: {diff}; "
                          "not moving")


def _record_difference(g: dict, fresh: dict) -> str | None:
    """What differs between a report record and its re-check, in words, or None."""
    for key in ("ok", "reasons"):
        if g.get(key) != fresh.get(key):
            return f"{key} {g.get(key)!r} in the report, {fresh.get(key)!r} re-checked"
    pairs = [("q_grasp", g.get("q_grasp"), fresh.get("q_grasp")),
             ("q_pregrasp", g.get("q_pregrasp"), fresh.get("q_pregrasp")),
             ("trajectory", g.get("trajectory"), fresh.get("trajectory"))]
    for key in ("transfer", "held"):
        a, b = g.get(key) or {}, fresh.get(key) or {}
        if bool(a) != bool(b) or a.get("ok") != b.get("ok") or a.get("via", None) != b.get("via", None):
            return f"{key} {'ok ' + str(a.get('ok')) if a else 'missing'} in the report, " \
                   f"{'ok ' + str(b.get('ok')) if b else 'missing'} re-checked"
        pairs.append((f"{key}.path", a.get("path"), b.get("path")))
    for name, x, y in pairs:
        if (x is None) != (y is None):
            return f"{name} {'missing' if x is None else 'present'} in the report, {'missing' if y is None else 'present'} re-checked"
        if x is None:
            continue
        X, Y = np.asarray(x, float), np.asarray(y, float)
        if X.shape != Y.shape:
            return f"{name} has {X.shape[0]} configurations in the report, {Y.shape[0]} re-checked"
        err = float(np.abs(X - Y).max()) if X.size else 0.0
        if not err <= RECHECK_TOL_RAD:
            return f"{name} differs by up to {err:.2e} rad (tolerance {RECHECK_TOL_RAD:.0e})"
    return None


def format_call(name: str, kw: dict) -> str:
    """One command as the dry run prints it: ``arm.<method>(<key>=<value>, ...)``."""
    return f"arm.{name}({', '.join(f'{k}={v!r}' for k, v in kw.items())})"


def check_at_ready(arm):
    """Refuse to move unless the controller reports the arm within ``READY_TOL_DEG`` of ``Q_READY``
    on every joint (``get_servo_angle(is_radian=False)``: code, 7 angles in degrees)."""
    ret = arm.get_servo_angle(is_radian=False)
    code, angles = (ret[0], ret[1]) if isinstance(ret, (tuple, list)) and len(ret) == 2 else (ret, None)
    a = np.asarray(angles if angles is not None else [], float).reshape(-1)
    if code != 0 or len(a) < 7 or not np.all(np.isfinite(a[:7])):
        raise GGDataError(f"the controller's get_servo_angle failed (code {code}, angles {angles}); not moving")
    ready = np.rad2deg(Q_READY)
    off = np.abs(a[:7] - ready)
    if off.max() > READY_TOL_DEG:
        j = int(off.argmax())
        raise GGDataError(f"the arm is not at the ready pose: joint {j + 1} reads {a[j]:.2f} deg, ready is "
                          f"{ready[j]:.2f} deg ({off.max():.2f} deg off, tolerance {READY_TOL_DEG} deg). Jog the arm "
                          f"to the ready pose first ({[round(float(x), 2) for x in ready]} deg); not moving")
    return a[:7]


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
           echo=print, dataset: str | Path | None = None) -> list[tuple]:
    """Dry run (default): print the plan. ``move``: connect to ``robot`` through ``api_factory``
    (default ``xarm.wrapper.XArmAPI``), check FK, then send the plan. Returns the plan. The plan
    is built only after the checks were re-run on it (``verify_plan``; ``dataset`` the dataset
    folder, default the report's ``dataset_path``)."""
    path = Path(report_path)
    from goalgrasp_data.config_io import REPORT_MAX_BYTES, load_json_file

    try:
        report = load_json_file(path, limit=REPORT_MAX_BYTES)
    except ConfigError as e:
        raise ConfigError(f"cannot read the report: {e}") from None
    check_report_version(report, str(path))
    scene, g = find_grasp(report, grasp_id)
    steps = plan(report, grasp_id, float(g["width_m"]), float(g.get("table_z_m", 0.0)), dataset)
    for name, kw in steps:
        echo(format_call(name, kw))
    if not move:
        echo("dry run: nothing was sent (add --move to execute)")
        return steps
    if not robot:
        raise ConfigError("--move needs --robot IP")
    if api_factory is None:
        from xarm.wrapper import XArmAPI as api_factory
    arm = api_factory(robot)
    try:
        check_at_ready(arm)                              # before anything else: where is the arm?
        W = approach_trajectory(report, g)
        check_controller_fk(arm, list(transfer_path(g, W)[1:]) + list(W[1:]) + list(held_path(g, W)[1:-1]))
        for name, kw in steps:
            code = getattr(arm, name)(**kw)
            code = code[0] if isinstance(code, tuple) else code
            if code not in (0, None):
                raise GGDataError(f"arm.{name} returned code {code}; stopped (the arm holds its last pose)")
    finally:
        arm.disconnect()
    return steps
