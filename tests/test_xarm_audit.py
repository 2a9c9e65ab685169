"""An independent audit of the xArm checks: MuJoCo Menagerie's kinematics (parsed from the
trimmed ``tests/data/xarm/xarm7_menagerie_kinematics.xml``, not our DH table) and the link
capsules in Menagerie's body frames (``xarm7_envelope_capsules.json``) re-walk every move of
the executable grasps of a synthetic scene as replay-xarm sends them (joint-space linear
between the planned configurations), at <= 5 mm TCP spacing (1 mm on the approach and the
retreat), and find no contact: arm vs table (not the base links), arm vs boxes, gripper vs
boxes, held object vs links and neighbours, link vs link. The same walk on a small RCV set
(``benchmarks/audit_xarm_paths.py``'s ``walk_audit``) against the detected and the ground-truth
boxes, the camera and its stand; a camera in the swept volume refuses the paths through it.
Frames: base (z up), metres."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import yaml

from goalgrasp_data.geometry.box3d import boxes_overlap, point_box_distance
from goalgrasp_data.grasp.gripper import GripperSpec
from goalgrasp_data.xarm import checks as C
from goalgrasp_data.xarm.model import Q_READY, fk_tcp

DATA = Path(__file__).parent / "data" / "xarm"


def _quat(q):
    w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _chain():
    """Menagerie's arm chain: [(body name, parent_from_body (4, 4), has a hinge about z)]."""
    b = ET.parse(DATA / "xarm7_menagerie_kinematics.xml").getroot().find("worldbody/body")
    out = []
    while b is not None:
        T = np.eye(4)
        T[:3, 3] = [float(v) for v in b.get("pos", "0 0 0").split()]
        T[:3, :3] = _quat([float(v) for v in b.get("quat", "1 0 0 0").split()])
        out.append((b.get("name"), T, b.find("joint") is not None and b.get("name").startswith("link")))
        nxt = [c for c in b.findall("body") if c.get("name").startswith("link") or c.get("name") == "xarm_gripper_base_link"]
        b = nxt[0] if nxt else None
    return out


CHAIN = _chain()


def menagerie_frames(q: np.ndarray) -> dict[str, np.ndarray]:
    """World-from-body (n, 4, 4) of each Menagerie body for joint vectors q (n, 7) radians, in
    our base frame (Menagerie's ``link_base``; its 120 mm pedestal left out)."""
    q = np.atleast_2d(q)
    T = np.tile(np.eye(4), (len(q), 1, 1))
    out, k = {}, 0
    for i, (name, Tb, hinge) in enumerate(CHAIN):
        T = T @ (np.eye(4) if i == 0 else Tb)
        if hinge:
            c, s = np.cos(q[:, k]), np.sin(q[:, k])
            Rz = np.tile(np.eye(4), (len(q), 1, 1))
            Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1] = c, -s, s, c
            T = T @ Rz
            k += 1
        out[name] = T
    return out


CAPS = json.loads((DATA / "xarm7_envelope_capsules.json").read_text())["capsules"]
ORDER = ["link_base"] + [f"link{k}" for k in range(1, 8)]


def capsules(q):
    """Capsule ends a, b (n, K, 3) world, radii (K,), link index (K,) for configurations q (n, 7)."""
    Fm = menagerie_frames(q)
    a = np.stack([Fm[c["body"]][:, :3, :3] @ c["a"] + Fm[c["body"]][:, :3, 3] for c in CAPS], 1)
    b = np.stack([Fm[c["body"]][:, :3, :3] @ c["b"] + Fm[c["body"]][:, :3, 3] for c in CAPS], 1)
    return a, b, np.array([c["r"] for c in CAPS]), np.array([ORDER.index(c["body"]) for c in CAPS])


def segment_distance(p1, q1, p2, q2):
    """Closest distance (...) between segments p1-q1 and p2-q2 (..., 3), closed form (Ericson,
    Real-Time Collision Detection 5.1.9), clamping each parameter to [0, 1]."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a, e, f = (d1 * d1).sum(-1), (d2 * d2).sum(-1), (d2 * r).sum(-1)
    c, b = (d1 * r).sum(-1), (d1 * d2).sum(-1)
    den = a * e - b * b
    s = np.where(den > 1e-15, np.clip((b * f - c * e) / np.maximum(den, 1e-15), 0, 1), 0.0)
    t = np.where(e > 1e-15, (b * s + f) / np.maximum(e, 1e-15), 0.0)
    s = np.where(t < 0, np.where(a > 1e-15, np.clip(-c / np.maximum(a, 1e-15), 0, 1), 0.0),
                 np.where(t > 1, np.where(a > 1e-15, np.clip((b - c) / np.maximum(a, 1e-15), 0, 1), 0.0), s))
    t = np.clip(t, 0, 1)
    return np.linalg.norm(p1 + s[..., None] * d1 - (p2 + t[..., None] * d2), axis=-1)


def _seg_points(a, b, step=0.002):
    """Points (n, K, P, 3) along each capsule's axis, at most ``step`` apart."""
    P = int(np.ceil(np.linalg.norm(b - a, axis=-1).max() / step)) + 1
    t = np.linspace(0, 1, P)
    return a[..., None, :] + t[:, None] * (b - a)[..., None, :]


def test_our_fk_agrees_with_menagerie():
    rng = np.random.default_rng(0)
    q = rng.uniform(-3, 3, (200, 7))
    Fm = menagerie_frames(q)
    site = np.eye(4)
    site[2, 3] = 0.172                                          # Menagerie's link_tcp site
    T_men = Fm["xarm_gripper_base_link"] @ site
    T_ours = fk_tcp(q)
    assert np.abs(T_men[:, :3, 3] - T_ours[:, :3, 3]).max() < 1e-9
    assert np.abs(T_men[:, :3, 2] - T_ours[:, :3, 2]).max() < 1e-9     # the approach axis
    assert np.abs(T_men[:, :3, :2] + T_ours[:, :3, :2]).max() < 1e-9   # x, y: the gripper's 180 degree roll


def test_envelope_spheres_cover_the_menagerie_frame_capsules():
    """The checks' spheres (our DH frames) contain every point of the audit's capsules (Menagerie
    frames) at random configurations: points on each capsule's surface lie in some sphere."""
    rng = np.random.default_rng(1)
    q = rng.uniform(-2.5, 2.5, (30, 7))
    a, b, r, _ = capsules(q)
    S = C.link_spheres(q)                                                   # (n, N, 3)
    u = rng.normal(size=(len(q), len(r), 200, 3))
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    t = rng.uniform(0, 1, (len(q), len(r), 200, 1))
    p = a[:, :, None] + t * (b - a)[:, :, None] + u * r[None, :, None, None]
    d = np.linalg.norm(p.reshape(len(q), -1, 1, 3) - S[:, None], axis=-1) - C.SPHERE_R
    assert d.min(axis=2).max() <= 1e-6


def _walk(q_path, spacing):
    """Configurations along the joint-linear moves between consecutive rows of q_path (k, 7),
    each move sampled so the TCP moves at most ``spacing`` metres between samples (checked)."""
    out = []
    for qa, qb in zip(q_path[:-1], q_path[1:], strict=True):
        n = 2
        while True:
            Q = qa + np.linspace(0, 1, n)[:, None] * (qb - qa)
            if np.linalg.norm(np.diff(fk_tcp(Q)[:, :3, 3], axis=0), axis=1).max() <= spacing or n > 4000:
                break
            n *= 2
        out.append(Q)
    return np.concatenate(out)


def _contacts(Q, boxes, table_z, grip_flange, held_flange):
    """Smallest distances over configurations Q (k, 7) of: arm capsules (links 2-7) to the table,
    arm capsules to the boxes, link pairs two apart; and overlaps of the gripper's boxes and the
    held object's box (flange frame, riding on Menagerie's link7) with the boxes and the links."""
    a, b, r, link = capsules(Q)
    pts = _seg_points(a, b)                                               # (k, K, P, 3)
    res = {"table": (pts[..., 2] - table_z - r[None, :, None])[:, link >= 2].min()}
    bc, bs, bR = boxes
    res["arm_boxes"] = np.inf
    if len(bc):
        d = point_box_distance(pts.reshape(-1, 3), bc, bs, bR).reshape(pts.shape[:3] + (-1,))
        res["arm_boxes"] = (d - r[None, :, None, None]).min()
    i, j = np.nonzero(link[:, None] - link[None] >= 2)
    res["link_link"] = (segment_distance(a[:, i], b[:, i], a[:, j], b[:, j]) - r[i] - r[j]).min()
    T7 = menagerie_frames(Q)["link7"]
    for name, (fc, fs, fR), upto in (("gripper", grip_flange, 6), ("held", held_flange, 7)):
        if fc is None:
            continue
        c = T7[:, None, :3, 3] + np.einsum("kij,bj->kbi", T7[:, :3, :3], fc)
        R = np.einsum("kij,bjl->kbil", T7[:, :3, :3], fR)
        flat = (c.reshape(-1, 3), np.tile(fs, (len(Q), 1)), R.reshape(-1, 3, 3))
        res[name + "_boxes"] = bool(len(bc) and boxes_overlap(flat, boxes).any())
        use = link < upto
        P = pts[:, use].reshape(len(Q), -1, 3)
        rr = np.repeat(r[use], pts.shape[2])
        loc = np.einsum("kbji,kpbj->kpbi", R, P[:, :, None] - c[:, None])
        dist = np.linalg.norm(np.maximum(np.abs(loc) - 0.5 * fs[None, None], 0), axis=-1) - rr[None, :, None]
        res[name + "_links"] = dist.min()
    return res


def _to_flange(q, boxes):
    """Boxes (base frame) as boxes in Menagerie's link7 frame at configuration q (7,)."""
    T7 = menagerie_frames(q[None])["link7"][0]
    c, s, R = boxes
    return (c - T7[:3, 3]) @ T7[:3, :3], s, np.einsum("ji,bjl->bil", T7[:3, :3], R)


def test_executable_paths_touch_nothing_in_the_independent_model():
    """A target box among three neighbours: the plans of (up to five) executable grasps (ready -> [via ->]
    pre-grasp -> approach -> grasp, retreat -> pre-grasp -> [via ->] ready with the object)
    walked at <= 5 mm (1 mm on the approach and retreat) touches nothing."""
    def box(c, s, yaw=0.0):
        cz, sz = np.cos(yaw), np.sin(yaw)
        return np.array(c, float), np.array(s, float), np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1.0]])

    objs = [box([0.45, 0.0, 0.04], [0.05, 0.06, 0.08]), box([0.45, 0.13, 0.05], [0.06, 0.06, 0.10], 0.3),
            box([0.56, -0.06, 0.03], [0.08, 0.05, 0.06], -0.4), box([0.33, -0.1, 0.06], [0.05, 0.05, 0.12])]
    oc, os_, oR = (np.stack(x) for x in zip(*objs, strict=True))
    grasps = []
    for yaw in np.deg2rad(np.arange(0, 180, 30)):                          # top-down, the closing axis turning
        G = np.eye(4)
        G[:3, 0] = [0, 0, -1]
        G[:3, 1] = [np.cos(yaw), np.sin(yaw), 0]
        G[:3, 2] = np.cross(G[:3, 0], G[:3, 1])
        G[:3, 3] = [0.45, 0.0, 0.08]
        grasps.append(G)
    for ang in np.deg2rad([150, 180, 210]):                                # from the side, towards the target
        X = np.array([-np.cos(ang), -np.sin(ang), 0.0])
        G = np.eye(4)
        G[:3, 0], G[:3, 1] = X, [0, 0, 1.0]
        G[:3, 2] = np.cross(X, G[:3, 1])
        G[:3, 3] = [0.45, 0.0, 0.04] - X * 0.025
        grasps.append(G)
    G = np.stack(grasps)
    n = len(G)
    w, d = np.full(n, 0.05), np.full(n, 0.02)
    tb = tuple(np.repeat(x[None], n, 0) for x in objs[0])
    res = C.check_grasps(G, w, d, tb, (oc, os_, oR), table_z=0.0, obstacle_mask=np.tile([False, True, True, True], (n, 1)))
    ok = np.flatnonzero(res["reasons"] == 0)
    assert len(ok) >= 3, [C.reason_names(int(b)) for b in res["reasons"]]
    cfg = C.CheckConfig()
    others = (oc[1:], os_[1:], oR[1:])
    walked = 0
    for g in ok[:5]:                                                       # a handful of grasps, each a few moves
        traj = res["trajectory"][g]
        there = [Q_READY] + ([res["transfer_via"][g]] if np.isfinite(res["transfer_via"][g]).all() else []) + [traj[0]]
        back = [traj[0]] + ([res["held_via"][g]] if np.isfinite(res["held_via"][g]).all() else []) + [Q_READY]
        w_app = min(w[g] + cfg.open_extra_m, 0.084)
        at_pre = C._gripper_boxes_base(_shift(G[g], -cfg.pregrasp_m)[None], np.array([w_app]), d[g:g + 1], GripperSpec())
        grip_open = _to_flange(traj[0], tuple(x[0] for x in at_pre))
        held = _to_flange(traj[-1], tuple(x[None] for x in objs[0]))
        everything = (oc, os_, oR)                                         # the target too, before the grasp
        legs = [(_walk(np.array(there), 0.005), everything, None),
                (_walk(traj, 0.001), others, None),
                (_walk(traj[::-1], 0.001), others, held),
                (_walk(np.array(back), 0.005), others, held)]
        for Q, boxes, h in legs:
            m = _contacts(Q, boxes, 0.0, grip_open, h if h is not None else (None, None, None))
            walked += len(Q)
            assert m["table"] > 0 and m["arm_boxes"] > 0 and m["link_link"] > 0, (g, m)
            assert not m["gripper_boxes"] and m["gripper_links"] > 0, (g, m)
            if h is not None:
                assert m["held_links"] > 0 and not m["held_boxes"], (g, m)
    assert walked > 100


def _shift(G, s):
    """The grasp pose G (4, 4) moved s metres along its approach (X)."""
    out = np.array(G, float)
    out[:3, 3] += out[:3, 0] * s
    return out


def test_segment_distance_matches_dense_sampling():
    rng = np.random.default_rng(2)
    p1, q1, p2, q2 = (rng.normal(size=(100, 3)) * 0.1 for _ in range(4))
    t = np.linspace(0, 1, 801)
    A = p1[:, None] + t[:, None] * (q1 - p1)[:, None]
    B = p2[:, None] + t[:, None] * (q2 - p2)[:, None]
    dense = np.concatenate([np.linalg.norm(A[k:k + 10, :, None] - B[k:k + 10, None], axis=-1).min(axis=(1, 2))
                            for k in range(0, len(A), 10)])       # 10 pairs at a time: 150 MB, not 4.6 GB
    d = segment_distance(p1, q1, p2, q2)
    assert (d <= dense + 1e-12).all() and (dense - d).max() < 5e-4


# --- the audit on real scenes, and the camera in the room --------------------------------------

def _audit_module():
    """``benchmarks/audit_xarm_paths.py``: the re-walk of a report on its dataset, this model."""
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "audit_xarm_paths.py"
    spec = importlib.util.spec_from_file_location("audit_xarm_paths", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def rcv_set(tmp_path_factory):
    """Two synthetic scenes (two and three objects) with the shipped RCV model's boxes and the
    ground-truth boxes stored, checked by check-xarm's own path (6 grasps per object: 15 of 18
    executable)."""
    from goalgrasp_data.dataset.pipeline import load_pipeline
    from goalgrasp_data.dataset.runner import build_dataset
    from goalgrasp_data.xarm.report import check_dataset

    base = tmp_path_factory.mktemp("xarm_audit")
    raw = {"schema_version": "1.0", "name": "audit", "seed": 0,
           "source": {"kind": "synth", "scenes": 2, "mix": {"single": 1, "multi": 1}, "multi_objects": [2, 2]},
           "boxes": "rcv", "store": {"shard_mb": 50, "rejected": False, "gt_boxes": True, "images": True}}
    (base / "p.yaml").write_text(yaml.safe_dump(raw))
    build_dataset(load_pipeline(base / "p.yaml"), base / "ds", progress=False)
    return base / "ds", check_dataset(base / "ds", 2, max_per_object=6, progress=False)


@pytest.fixture(scope="module")
def rcv_walk(rcv_set):
    """The independent re-walk of the RCV set's report, the real-mesh check included."""
    ds, rep = rcv_set
    return _audit_module().walk_audit(rep, ds)


def test_every_executable_path_of_an_rcv_set_touches_neither_detected_nor_true_boxes(rcv_set, rcv_walk):
    """check-xarm's executable grasps on RCV boxes, re-walked (<= 5 mm, 1 mm on the approach and
    retreat) by the independent model: no contact with the detected boxes, the ground-truth boxes
    of the same scenes, the camera and its stand, the table or the robot itself; no executable
    grasp on a detection that is no object's most confident one."""
    ds, rep = rcv_set
    walk = rcv_walk
    assert walk["executable"] >= 10, rep["summary"]
    assert walk["grasps_with_contact"] == {"detected boxes": 0, "ground-truth boxes": 0, "camera and stand": 0,
                                           "robot itself / table": 0, "any": 0}, walk["per_check"]
    assert walk["contact_ids"] == {}
    assert walk["phantom_targets_executable"] == {}
    assert {"gt:gripper", "gt:held", "gt:arm", "room:arm", "table", "self_links"} <= set(walk["per_check"])


def test_no_open_hand_enters_its_targets_true_mesh_before_closing(rcv_set, rcv_walk):
    """Every executable grasp's open gripper (all seven boxes: housing, knuckles, fingers), on the
    way there and down the approach to the grasp pose before closing, against the target's true
    mesh (regenerated from the dataset's pipeline, sampled at <= 1.5 mm): no sample inside any box.
    The check is not blind: the same mesh moved so that one sample lies at a finger box's centre
    (put there by our grasp-frame boxes, found by the walk through Menagerie's flange) is that
    box's half-thickness deep in it, and the regenerated mesh lies in its ground-truth box."""
    from scipy.spatial import cKDTree

    from goalgrasp_data.dataset.reader import DatasetReader
    from goalgrasp_data.xarm.report import default_base_from_table

    A = _audit_module()
    ds, rep = rcv_set
    m = rcv_walk["real_target_mesh"]
    assert m["grasps_checked"] == rcv_walk["executable"] >= 10
    assert m["grasps_entering"] == 0 and m["entering"] == [], m["entering"]
    s = next(x for x in rep["scenes"] if any(g["ok"] for g in x["grasps"]))
    g = next(g for g in s["grasps"] if g["ok"])
    r = DatasetReader(ds)
    try:
        attrs, a = r.scene(s["scene_id"])
        T_tc = np.asarray(a["camera/table_from_cam"], float)
        B = default_base_from_table() @ T_tc                # base_from_cam, as check-xarm placed it
        T_bt = B @ np.linalg.inv(T_tc)
        pts = A.SceneMeshes(r).points_base(attrs, a, T_bt)
    finally:
        r.close()
    k = int(a["objects/gt_index"][g["object_index"]])
    gt = A._boxes_base(a["gt_objects/box_center"][k], a["gt_objects/box_size"][k], a["gt_objects/box_R"][k], T_bt)
    assert (point_box_distance(pts[k], *gt) < 1e-6).all()
    row = int(g["grasp"])
    G = B @ np.asarray(a["grasps/pose"][row], float)
    w, d = float(a["grasps/width"][row]), float(a["grasps/depth"][row])
    q = np.asarray(g["trajectory"], float)[-1:]
    boxes = tuple(x[0] for x in C._gripper_boxes_base(G[None], np.array([min(w + rep["config"]["open_extra_m"],
                                                                                0.084)]), np.array([d]), None))
    flange = _to_flange(q[0], boxes)
    res = A.mesh_leg(q, flange, cKDTree(pts[k]), pts[k])
    assert res["depth"] <= 0, res
    P = pts[k] + (boxes[0][1] - pts[k][np.linalg.norm(pts[k] - boxes[0][1], axis=1).argmin()])  # one at its centre
    res = A.mesh_leg(q, flange, cKDTree(P), P)
    assert res["part"] == "finger" and res["depth"] == pytest.approx(0.5 * boxes[1][1].min(), abs=1e-6), res


def test_the_walk_sees_a_box_on_the_approach():
    """The audit is not blind: a 2 cm cube on the approach line, 5 cm before the grasp, is a
    gripper contact in ``walk_leg``; 30 cm aside it is none."""
    A = _audit_module()
    G = np.eye(4)
    G[:3, 0], G[:3, 1] = [0, 0, -1.0], [0, 1.0, 0]
    G[:3, 2] = np.cross(G[:3, 0], G[:3, 1])
    G[:3, 3] = [0.45, 0.0, 0.05]
    tcp = C.base_from_tcp_of_grasps(G[None], np.array([0.02]))[0]
    W = C.approach_waypoints(tcp[None], 0.10, 6)[0]
    q, ok = C.ik(W, np.tile(Q_READY, (6, 1)))
    assert ok.all()
    Q = A._walk(q, 0.001)
    grip = _to_flange(q[-1], tuple(x[0] for x in C._gripper_boxes_base(G[None], np.array([0.07]), np.array([0.02]),
                                                                        None)))
    for shift, hit in ((0.0, True), (0.3, False)):
        cube = (np.array([[0.45, shift, 0.05 + 0.10]]), np.full((1, 3), 0.02), np.eye(3)[None])
        m = A.walk_leg(Q, -1.0, {"x": {"arm": cube, "grip": cube, "held": cube}}, grip)
        assert (m["x:gripper"] < 0) == hit, (shift, m)


def _scene4():
    """The four-box scene of the test above and its nine grasps: (objects, G (9, 4, 4))."""
    def box(c, s, yaw=0.0):
        cz, sz = np.cos(yaw), np.sin(yaw)
        return np.array(c, float), np.array(s, float), np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1.0]])

    objs = [box([0.45, 0.0, 0.04], [0.05, 0.06, 0.08]), box([0.45, 0.13, 0.05], [0.06, 0.06, 0.10], 0.3),
            box([0.56, -0.06, 0.03], [0.08, 0.05, 0.06], -0.4), box([0.33, -0.1, 0.06], [0.05, 0.05, 0.12])]
    grasps = []
    for yaw in np.deg2rad(np.arange(0, 180, 30)):
        G = np.eye(4)
        G[:3, 0] = [0, 0, -1]
        G[:3, 1] = [np.cos(yaw), np.sin(yaw), 0]
        G[:3, 2] = np.cross(G[:3, 0], G[:3, 1])
        G[:3, 3] = [0.45, 0.0, 0.08]
        grasps.append(G)
    for ang in np.deg2rad([150, 180, 210]):
        X = np.array([-np.cos(ang), -np.sin(ang), 0.0])
        G = np.eye(4)
        G[:3, 0], G[:3, 1] = X, [0, 0, 1.0]
        G[:3, 2] = np.cross(X, G[:3, 1])
        G[:3, 3] = [0.45, 0.0, 0.04] - X * 0.025
        grasps.append(G)
    return objs, np.stack(grasps)


def test_a_camera_in_the_swept_volume_refuses_the_paths_through_it():
    """The camera (its body at a pose ``base_from_cam``) and its stand are keep-out boxes
    (``world.room_boxes``): put where an executable grasp's transfer passes (the wrist halfway
    from the ready pose to the pre-grasp), the independent model walks that old path into it,
    the checks now refuse it as ``collision_keepout``, and every grasp still executable walks
    clear of the camera and the stand."""
    from goalgrasp_data.xarm.model import joint_frames
    from goalgrasp_data.xarm.world import WorldConfig, room_boxes

    A = _audit_module()
    objs, G = _scene4()
    oc, os_, oR = (np.stack(x) for x in zip(*objs, strict=True))
    n = len(G)
    w, d = np.full(n, 0.05), np.full(n, 0.02)
    tb = tuple(np.repeat(x[None], n, 0) for x in objs[0])
    mask = np.tile([False, True, True, True], (n, 1))
    free = C.check_grasps(G, w, d, tb, (oc, os_, oR), table_z=0.0, obstacle_mask=mask)
    ok = np.flatnonzero(free["reasons"] == 0)
    assert len(ok) >= 3
    g = ok[0]
    P = [Q_READY, *([free["transfer_via"][g]] if np.isfinite(free["transfer_via"][g]).all() else []),
         free["trajectory"][g][0]]
    mid = 0.5 * (np.asarray(P[0]) + np.asarray(P[1]))
    wrist = joint_frames(mid[None])[0, 5, :3, 3]
    B = np.eye(4)                                        # the camera looking down (optical z = -base z)
    B[:3, :3] = np.diag([1.0, -1.0, -1.0])
    B[:3, 3] = wrist - B[:3, :3] @ np.array([0.0, 0.0, -0.063])           # its body centred on the wrist
    room = room_boxes(B, np.eye(4), WorldConfig())
    assert [r[0] for r in room] == ["camera", "camera_stand"]
    rm = tuple(np.array([r[k] for r in room]) for k in (1, 2, 3))
    sets = {"room": {"arm": rm, "grip": rm, "held": rm}}

    def walk(res, k):
        there = [Q_READY, *([res["transfer_via"][k]] if np.isfinite(res["transfer_via"][k]).all() else []),
                 res["trajectory"][k][0]]
        back = [res["trajectory"][k][0], *([res["held_via"][k]] if np.isfinite(res["held_via"][k]).all() else []),
                Q_READY]
        at_pre = C._gripper_boxes_base(_shift(G[k], -0.10)[None], np.array([0.07]), d[k:k + 1], None)
        grip = _to_flange(res["trajectory"][k][0], tuple(x[0] for x in at_pre))
        held = {"room": _to_flange(res["trajectory"][k][-1], tuple(x[None] for x in objs[0]))}
        legs = [A.walk_leg(A._walk(np.array(there), 0.005), 0.0, sets, grip),
                A.walk_leg(A._walk(res["trajectory"][k], 0.001), 0.0, sets, grip),
                A.walk_leg(A._walk(np.array(back), 0.005), 0.0, sets, grip, held)]
        return min(m[f"room:{p}"] for m in legs for p in ("arm", "gripper", "held"))

    assert walk(free, g) < 0                             # the old path runs through the camera
    res = C.check_grasps(G, w, d, tb, (oc, os_, oR), table_z=0.0, obstacle_mask=mask, keepout=rm)
    assert "collision_keepout" in C.reason_names(int(res["reasons"][g]))
    for k in np.flatnonzero(res["reasons"] == 0):
        assert walk(res, k) > 0, k
