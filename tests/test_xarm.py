"""xArm7 checks: our DH kinematics against MuJoCo, IK, the executability checks on hand-made
grasps, real physics replay, the report, and replay against a recording stand-in of XArmAPI."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
import yaml

from goalgrasp_data.errors import ConfigError, GGDataError
from goalgrasp_data.grasp.gripper import GripperSpec
from goalgrasp_data.schemas import validate_json
from goalgrasp_data.xarm import checks as C
from goalgrasp_data.xarm.model import Q_MAX, Q_MIN, fk_tcp, ik

BIN = Path(sys.executable).parent


def test_mujoco_model_fk_equals_dh_table():
    from goalgrasp_data.xarm.mjcf import mujoco_fk_tcp

    rng = np.random.default_rng(3)
    q = rng.uniform(np.maximum(Q_MIN, -np.pi), np.minimum(Q_MAX, np.pi), (300, 7))
    a, b = mujoco_fk_tcp(q), fk_tcp(q)
    assert np.abs(a[:, :3, 3] - b[:, :3, 3]).max() < 1e-6          # micrometres
    assert np.abs(a[:, :3, :3] - b[:, :3, :3]).max() < 1e-9
    # a known value: the DH chain at q = 0 puts the flange 206 mm forward, tool pointing down
    z = fk_tcp(np.zeros(7))[0]
    assert np.allclose(z[:3, 2], [0, 0, -1]) and np.isclose(z[0, 3], 0.0525 + 0.0775 + 0.076)


def test_ik_recovers_reachable_poses():
    rng = np.random.default_rng(4)
    q = rng.uniform(np.maximum(Q_MIN, -2.5), np.minimum(Q_MAX, 2.5), (200, 7))
    T = fk_tcp(q)
    qs, ok = ik(T, q + rng.normal(0, 0.2, q.shape))
    assert ok.mean() > 0.9
    assert np.abs(fk_tcp(qs[ok])[:, :3, 3] - T[ok, :3, 3]).max() < 2e-4


def test_rotation_log_matches_scipy_near_zero_and_pi():
    from scipy.spatial.transform import Rotation

    from goalgrasp_data.xarm.model import _rotvec_fast, rotvec_of

    rng = np.random.default_rng(5)
    axes = rng.normal(size=(600, 3))
    axes /= np.linalg.norm(axes, axis=1)[:, None]
    angles = np.concatenate([rng.uniform(0, np.pi, 400), np.zeros(20), np.full(60, 1e-8),
                             np.full(60, np.pi - 1e-9), np.full(60, np.pi - 2e-3)])
    R = Rotation.from_rotvec(axes * angles[:, None])
    for f in (rotvec_of, _rotvec_fast):
        r = f(R.as_matrix())
        assert (Rotation.from_rotvec(r).inv() * R).magnitude().max() < 1e-9
        assert np.abs(np.linalg.norm(r, axis=1) - R.magnitude()).max() < 1e-9


def _top_down(x, y, z):
    """A grasp at (x, y, z) in the base frame approaching straight down, closing along base y."""
    G = np.eye(4)
    G[:3, 0] = [0, 0, -1]          # X approach
    G[:3, 1] = [0, 1, 0]           # Y closing
    G[:3, 2] = np.cross(G[:3, 0], G[:3, 1])
    G[:3, 3] = [x, y, z]
    return G


def _box(center, size):
    return (np.array([center], float), np.array([size], float), np.eye(3)[None])


def test_checks_on_hand_made_grasps():
    box = _box([0.45, 0.0, 0.03], [0.05, 0.05, 0.06])
    none = (np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3, 3)))
    G = np.stack([_top_down(0.45, 0.0, 0.06),                     # nominal: a box in front of the robot
                  _top_down(1.40, 0.0, 0.06),                     # beyond reach
                  _top_down(0.45, 0.0, 0.06),                     # width over the stroke
                  _top_down(0.45, 0.2, 0.06)])                    # the box is not between the fingers
    w = np.array([0.05, 0.05, 0.095, 0.05])
    d = np.full(4, 0.02)
    tb = tuple(np.repeat(x, 4, 0) for x in box)
    res = C.check_grasps(G, w, d, tb, none, table_z=0.0)
    bits = res["reasons"]
    assert bits[0] == 0, C.reason_names(int(bits[0]))
    assert bits[1] & C.REACH and bits[1] & C.IK_GRASP
    assert bits[2] & C.WIDTH
    assert bits[3] & C.TARGET_NOT_IN_GAP
    assert np.all(np.isfinite(res["q_grasp"][0])) and np.isnan(res["q_grasp"][1]).all()
    assert np.allclose(fk_tcp(res["q_grasp"][:1])[0, :3, 3], [0.45, 0.0, 0.06 - (0.02 - 0.01)], atol=2e-4)   # TCP = T + (d - pad) X
    # an obstacle where the palm goes, and a grasp so low the fingers enter the table
    wall = _box([0.45, 0.0, 0.14], [0.2, 0.2, 0.02])
    res = C.check_grasps(G[:1], w[:1], d[:1], box, wall, table_z=0.0)
    assert res["reasons"][0] & C.COLLISION_OBJECTS
    low = _top_down(0.45, 0.0, 0.005)
    res = C.check_grasps(low[None], w[:1], np.array([0.03]), box, none, table_z=0.0)
    assert res["reasons"][0] & C.COLLISION_TABLE


def test_physics_replay_holds_a_box_and_misses_in_air():
    from goalgrasp_data.physics.sim import GraspSim

    cube = trimesh.creation.box(extents=[0.05, 0.05, 0.06])
    P = np.eye(4)
    P[2, 3] = 0.03
    sim = GraspSim([(np.asarray(cube.vertices), np.asarray(cube.faces))], [P], GripperSpec())
    H = _top_down(0.0, 0.0, 0.045)            # fingertips 15 mm below the box top
    hit = sim.run(H, 0.05, 0)
    assert hit["held"] and hit["rise_m"] > 0.08
    H_air = _top_down(0.0, 0.15, 0.045)
    miss = sim.run(H_air, 0.05, 0)
    assert not miss["held"] and abs(miss["rise_m"]) < 0.01


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    from goalgrasp_data.dataset.pipeline import load_pipeline
    from goalgrasp_data.dataset.runner import build_dataset

    base = tmp_path_factory.mktemp("xarm")
    raw = {"schema_version": "1.0", "name": "xarm", "seed": 5,
           "source": {"kind": "synth", "scenes": 3, "mix": {"single": 1, "multi": 1}, "multi_objects": [2, 3]},
           "boxes": "gt", "store": {"shard_mb": 50}}
    (base / "p.yaml").write_text(yaml.safe_dump(raw))
    build_dataset(load_pipeline(base / "p.yaml"), base / "ds", progress=False)
    return base / "ds"


def test_check_xarm_report(ds, tmp_path):
    out = tmp_path / "r.json"
    res = subprocess.run([str(BIN / "gg-data"), "check-xarm", str(ds), "--sample", "2", "--sim", "--per-object", "3",
                          "--out", str(out)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-2000:]
    rep = json.loads(out.read_text())
    assert validate_json(rep, "reports/xarm_check.v1") == []
    recs = [g for s in rep["scenes"] for g in s["grasps"] if not g.get("search")]    # the summary's records
    s = rep["summary"]
    assert s["grasps"] == len(recs) > 0 and s["ok"] == sum(g["ok"] for g in recs)
    assert sum(v["grasps"] for v in s["per_category"].values()) == len(recs)
    for g in recs:
        assert g["ok"] == (g["reasons"] == [])
        if g["ok"]:
            assert len(g["q_grasp"]) == 7 and len(g["q_pregrasp"]) == 7
        assert "held" in g["sim"]
    assert "sim" in s and 0 <= s["sim"]["success_rate"] <= 1
    assert "executable" in res.stdout and "physics replay" in res.stdout


class FakeXArm:
    """Stands in for xarm.wrapper.XArmAPI (no robot here): records every call; FK from our model
    plus an optional error, in the SDK's units (degrees, millimetres); ``get_servo_angle`` reports
    ``angles_deg`` (default: the ready pose) as the SDK does, (code, 7 angles in degrees)."""

    def __init__(self, ip, fk_error_mm=0.0, angles_deg=None, angle_code=0):
        from goalgrasp_data.xarm.model import Q_READY

        self.ip, self.calls, self.err = ip, [], fk_error_mm
        self.angles = [float(f"{x:.6f}") for x in (np.rad2deg(Q_READY) if angles_deg is None else angles_deg)]
        self.angle_code = angle_code

    def get_servo_angle(self, servo_id=None, is_radian=None, is_real=False):
        self.calls.append(("get_servo_angle", {"is_radian": is_radian}))
        return self.angle_code, list(self.angles)

    def get_forward_kinematics(self, angles, input_is_radian=None, return_is_radian=None):
        self.calls.append(("get_forward_kinematics", {}))
        p = fk_tcp(np.deg2rad(angles))[0, :3, 3] * 1000
        return 0, [p[0] + self.err, p[1], p[2], 180.0, 0.0, 0.0]

    def disconnect(self):
        self.calls.append(("disconnect", {}))

    def __getattr__(self, name):
        def call(**kw):
            self.calls.append((name, kw))
            return 0
        return call


def test_replay_dry_run_and_recorded_motion(ds, tmp_path):
    from goalgrasp_data.xarm.replay import replay
    from goalgrasp_data.xarm.report import check_dataset

    rep = check_dataset(ds, 2, max_per_object=5, progress=False)
    path = tmp_path / "r.json"
    path.write_text(json.dumps(rep))
    gid = next(g["id"] for s in rep["scenes"] for g in s["grasps"] if g["ok"])
    printed = []
    made = []

    def factory(ip, err=0.0):
        made.append(FakeXArm(ip, err))
        return made[-1]

    plan = replay(path, gid, None, move=False, api_factory=factory, echo=printed.append)
    assert not made and printed[-1].startswith("dry run")
    assert any("set_servo_angle" in p for p in printed)
    sent = replay(path, gid, "10.0.0.1", move=True, api_factory=factory, echo=lambda *_: None)
    assert made[0].calls[0] == ("get_servo_angle", {"is_radian": False})     # where the arm is, before anything else
    moves = [c for c in made[0].calls if c[0] not in ("get_servo_angle", "get_forward_kinematics", "disconnect")]
    assert moves == plan == sent
    speeds = [kw["speed"] for n, kw in moves if n == "set_servo_angle"]
    assert speeds and max(speeds) <= 15.0                              # reduced speed
    g = next(g for s in rep["scenes"] for g in s["grasps"] if g["id"] == gid)
    angles = [kw["angle"] for n, kw in moves if n == "set_servo_angle"]
    w = len(g["trajectory"])
    v = len(g["transfer"]["path"]) - 2                                  # 1 where the lift-first via pose is used
    vb = len(g["held"]["path"]) - 2                                     # the same on the way back with the object
    # ready, (via), the waypoints pre-grasp -> grasp, then back along them to the pre-grasp, (via), ready
    assert len(angles) == 2 * w + v + vb + 1
    assert np.allclose(angles[0], np.rad2deg(g["transfer"]["path"][0]), atol=1e-3)
    assert np.allclose(angles[1 + v:w + v + 1], np.rad2deg(g["trajectory"]), atol=1e-3)   # joint space, from our IK
    assert np.allclose(angles[w + v], np.rad2deg(g["q_grasp"]), atol=1e-3)
    assert np.allclose(angles[w + v + 1:2 * w + v], np.rad2deg(g["trajectory"][-2::-1]), atol=1e-3)
    assert np.allclose(angles[2 * w + v:], np.rad2deg(g["held"]["path"][1:]), atol=1e-3)   # the checked way back
    # the printed plan is the plan that is sent: the dry run's lines are the recorded calls
    from goalgrasp_data.xarm.replay import format_call

    assert printed[:-1] == [format_call(n, kw) for n, kw in moves]
    fk_checked = [c for c in made[0].calls if c[0] == "get_forward_kinematics"]
    assert len(fk_checked) == w + v + vb                                  # every target's FK but ready's, before moving
    with pytest.raises(GGDataError, match="FK differs"):
        replay(path, gid, "10.0.0.1", move=True, api_factory=lambda ip: factory(ip, 5.0), echo=lambda *_: None)
    assert not [c for c in made[1].calls if c[0] == "set_servo_angle"]    # nothing moved
    bad = next((g["id"] for s in rep["scenes"] for g in s["grasps"] if not g["ok"]), None)
    if bad:
        with pytest.raises(ConfigError, match="failed the checks"):
            replay(path, bad, None, echo=lambda *_: None)


def test_bad_extrinsic_and_empty_scenes(ds, tmp_path):
    from goalgrasp_data.xarm.report import check_dataset, read_extrinsic

    p = tmp_path / "e.json"
    M = np.eye(4)
    M[0, 0] = 2.0
    p.write_text(json.dumps({"base_from_cam": M.tolist()}))
    with pytest.raises(ConfigError, match="not a rigid transform"):
        read_extrinsic(p)
    M = np.eye(4)
    M[0, 3] = 450.0
    p.write_text(json.dumps(M.tolist()))
    with pytest.raises(ConfigError, match="millimetres"):
        read_extrinsic(p)
    p.write_text("[1, 2")
    with pytest.raises(ConfigError, match="cannot read"):
        read_extrinsic(p)
    with pytest.raises(ConfigError, match="sample"):
        check_dataset(ds, 0)
    with pytest.raises(ConfigError, match="unknown device type"):
        check_dataset(ds, 1, device="ur5")
    # a scene without grasps (every candidate rejected) is reported with a note, not an error
    import shutil

    import h5py

    from goalgrasp_data.dataset.reader import DatasetReader

    other = tmp_path / "nograsps"
    shutil.copytree(ds, other)
    r = DatasetReader(other)
    sids = list(r.scene_ids)
    shards = {s: r.shard_of(s) for s in sids}
    r.close()
    from goalgrasp_data.dataset.store import CRC_ATTR, array_crc32, read_scene_group, scene_hash

    man = json.loads((other / "manifest.json").read_text())
    for sid in sids:
        with h5py.File(shards[sid], "r+") as f:
            fb = f["scenes"][sid]["grasps/filter_bits"]
            fb[...] = np.full(fb.shape, 1, np.uint8)
            fb.attrs[CRC_ATTR] = np.uint32(array_crc32(fb[()]))
            attrs, arrays = read_scene_group(f["scenes"][sid])         # record the edit as built
            man["scenes"][sid]["sha256"] = f["scenes"][sid].attrs["sha256"] = scene_hash(attrs, arrays, "1.1.0")
    (other / "manifest.json").write_text(json.dumps(man))
    rep = check_dataset(other, 3, progress=False)
    assert rep["summary"]["grasps"] == 0
    assert all(s["note"] == "no accepted grasps in this scene" for s in rep["scenes"])


# --- the approach: one branch, joint waypoints on the straight line (issue 18, part 1) ---------

def _grasp(x, y, z, yaw_deg):
    """A top-down grasp at (x, y, z) in the base frame, closing direction turned ``yaw_deg``
    about the vertical (0: base y)."""
    yaw = np.deg2rad(yaw_deg)
    G = np.eye(4)
    G[:3, 0] = [0, 0, -1]
    G[:3, 1] = [-np.sin(yaw), np.cos(yaw), 0]
    G[:3, 2] = np.cross(G[:3, 0], G[:3, 1])
    G[:3, 3] = [x, y, z]
    return G


NONE = (np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3, 3)))
YAWS = [0, 180, 30, 210, 60, 240, 90, 270]         # pairs of roll twins: the same grasp for a parallel jaw


def _check_twins(cfg=None):
    G = np.stack([_grasp(0.45, 0.0, 0.06, y) for y in YAWS])
    n = len(G)
    box = tuple(np.repeat(x, n, 0) for x in _box([0.45, 0.0, 0.03], [0.05, 0.05, 0.06]))
    return C.check_grasps(G, np.full(n, 0.05), np.full(n, 0.02), box, NONE, table_z=0.0, cfg=cfg)


def _sub_step_deviation(traj, substeps=20):
    """FK of the linear joint-space moves between waypoints (traj (w, 7) radians), ``substeps``
    points per segment: the largest TCP distance (m) from the segment between the ends' TCPs."""
    t = np.linspace(0, 1, substeps + 1)
    Q = (traj[:-1, None] + (traj[1:] - traj[:-1])[:, None] * t[None, :, None]).reshape(-1, 7)
    p = fk_tcp(Q)[:, :3, 3]
    a, b = fk_tcp(traj[[0, -1]])[:, :3, 3]
    u = np.clip((p - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
    return np.linalg.norm(p - (a + u[:, None] * (b - a)), axis=1).max()


def test_twin_grasp_solution_keeps_its_branch_to_the_pregrasp():
    """Where the chosen grasp solution is the roll twin, the old approach solved the pre-grasp for
    the untwinned pose: a wrist flip (J7 by ~pi) between pre-grasp and grasp that went to the robot."""
    res = _check_twins()
    Tg, Tp = fk_tcp(res["q_grasp"]), fk_tcp(res["q_pregrasp"])
    assert np.einsum("ni,ni->n", Tg[:, :3, 0], Tp[:, :3, 0]).min() > 0.999     # old: -1 for every twin
    assert np.abs(res["q_pregrasp"] - res["q_grasp"]).max() < 1.0              # old: up to 3.2 rad
    assert (res["reasons"] == 0).all(), [C.reason_names(int(b)) for b in res["reasons"]]
    twin = res["twin"]
    assert twin.any() and not twin.all()                # each pair: one grasp's solution is its twin's
    cfg = C.CheckConfig()
    for k in range(len(YAWS)):
        traj = res["trajectory"][k]
        assert traj.shape == (cfg.path_steps, 7)
        assert np.allclose(traj[-1], res["q_grasp"][k]) and np.allclose(traj[0], res["q_pregrasp"][k])
        T = fk_tcp(traj)
        # every waypoint has the grasp solution's gripper orientation (same branch, no flip)
        assert np.einsum("wi,i->w", T[:, :3, 0], T[-1, :3, 0]).min() > 0.999
        assert np.abs(np.diff(traj, axis=0)).max() <= cfg.max_joint_step_rad
        assert _sub_step_deviation(traj) <= cfg.max_line_dev_m


def test_large_joint_change_between_waypoints_is_refused_first_step_included():
    res = _check_twins()
    steps = np.abs(np.diff(res["trajectory"], axis=1)).max(axis=2)           # (n, segments)
    assert np.allclose(res["max_joint_step_rad"], steps.max(axis=1))
    # grasps whose largest change is on the segment into the grasp (the step the old test exempted)
    rows = np.flatnonzero(steps[:, -1] > steps[:, :-1].max(axis=1) + 1e-4)
    assert len(rows)
    k = rows[0]
    limit = float((steps[k, -1] + steps[k, :-1].max()) / 2)
    tight = _check_twins(C.CheckConfig(max_joint_step_rad=limit))
    assert tight["reasons"][k] & C.APPROACH_PATH
    assert C.reason_names(int(tight["reasons"][k])) == ["approach_joint_jump"]
    assert (tight["reasons"][steps.max(axis=1) <= limit] == 0).all()


def test_tcp_off_the_approach_line_is_refused():
    """Two waypoints (pre-grasp and grasp only): moving linearly in joint space across 10 cm, the
    TCP bows several mm off the line the collision check covered; six waypoints keep it under 1 mm."""
    coarse = _check_twins(C.CheckConfig(path_steps=2))
    assert (coarse["line_dev_m"] > C.CheckConfig().max_line_dev_m).all()
    assert all(int(b) & C.APPROACH_OFF_LINE for b in coarse["reasons"])
    for k in range(len(YAWS)):                            # the checks' figure is what FK measures
        assert abs(_sub_step_deviation(coarse["trajectory"][k], 64) - coarse["line_dev_m"][k]) < 2e-4
    fine = _check_twins()
    assert (fine["line_dev_m"] < 1e-3).all() and not any(int(b) & C.APPROACH_OFF_LINE for b in fine["reasons"])


def test_gripper_is_checked_at_every_waypoint():
    """A thin post beside the grasp, above the palm: the open fingers of the pre-grasp (10 cm
    higher) pass through it, the gripper at the grasp and the arm do not. Checking the gripper
    only at the grasp let this approach through."""
    G = _grasp(0.45, 0.0, 0.06, 0)[None]
    box = _box([0.45, 0.0, 0.03], [0.05, 0.05, 0.06])
    w, d = np.array([0.08]), np.array([0.02])
    assert C.check_grasps(G, w, d, box, NONE)["reasons"][0] == 0
    post = _box([0.45, 0.048, 0.16], [0.01, 0.004, 0.02])        # fingers at the pre-grasp: y 40-50 mm, z 140-190 mm
    hit = C.check_grasps(G, w, d, box, post)
    # the transfer from the ready pose ends at the pre-grasp, where the fingers meet the post too
    assert C.reason_names(int(hit["reasons"][0])) == ["collision_objects", "transfer_collision"]
    assert hit["clearance_m"][0] > 0.02                          # not the arm spheres: the gripper boxes
    # the same post masked out for this grasp (as the grasp's own object is): no collision
    masked = C.check_grasps(G, w, d, box, post, obstacle_mask=np.zeros((1, 1), bool))
    assert masked["reasons"][0] == 0


def test_executable_grasps_never_jump_and_stay_on_the_line(ds):
    """Property over a small built dataset: every executable grasp's trajectory stays on one
    branch, changes no joint by more than the threshold between consecutive waypoints, and
    under linear joint interpolation (FK at 20 sub-steps per segment) keeps the TCP within the
    tolerance of the straight approach."""
    from goalgrasp_data.xarm.report import check_dataset

    rep = check_dataset(ds, 3, max_per_object=20, progress=False)
    assert validate_json(rep, "reports/xarm_check.v1") == []
    cfg = C.CheckConfig()
    recs = [g for s in rep["scenes"] for g in s["grasps"]]
    ok = [g for g in recs if g["ok"]]
    assert len(ok) >= 20
    for g in ok:
        traj = np.asarray(g["trajectory"])
        assert traj.shape == (cfg.path_steps, 7)
        assert np.allclose(traj[0], g["q_pregrasp"]) and np.allclose(traj[-1], g["q_grasp"])
        assert np.abs(np.diff(traj, axis=0)).max() <= cfg.max_joint_step_rad, g["id"]
        T = fk_tcp(traj)
        assert np.einsum("wi,i->w", T[:, :3, 0], T[-1, :3, 0]).min() > 0.999, g["id"]
        assert _sub_step_deviation(traj) <= cfg.max_line_dev_m + 1e-5, g["id"]
        assert g["line_dev_m"] <= cfg.max_line_dev_m and g["max_joint_step_rad"] <= cfg.max_joint_step_rad
    assert any(g["twin"] for g in ok)                   # the twin branch occurs and is covered


def _report_with(ds, tmp_path):
    from goalgrasp_data.xarm.report import check_dataset

    rep = check_dataset(ds, 2, max_per_object=5, progress=False)
    gid = next(g["id"] for s in rep["scenes"] for g in s["grasps"] if g["ok"])
    return rep, gid


def _grasp_rec(rep, gid):
    return next(g for s in rep["scenes"] for g in s["grasps"] if g["id"] == gid)


def test_replay_refuses_reports_before_the_one_branch_approach(ds, tmp_path):
    from goalgrasp_data.xarm.replay import replay

    rep, gid = _report_with(ds, tmp_path)
    path = tmp_path / "old.json"
    # 1.1.0: one branch, but the move ready -> pre-grasp was never checked
    old = json.loads(json.dumps(rep))
    old["schema_version"] = "1.1.0"
    for s in old["scenes"]:
        for g in s["grasps"]:
            g.pop("transfer", None)
    path.write_text(json.dumps(old))
    with pytest.raises(ConfigError, match="1.4.0 or later.*no collision check covered"):
        replay(path, gid, None, echo=lambda *_: None)
    old["schema_version"] = "1.0.0"
    for s in old["scenes"]:
        for g in s["grasps"]:
            g.pop("trajectory", None)
    path.write_text(json.dumps(old))
    with pytest.raises(ConfigError, match="Rerun check-xarm"):
        replay(path, gid, None, echo=lambda *_: None)
    res = subprocess.run([str(BIN / "gg-data"), "replay-xarm", str(path), "--grasp", gid], capture_output=True, text=True)
    assert res.returncode != 0 and "Rerun check-xarm" in res.stderr + res.stdout
    assert "set_servo_angle" not in res.stdout                                     # nothing printed as a plan


def test_replay_refuses_an_edited_trajectory(ds, tmp_path):
    """Replay checks the trajectory against the report's own limits before printing or sending."""
    from goalgrasp_data.xarm.replay import replay

    rep, gid = _report_with(ds, tmp_path)
    path = tmp_path / "r.json"
    # a wrist flip at the first waypoint: J7 turned by pi, the TCP does not move, only the jump test sees it
    bad = json.loads(json.dumps(rep))
    g = _grasp_rec(bad, gid)
    g["trajectory"][0][6] += np.pi
    g["q_pregrasp"] = g["trajectory"][0]
    path.write_text(json.dumps(bad))
    with pytest.raises(ConfigError, match="joint changes by 3.1"):
        replay(path, gid, None, echo=lambda *_: None)
    # a mid waypoint pushed off the line: J1 by 0.03 rad (under the jump threshold) moves the TCP ~15 mm
    bad = json.loads(json.dumps(rep))
    g = _grasp_rec(bad, gid)
    g["trajectory"][2][0] += 0.03
    path.write_text(json.dumps(bad))
    with pytest.raises(ConfigError, match="leaves the straight approach"):
        replay(path, gid, None, echo=lambda *_: None)


# --- the transfer ready <-> pre-grasp: checked, certified between samples, and what is sent ----

def _pregrasp_gripper(G, w, d, cfg=None):
    """Gripper boxes (n, 7, ...) at the pre-grasp of grasps G (n, 4, 4) base frame, open at the approach width."""
    cfg = cfg or C.CheckConfig()
    Gp = np.array(G, float)
    Gp[:, :3, 3] -= Gp[:, :3, 0] * cfg.pregrasp_m
    w_open = np.minimum(np.asarray(w) + cfg.open_extra_m, 0.084)
    return C._gripper_boxes_base(Gp, w_open, np.asarray(d, float), GripperSpec())


def _dense_move(q_from, q_to, gripper_pre, q_pre, plate, samples):
    """Reference, brute force: at ``samples`` configurations of the linear joint move, the arm
    spheres' smallest clearance to ``plate`` and whether a gripper box overlaps it."""
    from goalgrasp_data.geometry.box3d import boxes_overlap, point_box_distance
    from goalgrasp_data.xarm.model import joint_frames

    Q = q_from + np.linspace(0, 1, samples)[:, None] * (q_to - q_from)
    F = joint_frames(Q)
    S = C._spheres_from_frames(F)
    d = point_box_distance(S.reshape(-1, 3), *plate).reshape(samples, C.N_SPHERES, -1) - C.SPHERE_R[None, :, None]
    F7 = joint_frames(q_pre[None])[0, -1]
    gc, gs, gR = gripper_pre
    loc_c = (gc - F7[:3, 3]) @ F7[:3, :3]                                  # flange frame
    loc_R = np.einsum("ji,kjl->kil", F7[:3, :3], gR)
    c = F[:, -1, None, :3, 3] + np.einsum("sij,kj->ski", F[:, -1, :3, :3], loc_c)
    R = np.einsum("sij,kjl->skil", F[:, -1, :3, :3], loc_R)
    hit = boxes_overlap((c.reshape(-1, 3), np.tile(gs, (samples, 1)), R.reshape(-1, 3, 3)), plate).reshape(samples, -1)
    return d.min(axis=(1, 2)), hit.any(axis=1)


def test_transfer_sweep_catches_thin_plates_between_samples():
    """Thin plates (0.5 x 6 x 6 mm) placed where the arm or the open gripper passes on the joint move from
    the ready pose to the pre-grasp. Brute force (2001 configurations per move) says which the
    move touches; the transfer check must refuse every one of those (its acceptance is
    continuous, not per sample), while a fixed sampling at 8 steps (the approach's density)
    misses some of them, and plates off the path are accepted."""
    from scipy.spatial.transform import Rotation

    from goalgrasp_data.xarm.model import Q_READY, joint_frames

    cfg = C.CheckConfig()
    G = np.stack([_grasp(0.45, 0.0, 0.06, y) for y in YAWS])
    box = tuple(np.repeat(x, len(G), 0) for x in _box([0.45, 0.0, 0.03], [0.05, 0.05, 0.06]))
    res = C.check_grasps(G, np.full(len(G), 0.05), np.full(len(G), 0.02), box, NONE, table_z=0.0)
    assert (res["reasons"] == 0).all()
    q_pre = res["q_pregrasp"]
    gc, gs, gR = _pregrasp_gripper(G, np.full(len(G), 0.05), np.full(len(G), 0.02))
    rng = np.random.default_rng(7)
    n = 120
    which = rng.integers(0, len(G), n)
    t = rng.uniform(0.05, 0.95, n)
    F = joint_frames(Q_READY + t[:, None] * (q_pre[which] - Q_READY))
    S = C._spheres_from_frames(F)                                            # (n, N, 3)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    on_arm = rng.random(n) < 0.5
    sph = rng.choice(np.flatnonzero(C.SPHERE_FRAME >= 3), n)
    p_arm = S[np.arange(n), sph] + u * (C.SPHERE_R[sph] + rng.uniform(-0.004, 0.08, n))[:, None]
    # a gripper point: a corner of one of its boxes at that configuration, jittered
    F7p = joint_frames(q_pre[which])[:, -1]
    k = rng.integers(0, gc.shape[1], n)
    from goalgrasp_data.geometry.box3d import box_corners

    corner = box_corners(gc[which, k], gs[which, k], gR[which, k])[np.arange(n), rng.integers(0, 8, n)]
    loc = np.einsum("nji,nj->ni", F7p[:, :3, :3], corner - F7p[:, :3, 3])
    p_grip = F[:, -1, :3, 3] + np.einsum("nij,nj->ni", F[:, -1, :3, :3], loc) + u * rng.uniform(-0.005, 0.08, n)[:, None]
    centre = np.where(on_arm[:, None], p_arm, p_grip)
    sizes = np.tile([0.0005, 0.006, 0.006], (n, 1))
    Rs = Rotation.random(n, random_state=3).as_matrix()
    out = C.check_transfer(q_pre[which], (gc[which], gs[which], gR[which]), (centre, sizes, Rs), np.eye(n, dtype=bool),
                           -1.0, cfg)
    direct_ok = out["ok"] & np.isnan(out["via"][:, 0])
    floor = cfg.clearance_m - cfg.transfer_sweep_m / 2
    touched, coarse_clear = np.zeros(n, bool), np.zeros(n, bool)
    for i in range(n):                                  # the brute-force reference, one plate at a time
        plate = (centre[i:i + 1], sizes[i:i + 1], Rs[i:i + 1])
        g = (gc[which[i]], gs[which[i]], gR[which[i]])
        d, hit = _dense_move(Q_READY, q_pre[which[i]], g, q_pre[which[i]], plate, 2001)
        touched[i] = (d < floor).any() or hit.any()
        dc, hc = _dense_move(Q_READY, q_pre[which[i]], g, q_pre[which[i]], plate, 9)
        coarse_clear[i] = (dc >= cfg.clearance_m).all() and not hc.any()
    counts = (touched.sum(), (touched & coarse_clear).sum(), (~touched).sum(), direct_ok[~touched].sum())
    assert touched.sum() >= 15 and (~touched).sum() >= 10, counts
    assert not (touched & direct_ok).any(), np.flatnonzero(touched & direct_ok)       # never accepts a touch
    assert (touched & coarse_clear).sum() >= 3, counts  # 8 steps let these through between samples
    assert direct_ok[~touched].mean() > 0.5, counts     # not refusing everything


def test_transfer_collision_at_the_ready_pose_alone():
    """A small box where the flange is at the ready pose: the approach never comes near it, but
    every path from the ready pose starts in it (the via pose does not help)."""
    from goalgrasp_data.xarm.model import Q_READY, joint_frames

    G = _grasp(0.45, 0.0, 0.06, 0)[None]
    box = _box([0.45, 0.0, 0.03], [0.05, 0.05, 0.06])
    w, d = np.array([0.05]), np.array([0.02])
    flange = joint_frames(Q_READY[None])[0, -1, :3, 3]
    res = C.check_grasps(G, w, d, box, _box(flange, [0.01, 0.01, 0.01]))
    # (the forearm's envelope, 77 mm at the wrist housing, also reaches the box on the approach)
    assert "transfer_collision" in C.reason_names(int(res["reasons"][0]))
    assert res["transfer_samples"][0] >= 2 and np.isnan(res["transfer_via"][0]).all()
    assert C.check_grasps(G, w, d, box, _box(flange + [0, 0.3, 0], [0.01, 0.01, 0.01]))["reasons"][0] == 0


def test_approach_gripper_is_checked_open_at_the_replay_width():
    """replay-xarm opens the gripper to width + 20 mm before the approach; a post 5 mm outside the
    fingers at the grasp width is inside them at that opening. The approach checked the grasp
    width and let it through."""
    G = _grasp(0.45, 0.0, 0.06, 0)[None]
    box = _box([0.45, 0.0, 0.03], [0.05, 0.05, 0.06])
    w, d = np.array([0.05]), np.array([0.02])
    # y 58-62 mm: the real fingers (31.9 mm from the pad face out) span 25-57 mm at the grasp
    # width, 35-67 mm opened 20 mm wider; z 60-80 mm, beside the fingers above their tips
    post = _box([0.45, 0.060, 0.07], [0.01, 0.004, 0.02])
    res = C.check_grasps(G, w, d, box, post)
    assert res["reasons"][0] & C.COLLISION_OBJECTS
    narrow = C.check_grasps(G, w, d, box, post, cfg=C.CheckConfig(open_extra_m=0.0))
    assert not narrow["reasons"][0] & C.COLLISION_OBJECTS


def test_nearest_turn_keeps_the_path_and_shortens_the_transfer():
    from goalgrasp_data.xarm.model import Q_READY

    res = _check_twins()
    traj = res["trajectory"]
    turned = traj.copy()
    turned[:, :, 6] += 2 * np.pi                        # J7 one turn off: the same pose
    turned[:, :, 0] -= 2 * np.pi
    back = C.nearest_turn(turned, Q_READY, C.CheckConfig().joint_margin_rad)
    assert np.allclose(back, traj)
    assert np.allclose(fk_tcp(back.reshape(-1, 7)), fk_tcp(turned.reshape(-1, 7)))
    j2 = traj.copy()
    j2[:, :, 1] += 2 * np.pi                            # J2 has no second turn: left alone
    assert np.allclose(C.nearest_turn(j2, Q_READY, 0.0)[:, :, 1], j2[:, :, 1])


def test_executable_grasps_have_a_checked_transfer(ds):
    from goalgrasp_data.xarm.model import Q_READY

    rep, _ = _report_with(ds, None)
    ok = [g for s in rep["scenes"] for g in s["grasps"] if g["ok"]]
    assert ok
    for g in ok:
        tr = g["transfer"]
        assert tr["ok"] and tr["samples"] >= 2 and tr["clearance_m"] >= C.CheckConfig().clearance_m - 0.002
        assert np.allclose(tr["path"][0], Q_READY, atol=1e-6) and np.allclose(tr["path"][-1], g["q_pregrasp"])
        assert tr["via"] == (len(tr["path"]) == 3)
        d = np.abs(np.asarray(g["q_pregrasp"]) - Q_READY)[C.WRAPPING_JOINTS]
        assert d.max() <= np.pi + 1e-6, g["id"]                                  # the short way round
    refused = [g for s in rep["scenes"] for g in s["grasps"] if "transfer_collision" in g["reasons"]]
    assert all(g["transfer"] and not g["transfer"]["ok"] for g in refused)


def _walk(fake, rep, gid, tol_deg):
    """Walk the joint moves the fake robot was sent, from the angles it reported: each consecutive
    pair of targets must be a move of the report's transfer path or trajectory (either way) or of
    its checked way back with the object (``held.path``, in its direction)."""
    g = _grasp_rec(rep, gid)
    chain = np.rad2deg(np.concatenate([np.asarray(g["transfer"]["path"]), np.asarray(g["trajectory"])[1:]]))
    covered = [(a, b) for a, b in zip(chain[:-1], chain[1:], strict=True)]
    covered += [(b, a) for a, b in covered]
    back = np.rad2deg(np.asarray(g["held"]["path"]))
    covered += list(zip(back[:-1], back[1:], strict=True))
    start = next(np.asarray(fake.angles) for c in fake.calls if c[0] == "get_servo_angle")
    targets = [np.asarray(kw["angle"]) for n, kw in fake.calls if n == "set_servo_angle"]
    assert np.abs(targets[0] - start).max() <= tol_deg                    # the first move: within the read tolerance
    for a, b in zip(targets[:-1], targets[1:], strict=True):
        assert any(np.abs(a - x).max() < 1e-3 and np.abs(b - y).max() < 1e-3 for x, y in covered), (a, b)
    return len(targets)


def test_every_joint_move_sent_is_one_the_checks_covered(ds, tmp_path):
    from goalgrasp_data.xarm.replay import READY_TOL_DEG, replay
    from goalgrasp_data.xarm.report import check_dataset

    rep = check_dataset(ds, 3, max_per_object=20, progress=False)
    path = tmp_path / "r.json"
    path.write_text(json.dumps(rep))
    ok = [g for s in rep["scenes"] for g in s["grasps"] if g["ok"]]
    picks = [next((g for g in ok if g["transfer"]["via"]), None), next(g for g in ok if not g["transfer"]["via"])]
    assert picks[0] is not None, "no executable grasp with a via pose in the fixture"
    from goalgrasp_data.xarm.model import Q_READY

    for g in picks:
        fake = FakeXArm("10.0.0.1", angles_deg=np.rad2deg(Q_READY) + 0.1)          # a little off, within tolerance
        replay(path, g["id"], "10.0.0.1", move=True, api_factory=lambda ip, f=fake: f, echo=lambda *_: None)
        n = _walk(fake, rep, g["id"], READY_TOL_DEG)
        assert n == 2 * len(g["trajectory"]) + len(g["transfer"]["path"]) - 2 + len(g["held"]["path"]) - 2 + 1
    # an edited report whose transfer skips the via pose is refused before anything is printed
    bad = json.loads(json.dumps(rep))
    b = _grasp_rec(bad, picks[0]["id"])
    b["transfer"]["path"] = [b["transfer"]["path"][0], b["transfer"]["path"][2][:6] + [b["transfer"]["path"][2][6] + 0.1]]
    path.write_text(json.dumps(bad))
    printed = []
    with pytest.raises(ConfigError, match="does not end at the trajectory"):
        replay(path, picks[0]["id"], None, echo=printed.append)
    assert not printed


def test_move_refused_unless_the_arm_is_at_the_ready_pose(ds, tmp_path):
    from goalgrasp_data.xarm.model import Q_READY
    from goalgrasp_data.xarm.replay import replay

    rep, gid = _report_with(ds, tmp_path)
    path = tmp_path / "r.json"
    path.write_text(json.dumps(rep))
    off = np.rad2deg(Q_READY)
    off[3] += 5.0
    for fake, msg in ((FakeXArm("ip", angles_deg=off), "Jog the arm to the ready pose first"),
                      (FakeXArm("ip", angle_code=1), "get_servo_angle failed")):
        with pytest.raises(GGDataError, match=msg):
            replay(path, gid, "ip", move=True, api_factory=lambda ip, f=fake: f, echo=lambda *_: None)
        assert [c[0] for c in fake.calls] == ["get_servo_angle", "disconnect"]      # read, nothing sent


def _object_at(q_grasp, q, box):
    """The held box (base frame) at configuration q, attached to the flange at q_grasp."""
    from goalgrasp_data.xarm.model import joint_frames

    Fg, Fq = joint_frames(np.stack([q_grasp, q]))[:, -1]
    T = Fq @ np.linalg.inv(Fg)
    return T[:3, :3] @ box[0][0] + T[:3, 3], T[:3, :3] @ box[2][0]


def test_the_way_back_is_checked_with_the_object_in_the_gripper():
    """A 1 cm cube where the held object's bottom passes halfway on the direct move back to the
    ready pose: 4 cm below the fingertips, far from the arm and the gripper, so the way there is
    clear. Carried back, the object would run into it: the way back takes the lift-first path
    (pre-grasp -> via -> ready) instead. A second cube on that path too: refused, as
    held_object_collision alone. And a shelf over the object's overhang (beyond the fingers)
    that the retreat lifts the object into: refused; moved 8 cm aside, accepted."""
    from goalgrasp_data.xarm.model import Q_READY

    G = _grasp(0.50, 0.0, 0.06, 0)[None]
    box = _box([0.50, 0.0, 0.03], [0.05, 0.05, 0.06])
    w, d = np.array([0.05]), np.array([0.02])
    free = C.check_grasps(G, w, d, box, NONE)
    assert free["reasons"][0] == 0 and free["held_samples"][0] >= 2
    assert np.isnan(free["transfer_via"][0]).all() and np.isnan(free["held_via"][0]).all()
    q_g, q_pre = free["q_grasp"][0], free["q_pregrasp"][0]

    def under_object(q):                               # inside the object's box, 5 mm above its bottom face
        c, R = _object_at(q_g, q, box)
        return c - R[:, 2] * 0.025

    b1 = under_object(Q_READY + 0.5 * (q_pre - Q_READY))
    res = C.check_grasps(G, w, d, box, _box(b1, [0.01, 0.01, 0.01]))
    assert res["reasons"][0] == 0 and np.isnan(res["transfer_via"][0]).all()
    qv = res["held_via"][0]
    assert np.isfinite(qv).all()                       # the way back lifts first
    b2 = under_object(qv + 0.5 * (Q_READY - qv))
    cubes = (np.stack([b1, b2]), np.full((2, 3), 0.01), np.stack([np.eye(3)] * 2))
    res = C.check_grasps(G, w, d, box, cubes)
    names = C.reason_names(int(res["reasons"][0]))        # (the arm's envelope passes near b2 on the approach too)
    assert "held_object_collision" in names and "transfer_collision" not in names, names
    aside = C.check_grasps(G, w, d, box, _box(b1 + [0.0, 0.0, -0.08], [0.01, 0.01, 0.01]))
    assert aside["reasons"][0] == 0 and np.isnan(aside["held_via"][0]).all()
    # the retreat: a thin shelf 2 cm above the object, over its part beyond the fingers (x > 0.516:
    # the real fingers are 3.2 cm wide about x = 0.50), reached only by the lifted object
    shelf = _box([0.5225, 0.0, 0.08], [0.005, 0.05, 0.004])
    res = C.check_grasps(G, w, d, box, shelf)
    assert C.reason_names(int(res["reasons"][0])) == ["held_object_collision"], C.reason_names(int(res["reasons"][0]))
    assert res["held_retreat_gap_m"][0] <= 0
    assert C.check_grasps(G, w, d, box, _box([0.6025, 0.0, 0.08], [0.005, 0.05, 0.004]))["reasons"][0] == 0


def test_replay_refuses_a_grasp_whose_way_back_is_not_checked(ds, tmp_path):
    from goalgrasp_data.xarm.replay import replay

    rep, gid = _report_with(ds, tmp_path)
    path = tmp_path / "old.json"
    old = json.loads(json.dumps(rep))
    old["schema_version"] = "1.2.0"
    path.write_text(json.dumps(old))
    with pytest.raises(ConfigError, match="1.4.0 or later.*object in the gripper"):
        replay(path, gid, None, echo=lambda *_: None)
    cur = json.loads(json.dumps(rep))
    _grasp_rec(cur, gid)["held"] = None                   # a current report edited: no held record
    path.write_text(json.dumps(cur))
    with pytest.raises(ConfigError, match="way back with the object"):
        replay(path, gid, None, echo=lambda *_: None)


def test_the_plan_goes_back_along_the_checked_way_back(ds, tmp_path):
    """After the close, the plan sends the trajectory back to the pre-grasp, then the report's
    held path: nothing else, and never the way there reversed unless that is the held path. A via
    pose written into the held path is refused (the digests), and a held path that does not start
    at the pre-grasp is refused before anything is printed."""
    from goalgrasp_data.xarm.replay import plan

    rep, gid = _report_with(ds, tmp_path)
    g = _grasp_rec(rep, gid)
    W = np.asarray(g["trajectory"])
    targets = lambda steps: [np.deg2rad(kw["angle"]) for n, kw in steps if n == "set_servo_angle"]  # noqa: E731
    closed = lambda steps: next(i for i, (n, kw) in enumerate(steps) if n == "set_gripper_position" and kw["pos"] == 0)  # noqa: E731
    steps = plan(rep, gid, g["width_m"], g["table_z_m"])
    after = targets(steps[closed(steps):])
    expect = list(W[-2::-1]) + [np.asarray(q) for q in g["held"]["path"][1:]]
    assert len(after) == len(expect) and all(np.allclose(a, b, atol=1e-6) for a, b in zip(after, expect, strict=True))
    # a via on the way back written into the report: the way back the plan is built from holds it,
    # and the plan is refused, for the report no longer matches the digest check-xarm wrote
    from goalgrasp_data.xarm.replay import held_path

    via = (np.asarray(g["held"]["path"][0]) + np.asarray(g["held"]["path"][-1])) / 2
    g["held"]["path"] = [g["held"]["path"][0], via.tolist(), g["held"]["path"][-1]]
    assert np.allclose(held_path(g, W)[1], via, atol=1e-9)
    with pytest.raises(ConfigError, match="differ from the digest check-xarm wrote"):
        plan(rep, gid, g["width_m"], g["table_z_m"])
    g["held"]["path"][0] = (np.asarray(g["held"]["path"][0]) + 0.01).tolist()
    with pytest.raises(ConfigError, match="way back does not run from the trajectory's pre-grasp"):
        plan(rep, gid, g["width_m"], g["table_z_m"])


def test_the_gripper_is_checked_against_the_arms_own_links():
    """A box riding on the flange where a sphere of link 1 is (at the ready pose) touches the arm:
    the self measure of every check is negative there, and a transfer starting at the ready pose
    is refused. The same box at the flange's own sphere (frame 7, the gripper's mount) is not counted, and
    30 cm out along the tool axis it is clear."""
    from goalgrasp_data.xarm.model import Q_READY, joint_frames

    F = joint_frames(Q_READY[None])
    S = C._spheres_from_frames(F)
    R7, o7 = F[0, -1, :3, :3], F[0, -1, :3, 3]
    at = lambda p: (R7.T @ (p - o7))[None, None]                     # noqa: E731  a base point in the flange frame
    size, rot = np.full((1, 1, 3), 0.02), np.eye(3)[None, None]
    s_up, s_wr = np.flatnonzero(C.SPHERE_FRAME == 2)[0], np.flatnonzero(C.SPHERE_FRAME == 7)[0]
    assert C.flange_boxes_link_gap(F, S, (at(S[0, s_up]), size, rot))[0] < 0
    assert C.flange_boxes_link_gap(F, S, (at(S[0, s_wr]), size, rot))[0] > 0
    out = R7.T @ (o7 + R7[:, 2] * 0.3 - o7)
    assert C.flange_boxes_link_gap(F, S, (out[None, None], size, rot))[0] > 0.05
    m = C._sample_measures(Q_READY[None], np.zeros(1, int), (at(S[0, s_up]), size, rot), NONE,
                           np.zeros((1, 0), bool), np.array([-1.0]))
    assert m["self"][0] < 0
    q_to = (Q_READY + 0.1)[None]
    res = C.sweep_check(Q_READY[None], q_to, C.lever_arms(np.array([0.5])), (at(S[0, s_up]), size, rot), NONE,
                        np.zeros((1, 0), bool), np.array([-1.0]), C.CheckConfig())
    assert not res["ok"][0]
    clear = C.sweep_check(Q_READY[None], q_to, C.lever_arms(np.array([0.5])), (out[None, None], size, rot), NONE,
                          np.zeros((1, 0), bool), np.array([-1.0]), C.CheckConfig())
    assert clear["ok"][0]


def test_the_search_goes_down_the_ranking_until_a_grasp_is_executable(ds):
    """The scores of a scene re-ranked so that, for each object with both kinds, its grasps that
    fail the checks come first. With one grasp per object and the search, each such object's
    records run down the ranking until its first executable grasp, the search records flagged;
    objects whose best is executable get no search; the summary leaves the search out. Without
    the search the records are the plain top one."""
    import collections

    from goalgrasp_data.dataset.reader import DatasetReader
    from goalgrasp_data.xarm.checks import CheckConfig
    from goalgrasp_data.xarm.report import check_scene, summarise

    r = DatasetReader(ds)
    gripper = GripperSpec.from_dict(json.loads(r.root_attrs.get("gripper", "{}")))
    cfg, cats = CheckConfig(), r.categories()
    searched_objects = 0
    for sid in r.scene_ids:
        attrs, a = r.scene(sid)
        every = check_scene(attrs, a, None, cfg, gripper, cats, None)
        ok = {x["grasp"]: x["ok"] for x in every}
        a = dict(a)
        score = np.array(a["grasps/score"], float)
        bad = np.array([g for g, v in ok.items() if not v], int)
        score[bad] += 10.0                                 # the failing ones first
        a["grasps/score"] = score
        plain = check_scene(attrs, a, None, cfg, gripper, cats, 1)
        recs = check_scene(attrs, a, None, cfg, gripper, cats, 1, until_executable=True)
        assert [x["grasp"] for x in recs if not x.get("search")] == [x["grasp"] for x in plain]
        by = collections.defaultdict(list)
        for x in recs:
            by[x["object_index"]].append(x)
        for v in by.values():
            if v[0]["ok"]:
                assert len(v) == 1                          # no search where the best one is executable
                continue
            n_acc = sum(1 for x in every if x["object_index"] == v[0]["object_index"])
            searched_objects += len(v) > 1
            assert all(x.get("search") for x in v[1:]) and [x["score"] for x in v] == sorted((x["score"] for x in v), reverse=True)
            # it ends on the first executable one, or when the object's accepted grasps run out
            # (IK starts are random per batch, so a verdict may differ from the all-at-once check)
            assert not any(x["ok"] for x in v[:-1]) and (v[-1]["ok"] or len(v) == n_acc)
        assert summarise(recs)["grasps"] == len(plain)
    r.close()
    assert searched_objects >= 1


def test_a_neighbour_box_overlapping_at_rest_is_no_collision_unless_the_object_goes_deeper():
    """Detected boxes of touching objects overlap. A neighbour overlapping the target's box by 5 mm
    at its side: lifting the object out goes no deeper, accepted (the strict rule refused it). A
    thin plate overlapping the top of the object's overhang (beyond the fingers) by 5 mm: lifting
    pushes into it, refused."""
    G = _grasp(0.45, 0.0, 0.06, 0)[None]
    box = _box([0.45, 0.0, 0.03], [0.05, 0.05, 0.06])
    w, d = np.array([0.05]), np.array([0.02])
    side = _box([0.45 + 0.025 + 0.02 - 0.005, 0.0, 0.03], [0.04, 0.05, 0.06])     # x 0.470 .. 0.510
    res = C.check_grasps(G, w, d, box, side)
    assert res["reasons"][0] == 0 and res["held_retreat_gap_m"][0] < 0
    lid = _box([0.4725, 0.0, 0.06 - 0.005 + 0.002], [0.005, 0.05, 0.004])          # its bottom 5 mm into the top
    res = C.check_grasps(G, w, d, box, lid)
    assert C.reason_names(int(res["reasons"][0])) == ["held_object_collision"], C.reason_names(int(res["reasons"][0]))


def test_observed_points_and_keepout_boxes_block_the_hand_and_the_arm():
    """Points where no box is (a missed object) block the approach as
    collision_observed_points; a point of the grasp's own target (its owner masked out) does
    not; a keep-out box over the ready pose's arm blocks every grasp as collision_keepout."""
    G = _grasp(0.45, 0.0, 0.06, 0)[None]
    box = _box([0.45, 0.0, 0.03], [0.05, 0.05, 0.06])
    w, d = np.array([0.05]), np.array([0.02])
    assert C.check_grasps(G, w, d, box, NONE)["reasons"][0] == 0
    # a column of points on the approach line, 6 cm above the grasp point (where the palm passes)
    col = np.array([[0.45, 0.0, z] for z in np.linspace(0.10, 0.14, 9)])
    res = C.check_grasps(G, w, d, box, NONE, obstacle_points=col)
    assert res["reasons"][0] & C.COLLISION_POINTS, C.reason_names(int(res["reasons"][0]))
    # the same points owned by the target (obstacle 0, masked out for this grasp): not counted
    res = C.check_grasps(G, w, d, box, box, obstacle_mask=np.zeros((1, 1), bool), obstacle_points=col,
                         point_owner=np.zeros(len(col), int))
    assert res["reasons"][0] == 0, C.reason_names(int(res["reasons"][0]))
    # points 20 cm aside: clear
    assert C.check_grasps(G, w, d, box, NONE, obstacle_points=col + [0.0, 0.2, 0.0])["reasons"][0] == 0
    # a keep-out box where the arm stands at the ready pose: every move starts there
    from goalgrasp_data.xarm.model import Q_READY, joint_frames

    elbow = joint_frames(Q_READY[None])[0, 4, :3, 3]
    res = C.check_grasps(G, w, d, box, NONE, keepout=_box(elbow, [0.05, 0.05, 0.05]))
    assert res["reasons"][0] & C.COLLISION_KEEPOUT, C.reason_names(int(res["reasons"][0]))
    assert C.check_grasps(G, w, d, box, NONE, keepout=_box([-0.5, 0.5, 0.5], [0.05] * 3))["reasons"][0] == 0
    with pytest.raises(ValueError, match="obstacle_points"):
        C.check_grasps(G, w, d, box, NONE, obstacle_points=np.zeros((3, 2)))
