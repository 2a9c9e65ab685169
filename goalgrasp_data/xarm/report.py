"""``gg-data check-xarm``: sample scenes of a dataset, check their accepted grasps on the xArm7
(``checks``), optionally replay them in physics (``sim``), and write a JSON report
(``schemas/reports/xarm_check.v1.schema.json``) with a summary per reason, category and scene mix.

Frames: the robot base is placed by ``base_from_cam`` (a JSON 4x4, metres) when given, else by
the default stand-beside-the-table extrinsic ``default_base_from_table`` composed with the scene's
``table_from_cam``.
"""

from __future__ import annotations

import json
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from goalgrasp_data.errors import ConfigError
from goalgrasp_data.xarm.checks import (HELD_COLLISION, REASONS, TRANSFER_COLLISION, CheckConfig, check_grasps,
                                        reason_names)
from goalgrasp_data.xarm.model import Q_READY
from goalgrasp_data.xarm.world import WorldConfig

#: 1.1.0: the approach is one joint trajectory on one branch (``trajectory``); reports before it
#: hold a pre-grasp and a grasp solution that may lie on opposite roll twins (a wrist flip).
#: 1.2.0: the transfer ready <-> pre-grasp is checked (``transfer``: its joint path, samples,
#: clearance; reason ``transfer_collision``), and the approach's gripper boxes are open at the
#: width replay-xarm opens to; reports before it hold joint moves no check covered.
#: 1.3.0: the way back with the object in the gripper is checked (``held``; reason
#: ``held_object_collision``); reports before it accepted grasps whose object hits a neighbour
#: or the table on the retreat or the transfer back
#: 1.4.0: the collision world is recorded (targets and why not, boxes grown by their measured
#: uncertainty, the observed points, the camera, its stand and keep-out boxes), each record its
#: ``batch`` and ``digests``; replay-xarm re-runs the checks; reports before it cannot be re-checked
SCHEMA_VERSION = "1.4.0"
#: the oldest report version ``replay-xarm`` executes
MIN_REPLAY_VERSION = (1, 4, 0)
#: robot + gripper models this module has (checks, MuJoCo model, SDK replay)
DEVICES = ("xarm7",)
#: robot base 0.45 m behind the table origin on the table top, x towards the table centre
BASE_X_M = -0.45


def default_base_from_table() -> np.ndarray:
    """``base_from_table``: the base stands on the table plane at (-0.45, 0, 0) of the table
    frame, axes aligned with it (so the objects around the origin are 0.2-0.8 m in front)."""
    T = np.eye(4)
    T[0, 3] = -BASE_X_M
    return T


def read_extrinsic(path: str | Path) -> np.ndarray:
    """``base_from_cam`` from a JSON file ({"base_from_cam": 4x4} or a bare 4x4 list), metres."""
    path = Path(path)
    from goalgrasp_data.config_io import load_json_file

    try:
        data = load_json_file(path)
    except ConfigError as e:
        raise ConfigError(f"cannot read the extrinsic: {e}") from None
    M = np.asarray(data.get("base_from_cam") if isinstance(data, dict) else data, dtype=float)
    if M.shape != (4, 4) or not np.all(np.isfinite(M)):
        raise ConfigError(f"{path}: base_from_cam must be a 4x4 matrix of numbers, got shape {M.shape}")
    R = M[:3, :3]
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > 1e-6 or abs(np.linalg.det(R) - 1) > 1e-6 or np.abs(M[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise ConfigError(f"{path}: base_from_cam is not a rigid transform (|R^T R - I| = {err:.2e}, "
                          f"det {np.linalg.det(R):.4f}, last row {M[3].tolist()}); give metres and a rotation")
    if np.linalg.norm(M[:3, 3]) > 10:
        raise ConfigError(f"{path}: translation {M[:3, 3].tolist()} is over 10 m: the file is probably in millimetres")
    return M


def _boxes(a, prefix, T):
    c = a[f"{prefix}/box_center"] @ T[:3, :3].T + T[:3, 3]
    R = np.einsum("ij,njk->nik", T[:3, :3], a[f"{prefix}/box_R"])
    return c, a[f"{prefix}/box_size"], R


#: the most accepted grasps per object ``check_scene(..., until_executable=True)`` goes through
MAX_SEARCH_PER_OBJECT = 200
#: the reason of a record whose object is no target (``world.target_status``); its grasps are not checked
NOT_A_TARGET = "not_a_target"


def scene_world(a: dict, base_from_cam: np.ndarray | None, categories: list[str], scene_id: str,
                world: WorldConfig, box_source: str = "rcv") -> dict:
    """The collision world of one dataset scene (``a``: its arrays), base frame, metres:
    ``base_from_cam`` / ``base_from_table`` (4, 4), ``table_z`` the table plane's height, per
    detection ``category``, ``confidence``, ``target`` (bool) and ``why`` (None for targets),
    ``margin_m`` (0 where ``box_source`` is ``gt``), ``boxes`` (grown by it, ``world.grow_boxes``), ``explained_by`` (the
    more confident detection that explains it, -1), the observed ``points`` (p, 3) and the
    room's ``keepout`` boxes [(name, c, s, R)]. Built from the scene alone, so replay builds it again."""
    from goalgrasp_data.xarm.world import (grow_boxes, object_margins, observed_points_table, room_boxes,
                                           target_status)

    T_tc = a["camera/table_from_cam"]
    B = np.asarray(base_from_cam, float) if base_from_cam is not None else default_base_from_table() @ T_tc
    base_from_table = B @ np.linalg.inv(T_tc)
    cats = [categories[int(i)] for i in a["objects/class_id"]]
    conf = np.asarray(a["objects/confidence"], float)
    table_boxes = tuple(np.asarray(a[f"objects/{k}"], float) for k in ("box_center", "box_size", "box_R"))
    pts_t = observed_points_table(a, world)
    target, why, explained_by = target_status(conf, table_boxes, pts_t, cats, scene_id, world)
    margin = object_margins(cats, world) * (box_source != "gt")       # ground-truth boxes are exact
    c, s, R = _boxes({f"g/{k}": v for k, v in zip(("box_center", "box_size", "box_R"),
                                                   grow_boxes(*table_boxes, margin), strict=True)}, "g", base_from_table)
    pts = pts_t @ base_from_table[:3, :3].T + base_from_table[:3, 3] if world.points else np.zeros((0, 3))
    return {"base_from_cam": B, "base_from_table": base_from_table, "table_z": float(base_from_table[2, 3]),
            "category": cats, "confidence": conf, "target": target, "why": why, "margin_m": margin,
            "boxes": (c, s, R), "explained_by": explained_by, "points": pts,
            "keepout": room_boxes(B, base_from_table, world)}


def _ranked(a: dict) -> list[np.ndarray]:
    """Each object's accepted grasps (rows of grasps/*), best score first."""
    off, fb, score = a["objects/grasp_offsets"], a["grasps/filter_bits"], a["grasps/score"]
    ranked = []
    for j in range(len(off) - 1):                      # per object, not per grasp
        idx = np.arange(off[j], off[j + 1])
        idx = idx[fb[idx] == 0]
        ranked.append(idx[np.argsort(-score[idx], kind="stable")])
    return ranked


def check_scene(attrs: dict, a: dict, base_from_cam: np.ndarray | None, cfg: CheckConfig, gripper,
                categories: list[str], max_per_object: int | None = None, until_executable: bool = False,
                world: WorldConfig | None = None, scene_id: str | None = None) -> list[dict]:
    """Records of one dataset scene (``check_scene_world``'s, without the world)."""
    return check_scene_world(attrs, a, base_from_cam, cfg, gripper, categories, max_per_object, until_executable,
                             world, scene_id)[1]


def check_scene_world(attrs: dict, a: dict, base_from_cam: np.ndarray | None, cfg: CheckConfig, gripper,
                      categories: list[str], max_per_object: int | None = None, until_executable: bool = False,
                      world: WorldConfig | None = None, scene_id: str | None = None) -> tuple[dict, list[dict]]:
    """(the scene's collision world ``scene_world``, its records: one per checked grasp, the
    ``max_per_object`` best accepted ones of each object). ``a`` holds the scene's arrays (grasp
    poses ``cam_from_grasp``, boxes in the table frame, metres); ``base_from_cam`` (4, 4) metres
    places the robot, or None for ``default_base_from_table() @ table_from_cam``. Joint solutions
    in the records are radians. The grasps of an object that is no target
    (``world.target_status``) are recorded unchecked with reason ``not_a_target`` and its ``why``.

    ``until_executable``: a target none of whose ``max_per_object`` best accepted grasps is
    executable gets its next ones checked, ``max_per_object`` at a time in score order (at most
    ``MAX_SEARCH_PER_OBJECT`` in all), until one is: what a robot that takes the best executable
    grasp of a target does (the paper protocol). Those records carry ``"search": true``. Each
    record names its ``batch`` (the objects and ranks of the one ``check_grasps`` call it came
    from: ``recheck_batch`` repeats that call)."""
    world = world or WorldConfig()
    sid = scene_id or attrs.get("scene_id") or "-"
    W = scene_world(a, base_from_cam, categories, sid, world, str(attrs.get("box_source", "rcv")))
    ranked = _ranked(a)
    k = max_per_object
    targets = [j for j in range(len(ranked)) if W["target"][j]]
    out = [_unchecked(a, attrs, W, j, g) for j in range(len(ranked)) if not W["target"][j] for g in ranked[j][:k]]
    out += _check_ranks(a, attrs, W, cfg, gripper, ranked, targets, 0, k)
    if not until_executable or k is None:
        return W, out
    start = k
    todo = [j for j in targets if not any(r["ok"] for r in out if r["object_index"] == j)]
    while todo and start < MAX_SEARCH_PER_OBJECT:
        todo = [j for j in todo if len(ranked[j]) > start]
        stop = min(start + k, MAX_SEARCH_PER_OBJECT)
        more = _check_ranks(a, attrs, W, cfg, gripper, ranked, todo, start, stop)
        for r in more:
            r["search"] = True
        out += more
        found = {r["object_index"] for r in more if r["ok"]}
        todo = [j for j in todo if j not in found]
        start = stop
    return W, out


def _unchecked(a, attrs, W, j, gi) -> dict:
    """The record of grasp row ``gi`` of object ``j``, which is no target: nothing checked."""
    return {"grasp": int(gi), "object_index": int(j), "category": W["category"][j], "mix": attrs.get("mix") or "-",
            "score": float(a["grasps/score"][gi]), "width_m": round(float(a["grasps/width"][gi]), 6),
            "table_z_m": round(W["table_z"], 6), "ok": False, "reasons": [NOT_A_TARGET], "not_target": W["why"][j],
            "joint_margin_rad": None, "clearance_m": None, "q_grasp": None, "q_pregrasp": None, "trajectory": None,
            "transfer": None, "held": None}


def run_batch(a: dict, W: dict, cfg: CheckConfig, gripper, rows: np.ndarray, j: int) -> dict:
    """One ``check_grasps`` call: grasp rows ``rows`` of object ``j`` in the scene world ``W``:
    the boxes grown, every other object an obstacle but the detections ``j`` explains (their
    points lie inside its box: they are part of it), the observed points but those within
    ``point_exclusion_m`` of ``j``'s grown box (its own surface), the room's keep-out boxes."""
    from goalgrasp_data.geometry.box3d import point_box_distance

    rows = np.asarray(rows, int)
    G = np.einsum("ij,njk->nik", W["base_from_cam"], a["grasps/pose"][rows].astype(np.float64))
    c, s, R = W["boxes"]
    n = len(rows)
    mask = np.repeat(((np.arange(len(c)) != j) & (W["explained_by"] != j))[None], n, axis=0)
    P = W["points"]
    if len(P):
        P = P[point_box_distance(P, c[j:j + 1], s[j:j + 1], R[j:j + 1])[:, 0] > point_exclusion_m(cfg)]
    ko = W["keepout"]
    keepout = (np.array([x[1] for x in ko]).reshape(-1, 3), np.array([x[2] for x in ko]).reshape(-1, 3),
               np.array([x[3] for x in ko]).reshape(-1, 3, 3))
    return check_grasps(G, a["grasps/width"][rows], a["grasps/depth"][rows],
                        tuple(np.repeat(x[j:j + 1], n, axis=0) for x in (c, s, R)), (c, s, R), W["table_z"],
                        gripper, cfg, obstacle_mask=mask, obstacle_points=P if len(P) else None,
                        keepout=keepout if len(ko) else None)


def point_exclusion_m(cfg: CheckConfig) -> float:
    """Observed points this close to the target's grown box are its own surface, not obstacles:
    the clearance the checks keep (``clearance_m``) plus the half-diagonal of the checks' point
    voxels (``points.POINT_VOXEL_M``), so a point of the target's surface never blocks the hand
    that holds it (measured on the smoke set: without it every grasp fails on the target's own
    points 0.4-3 mm outside its box at the start of the retreat)."""
    from goalgrasp_data.xarm.points import POINT_VOXEL_M

    return float(cfg.clearance_m) + 0.5 * np.sqrt(3.0) * POINT_VOXEL_M


def _check_ranks(a, attrs, W, cfg, gripper, ranked, objects, start, stop):
    """The records of ranks ``start``:``stop`` of ``ranked`` (each object's accepted grasps, best
    first) for ``objects``: one ``check_grasps`` call per object (``run_batch``). Frames as
    ``check_scene``."""
    out = []
    for j in objects:                                  # per object, not per grasp
        rows = ranked[j][start:stop]
        if len(rows):
            out += batch_records(a, attrs, W, run_batch(a, W, cfg, gripper, rows, j), rows, j,
                                 {"start": int(start), "stop": None if stop is None else int(stop)})
    return out


def batch_records(a, attrs, W, res, rows, j, batch) -> list[dict]:
    """One record per checked grasp (rows ``rows`` of object ``j``) from ``run_batch``'s results."""
    out = []
    for k, gi in enumerate(rows):                      # one record per checked grasp
        bits = int(res["reasons"][k])
        traj = res["trajectory"][k]
        out.append({"grasp": int(gi), "object_index": int(j),
                    "category": W["category"][j], "mix": attrs.get("mix") or "-",
                    "score": float(a["grasps/score"][gi]), "width_m": round(float(a["grasps/width"][gi]), 6),
                    "table_z_m": round(W["table_z"], 6), "ok": bits == 0, "reasons": reason_names(bits),
                    "joint_margin_rad": _f(res["joint_margin_rad"][k]), "clearance_m": _f(res["clearance_m"][k]),
                    "q_grasp": _q(res["q_grasp"][k]), "q_pregrasp": _q(res["q_pregrasp"][k]),
                    "trajectory": [_q(q) for q in traj] if np.all(np.isfinite(traj)) else None,
                    "twin": bool(res["twin"][k]), "max_joint_step_rad": _f(res["max_joint_step_rad"][k]),
                    "line_dev_m": _f(res["line_dev_m"][k]), "transfer": _transfer(res, k), "held": _held(res, k),
                    "batch": batch})
    return out


def _transfer(res: dict, k: int) -> dict | None:
    """The transfer record of grasp k (radians, metres): the joint path ready -> (via) -> pre-grasp
    that was checked and is sent (there, and reversed after the grasp), or None where no
    trajectory was solved (nothing checked)."""
    n = int(res["transfer_samples"][k])
    if n == 0:
        return None
    via = res["transfer_via"][k]
    path = [Q_READY, *([via] if np.all(np.isfinite(via)) else []), res["q_pregrasp"][k]]
    return {"ok": not (int(res["reasons"][k]) & TRANSFER_COLLISION), "path": [_q(q) for q in path],
            "via": bool(np.all(np.isfinite(via))), "samples": n, "clearance_m": _f(res["transfer_clearance_m"][k])}


def _held(res: dict, k: int) -> dict | None:
    """The record of the way back with the object (radians, metres): its joint path pre-grasp ->
    (via) -> ready, sent after the retreat, or None where it was not checked."""
    n = int(res["held_samples"][k])
    if n == 0:
        return None
    via = res["held_via"][k]
    path = [res["q_pregrasp"][k], *([via] if np.all(np.isfinite(via)) else []), Q_READY]
    return {"ok": not (int(res["reasons"][k]) & HELD_COLLISION), "samples": n, "path": [_q(q) for q in path],
            "retreat_gap_m": _f(res["held_retreat_gap_m"][k]),
            "clearance_m": _f(res["held_clearance_m"][k])}


def _f(x):
    return None if not np.isfinite(x) else round(float(x), 6)


def _q(q):
    return None if not np.all(np.isfinite(q)) else [round(float(v), 6) for v in q]


def summarise(records: list[dict]) -> dict:
    """Counts per reason, category and mix over the ``--per-object`` grasps (the records of the
    search for an executable grasp, ``"search": true``, are counted apart: ``searched``)."""
    searched = [r for r in records if r.get("search")]
    records = [r for r in records if not r.get("search")]
    n = len(records)
    ok = sum(r["ok"] for r in records)
    per_reason = Counter(x for r in records for x in r["reasons"])
    by = lambda key: {k: {"grasps": len(v), "ok": sum(r["ok"] for r in v),   # noqa: E731
                          "ok_rate": round(sum(r["ok"] for r in v) / len(v), 3)}
                      for k, v in sorted(_group(records, key).items())}
    out = {"grasps": n, "ok": ok, "ok_rate": round(ok / n, 3) if n else None,
           "per_reason": {name: per_reason.get(name, 0) for name in (*REASONS.values(), NOT_A_TARGET)},
           "per_category": by("category"), "per_mix": by("mix")}
    if searched:
        out["searched"] = {"grasps": len(searched), "ok": sum(r["ok"] for r in searched)}
    if any(r.get("sim") is not None for r in records):
        from goalgrasp_data.xarm.sim_eval import sim_summary

        out["sim"] = sim_summary(records)
    return out


def _group(records, key):
    g = defaultdict(list)
    for r in records:
        g[r[key]].append(r)
    return g


def check_dataset(dataset: str | Path, sample: int, seed: int = 0, extrinsic: str | Path | None = None,
                  sim: bool = False, max_per_object: int | None = 20, cfg: CheckConfig | None = None,
                  progress: bool = True, device: str = "xarm7", sim_config=None,
                  world: WorldConfig | None = None, catalogue: str | Path | None = None) -> dict:
    """Check ``sample`` scenes drawn (with ``seed``) from a dataset; returns the report dict.
    ``sim_config``: the physics replay's ``sim.SimConfig`` (default: its stated model);
    ``catalogue``: the catalogue file a synthetic dataset was built from, for the replay's meshes
    (needed where its pipeline named one; checked against the dataset's record);
    ``world``: how the collision world is built (targets, margins, points, room; ``WorldConfig``).
    Every scene record carries the inputs its checks saw (boxes, targets, the observed points'
    hash, the room) and every grasp record a digest over them, the run's parameters and itself
    (``digests``), which ``replay-xarm`` verifies before it re-runs the checks."""
    if device not in DEVICES:
        raise ConfigError(f"--device {device!r}: unknown device type; supported: {', '.join(DEVICES)} "
                          "(with the xArm Gripper)")
    from tqdm import tqdm

    from goalgrasp_data.dataset.reader import DatasetReader
    from goalgrasp_data.grasp.gripper import GripperSpec

    if sample < 1:
        raise ConfigError(f"--sample must be >= 1, got {sample}")
    world = world or WorldConfig()
    r = DatasetReader(dataset)
    if not r.scene_ids:
        raise ConfigError(f"{dataset}: the dataset has no built scenes")
    B = read_extrinsic(extrinsic) if extrinsic else None
    cfg = cfg or CheckConfig(seed=seed)
    gripper_dict = json.loads(r.root_attrs.get("gripper", "{}"))
    gripper = GripperSpec.from_dict(gripper_dict, where=f"{dataset}: gripper")
    cats = r.categories()
    rng = np.random.default_rng(seed)
    ids = sorted(rng.choice(r.scene_ids, size=min(sample, len(r.scene_ids)), replace=False).tolist(),
                 key=r.scene_ids.index)
    scenes = []
    replay = None
    tasks = []
    if sim:
        from goalgrasp_data.physics.sim import SceneReplayer

        replay = SceneReplayer(r, sim_config, catalogue=catalogue)
    for sid in tqdm(ids, desc="check-xarm", unit="scene", disable=not progress):
        attrs, a = r.scene(sid)
        if sim:
            from goalgrasp_data.xarm.sim_eval import scene_tasks

            tasks += scene_tasks(sid, attrs, a)          # every target, with or without a grasp
        W, recs = check_scene_world(attrs, a, B, cfg, gripper, cats, max_per_object, until_executable=sim,
                                    world=world, scene_id=sid)
        inputs = scene_inputs(W, r.manifest["scenes"][sid].get("sha256"))
        if not recs:
            scenes.append({"scene_id": sid, "mix": attrs.get("mix") or "-", **inputs, "grasps": [],
                           "note": "no accepted grasps in this scene"})
            continue
        if replay is not None:
            # the replay runs the per-object grasps and, of a search, only the best executable one
            best = {}
            for rec in recs:
                if rec.get("search") and rec["ok"] and (rec["object_index"] not in best
                                                        or rec["score"] > best[rec["object_index"]]["score"]):
                    best[rec["object_index"]] = rec
            keep = {id(x) for x in best.values()}
            replay.run(sid, attrs, a, [rec for rec in recs if not rec.get("search") or id(rec) in keep], gripper)
        for rec in recs:
            rec["id"] = f"{sid}/{rec['grasp']}"
        scenes.append({"scene_id": sid, "mix": attrs.get("mix") or "-", **inputs, "grasps": recs})
    r.close()
    records = [g for s in scenes for g in s["grasps"]]
    summary = summarise(records)
    if replay is not None and "sim" in summary:
        from goalgrasp_data.xarm.sim_eval import sim_summary

        summary["sim"] = sim_summary(records, replay.settle, replay.config(), tasks)
    rep = {"schema_version": SCHEMA_VERSION, "device": device, "dataset": Path(dataset).name,
           "dataset_path": str(Path(dataset).resolve()), "sample": len(ids), "seed": seed,
           "extrinsic": "file" if extrinsic else "default_base_from_table",
           "base_from_cam": None if B is None else _rows(B, 9),
           "config": {k: (float(v) if isinstance(v, float) else v) for k, v in cfg.__dict__.items()},
           "world": world.to_dict(), "gripper": gripper_dict, "per_object": max_per_object, "until_executable": sim,
           "robot_model": robot_model_version(device), "scenes": scenes, "summary": summary}
    stamp_digests(rep)
    return rep


def _rows(M, nd: int = 6):
    return [[_r(v, nd) for v in row] for row in np.asarray(M, float)]


def _r(v, nd: int = 6) -> float:
    x = round(float(v), nd)
    return 0.0 if x == 0 else x                          # no -0.0 in a canonical form


def scene_inputs(W: dict, scene_sha256: str | None) -> dict:
    """The inputs a scene's checks saw, as the report stores them (base frame, metres; rounded
    to micrometres): the dataset scene's content hash, the robot placement, each detection
    (target or why not, its margin, its grown box), the observed points (count, sha256 of
    their rounded coordinates and owners) and the room's keep-out boxes."""
    c, s, R = W["boxes"]
    objs = []
    for j, cat in enumerate(W["category"]):
        o = {"index": j, "category": cat, "confidence": _r(W["confidence"][j]), "target": bool(W["target"][j]),
             "margin_m": _r(W["margin_m"][j]), "explained_by": int(W["explained_by"][j]),
             "box": {"center": [_r(x) for x in c[j]], "size": [_r(x) for x in s[j]], "R": _rows(R[j])}}
        if W["why"][j]:
            o["why_not_target"] = W["why"][j]
        objs.append(o)
    return {"scene_sha256": scene_sha256, "base_from_cam": _rows(W["base_from_cam"], 9),
            "table_z_m": _r(W["table_z"]), "objects": objs,
            "points": {"count": int(len(W["points"])), "sha256": points_sha256(W["points"])},
            "keepout": [{"name": n, "center": [_r(x) for x in c_], "size": [_r(x) for x in s_], "R": _rows(R_)}
                        for n, c_, s_, R_ in W["keepout"]]}


def points_sha256(points: np.ndarray) -> str:
    """sha256 of the observed points (base frame, rounded to micrometres, int64)."""
    import hashlib

    q = np.round(np.asarray(points, float).reshape(-1, 3) * 1e6).astype(np.int64)
    return hashlib.sha256(q.tobytes()).hexdigest()


def robot_model_version(device: str = "xarm7") -> dict:
    """The robot model the checks ran with: the device and a sha256 of the code that makes the
    model and the checks (``xarm/model.py``, ``checks.py``, ``points.py``, ``world.py``), so a
    report made by another model is refused by replay-xarm."""
    import hashlib

    here = Path(__file__).parent
    h = hashlib.sha256()
    for name in ("model.py", "checks.py", "points.py", "world.py"):
        p = here / name
        h.update(name.encode() + b"\0" + (p.read_bytes() if p.exists() else b"") + b"\0")
    return {"device": device, "code_sha256": h.hexdigest()}


def canonical_sha256(value) -> str:
    """sha256 of a canonical serialisation of a JSON value: keys sorted, no spaces, floats
    rounded to 6 decimals (-0.0 as 0.0), NaN refused."""
    import hashlib

    def norm(x):
        if isinstance(x, dict):
            return {str(k): norm(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [norm(v) for v in x]
        if isinstance(x, (bool, np.bool_)):
            return bool(x)
        if isinstance(x, (int, np.integer)):
            return int(x)
        if isinstance(x, (float, np.floating)):
            return _r(x)
        return x

    text = json.dumps(norm(value), sort_keys=True, separators=(",", ":"), allow_nan=False, ensure_ascii=True)
    return hashlib.sha256(text.encode()).hexdigest()


#: the report's fields every record's digest covers (the run's parameters)
RUN_FIELDS = ("schema_version", "device", "dataset", "extrinsic", "base_from_cam", "config", "world", "gripper",
              "per_object", "until_executable", "robot_model")
#: a scene's fields (the inputs its checks saw)
SCENE_FIELDS = ("scene_id", "scene_sha256", "base_from_cam", "table_z_m", "objects", "points", "keepout")


def record_digests(report: dict, scene: dict, g: dict) -> dict:
    """The digests of one grasp record: ``run`` (the report's parameters, ``RUN_FIELDS``),
    ``scene`` (its inputs, ``SCENE_FIELDS``), ``record`` (every field of the record but
    ``digests``) and ``all`` (the three together)."""
    d = {"run": canonical_sha256({k: report.get(k) for k in RUN_FIELDS}),
         "scene": canonical_sha256({k: scene.get(k) for k in SCENE_FIELDS}),
         "record": canonical_sha256({k: v for k, v in g.items() if k != "digests"})}
    d["all"] = canonical_sha256([d["run"], d["scene"], d["record"]])
    return d


def stamp_digests(report: dict) -> dict:
    """Put ``digests`` (``record_digests``) on every grasp record of the report, in place."""
    for s in report["scenes"]:
        for g in s["grasps"]:
            g.pop("digests", None)
            g["digests"] = record_digests(report, s, g)
    return report


#: the scene-input fields ``recheck`` rebuilds from the dataset, and what each names
RECHECKED_INPUTS = {"base_from_cam": "the robot placement", "table_z_m": "the table height",
                    "objects": "the detections (targets, margins, grown boxes)",
                    "points": "the observed points", "keepout": "the room's keep-out boxes (camera, stand, user boxes)"}


def recheck(report: dict, scene: dict, g: dict, dataset: str | Path | None = None) -> dict:
    """Re-run the checks of grasp record ``g`` (in ``scene`` of ``report``) from the dataset:
    the dataset scene must be the one checked (content hash), the collision world it builds with
    the report's parameters must equal the report's scene inputs (``RECHECKED_INPUTS``), the
    object must be a target, and the grasp's ``batch`` (its object's ranks) is checked again
    with ``check_grasps``. Returns the fresh record. Raises ConfigError naming what differs."""
    from goalgrasp_data.dataset.reader import DatasetReader
    from goalgrasp_data.grasp.gripper import GripperSpec

    gid = g.get("id")
    path = dataset or report.get("dataset_path")
    if not path or not Path(path).is_dir():
        raise ConfigError(f"grasp {gid}: replay-xarm re-runs the checks on the dataset they read, and "
                          f"{path or 'no dataset path'} is not a folder: pass --dataset PATH (the dataset "
                          f"{report.get('dataset')!r} check-xarm read); not moving")
    r = DatasetReader(path)
    try:
        sid = scene["scene_id"]
        if sid not in r.scene_ids:
            raise ConfigError(f"grasp {gid}: scene {sid} is not in the dataset {path}; not moving")
        h = r.manifest["scenes"][sid].get("sha256")
        if h != scene.get("scene_sha256"):
            raise ConfigError(f"grasp {gid}: scene {sid} of {path} (sha256 {str(h)[:12]}...) is not the scene "
                              f"check-xarm checked (sha256 {str(scene.get('scene_sha256'))[:12]}...); rerun check-xarm")
        attrs, a = r.scene(sid)
        gripper_dict = json.loads(r.root_attrs.get("gripper", "{}"))
        if canonical_sha256(gripper_dict) != canonical_sha256(report.get("gripper")):
            raise ConfigError(f"grasp {gid}: the dataset's gripper differs from the report's; rerun check-xarm")
        gripper = GripperSpec.from_dict(gripper_dict, where=f"{path}: gripper")
        cats = r.categories()
    finally:
        r.close()
    cfg = _config_of(report, gid)
    world = WorldConfig.from_dict(report.get("world"), where=f"grasp {gid}: the report's world")
    B = report.get("base_from_cam")
    W = scene_world(a, None if B is None else np.asarray(B, float), cats, sid, world, str(attrs.get("box_source", "rcv")))
    fresh = scene_inputs(W, h)
    for key, what in RECHECKED_INPUTS.items():
        if canonical_sha256(fresh[key]) != canonical_sha256(scene.get(key)):
            raise ConfigError(f"grasp {gid}: {what} rebuilt from the dataset differ from the report's scene "
                              f"{sid} ({key}); the report was edited or made by another version; rerun check-xarm; "
                              "not moving")
    j = int(g["object_index"])
    if not 0 <= j < len(W["target"]) or not W["target"][j]:
        why = W["why"][j] if 0 <= j < len(W["why"]) else "no such object"
        raise ConfigError(f"grasp {gid}: object {j} is no target ({why}); name it with --target to check it; "
                          "not moving")
    b = g.get("batch") or {}
    rows = _ranked(a)[j][b.get("start", 0):b.get("stop")]
    k = np.flatnonzero(rows == int(g["grasp"]))
    if not len(k):
        raise ConfigError(f"grasp {gid}: not among the ranks {b.get('start')}:{b.get('stop')} of object {j} "
                          "its record names (batch); the report was edited; not moving")
    res = run_batch(a, W, cfg, gripper, rows, j)
    return batch_records(a, attrs, W, res, rows, j, b)[int(k[0])]


def _config_of(report: dict, gid) -> CheckConfig:
    """The report's ``config`` as a ``CheckConfig``: exactly its fields, or ConfigError."""
    c = report.get("config")
    known = set(CheckConfig.__dataclass_fields__)
    if not isinstance(c, dict) or set(c) != known:
        got = sorted(c) if isinstance(c, dict) else type(c).__name__
        raise ConfigError(f"grasp {gid}: the report's config has fields {got}, this version's checks take "
                          f"{sorted(known)}; rerun check-xarm")
    return CheckConfig(**c)
