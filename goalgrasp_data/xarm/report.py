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

#: 1.1.0: the approach is one joint trajectory on one branch (``trajectory``); reports before it
#: hold a pre-grasp and a grasp solution that may lie on opposite roll twins (a wrist flip).
#: 1.2.0: the transfer ready <-> pre-grasp is checked (``transfer``: its joint path, samples,
#: clearance; reason ``transfer_collision``), and the approach's gripper boxes are open at the
#: width replay-xarm opens to; reports before it hold joint moves no check covered.
#: 1.3.0: the way back with the object in the gripper is checked (``held``; reason
#: ``held_object_collision``); reports before it accepted grasps whose object hits a neighbour
#: or the table on the retreat or the transfer back
SCHEMA_VERSION = "1.3.0"
#: the oldest report version ``replay-xarm`` executes
MIN_REPLAY_VERSION = (1, 3, 0)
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


def check_scene(attrs: dict, a: dict, base_from_cam: np.ndarray | None, cfg: CheckConfig, gripper,
                categories: list[str], max_per_object: int | None = None, until_executable: bool = False) -> list[dict]:
    """Records (one per checked grasp: the ``max_per_object`` best accepted ones of each object) of
    one dataset scene. ``a`` holds the scene's arrays (grasp poses ``cam_from_grasp``, boxes in the
    table frame, metres); ``base_from_cam`` (4, 4) metres places the robot, or None for
    ``default_base_from_table() @ table_from_cam``. Joint solutions in the records are radians.

    ``until_executable``: an object none of whose ``max_per_object`` best accepted grasps is
    executable gets its next ones checked, ``max_per_object`` at a time in score order (at most
    ``MAX_SEARCH_PER_OBJECT`` in all), until one is: what a robot that takes the best executable
    grasp of a target does (the paper protocol). Those records carry ``"search": true``."""
    T_tc = a["camera/table_from_cam"]
    B = base_from_cam if base_from_cam is not None else default_base_from_table() @ T_tc
    base_from_table = B @ np.linalg.inv(T_tc)
    table_z = float(base_from_table[2, 3])             # table plane height in the base frame
    off, fb, score = a["objects/grasp_offsets"], a["grasps/filter_bits"], a["grasps/score"]
    ranked = []
    for j in range(len(off) - 1):                      # per object, not per grasp
        idx = np.arange(off[j], off[j + 1])
        idx = idx[fb[idx] == 0]
        ranked.append(idx[np.argsort(-score[idx], kind="stable")])
    k = max_per_object
    out = _check_ranks(a, attrs, B, base_from_table, table_z, cfg, gripper, categories, ranked,
                       range(len(ranked)), 0, k)
    if not until_executable or k is None:
        return out
    start = k
    todo = [j for j in range(len(ranked)) if not any(r["ok"] for r in out if r["object_index"] == j)]
    while todo and start < MAX_SEARCH_PER_OBJECT:
        todo = [j for j in todo if len(ranked[j]) > start]
        stop = min(start + k, MAX_SEARCH_PER_OBJECT)
        more = _check_ranks(a, attrs, B, base_from_table, table_z, cfg, gripper, categories, ranked, todo, start, stop)
        for r in more:
            r["search"] = True
        out += more
        found = {r["object_index"] for r in more if r["ok"]}
        todo = [j for j in todo if j not in found]
        start = stop
    return out


def _check_ranks(a, attrs, B, base_from_table, table_z, cfg, gripper, categories, ranked, objects, start, stop):
    """The records of ranks ``start``:``stop`` of ``ranked`` (each object's accepted grasps, best
    first) for ``objects``: one ``check_grasps`` batch, every other object of the scene an
    obstacle. Frames as ``check_scene``."""
    score = a["grasps/score"]
    sel = [ranked[j][start:stop] for j in objects]
    obj = [np.full(len(x), j) for j, x in zip(objects, sel, strict=True)]
    sel = np.concatenate(sel).astype(int) if sel else np.zeros(0, int)
    obj = np.concatenate(obj).astype(int) if obj else np.zeros(0, int)
    if len(sel) == 0:
        return []
    G = np.einsum("ij,njk->nik", B, a["grasps/pose"][sel].astype(np.float64))
    c, s, R = _boxes(a, "objects", base_from_table)
    # one batch for the whole scene: each grasp's obstacles are every object but its own
    res = check_grasps(G, a["grasps/width"][sel], a["grasps/depth"][sel], (c[obj], s[obj], R[obj]),
                       (c, s, R), table_z, gripper, cfg, obstacle_mask=obj[:, None] != np.arange(len(c))[None])
    out = []
    for k, gi in enumerate(sel):                       # one record per checked grasp
        bits = int(res["reasons"][k])
        j = int(obj[k])
        traj = res["trajectory"][k]
        out.append({"grasp": int(gi), "object_index": j,
                    "category": categories[int(a["objects/class_id"][j])], "mix": attrs.get("mix") or "-",
                    "score": float(score[gi]), "width_m": round(float(a["grasps/width"][gi]), 6),
                    "table_z_m": round(table_z, 6), "ok": bits == 0, "reasons": reason_names(bits),
                    "joint_margin_rad": _f(res["joint_margin_rad"][k]), "clearance_m": _f(res["clearance_m"][k]),
                    "q_grasp": _q(res["q_grasp"][k]), "q_pregrasp": _q(res["q_pregrasp"][k]),
                    "trajectory": [_q(q) for q in traj] if np.all(np.isfinite(traj)) else None,
                    "twin": bool(res["twin"][k]), "max_joint_step_rad": _f(res["max_joint_step_rad"][k]),
                    "line_dev_m": _f(res["line_dev_m"][k]), "transfer": _transfer(res, k), "held": _held(res, k)})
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
           "per_reason": {name: per_reason.get(name, 0) for name in REASONS.values()},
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
                  progress: bool = True, device: str = "xarm7", sim_config=None) -> dict:
    """Check ``sample`` scenes drawn (with ``seed``) from a dataset; returns the report dict.
    ``sim_config``: the physics replay's ``sim.SimConfig`` (default: its stated model)."""
    if device not in DEVICES:
        raise ConfigError(f"--device {device!r}: unknown device type; supported: {', '.join(DEVICES)} "
                          "(with the xArm Gripper)")
    from tqdm import tqdm

    from goalgrasp_data.dataset.reader import DatasetReader
    from goalgrasp_data.grasp.gripper import GripperSpec

    if sample < 1:
        raise ConfigError(f"--sample must be >= 1, got {sample}")
    r = DatasetReader(dataset)
    if not r.scene_ids:
        raise ConfigError(f"{dataset}: the dataset has no built scenes")
    B = read_extrinsic(extrinsic) if extrinsic else None
    cfg = cfg or CheckConfig(seed=seed)
    gripper = GripperSpec.from_dict(json.loads(r.root_attrs.get("gripper", "{}")), where=f"{dataset}: gripper")
    cats = r.categories()
    rng = np.random.default_rng(seed)
    ids = sorted(rng.choice(r.scene_ids, size=min(sample, len(r.scene_ids)), replace=False).tolist(),
                 key=r.scene_ids.index)
    scenes = []
    replay = None
    tasks = []
    if sim:
        from goalgrasp_data.physics.sim import SceneReplayer

        replay = SceneReplayer(r, sim_config)
    for sid in tqdm(ids, desc="check-xarm", unit="scene", disable=not progress):
        attrs, a = r.scene(sid)
        if sim:
            from goalgrasp_data.xarm.sim_eval import scene_tasks

            tasks += scene_tasks(sid, attrs, a)          # every target, with or without a grasp
        recs = check_scene(attrs, a, B, cfg, gripper, cats, max_per_object, until_executable=sim)
        if not recs:
            scenes.append({"scene_id": sid, "mix": attrs.get("mix") or "-", "grasps": [],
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
        scenes.append({"scene_id": sid, "mix": attrs.get("mix") or "-", "grasps": recs})
    r.close()
    records = [g for s in scenes for g in s["grasps"]]
    summary = summarise(records)
    if replay is not None and "sim" in summary:
        from goalgrasp_data.xarm.sim_eval import sim_summary

        summary["sim"] = sim_summary(records, replay.settle, replay.config(), tasks)
    return {"schema_version": SCHEMA_VERSION, "device": device, "dataset": Path(dataset).name, "sample": len(ids), "seed": seed,
            "extrinsic": "file" if extrinsic else "default_base_from_table",
            "config": {k: (float(v) if isinstance(v, float) else v) for k, v in cfg.__dict__.items()},
            "scenes": scenes, "summary": summary}
