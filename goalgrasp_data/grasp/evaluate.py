"""The paper's Table I protocol on synthetic scenes, with an analytic success test in place of
a human judge, for our labels or for any detector's grasps.

Per object: its surviving grasps (filter bits 0; an external detector's grasps all count), the
top 5 by score, and the mean of ``M x beta`` over them, where M is Eq. 6 on the ground-truth box
and beta = 1 when the grasp is analytically successful on the true meshes (collision-free,
both fingers meet the target, antipodal force closure at mu = 0.4; ``grasp.quality``). An
object with fewer than 5 grasps counts the missing ones as 0. Splits: single, multi, occluded
(and the occluded targets alone). Also the share of all surviving grasps that succeed, per shape
class and per category.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from goalgrasp_data.errors import CaptureError
from goalgrasp_data.geometry.box3d import points_in_boxes, stack_boxes
from goalgrasp_data.geometry.transforms import invert_rigid
from goalgrasp_data.grasp.graspset import GraspSet, kind_code
from goalgrasp_data.grasp.quality import analytic_quality
from goalgrasp_data.grasp.scene import scene_grasps, stability
from goalgrasp_data.grasp.sources import objects_from_scene

TOP_K = 5


@dataclass
class ObjectRecord:
    scene: str
    mix: str
    object_id: int
    category: str
    shape_class: str
    visible_fraction: float
    is_target: bool
    candidates: int
    surviving: int
    successful: int          # surviving and analytically successful
    top5_m_beta: float       # mean of M x beta over the top 5 (missing grasps count 0)
    top5_success: float      # share of the top 5 that succeed


def load_scene_meshes(scene_dir: Path, scene) -> list[tuple[np.ndarray, np.ndarray]]:
    """The ground-truth meshes of a synthetic scene in the table frame, in gt object order."""
    from goalgrasp_data.safe_read import read_mesh

    out = []
    for o in scene.gt.objects:
        if not o.mesh:
            raise CaptureError(scene_dir / "gt.json", f"object {o.object_id} has no mesh: analytic quality needs "
                               "the meshes of a synthetic scene")
        path = scene_dir / o.mesh
        if not path.is_file():
            raise CaptureError(path, "mesh file is missing")
        m = read_mesh(path, inside=scene_dir)           # inside the capture, size-checked, parsed from bytes
        T = np.asarray(o.table_from_obj, float)
        out.append((np.asarray(m.vertices) @ T[:3, :3].T + T[:3, 3], np.asarray(m.faces)))
    return out


def read_external_grasps(path: Path) -> GraspSet:
    """Another detector's grasps for one scene, camera frame (OpenCV), metres.

    ``.npy``: GraspNet-1Billion rows (n, 17) ``[score, width, height, depth, R (9, row-major),
    T (3), object_id]`` (graspnetAPI ``GraspGroup``), X approach, Y closing.
    ``.npz``: ``poses`` (n, 4, 4) ``cam_from_grasp``, ``width`` (n,), optional ``depth`` (n,)
    (default 0.02), ``score`` (n,) (default 1) and ``convention``: ``graspnet`` (default; X
    approach, Y closing, origin at the grasp point) or ``z_approach`` (z approach, x closing,
    origin at the grasp point, as a TCP pose).
    """
    from goalgrasp_data.safe_read import load_npy, load_npz

    path = Path(path)
    if not path.is_file():
        raise CaptureError(path, "grasp file is missing")
    if path.suffix == ".npy":
        a = load_npy(path, "grasps")                   # header checked before allocating (safe_read)
        if a.ndim != 2 or a.shape[1] != 17:
            raise CaptureError(path, f"GraspNet grasps must be (n, 17) rows, got {a.shape}")
        R = a[:, 4:13].reshape(-1, 3, 3)
        g = GraspSet(R, a[:, 13:16].astype(float), a[:, 1].astype(float), a[:, 3].astype(float),
                     np.full(len(a), kind_code("external"), np.int16), "cam")
        g.extra["score"] = a[:, 0].astype(float)
        return g
    if path.suffix == ".npz":
        d = load_npz(path, what="grasps")
        if "poses" not in d or "width" not in d:
            raise CaptureError(path, f"npz grasps need 'poses' (n,4,4) and 'width' (n,); found {sorted(d.keys())}")
        P = d["poses"].astype(float)
        n = len(P)
        conv = str(d["convention"]) if "convention" in d else "graspnet"
        R = P[:, :3, :3]
        if conv == "z_approach":                       # columns [x closing, y, z approach] -> [X, Y, Z]
            R = np.stack([R[:, :, 2], R[:, :, 0], R[:, :, 1]], axis=2)
        elif conv != "graspnet":
            raise CaptureError(path, f"convention {conv!r} unknown; use 'graspnet' or 'z_approach'")
        g = GraspSet(R, P[:, :3, 3], d["width"].astype(float),
                     d["depth"].astype(float) if "depth" in d else np.full(n, 0.02),
                     np.full(n, kind_code("external"), np.int16), "cam")
        g.extra["score"] = d["score"].astype(float) if "score" in d else np.ones(n)
        return g
    raise CaptureError(path, "grasp file must be .npy (GraspNet rows) or .npz (poses + widths)")


def _closing_samples(grasps_cam: GraspSet, gripper, ny: int = 9):
    """Points the closing fingers sweep, camera frame, metres: (n, S, 3) and their |y| (S,) in the
    grasp frame. X from the grasp point to the fingertips, Z across the pad, Y from each finger's
    open position inwards; |y| is how early in the closing a sample is reached (largest first)."""
    fw = gripper.finger_width_m if gripper is not None else 0.02
    ax = np.linspace(0.0, 1.0, 4)
    az = np.array([-0.25, 0.0, 0.25]) * fw
    ay = np.linspace(-1.0, 1.0, ny)                                  # fraction of w / 2
    X, Y, Z = np.meshgrid(ax, ay, az, indexing="ij")
    X, Y, Z = X.ravel(), Y.ravel(), Z.ravel()
    loc = np.stack([X[None] * grasps_cam.depth[:, None], Y[None] * 0.5 * grasps_cam.width[:, None],
                    np.broadcast_to(Z[None], (len(grasps_cam), len(Z)))], -1)   # (n, S, 3)
    P = grasps_cam.T[:, None] + np.einsum("nij,nsj->nsi", grasps_cam.R, loc)
    return P, np.abs(Y)


def assign_to_objects(grasps_cam: GraspSet, scene, table_from_cam, margin_m: float = 0.005,
                      gripper=None) -> np.ndarray:
    """Object id (n,) each grasp (camera frame) would hold: the object whose ground-truth box
    (grown by ``margin_m``) the closing fingers meet first, sampling the volume between the pads
    from the open fingers inwards (``_closing_samples``); 0 when the closing fingers meet no box
    (those count as failures for no object). The origin alone misses thin objects when it sits
    beside them. Ties (both at the same closing stage) go to the nearer box centre."""
    n = len(grasps_cam)
    boxes = [o.box_table for o in scene.gt.objects]
    ids = np.array([o.object_id for o in scene.gt.objects])
    if n == 0 or not boxes:
        return np.zeros(n, int)
    P, ay = _closing_samples(grasps_cam, gripper)
    S = P.shape[1]
    Pt = P.reshape(-1, 3) @ table_from_cam[:3, :3].T + table_from_cam[:3, 3]
    inside = points_in_boxes(Pt, *stack_boxes(boxes), margin=margin_m).reshape(n, S, -1)   # (n, S, m)
    stage = np.where(inside, ay[None, :, None], -1.0).max(axis=1)                        # (n, m)
    T_table = grasps_cam.T @ table_from_cam[:3, :3].T + table_from_cam[:3, 3]
    dist = np.linalg.norm(T_table[:, None] - np.stack([b.center for b in boxes])[None], axis=-1)
    best = stage.max(axis=1, keepdims=True)
    cand = (stage == best) & (stage >= 0)
    j = np.argmin(np.where(cand, dist, np.inf), axis=1)
    return np.where(cand.any(1), ids[j], 0)


def origin_offset(grasps_cam: GraspSet, scene, table_from_cam, gripper=None, max_m: float = 0.2,
                  step_m: float = 0.01) -> float | None:
    """A pose convention check for external grasps (camera frame): when most grasps meet no
    object but would if their origins moved forward along the approach X by one common offset
    (a hand-base or flange frame instead of the grasp point), that offset in metres; else None.
    The protocol does not correct it: the file's origins must be the grasp points."""
    n = len(grasps_cam)
    if n == 0:
        return None
    base = assign_to_objects(grasps_cam, scene, table_from_cam, gripper=gripper) > 0
    if base.mean() >= 0.5:
        return None
    best, best_share = None, base.mean()
    for s in np.arange(step_m, max_m + 1e-9, step_m):                  # ~20 offsets, each vectorised
        g = GraspSet(grasps_cam.R, grasps_cam.T + s * grasps_cam.approach, grasps_cam.width, grasps_cam.depth,
                     grasps_cam.kind, grasps_cam.frame)
        share = (assign_to_objects(g, scene, table_from_cam, gripper=gripper) > 0).mean()
        if share > best_share + 1e-9:
            best, best_share = float(s), share
    return best if best is not None and best_share >= 0.5 else None


def _no_grasps() -> GraspSet:
    """An empty grasp set (camera frame) with the extras the scoring reads."""
    g = GraspSet.empty("cam")
    g.extra.update(score=np.zeros(0), object_id=np.zeros(0, int))
    return g


def _our_grasps(scene, source, model, catalogue, gripper, cfg, seed):
    """Our labels for ``scene`` from box source ``source``: the grasps (camera frame, metres),
    which of them to score (they survive every filter and, for RCV's boxes, touch a ground-truth
    object) and ``table_from_cam`` (4, 4) the boxes were made in."""
    objects, table_from_cam, _ = objects_from_scene(scene, source, model)
    obs = None
    if cfg.observed_filters:
        from goalgrasp_data.grasp.observed import observation_from_scene

        obs = observation_from_scene(scene, table_from_cam)
    g = scene_grasps(objects, table_from_cam, catalogue, gripper, cfg, seed=seed, observation=obs).grasps
    keep = g.extra["filter_bits"] == 0
    if source == "rcv":                           # detections carry their own ids: assign to gt
        g.extra["object_id"] = assign_to_objects(g, scene, table_from_cam, gripper=gripper)
        keep &= g.extra["object_id"] > 0
    return g, keep, table_from_cam


def evaluate_scene(scene_dir: Path, catalogue, gripper, cfg, source: str = "gt", external: Path | None = None,
                   seed: int = 0, model=None) -> tuple[list[ObjectRecord], dict]:
    """Records per object of one synthetic scene, plus counts of unassigned external grasps.
    ``model``: the ``RCVModel`` for ``source`` rcv (None: the shipped one, loaded here).

    The ground truth (capture, ``gt.json``, meshes) is read first; where it cannot be, the scene
    cannot be scored and the error propagates. Where the grasps cannot be had (our pipeline raises
    on the scene, or an external grasp file is missing or unreadable), every object of the scene
    counts 0 and ``extra`` says why (``grasp_error``, ``missing_file``): a detector that fails on
    the hard scenes does not gain by dropping them from the average."""
    from goalgrasp_data.scene.capture_io import read_capture
    from goalgrasp_data.scene.points import table_from_cam_of

    scene = read_capture(scene_dir)
    if scene.gt is None:
        raise CaptureError(Path(scene_dir) / "gt.json", "the evaluation needs the ground truth of a synthetic scene")
    meshes = load_scene_meshes(scene_dir, scene)
    index_of = {o.object_id: i for i, o in enumerate(scene.gt.objects)}
    extra = {"unassigned": 0, "external": 0, "missing_file": False, "origin_offset_m": None, "scene": scene.name,
             "grasp_error": None}
    table_from_cam = table_from_cam_of(scene)         # table frame, metres: the scene's own plane
    try:
        if external is None:
            g, keep, table_from_cam = _our_grasps(scene, source, model, catalogue, gripper, cfg, seed)
        else:
            if Path(external).is_file():
                g = read_external_grasps(external)
            else:                                 # a detector that wrote nothing scores 0 here
                g = _no_grasps()
                extra["missing_file"] = True
            oid = assign_to_objects(g, scene, table_from_cam, gripper=gripper)
            g.extra["object_id"] = oid
            extra.update(unassigned=int((oid == 0).sum()), external=len(g),
                         origin_offset_m=origin_offset(g, scene, table_from_cam, gripper))
            keep = oid > 0
    except Exception as err:  # noqa: BLE001 - whatever made the grasps fail, the scene scores 0, said
        extra["grasp_error"] = f"{type(err).__name__}: {err}"
        g, keep = _no_grasps(), np.zeros(0, bool)
    cam_from_table = invert_rigid(table_from_cam)
    g_ok = g.select(np.flatnonzero(keep))
    oid = g_ok.extra["object_id"]
    # Eq. 6 on the ground-truth box of the assigned object, for every grasp
    M = np.zeros(len(g_ok))
    for o in scene.gt.objects:                                    # per object, not per grasp
        sel = oid == o.object_id
        if sel.any():
            M[sel] = stability(g_ok.select(sel), o.box_table.transformed(cam_from_table), cfg.alpha)[0]
    g_tab = g_ok.transformed(table_from_cam, "table")
    q = analytic_quality(g_tab.poses, g_tab.width, g_tab.depth, np.array([index_of[i] for i in oid], int),
                         meshes, gripper, table_z=0.0)
    beta = q["success_mu04"]
    score = g_ok.extra["score"]
    recs = []
    cand = np.bincount(g.extra["object_id"], minlength=max(index_of) + 1) if len(g) else np.zeros(max(index_of) + 1, int)
    for o in scene.gt.objects:
        sel = np.flatnonzero(oid == o.object_id)
        top = sel[np.argsort(-score[sel], kind="stable")[:TOP_K]]
        mb = np.zeros(TOP_K)
        mb[:len(top)] = M[top] * beta[top]
        recs.append(ObjectRecord(scene.name, scene.gt.mix, o.object_id, o.category, str(o.shape_class),
                                 float(o.visible_fraction), o.object_id == scene.gt.target_id,
                                 int(cand[o.object_id]), int(len(sel)), int(beta[sel].sum()),
                                 float(mb.mean()), float(beta[top].sum() / TOP_K)))
    return recs, extra


def _mean(v):
    v = list(v)
    return float(np.mean(v)) if v else None


def aggregate(records: list[ObjectRecord], extras: list[dict]) -> dict:
    """Table I figures: mean top-5 M x beta overall and per split; success shares per class/category."""
    def split(pred):
        rs = [r for r in records if pred(r)]
        return {"objects": len(rs), "top5_m_beta": _mean(r.top5_m_beta for r in rs),
                "top5_success": _mean(r.top5_success for r in rs)}

    def share(key):
        out = {}
        for k in sorted({getattr(r, key) for r in records}):
            rs = [r for r in records if getattr(r, key) == k]
            surv = sum(r.surviving for r in rs)
            succ = sum(r.successful for r in rs)
            out[k] = {"objects": len(rs), "surviving": surv, "successful": succ,
                      "success_share": succ / surv if surv else 0.0,
                      "objects_with_success": sum(r.successful > 0 for r in rs),
                      "top5_m_beta": _mean(r.top5_m_beta for r in rs)}
        return out

    return {
        "overall": split(lambda r: True),
        "single": split(lambda r: r.mix == "single"),
        "multi": split(lambda r: r.mix == "multi"),
        "occluded": split(lambda r: r.mix == "occluded"),
        "occluded_targets": split(lambda r: r.mix == "occluded" and r.is_target),
        # objects whose surviving pool holds at least one successful grasp: how well the score
        # ranks what the generator offers, apart from objects no grasp of this gripper can hold
        "graspable_objects": split(lambda r: r.successful > 0),
        "per_shape_class": share("shape_class"),
        "per_category": share("category"),
        "external_grasps": sum(e["external"] for e in extras),
        "unassigned_external_grasps": sum(e["unassigned"] for e in extras),
        # protocol rules (docs/eval_grasps.md): a scene without a grasp file counts 0 for all its
        # objects and is listed; origins that look offset along the approach are listed too
        "missing_grasp_files": sorted(e.get("scene", "") for e in extras if e.get("missing_file")),
        # scenes whose grasps could not be had (our pipeline or an external file failed on them):
        # their objects count 0 in every figure above
        "grasp_errors": {e.get("scene", ""): e["grasp_error"] for e in extras if e.get("grasp_error")},
        "origin_offsets_m": {e.get("scene", ""): e["origin_offset_m"] for e in extras
                             if e.get("origin_offset_m") is not None},
        "paper_table_1": {"mean": 0.856, "single": 0.857, "multi": 0.866, "occluded": 0.846},
    }


def records_to_json(records: list[ObjectRecord]) -> list[dict]:
    return [asdict(r) for r in records]
