"""replay-xarm checks twice: a report edited after check-xarm (an ok flipped, a via pose inserted,
joints shifted, a box or the config changed) is refused, with its digests as written and with
them recomputed (then the re-run checks refuse it); the collision world check-xarm builds:
targets (confidence, explained detections, named targets), grown boxes, the room, keep-out files."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from goalgrasp_data.errors import ConfigError

BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    """Two real synthetic scenes (one single, one multi), ground-truth boxes, depth stored."""
    from goalgrasp_data.dataset.pipeline import load_pipeline
    from goalgrasp_data.dataset.runner import build_dataset

    base = tmp_path_factory.mktemp("xarm_safety")
    raw = {"schema_version": "1.0", "name": "safety", "seed": 5,
           "source": {"kind": "synth", "scenes": 3, "mix": {"single": 1, "multi": 1}, "multi_objects": [2, 3]},
           "boxes": "gt", "store": {"shard_mb": 50}}
    (base / "p.yaml").write_text(yaml.safe_dump(raw))
    build_dataset(load_pipeline(base / "p.yaml"), base / "ds", progress=False)
    return base / "ds"


@pytest.fixture(scope="module")
def report(ds, tmp_path_factory):
    """A report written by the real check-xarm command."""
    out = tmp_path_factory.mktemp("xarm_report") / "r.json"
    res = subprocess.run([str(BIN / "gg-data"), "check-xarm", str(ds), "--sample", "3", "--per-object", "4",
                          "--out", str(out)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-2000:]
    return out


class RecordingArm:
    """Stands in for xarm.wrapper.XArmAPI: records every call, reports the ready pose, FK from our model."""

    def __init__(self, ip):
        from goalgrasp_data.xarm.model import Q_READY

        self.calls = []
        self.angles = [float(f"{x:.6f}") for x in np.rad2deg(Q_READY)]

    def get_servo_angle(self, servo_id=None, is_radian=None, is_real=False):
        self.calls.append(("get_servo_angle", {}))
        return 0, list(self.angles)

    def get_forward_kinematics(self, angles, input_is_radian=None, return_is_radian=None):
        from goalgrasp_data.xarm.model import fk_tcp

        self.calls.append(("get_forward_kinematics", {}))
        p = fk_tcp(np.deg2rad(angles))[0, :3, 3] * 1000
        return 0, [p[0], p[1], p[2], 180.0, 0.0, 0.0]

    def disconnect(self):
        self.calls.append(("disconnect", {}))

    def __getattr__(self, name):
        def call(**kw):
            self.calls.append((name, kw))
            return 0
        return call


def _records(rep):
    return [(s, g) for s in rep["scenes"] for g in s["grasps"]]


def _try(rep, gid, tmp_path, restamp):
    """Replay an edited report with --move against a recording arm: (refused?, message, sent moves)."""
    from goalgrasp_data.xarm.replay import replay
    from goalgrasp_data.xarm.report import stamp_digests

    if restamp:
        stamp_digests(rep)
    path = tmp_path / "edited.json"
    path.write_text(json.dumps(rep))
    arms, printed = [], []

    def factory(ip):
        arms.append(RecordingArm(ip))
        return arms[-1]

    try:
        replay(path, gid, "10.0.0.1", move=True, api_factory=factory, echo=printed.append)
    except ConfigError as e:
        sent = [c for a in arms for c in a.calls if c[0] == "set_servo_angle"]
        return True, str(e), sent, printed
    sent = [c for a in arms for c in a.calls if c[0] == "set_servo_angle"]
    return False, "", sent, printed


def _edits(rep):
    """(name, edit function(report) -> grasp id) for every edit the replay must refuse."""
    from goalgrasp_data.xarm.model import Q_READY

    ok = next(g for _, g in _records(rep) if g["ok"])
    failed = [g for _, g in _records(rep) if not g["ok"] and g["trajectory"] is not None
              and (g.get("transfer") or {}).get("path") and (g.get("held") or {}).get("path")]
    failed = failed or [g for _, g in _records(rep) if not g["ok"] and g["trajectory"] is not None]
    assert failed, "no failed grasp with a trajectory in the fixture"

    def rec(r, gid):
        return next(g for _, g in _records(r) if g["id"] == gid)

    def flip(r):
        g = rec(r, failed[0]["id"])
        g["ok"], g["reasons"] = True, []
        for k in ("transfer", "held"):
            if g.get(k):
                g[k]["ok"] = True
        return g["id"]

    def via(r):
        g = rec(r, ok["id"])
        P = g["transfer"]["path"]
        mid = (0.5 * (np.asarray(P[0]) + np.asarray(P[-1])) + [0, 0.05, 0, 0, 0, 0, 0]).round(6).tolist()
        g["transfer"]["path"] = [P[0], mid, *P[1:]] if len(P) == 2 else [P[0], mid, P[-1]]
        g["transfer"]["via"] = True
        return g["id"]

    def shift(r):
        g = rec(r, ok["id"])
        up = lambda q: (np.asarray(q) + 0.01).round(6).tolist()       # noqa: E731
        g["trajectory"] = [up(q) for q in g["trajectory"]]
        g["q_grasp"], g["q_pregrasp"] = g["trajectory"][-1], g["trajectory"][0]
        g["transfer"]["path"] = [g["transfer"]["path"][0], *[up(q) for q in g["transfer"]["path"][1:-1]],
                                 g["trajectory"][0]]
        g["held"]["path"] = [g["trajectory"][0], *[up(q) for q in g["held"]["path"][1:-1]], Q_READY.round(6).tolist()]
        return g["id"]

    def box(r):
        s = next(s for s, g in _records(r) if g["id"] == ok["id"])
        o = next(o for o in s["objects"] if o["index"] != ok["object_index"]) if len(s["objects"]) > 1 \
            else s["objects"][0]
        o["box"]["center"][0] += 0.02
        return ok["id"]

    def config(r):
        r["config"]["clearance_m"] = 0.0
        return ok["id"]

    def held_via(r):
        g = rec(r, ok["id"])
        H = g["held"]["path"]
        mid = (0.5 * (np.asarray(H[0]) + np.asarray(H[-1])) + [0, -0.05, 0, 0, 0, 0, 0]).round(6).tolist()
        g["held"]["path"] = [H[0], mid, *H[1:]]
        return g["id"]

    def one_joint(r):
        g = rec(r, ok["id"])
        g["trajectory"][2][3] = round(g["trajectory"][2][3] + 0.01, 6)
        return g["id"]

    def target_box(r):
        s = next(s for s, g in _records(r) if g["id"] == ok["id"])
        o = next(o for o in s["objects"] if o["index"] == ok["object_index"])
        o["box"]["size"] = [x + 0.01 for x in o["box"]["size"]]
        return ok["id"]

    def no_camera(r):
        s = next(s for s, g in _records(r) if g["id"] == ok["id"])
        s["keepout"] = [k for k in s["keepout"] if k["name"] != "camera"]
        return ok["id"]

    def world(key, value):
        def edit(r):
            r["world"][key] = value
            return ok["id"]
        return edit

    def placed(r):
        s = next(s for s, g in _records(r) if g["id"] == ok["id"])
        B = np.asarray(s["base_from_cam"], float)
        B[1, 3] += 0.01
        r["base_from_cam"] = B.tolist()
        return ok["id"]

    return [("ok flipped on a failed grasp", flip), ("via pose inserted", via), ("all joints +0.01 rad", shift),
            ("a box moved 2 cm", box), ("config clearance 0", config),
            ("a via pose inserted into the way back", held_via), ("one joint of one waypoint +0.01 rad", one_joint),
            ("the target's box grown 1 cm", target_box), ("the camera taken out of the room", no_camera),
            ("world: observed points off", world("points", False)), ("world: no camera stand", world("stand", "none")),
            ("the robot placed 1 cm aside", placed)]


def _flips(rep):
    """(reason, edit) per failure reason of the report: ok set on a failed grasp that has that reason."""
    seen = {}
    for _, g in _records(rep):
        if g["ok"] or g["trajectory"] is None:
            continue
        for reason in g["reasons"]:
            seen.setdefault(reason, g["id"])

    def flip(gid):
        def edit(r):
            g = next(g for _, g in _records(r) if g["id"] == gid)
            g["ok"], g["reasons"] = True, []
            for k in ("transfer", "held"):
                if g.get(k):
                    g[k]["ok"] = True
            return gid
        return edit

    return [(f"ok flipped on a {reason} grasp", flip(gid)) for reason, gid in sorted(seen.items())]


def test_untouched_report_replays_and_the_plan_printed_is_the_plan_sent(report, tmp_path):
    rep = json.loads(report.read_text())
    ok = [g for _, g in _records(rep) if g["ok"]]
    assert ok, rep["summary"]
    refused, msg, sent, printed = _try(json.loads(report.read_text()), ok[0]["id"], tmp_path, restamp=False)
    assert not refused, msg
    from goalgrasp_data.xarm.replay import format_call

    assert len(sent) > 0
    assert [p for p in printed if "set_servo_angle" in p] == [format_call(n, kw) for n, kw in sent]


#: edits that leave the plan as it was (only the digest, or the re-run checks, can see them)
WORLD_EDITS = {"a box moved 2 cm", "config clearance 0", "the target's box grown 1 cm", "the camera taken out of the room",
               "world: observed points off", "world: no camera stand", "the robot placed 1 cm aside", "via pose inserted",
               "all joints +0.01 rad"}


def test_every_edited_report_is_refused_before_anything_moves(report, tmp_path):
    """Each edit, with the digests as written (the digest refuses) and recomputed after the edit
    (the checks re-run on the dataset refuse): 24 of 24 refused, nothing sent, nothing printed."""
    base = json.loads(report.read_text())
    refused = []
    for name, edit in _edits(base):
        for restamp in (False, True):
            rep = json.loads(report.read_text())
            gid = edit(rep)
            was, msg, sent, printed = _try(rep, gid, tmp_path, restamp)
            assert was, f"{name} (digests recomputed: {restamp}) was not refused"
            assert not sent and not [p for p in printed if "set_servo_angle" in p], name
            assert "rerun check-xarm" in msg or "not moving" in msg or "failed the checks" in msg, msg
            if not restamp and name in WORLD_EDITS:        # the plan itself is intact: the digest refuses
                assert "digest" in msg, msg
            refused.append((name, restamp, msg))
    assert len(refused) == 2 * len(_edits(base)) == 24


def test_ok_flipped_on_a_grasp_of_each_failure_reason_is_refused(report, tmp_path):
    """Every failure reason the report holds (e.g. collision_objects, collision_table,
    self_collision, joint_limit_margin): ok set on one such grasp is refused, with the digests as
    written and recomputed (by the digest, the plan's own checks or the re-run). Nothing is sent."""
    base = json.loads(report.read_text())
    flips = _flips(base)
    assert len(flips) >= 3, [n for n, _ in flips]
    for name, edit in flips:
        for restamp in (False, True):
            rep = json.loads(report.read_text())
            gid = edit(rep)
            was, msg, sent, _ = _try(rep, gid, tmp_path, restamp)
            assert was and not sent, (name, restamp)
            assert "digest" in msg or "rerun check-xarm" in msg or "not moving" in msg, msg


def test_recomputed_digests_leave_the_recheck_to_refuse(report, tmp_path):
    """With the digests recomputed, what refuses a moved box and a zero clearance is the re-run."""
    for name, edit in _edits(json.loads(report.read_text())):
        if name not in ("a box moved 2 cm", "config clearance 0", "all joints +0.01 rad"):
            continue
        rep = json.loads(report.read_text())
        gid = edit(rep)
        was, msg, _, _ = _try(rep, gid, tmp_path, restamp=True)
        assert was and ("rebuilt from the dataset" in msg or "re-run on the dataset differ" in msg), (name, msg)


def test_replay_needs_the_dataset_and_this_robot_model(report, tmp_path):
    from goalgrasp_data.xarm.replay import replay
    from goalgrasp_data.xarm.report import stamp_digests

    rep = json.loads(report.read_text())
    gid = next(g["id"] for _, g in _records(rep) if g["ok"])
    rep["dataset_path"] = str(tmp_path / "gone")
    stamp_digests(rep)
    path = tmp_path / "r.json"
    path.write_text(json.dumps(rep))
    with pytest.raises(ConfigError, match="pass --dataset PATH"):
        replay(path, gid, None, echo=lambda *_: None)
    res = subprocess.run([str(BIN / "gg-data"), "replay-xarm", str(path), "--grasp", gid], capture_output=True, text=True)
    assert res.returncode != 0 and "--dataset" in res.stderr + res.stdout and "Traceback" not in res.stderr
    rep = json.loads(report.read_text())
    rep["robot_model"]["code_sha256"] = "0" * 64
    stamp_digests(rep)
    path.write_text(json.dumps(rep))
    with pytest.raises(ConfigError, match="another robot model"):
        replay(path, gid, None, echo=lambda *_: None)
    rep = json.loads(report.read_text())
    rep["schema_version"] = "1.3.0"
    path.write_text(json.dumps(rep))
    with pytest.raises(ConfigError, match="1.4.0 or later"):
        replay(path, gid, None, echo=lambda *_: None)


def test_report_records_the_world_and_validates(report):
    from goalgrasp_data.schemas import validate_json

    rep = json.loads(report.read_text())
    assert validate_json(rep, "reports/xarm_check.v1") == []
    assert rep["schema_version"] == "1.4.0" and rep["world"]["min_conf"] == 0.1
    for s in rep["scenes"]:
        assert {k["name"] for k in s["keepout"]} >= {"camera"}
        assert s["points"]["count"] > 0
        assert all(o["margin_m"] == 0 for o in s["objects"])              # ground-truth boxes: no margin
        for g in s["grasps"]:
            assert len(g["digests"]["all"]) == 64 and g["batch"]["start"] == 0


# --- the collision world ------------------------------------------------------------------


def _scene(ds, k=1):
    from goalgrasp_data.dataset.reader import DatasetReader

    r = DatasetReader(ds)
    sid = r.scene_ids[k]
    attrs, a = r.scene(sid)
    cats = r.categories()
    r.close()
    return sid, attrs, a, cats


def test_phantoms_are_no_targets_unless_named(ds):
    """A low-confidence detection, and a small one inside a more confident object's box (a piece
    of it), are no targets; their grasps are recorded unchecked with the reason; named, they are."""
    from goalgrasp_data.grasp.gripper import GripperSpec
    from goalgrasp_data.xarm.checks import CheckConfig
    from goalgrasp_data.xarm.report import NOT_A_TARGET, check_scene_world
    from goalgrasp_data.xarm.world import WorldConfig, observed_points_table, target_status

    sid, attrs, a, cats = _scene(ds, 1)
    a = dict(a)
    n = len(a["objects/confidence"])
    assert n >= 2
    a["objects/confidence"] = np.array([0.9] + [0.05] * (n - 1), np.float32)
    W, recs = check_scene_world(attrs, a, None, CheckConfig(), GripperSpec(), cats, 2, world=WorldConfig(),
                                scene_id=sid)
    low = [r for r in recs if r["object_index"] == 1]
    assert low and all(r["reasons"] == [NOT_A_TARGET] and "below --min-conf" in r["not_target"] for r in low)
    assert not W["target"][1] and W["target"][0]
    W2, recs2 = check_scene_world(attrs, a, None, CheckConfig(), GripperSpec(), cats, 2,
                                  world=WorldConfig(targets=(f"{sid}/1",)), scene_id=sid)
    assert W2["target"][1] and all(NOT_A_TARGET not in r["reasons"] for r in recs2 if r["object_index"] == 1)
    # a piece: a box on object 0's top (a third of its size, 1 cm above it), confidence 0.5 < 0.9
    c, s, R = (np.asarray(a[f"objects/{k}"], float) for k in ("box_center", "box_size", "box_R"))
    top = c[:1] + [0, 0, s[0].max() and 0.0]
    top[0, 2] = c[0, 2] + 0.5 * s[0, 2] - s[0, 2] / 6 + 0.005
    piece = s[:1] / 3 + [0, 0, 0.01]
    boxes = (np.concatenate([c, top]), np.concatenate([s, piece]), np.concatenate([R, R[:1]]))
    conf = np.concatenate([np.asarray(a["objects/confidence"], float), [0.5]])
    pts = observed_points_table(a, WorldConfig())
    target, why, by = target_status(conf, boxes, pts, cats[:n] + ["screw"], sid, WorldConfig())
    assert not target[n] and "explained by another detection" in why[n] and by[n] == 0
    assert target[0]


def test_boxes_grow_by_the_margin_but_not_below_the_table():
    from goalgrasp_data.xarm.world import grow_boxes

    c = np.array([[0.1, 0.0, 0.05], [0.0, 0.2, 0.08]])
    s = np.array([[0.04, 0.06, 0.10], [0.05, 0.05, 0.10]])                 # the second floats 3 cm up
    R = np.repeat(np.eye(3)[None], 2, axis=0)
    gc, gs, _ = grow_boxes(c, s, R, np.array([0.02, 0.02]))
    assert np.allclose(gs[:, :2], s[:, :2] + 0.04)
    bottom, top = gc[:, 2] - gs[:, 2] / 2, gc[:, 2] + gs[:, 2] / 2
    assert np.allclose(bottom, [0.0, 0.01]) and np.allclose(top, [0.12, 0.15])


def test_the_room_holds_the_camera_and_its_stand_down_to_the_table(ds):
    from goalgrasp_data.xarm.report import default_base_from_table
    from goalgrasp_data.xarm.world import CAMERA_BODY_M, WorldConfig, room_boxes

    _, _, a, _ = _scene(ds, 0)
    T_tc = a["camera/table_from_cam"]
    B = default_base_from_table() @ T_tc
    boxes = room_boxes(B, default_base_from_table(), WorldConfig())
    names = [b[0] for b in boxes]
    assert names == ["camera", "camera_stand"]
    cam, pole = boxes
    assert np.allclose(cam[2], CAMERA_BODY_M)
    assert np.linalg.norm(cam[1] - B[:3, 3]) == pytest.approx(CAMERA_BODY_M[2] / 2)   # behind the optical centre
    assert pole[1][2] - pole[2][2] / 2 == pytest.approx(0.0, abs=1e-9)           # the pole stands on the table
    assert room_boxes(B, default_base_from_table(), WorldConfig(stand="none"))[0][0] == "camera"


def test_keepout_files_are_validated_and_block_the_arm(ds, tmp_path):
    from goalgrasp_data.xarm.model import Q_READY, joint_frames

    bad = {"boxes": [{"name": "shelf", "center": [0.3, "x", 0.2], "size": [0.5, 0.1, 0.4]},
                     {"center": [0.3, 0.1, 0.2], "size": [0.5, -0.1, 0.4]},
                     {"center": [0.3, 0.1, 0.2], "size": [0.5, 0.1, 0.4], "R": [[1, 0, 0], [0, 1, 0], [0, 0, 2]]},
                     {"center": [0.3, 0.1, float("nan")], "size": [0.1, 0.1, 0.1], "colour": "red"}]}
    p = tmp_path / "ko.json"
    p.write_text(json.dumps(bad).replace("NaN", "1e999"))
    out = tmp_path / "r.json"
    res = subprocess.run([str(BIN / "gg-data"), "check-xarm", str(ds), "--sample", "1", "--keepout", str(p),
                          "--out", str(out)], capture_output=True, text=True)
    msg = res.stderr + res.stdout
    assert res.returncode != 0 and "Traceback" not in msg and not out.exists()
    for field in ("boxes[0].center", "boxes[1].size", "boxes[2].R", "boxes[3].center", "colour"):
        assert field in msg, (field, msg)
    elbow = joint_frames(Q_READY[None])[0, 4, :3, 3]
    p.write_text(json.dumps({"boxes": [{"name": "lamp", "center": elbow.tolist(), "size": [0.06, 0.06, 0.06]}]}))
    res = subprocess.run([str(BIN / "gg-data"), "check-xarm", str(ds), "--sample", "1", "--per-object", "2",
                          "--keepout", str(p), "--out", str(out)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-2000:]
    rep = json.loads(out.read_text())
    recs = [g for _, g in _records(rep)]
    assert recs and all("collision_keepout" in g["reasons"] for g in recs)
    assert "lamp" in [k["name"] for k in rep["scenes"][0]["keepout"]]


def _host(a: dict) -> int:
    """The object with the most accepted grasps."""
    off, fb = np.asarray(a["objects/grasp_offsets"]), np.asarray(a["grasps/filter_bits"])
    return int(np.argmax([(fb[off[j]:off[j + 1]] == 0).sum() for j in range(len(off) - 1)]))


def _with_detections(a: dict, cats: list, extra: list, host: int) -> dict:
    """Scene arrays ``a`` with detections appended: ``extra`` [(category, confidence, center (3),
    size (3))] (table frame, metres, the yaw of object ``host``), each given a copy of the host's
    grasps (moved by the box centre's offset), as a detector's phantom would get its own."""
    a = dict(a)
    off = np.asarray(a["objects/grasp_offsets"])
    rows = np.arange(off[host], off[host + 1])
    for cat, conf, c, s in extra:
        shift = np.asarray(c, float) - np.asarray(a["objects/box_center"][host], float)
        cam_shift = np.linalg.inv(a["camera/table_from_cam"])[:3, :3] @ shift
        for k in [k for k in a if k.startswith("grasps/")]:
            v = np.asarray(a[k])
            add = v[rows].copy()
            if k == "grasps/pose":
                add[:, :3, 3] += cam_shift
            a[k] = np.concatenate([v, add])
        n_g = len(a["grasps/score"])
        a["objects/grasp_offsets"] = np.concatenate([np.asarray(a["objects/grasp_offsets"]), [n_g]])
        for k, v in (("class_id", cats.index(cat)), ("confidence", conf), ("box_center", c), ("box_size", s),
                     ("box_R", a["objects/box_R"][host])):
            a[f"objects/{k}"] = np.concatenate([np.asarray(a[f"objects/{k}"]), np.asarray([v])])
    return a


def test_the_issues_phantoms_get_no_executable_grasp(ds):
    """The two phantoms the audit found, rebuilt on a real scene: a 0.24 "screw" that is a piece
    of an object (its box inside that object's, its points the object's) and a 0.08
    "small_box" standing on that object's top. Each has a copy of the object's grasps; neither is
    a target (explained by the object; below --min-conf 0.1), so none of their grasps is checked
    or executable. Named with --target (SCENE/INDEX or the category), they are checked."""
    from goalgrasp_data.grasp.gripper import GripperSpec
    from goalgrasp_data.xarm.checks import CheckConfig
    from goalgrasp_data.xarm.report import NOT_A_TARGET, check_scene_world
    from goalgrasp_data.xarm.world import WorldConfig

    sid, attrs, a, cats = _scene(ds, 1)
    h = _host(a)
    c0, s0 = np.asarray(a["objects/box_center"][h], float), np.asarray(a["objects/box_size"][h], float)
    n = len(a["objects/confidence"])
    piece = (c0 + [0, 0, s0[2] / 4], s0 * [0.5, 0.5, 0.5])
    on_top = (c0 + [0, 0, s0[2] / 2 + 0.02], np.array([0.04, 0.04, 0.04]))
    a2 = _with_detections(a, cats, [("screw", 0.24, *piece), ("small_box", 0.08, *on_top)], h)
    W, recs = check_scene_world(attrs, a2, None, CheckConfig(), GripperSpec(), cats, 3, world=WorldConfig(),
                                scene_id=sid)
    assert W["target"][:n].all() and not W["target"][n] and not W["target"][n + 1]
    assert "explained by another detection" in W["why"][n] and W["explained_by"][n] == h
    assert "below --min-conf 0.1" in W["why"][n + 1]
    ph = [r for r in recs if r["object_index"] >= n]
    assert len(ph) == 6 and all(not r["ok"] and r["reasons"] == [NOT_A_TARGET] for r in ph)
    W2, recs2 = check_scene_world(attrs, a2, None, CheckConfig(), GripperSpec(), cats, 3,
                                  world=WorldConfig(targets=(f"{sid}/{n}", "small_box")), scene_id=sid)
    assert W2["target"][n] and W2["target"][n + 1]
    assert [r for r in recs2 if r["object_index"] >= n] and \
        all(NOT_A_TARGET not in r["reasons"] for r in recs2 if r["object_index"] >= n)
