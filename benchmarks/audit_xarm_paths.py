"""Audit of the paths in a ``check-xarm`` report, measured from the report (and, with
``--dataset``, the dataset it checked) by a model that is not the checks' own.

Run:
  .venv/bin/python benchmarks/audit_xarm_paths.py REPORT.json                   # the approach paths
  .venv/bin/python benchmarks/audit_xarm_paths.py REPORT.json --dataset DS      # + the independent re-walk

**The approach paths** (``audit``). Per executable grasp, the joint path that ``replay-xarm``
sends from the pre-grasp to the grasp (the report's ``trajectory``; a report without one:
``q_pregrasp`` then ``q_grasp``), moved linearly in joint space between consecutive waypoints as
the controller does:
- twin mismatch: the TCP's x axis (base frame) at the pre-grasp points against the grasp's
  (the two ends lie on opposite roll twins, a wrist flip on the way in);
- joint change: the largest change of any joint between consecutive waypoints (radians), and
  how many grasps exceed ``--threshold``;
- TCP deviation: forward kinematics at ``--substeps`` points per segment, the largest distance
  (metres) from the straight segment between the first and last waypoint's TCP.

**The independent re-walk** (``walk_audit``, ``--dataset``). Every move of every executable
grasp as replay-xarm sends it: ready -> [via ->] pre-grasp (``transfer.path``, gripper open at
the approach width), pre-grasp -> waypoints -> grasp (``trajectory``), the same waypoints back
with the object (the retreat), pre-grasp -> [via ->] ready (``held.path``), each joint-linear
and sampled so that the TCP moves at most ``--spacing`` (5 mm) between samples, ``--fine``
(1 mm) on the approach and the retreat. The robot is the audit model of
``tests/test_xarm_audit.py``: MuJoCo Menagerie's kinematics (``xarm7.xml``'s bodies, not our DH
table) and the link capsules in Menagerie's body frames (``tests/data/xarm``); the gripper is
the envelope's boxes (housing, knuckles, fingers by the linkage) riding on Menagerie's link7,
open at the approach width on the way there and at the grasp width (closed on the object) on
the way back; the held object is its box, rigid on the flange from the grasp configuration.

Each pose is tested against three obstacle sets, base frame (the report's ``base_from_cam``, or
the default extrinsic it names, composed with the scene's ``table_from_cam``):
- ``detected``: the dataset's boxes as detected (not grown);
- ``gt``: the ground-truth boxes of the same scene (the synthetic scene's objects), the target
  being the ground-truth object its detection matched;
- ``room``: the camera body at the scene's camera pose and its stand (``world.room_boxes``).
A contact is any of: arm capsules (links 2-7) below the table plane; any gripper box below it;
the held object more than ``held_table_allow_m`` (3 mm, the checks' allowance) below it; arm
capsules in a box (the grasp's own target included until the grasp); the gripper in a box (on
the approach the target counts for the housing and knuckles, not the fingers, which reach
around it); the held object in another box (a neighbour its box overlaps at rest excepted, as
in the checks, counted under ``overlap_at_rest``); the gripper in the links of frames 0-5, the
held object in those of frames 0-6; link pairs two or more frames apart. Reported apart, not a
contact: the open fingers in the target's own box on the approach (``fingers_on_own_target``,
per category), which is also where a finger enters a mug's or a bowl's cavity.

**The real target** (``real_target_mesh``, synthetic datasets; ``--no-real-mesh`` leaves it out).
A box holds no shape, so the open hand is also tested against the target's true mesh: the
scene regenerated from the dataset's pipeline (``make_scene`` with its source and seed, as the
physics replay does; the object poses must equal ``gt_objects/table_from_obj``), the mesh
subdivided until no edge exceeds 1.5 mm (its vertices the samples: every surface point within
1.5 mm of one), in the base frame by the ground-truth pose. All seven gripper boxes (housing,
knuckles, fingers), open at the approach width, at every sample of the way there and of the
approach down to the grasp pose before closing: per grasp the deepest sample inside any box
(how far inside the box's nearest face; outside, minus the gap, down to 10 mm), the part, the
leg and where on the approach. A grasp with a sample inside is one whose open hand enters the
real object before closing (``grasps_entering``; the closing itself is the grasp, not tested).
The arm and the way back need no mesh: the ground-truth box holds the whole mesh, and they are
tested against it above.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import numpy as np  # noqa: E402


def audit(report: dict, substeps: int = 20, threshold: float = 0.35) -> dict:
    from goalgrasp_data.xarm.model import fk_tcp

    recs = [g for s in report["scenes"] for g in s["grasps"] if g["ok"]]
    twin, jump, dev, step = [], [], [], []
    for g in recs:                                           # per grasp: paths differ in length
        W = np.asarray(g["trajectory"] if g.get("trajectory") else [g["q_pregrasp"], g["q_grasp"]], float)
        T = fk_tcp(W)
        twin.append(float(T[0, :3, 0] @ T[-1, :3, 0]) < 0)
        d = np.abs(np.diff(W, axis=0)).max()
        step.append(d)
        jump.append(d > threshold)
        t = np.linspace(0, 1, substeps + 1)
        Q = (W[:-1, None] + (W[1:] - W[:-1])[:, None] * t[None, :, None]).reshape(-1, 7)
        p = fk_tcp(Q)[:, :3, 3]
        a, b = T[0, :3, 3], T[-1, :3, 3]
        u = np.clip((p - a) @ (b - a) / max(float((b - a) @ (b - a)), 1e-12), 0, 1)
        dev.append(float(np.linalg.norm(p - (a + u[:, None] * (b - a)), axis=1).max()))
    dev = np.asarray(dev)
    return {"schema_version": report.get("schema_version"), "executable": len(recs),
            "twin_mismatch": int(sum(twin)), f"joint_change_over_{threshold}_rad": int(sum(jump)),
            "max_joint_change_rad": round(float(max(step, default=0)), 4),
            "max_tcp_deviation_mm": round(1000 * float(dev.max(initial=0)), 3),
            "tcp_deviation_over_10mm": int((dev > 0.01).sum()),
            "max_tcp_deviation_same_branch_mm": round(1000 * float(dev[~np.asarray(twin, bool)].max(initial=0)), 3)
            if len(dev) else 0.0}


# --- the independent re-walk ---------------------------------------------------------------

#: the checks' allowance for the held object's box on the table it was lifted from (metres)
HELD_TABLE_ALLOW_M = 0.003
#: the walk's chunk of configurations (memory: capsule points x boxes)
CHUNK = 256


def _boxes_base(c, s, R, T):
    """Boxes (table frame) in the base frame by ``T`` = base_from_table (4, 4)."""
    c, s, R = (np.asarray(x, float).reshape(shape) for x, shape in zip((c, s, R), ((-1, 3), (-1, 3), (-1, 3, 3)),
                                                                       strict=True))
    return c @ T[:3, :3].T + T[:3, 3], s, np.einsum("ij,njk->nik", T[:3, :3], R)


def _sel(boxes, keep):
    return tuple(x[keep] for x in boxes)


def _box_point_dist(P, boxes):
    """Distance (p, b) metres of points (p, 3) to boxes (negative inside)."""
    from goalgrasp_data.geometry.box3d import point_box_distance

    if not len(boxes[0]):
        return np.full((len(P), 0), np.inf)
    return point_box_distance(P, *boxes)


def _overlap_depth(a, b):
    """Per pair of box sets: (na, nb) the smallest separating-axis gap (negative: overlapping by
    at least that much along every axis; positive: apart), boxes (c, s, R), one frame."""
    from goalgrasp_data.xarm.checks import _sat_pairs

    if not len(a[0]) or not len(b[0]):
        return np.full((len(a[0]), len(b[0])), np.inf)
    i, j = np.meshgrid(np.arange(len(a[0])), np.arange(len(b[0])), indexing="ij")
    i, j = i.ravel(), j.ravel()
    _, sep, r, valid = _sat_pairs(a[0][i], a[1][i], a[2][i], b[0][j], b[1][j], b[2][j])
    return np.where(valid, np.abs(sep) - r, -np.inf).max(axis=1).reshape(len(a[0]), len(b[0]))


def _on_flange(T7, fb):
    """Boxes ``fb`` (link7 frame) at flange poses T7 (k, 4, 4): centres (k, b, 3), Rs (k, b, 3, 3),
    the flat (c, s, R) of all k * b boxes, sizes (b, 3)."""
    fc, fs, fR = fb
    c = T7[:, None, :3, 3] + np.einsum("kij,bj->kbi", T7[:, :3, :3], fc)
    R = np.einsum("kij,bjl->kbil", T7[:, :3, :3], fR)
    return c, R, (c.reshape(-1, 3), np.tile(fs, (len(T7), 1)), R.reshape(-1, 3, 3)), fs


def _vs_links(pts, rr, link, c, R, fs, upto):
    """Smallest distance (metres) of the capsules of links below ``upto`` (axis points ``pts``
    (k, K, P, 3), radii ``rr`` (k, K, P)) to boxes riding on the flange (``_on_flange``)."""
    k = len(pts)
    use = link < upto
    P = pts[:, use].reshape(k, -1, 3)
    rad = rr[:, use].reshape(k, -1)
    loc = np.einsum("kbji,kpbj->kpbi", R, P[:, :, None] - c[:, None])
    return float((np.linalg.norm(np.maximum(np.abs(loc) - 0.5 * fs[None, None], 0), axis=-1)
                  - rad[:, :, None]).min())


def walk_leg(Q, table_z, sets, grip_flange, held=None, held_allow=None):
    """Smallest distances (metres; negative = contact) over configurations ``Q`` (k, 7), per
    obstacle set ``sets`` {name: {"arm": boxes, "grip": boxes, "held": boxes,
    "target_palm_only": index or None}} and for the table and the robot itself.
    ``grip_flange`` the gripper's boxes in Menagerie's link7 frame; ``held`` {set name: the held
    object's box in that frame} (None: nothing held), each set tested with its own. ``held_allow``
    {name: (b,) metres} the held object's gap at rest to each of that set's boxes (a neighbour it
    overlaps at rest may not be entered deeper)."""
    from goalgrasp_data.geometry.box3d import box_corners
    from test_xarm_audit import capsules, menagerie_frames, segment_distance

    held = held or {}
    out = {"table": np.inf, "self_links": np.inf, "gripper_links": np.inf}
    if held:
        out["held_links"] = np.inf
    for name in sets:
        for part in ("arm", "gripper", "held"):
            out[f"{name}:{part}"] = np.inf
    for a0 in range(0, len(Q), CHUNK):                 # chunks of configurations, not grasps
        q = Q[a0:a0 + CHUNK]
        a, b, r, link = capsules(q)
        n_p = int(np.ceil(np.linalg.norm(b - a, axis=-1).max() / 0.002)) + 1
        t = np.linspace(0, 1, n_p)
        pts = a[..., None, :] + t[:, None] * (b - a)[..., None, :]             # (k, K, P, 3)
        rr = np.broadcast_to(r[None, :, None], pts.shape[:3])
        arm = link >= 2
        out["table"] = min(out["table"], float((pts[..., 2][:, arm] - table_z - rr[:, arm]).min()))
        i, j = np.nonzero(link[:, None] - link[None] >= 2)
        out["self_links"] = min(out["self_links"],
                                float((segment_distance(a[:, i], b[:, i], a[:, j], b[:, j]) - r[i] - r[j]).min()))
        T7 = menagerie_frames(q)["link7"]

        gc, gR, gflat, gfs = _on_flange(T7, grip_flange)
        nb = len(gfs)
        out["table"] = min(out["table"], float((box_corners(*gflat)[..., 2].min(axis=1) - table_z).min()))
        out["gripper_links"] = min(out["gripper_links"], _vs_links(pts, rr, link, gc, gR, gfs, 6))
        hflat = {}
        for name, hb in held.items():
            hc, hR, hflat[name], hfs = _on_flange(T7, hb)
            low = box_corners(*hflat[name])[..., 2].min(axis=1) - table_z + HELD_TABLE_ALLOW_M
            out["table"] = min(out["table"], float(low.min()))
            out["held_links"] = min(out["held_links"], _vs_links(pts, rr, link, hc, hR, hfs, 7))
        flat_pts = pts[:, arm].reshape(-1, 3)
        flat_r = rr[:, arm].reshape(-1)
        for name, S in sets.items():
            if len(S["arm"][0]):
                d = _box_point_dist(flat_pts, S["arm"]) - flat_r[:, None]
                out[f"{name}:arm"] = min(out[f"{name}:arm"], float(d.min()))
            if len(S["grip"][0]):
                g = _overlap_depth(gflat, S["grip"])                              # (k * nb, b)
                if S.get("target_palm_only") is not None:               # the target: fingers may reach round it
                    fingers = np.isin(np.arange(len(g)) % nb, (1, 4))
                    key = f"{name}:fingers_on_own_target"
                    out[key] = min(out.get(key, np.inf), float(g[fingers, S["target_palm_only"]].min()))
                    g[fingers, S["target_palm_only"]] = np.inf
                out[f"{name}:gripper"] = min(out[f"{name}:gripper"], float(g.min()))
            h = hflat.get(name, hflat.get("detected"))
            if h is not None and len(S["held"][0]):
                g = _overlap_depth(h, S["held"])
                if held_allow is not None and name in held_allow:
                    g = g - np.minimum(held_allow[name][None], 0.0)             # no deeper than at rest
                out[f"{name}:held"] = min(out[f"{name}:held"], float(g.min()))
    return out


#: the gripper's boxes (``envelope.gripper_boxes_grasp``'s order): which part each is
GRIP_PARTS = ("housing", "finger", "outer_knuckle", "inner_knuckle", "finger", "outer_knuckle", "inner_knuckle")
#: how far outside a box the real-mesh check measures the gap (metres; farther: -inf)
MESH_NEAR_M = 0.010
#: the real mesh's sample spacing: the mesh subdivided until no edge is longer (metres), its vertices the points
MESH_EDGE_M = 0.0015


class SceneMeshes:
    """The true meshes of a synthetic dataset's scenes, regenerated from the dataset's pipeline
    (``make_scene(catalogue, its source, its seed, scene index)``, as the physics replay does),
    each checked against the stored ground-truth poses (``gt_objects/table_from_obj``)."""

    def __init__(self, reader):
        raw = json.loads(reader.root_attrs["pipeline"])
        if raw.get("source", {}).get("kind") != "synth":
            raise ValueError(f"{reader.root}: the real-mesh audit needs a synthetic dataset (source.kind: synth), "
                             f"got {raw.get('source', {}).get('kind')!r}")
        from goalgrasp_data.synth.catalogue import load_catalogue
        from goalgrasp_data.synth.source import synth_config_of

        self.cfg, self.seed, self.cat = synth_config_of(raw["source"]), int(raw["seed"]), load_catalogue()

    def points_base(self, attrs: dict, a: dict, T_bt: np.ndarray, edge: float = MESH_EDGE_M) -> list[np.ndarray]:
        """Per ground-truth object (the order of ``gt_objects/*``): its mesh's surface points (m, 3),
        base frame, metres (``T_bt`` = base_from_table), the mesh subdivided until no edge is longer
        than ``edge`` (every surface point within ``edge`` of a sample)."""
        import trimesh.remesh
        from goalgrasp_data.synth.compose import make_scene

        scene, meshes = make_scene(self.cat, self.cfg, self.seed, int(attrs["index"]))
        objs = scene.gt.objects
        T_store = np.asarray(a["gt_objects/table_from_obj"], float)
        T_new = np.array([o.table_from_obj for o in objs]).reshape(-1, 4, 4)
        if T_new.shape != T_store.shape or np.abs(T_new - T_store).max() > 1e-6:
            raise ValueError(f"scene {attrs['scene_id']}: the regenerated scene's object poses differ from "
                             "gt_objects/table_from_obj (another catalogue or generator than the dataset's)")
        out = []
        for o in objs:
            m = meshes[o.mesh]
            v, _ = trimesh.remesh.subdivide_to_size(np.asarray(m.vertices, float), np.asarray(m.faces), edge,
                                                    max_iter=20)
            T = T_bt @ o.table_from_obj
            out.append(v @ T[:3, :3].T + T[:3, 3])
        return out


def mesh_leg(Q, grip_flange, tree, points) -> dict:
    """The deepest reach of the gripper's boxes (``grip_flange``, Menagerie's link7 frame) into a
    true mesh over configurations ``Q`` (k, 7): ``points`` (m, 3) its surface samples, base frame,
    ``tree`` their ``scipy.spatial.cKDTree``. Depth of a sample in a box: how far inside the box's
    nearest face it lies (metres, > 0 inside), outside it minus its distance to the box (down to
    ``MESH_NEAR_M``). Returns {depth: the largest (-inf: no sample within ``MESH_NEAR_M`` of any
    box), part: that box's part (``GRIP_PARTS``), sample: that configuration's index, last: the
    depth at the last configuration}."""
    from test_xarm_audit import menagerie_frames

    best = {"depth": -np.inf, "part": None, "sample": None, "last": -np.inf}
    for a0 in range(0, len(Q), CHUNK):
        q = Q[a0:a0 + CHUNK]
        gc, gR, (c, s, R), gfs = _on_flange(menagerie_frames(q)["link7"], grip_flange)
        near = tree.query_ball_point(c, 0.5 * np.linalg.norm(s, axis=1) + MESH_NEAR_M)
        n = np.fromiter((len(x) for x in near), int, len(near))
        if not n.sum():
            continue
        bi = np.repeat(np.arange(len(c)), n)
        pi = np.concatenate([np.asarray(x, int) for x in near if len(x)])
        loc = np.einsum("nji,nj->ni", R[bi], points[pi] - c[bi])
        e = np.abs(loc) - 0.5 * s[bi]                                   # > 0: outside along that axis
        dep = np.where((e <= 0).all(axis=1), -e.max(axis=1), -np.linalg.norm(np.maximum(e, 0), axis=1))
        dep[dep < -MESH_NEAR_M] = -np.inf                               # the query ball reaches farther
        per_box = np.full(len(c), -np.inf)
        np.maximum.at(per_box, bi, dep)
        k = int(per_box.argmax())
        if per_box[k] > best["depth"]:
            best.update(depth=float(per_box[k]), part=GRIP_PARTS[k % len(gfs)], sample=a0 + k // len(gfs))
        if a0 + len(q) == len(Q):
            best["last"] = float(per_box[-len(gfs):].max())
    return best


def _walk(q_path, spacing):
    from test_xarm_audit import _walk as walk

    return walk(np.asarray(q_path, float), spacing)


def _to_flange(q, boxes):
    from test_xarm_audit import _to_flange as tf

    return tf(np.asarray(q, float), boxes)


def walk_audit(report: dict, dataset: str | Path, spacing: float = 0.005, fine: float = 0.001,
               progress: bool = False, scenes: list[str] | None = None, real_mesh: bool | None = None) -> dict:
    """The independent re-walk (module docstring) of every executable grasp of ``report`` on
    ``dataset`` (the one it checked; only the scenes ``scenes`` where given). Returns counts of
    grasps with any contact per obstacle set and part and in all, the smallest distance of each
    (mm), the worst grasps, the ids of the grasps with a contact per set, and the executable
    grasps on phantom targets (no ground-truth object, or not its object's most confident
    detection). ``real_mesh`` (default: where the dataset is synthetic and stores its ground
    truth): the open gripper's boxes, on the way there and the approach down to the grasp pose
    before closing, against the target's true mesh (``SceneMeshes``, ``mesh_leg``), under
    ``real_target_mesh``."""
    from scipy.spatial import cKDTree

    from goalgrasp_data.dataset.reader import DatasetReader
    from goalgrasp_data.xarm.checks import CheckConfig, _gripper_boxes_base
    from goalgrasp_data.xarm.report import default_base_from_table
    from goalgrasp_data.xarm.world import WorldConfig, room_boxes

    cfg = {**CheckConfig().__dict__, **report.get("config", {})}
    B_file = report.get("base_from_cam")
    r = DatasetReader(dataset)
    per = Counter()
    worst: dict[str, float] = {}
    worst_id: dict[str, str] = {}
    n_exec = n_walked = 0
    phantom_exec = Counter()
    overlap_rest = 0
    exec_ids = []
    ids: dict[str, list[str]] = {}
    fingers_cat = Counter()
    if real_mesh is None:
        real_mesh = json.loads(r.root_attrs.get("pipeline", "{}")).get("source", {}).get("kind") == "synth"
    sm = SceneMeshes(r) if real_mesh else None
    mesh_all = []
    try:
        for s in report["scenes"]:
            recs = [g for g in s["grasps"] if g["ok"]]
            if not recs or (scenes and s["scene_id"] not in scenes):
                continue
            attrs, a = r.scene(s["scene_id"])
            T_tc = np.asarray(a["camera/table_from_cam"], float)
            B = np.asarray(B_file, float) if B_file is not None else default_base_from_table() @ T_tc
            T_bt = B @ np.linalg.inv(T_tc)
            tz = float(T_bt[2, 3])
            det = _boxes_base(a["objects/box_center"], a["objects/box_size"], a["objects/box_R"], T_bt)
            has_gt = "gt_objects/box_center" in a
            gt = _boxes_base(a["gt_objects/box_center"], a["gt_objects/box_size"], a["gt_objects/box_R"], T_bt) \
                if has_gt else None
            gidx = np.asarray(a["objects/gt_index"]) if "objects/gt_index" in a else np.full(len(det[0]), -1)
            conf = np.asarray(a["objects/confidence"], float)
            room = room_boxes(B, T_bt, WorldConfig())
            if sm is not None:
                if not has_gt:
                    raise ValueError(f"{dataset}: scene {s['scene_id']} stores no gt_objects (the real-mesh audit "
                                     "needs the ground truth; pass real_mesh=False)")
                mpts = sm.points_base(attrs, a, T_bt)
                trees = {}
            rm = (np.array([x[1] for x in room]).reshape(-1, 3), np.array([x[2] for x in room]).reshape(-1, 3),
                  np.array([x[3] for x in room]).reshape(-1, 3, 3))
            for g in recs:                             # per grasp: each has its own paths and world
                n_exec += 1
                exec_ids.append(g["id"])
                j, row = int(g["object_index"]), int(g["grasp"])
                gt_j = int(gidx[j]) if j < len(gidx) else -1
                best = gt_j >= 0 and conf[j] >= conf[gidx == gt_j].max()
                if has_gt and gt_j < 0:
                    phantom_exec["no_ground_truth_object"] += 1
                elif has_gt and not best:
                    phantom_exec["not_its_objects_most_confident_detection"] += 1
                G = B @ np.asarray(a["grasps/pose"][row], float)
                w, d = float(a["grasps/width"][row]), float(a["grasps/depth"][row])
                W = np.asarray(g["trajectory"], float)
                there = np.asarray((g.get("transfer") or {}).get("path") or [W[0]], float)
                back = np.asarray((g.get("held") or {}).get("path") or [W[0]], float)
                w_app = min(w + cfg["open_extra_m"], 0.084)
                pre = G.copy()
                pre[:3, 3] -= G[:3, 0] * cfg["pregrasp_m"]
                open_pre = _gripper_boxes_base(pre[None], np.array([w_app]), np.array([d]), None)
                grip_open = _to_flange(W[0], tuple(x[0] for x in open_pre))
                closed = _gripper_boxes_base(G[None], np.array([w]), np.array([d]), None)
                grip_closed = _to_flange(W[-1], tuple(x[0] for x in closed))
                sets_there, sets_app, sets_back, allow = {}, {}, {}, {}
                held = {}
                for name, boxes, tgt in (("detected", det, j), ("gt", gt, gt_j)):
                    if boxes is None:
                        continue
                    nb = len(boxes[0])
                    others = np.arange(nb) != tgt
                    tbox = _sel(boxes, [tgt]) if tgt >= 0 else _sel(det, [j])
                    held[name] = _to_flange(W[-1], tbox)
                    allow[name] = _overlap_depth(tbox, _sel(boxes, others))[0]
                    sets_there[name] = {"arm": boxes, "grip": boxes, "held": boxes}
                    sets_app[name] = {"arm": boxes, "grip": boxes, "held": _sel(boxes, others),
                                      "target_palm_only": tgt if tgt >= 0 else None}
                    sets_back[name] = {"arm": _sel(boxes, others), "grip": _sel(boxes, others),
                                       "held": _sel(boxes, others)}
                    overlap_rest += int((allow[name] < 0).sum())
                for S in (sets_there, sets_app, sets_back):
                    S["room"] = {"arm": rm, "grip": rm, "held": rm}
                Qs = {"there": _walk(there, spacing), "app": _walk(W, fine), "ret": _walk(W[::-1], fine),
                      "back": _walk(back, spacing)}
                n_walked += sum(len(x) for x in Qs.values())
                if sm is not None and gt_j >= 0:         # the open hand vs the target's true mesh
                    if gt_j not in trees:
                        trees[gt_j] = cKDTree(mpts[gt_j])
                    there_m = mesh_leg(Qs["there"], grip_open, trees[gt_j], mpts[gt_j])
                    app_m = mesh_leg(Qs["app"], grip_open, trees[gt_j], mpts[gt_j])
                    leg, mb = max((("transfer", there_m), ("approach", app_m)), key=lambda x: x[1]["depth"])
                    row = {"id": g["id"], "category": g["category"], "depth_mm": round(1000 * mb["depth"], 2),
                           "part": mb["part"], "leg": leg,
                           "at_grasp_open_mm": round(1000 * app_m["last"], 2) if app_m["last"] > -np.inf else None,
                           "approach_fraction": round(mb["sample"] / max(len(Qs["app"]) - 1, 1), 3)
                           if leg == "approach" else None,
                           "fingers_in_own_box": False}
                    if mb["depth"] == -np.inf:
                        row["depth_mm"] = None                 # nothing within MESH_NEAR_M
                    mesh_all.append(row)
                m = Counter()
                back_sets = {**{nm: sets_back[nm] for nm in held}, "room": sets_back["room"]}
                res = [walk_leg(Qs["there"], tz, sets_there, grip_open),
                       walk_leg(Qs["app"], tz, sets_app, grip_open),
                       walk_leg(Qs["ret"], tz, back_sets, grip_closed, held, allow),
                       walk_leg(Qs["back"], tz, back_sets, grip_closed, held, allow)]
                for rr in res:
                    for k, v in rr.items():
                        m[k] = min(m.get(k, np.inf), v)
                hit = set()
                for k, v in m.items():
                    if v < np.inf:
                        worst[k] = min(worst.get(k, np.inf), v)
                        if worst[k] == v:
                            worst_id[k] = g["id"]
                    if v < 0:
                        per[k] += 1
                        if k.endswith("fingers_on_own_target"):        # apart: a box holds a cavity
                            fingers_cat[f"{k.split(':')[0]}:{g['category']}"] += 1
                            if k == "gt:fingers_on_own_target" and mesh_all and mesh_all[-1]["id"] == g["id"]:
                                mesh_all[-1]["fingers_in_own_box"] = True
                            continue
                        hit.add(k.split(":")[0] if ":" in k else "robot")
                for h in hit:
                    per[f"any:{h}"] += 1
                    ids.setdefault(h, []).append(g["id"])
                per["any:any"] += bool(hit)
                if progress:
                    print(f"{n_exec} {g['id']} {sorted(hit)}", file=sys.stderr)
    finally:
        r.close()
    keys = sorted(worst)
    mesh_out = None
    if sm is not None:
        hits = [x for x in mesh_all if (x["depth_mm"] or -np.inf) > 0]
        near = [x for x in mesh_all if x["depth_mm"] is not None]
        closest = max(near, key=lambda x: x["depth_mm"], default=None)
        mesh_out = {"grasps_checked": len(mesh_all), "sample_edge_mm": 1000 * MESH_EDGE_M,
                    "grasps_entering": len(hits),
                    "grasps_entering_over_1mm": sum(x["depth_mm"] > 1 for x in hits),
                    "per_part": dict(Counter(x["part"] for x in hits)),
                    "per_category": dict(Counter(x["category"] for x in hits)),
                    "at_grasp_open": sum((x["at_grasp_open_mm"] or -1) > 0 for x in hits),
                    "max_depth_mm": max((x["depth_mm"] for x in hits), default=0.0),
                    f"within_{1000 * MESH_NEAR_M:.0f}_mm": len(near),
                    "closest": closest,
                    "closest_per_category_mm": {c: max(x["depth_mm"] for x in near if x["category"] == c)
                                                for c in sorted({x["category"] for x in near})},
                    "fingers_in_own_box": sum(x["fingers_in_own_box"] for x in mesh_all),
                    "fingers_in_own_box_entering_mesh": sum(x["fingers_in_own_box"] for x in hits),
                    "entering": sorted(hits, key=lambda x: -x["depth_mm"])}
    robot_keys = ("table", "self_links", "gripper_links", "held_links")
    return {"schema_version": report.get("schema_version"), "executable": n_exec, "configurations": n_walked,
            "spacing_mm": 1000 * spacing, "fine_mm": 1000 * fine,
            "grasps_with_contact": {"detected boxes": per["any:detected"] + 0, "ground-truth boxes": per["any:gt"],
                                    "camera and stand": per["any:room"],
                                    "robot itself / table": per["any:robot"], "any": per["any:any"]},
            "contact_ids": ids,
            "per_check": {k: {"grasps_with_contact": per[k], "min_distance_mm": round(1000 * worst[k], 2),
                              "worst": worst_id.get(k)} for k in keys},
            "robot_checks": list(robot_keys),
            "phantom_targets_executable": dict(phantom_exec),
            "fingers_on_own_target_per_category": dict(fingers_cat),
            "neighbour_overlaps_at_rest_excepted": overlap_rest,
            **({"real_target_mesh": mesh_out} if mesh_out is not None else {})}


def per_reason_table(before: dict, after: dict) -> list[tuple[str, int, int]]:
    """(reason, count before, count after) from two reports' summaries, the union of reasons."""
    b, a = before["summary"]["per_reason"], after["summary"]["per_reason"]
    rows = [("executable", before["summary"]["ok"], after["summary"]["ok"]),
            ("checked", before["summary"]["grasps"], after["summary"]["grasps"])]
    for k in list(dict.fromkeys([*b, *a])):
        rows.append((k, int(b.get(k, 0)), int(a.get(k, 0))))
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("report")
    ap.add_argument("--substeps", type=int, default=20)
    ap.add_argument("--threshold", type=float, default=0.35)
    ap.add_argument("--dataset", default=None, help="the dataset the report checked: run the independent re-walk")
    ap.add_argument("--spacing", type=float, default=0.005, help="TCP spacing of the transfer walk, metres")
    ap.add_argument("--fine", type=float, default=0.001, help="TCP spacing on the approach and retreat, metres")
    ap.add_argument("--before", default=None, help="another report of the same dataset: the per-reason table")
    ap.add_argument("--progress", action="store_true")
    ap.add_argument("--scenes", nargs="*", default=None, help="walk only these scene ids")
    ap.add_argument("--no-real-mesh", action="store_true",
                    help="skip the open hand vs the target's true mesh (synthetic datasets)")
    args = ap.parse_args()
    rep = json.loads(Path(args.report).read_text())
    out = {"approach": audit(rep, args.substeps, args.threshold)}
    if args.dataset:
        out["walk"] = walk_audit(rep, args.dataset, args.spacing, args.fine, args.progress, args.scenes,
                                 real_mesh=False if args.no_real_mesh else None)
    if args.before:
        out["per_reason"] = per_reason_table(json.loads(Path(args.before).read_text()), rep)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
