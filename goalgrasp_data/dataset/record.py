"""One scene's dataset record: the arrays and attributes of ``/scenes/<id>/`` (layout:
``schemas/dataset/hdf5.v1.json``), built by pure functions from a scene, its objects and their
grasps. No files are touched here.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from goalgrasp_data.geometry.box3d import box_iou_3d, stack_boxes
from goalgrasp_data.resources import data_dir

SPEC_PATH = data_dir("schemas") / "dataset" / "hdf5.v1.json"
#: 1.1: the scene hash covers the scene attributes, every dataset carries its crc32, and the
#: optional grasps/sim/outcome (physics-verified labels). 1.2: the observed bits (64, 128) are
#: evaluated only for candidates that pass bits 1-32 (a rejected grasp keeps its first reason).
#: 1.3: grasps/quality/success also needs the opening within the gripper's stroke (a rejected
#: candidate wider than the stroke was labelled a success where the fingers, that far apart, held).
#: 1.4: grasps/quality/min_mu is the graded label on GraspNet-1Billion's grid 0.1..1.0 (before:
#: 0.2..1.2 in steps of 0.2), success is derived from it (unchanged meaning), and the contact points
#: and normals are stored (grasps/quality/contact_left, contact_right, normal_left, normal_right),
#: and synthetic objects' template variants (gt_objects/template, for splits.by: template)
SCHEMA_VERSION = "1.4.0"
#: the first layout whose scene hash covers the scene attributes too (1.0.x hashed the arrays only)
ATTRS_HASHED_FROM = (1, 1)
#: grasps/filter_bits groups (grasp.scene): the box filters (Eq. 2-5, table, box collision) and the
#: observed-geometry bits, which from layout 1.2 are evaluated only where every box filter passed
BOX_BITS = 1 | 2 | 4 | 8 | 16 | 32
OBSERVED_BITS = 64 | 128
OBSERVED_STAGED_FROM = (1, 2)
#: the first layout whose grasps/quality/success needs the opening within the gripper's stroke
SUCCESS_IN_STROKE_FROM = (1, 3)
#: the first layout whose min_mu is on the graded grid and whose success is derived from it
GRADED_FROM = (1, 4)
#: the graded label's grid (grasp.quality.GRADED_MUS) and the mu of the binary success label
GRADED_GRID = tuple(round(0.1 * k, 1) for k in range(1, 11))
SUCCESS_MU = 0.4
#: datasets where NaN means "none" (a finger that touches no target has no contact point or normal)
NAN_ALLOWED = ("grasps/quality/contact_left", "grasps/quality/contact_right", "grasps/quality/normal_left",
               "grasps/quality/normal_right")
MATCH_IOU = 0.1          # a detection is matched to the ground-truth box it overlaps most, above this
#: objects/class_id of an ``unknown:<shape_class>`` object (a box RCV fitted to points that no
#: catalogue class explains, ``rcv.passes.unknown``): it indexes no entry of /categories
UNKNOWN_CLASS_ID = -1
UNKNOWN_PREFIX = "unknown:"


def unknown_categories() -> dict[str, str]:
    """{``unknown:<shape_class>``: shape class} for every shape class: the categories a dataset may
    hold beside its catalogue's (class id ``UNKNOWN_CLASS_ID``), recorded in the root attribute
    ``unknown_categories``."""
    from goalgrasp_data.scene.model import ShapeClass

    return {f"{UNKNOWN_PREFIX}{sc.value}": sc.value for sc in ShapeClass}


@lru_cache(maxsize=1)
def layout_spec() -> dict:
    """The HDF5 layout spec (``schemas/dataset/hdf5.v1.json``)."""
    return json.loads(SPEC_PATH.read_text())


@dataclass
class SceneRecord:
    """``arrays`` maps dataset paths relative to the scene group (``grasps/pose``) to arrays;
    ``attrs`` the scene group's attributes. ``timings`` (seconds per stage) is not stored."""

    scene_id: str
    index: int
    attrs: dict
    arrays: dict[str, np.ndarray]
    timings: dict = field(default_factory=dict)

    def content_hash(self) -> str:
        return content_hash(self.arrays, self.attrs)

    @property
    def nbytes(self) -> int:
        return int(sum(a.nbytes for a in self.arrays.values()))


def _plain(v):
    """An attribute value as plain JSON (h5py hands back numpy scalars, bytes and arrays)."""
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    if isinstance(v, np.ndarray):
        return v.tolist()
    return v


def canonical_attrs(attrs: dict) -> bytes:
    """The scene attributes (all but ``sha256`` itself) as sorted JSON: what the hash covers."""
    return json.dumps({k: _plain(v) for k, v in attrs.items() if k != "sha256"}, sort_keys=True).encode()


def layout_at_least(schema_version: str, major_minor: tuple[int, int]) -> bool:
    """Whether layout ``schema_version`` ("1.2.0") is at least ``major_minor``; an unparsable
    version counts as the current layout."""
    try:
        major, minor = (int(x) for x in str(schema_version).split(".")[:2])
    except ValueError:
        return True
    return (major, minor) >= tuple(major_minor)


def observed_bits_staged(schema_version: str) -> bool:
    """Whether layout ``schema_version`` sets observed bits only on box-filter survivors (>= 1.2)."""
    return layout_at_least(schema_version, OBSERVED_STAGED_FROM)


def success_within_stroke(schema_version: str) -> bool:
    """Whether layout ``schema_version`` counts no grasp wider than the stroke a success (>= 1.3)."""
    return layout_at_least(schema_version, SUCCESS_IN_STROKE_FROM)


def graded_labels(schema_version: str) -> bool:
    """Whether layout ``schema_version`` stores min_mu on the 0.1..1.0 grid, success derived (>= 1.4)."""
    return layout_at_least(schema_version, GRADED_FROM)


def derived_success(min_mu: np.ndarray, collision: np.ndarray, contact_both: np.ndarray, width: np.ndarray,
                    stroke_max_m: float) -> np.ndarray:
    """The binary label from the graded one (layout >= 1.4): holds at mu 0.4 (``min_mu`` as
    stored, float32), no collision, both fingers on the target, opening within the stroke (m)."""
    return ((np.asarray(min_mu) <= np.float32(SUCCESS_MU)) & ~np.asarray(collision, bool)
            & np.asarray(contact_both, bool) & (np.asarray(width) <= stroke_max_m + 1e-6))


def hashes_attrs(schema_version: str) -> bool:
    """Whether scenes of layout ``schema_version`` have their attributes in the hash (>= 1.1)."""
    return layout_at_least(schema_version, ATTRS_HASHED_FROM)


def content_hash(arrays: dict[str, np.ndarray], attrs: dict | None = None) -> str:
    """sha256 over the scene attributes (``canonical_attrs``; layout >= 1.1, None = the 1.0
    definition without them), then every array's name, dtype, shape and bytes, in name order."""
    h = hashlib.sha256()
    if attrs is not None:
        h.update(b"attrs|" + canonical_attrs(attrs) + b"|")
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(f"{k}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _fixed(strings, width: int) -> np.ndarray:
    return np.array([s.encode("ascii", "replace")[:width] for s in strings], dtype=f"S{width}")


def match_to_gt(boxes_table: list, gt_boxes_table: list, thr: float = MATCH_IOU) -> np.ndarray:
    """Greedy one-to-one matching of boxes to ground-truth boxes by oriented 3D IoU (both in the
    table frame, metres): (k,) int index into the ground truth, -1 when no IoU reaches ``thr``."""
    out = np.full(len(boxes_table), -1, np.int32)
    if not boxes_table or not gt_boxes_table:
        return out
    iou = box_iou_3d(stack_boxes(boxes_table), stack_boxes(gt_boxes_table))
    order = np.dstack(np.unravel_index(np.argsort(-iou, axis=None), iou.shape))[0]
    used_a, used_b = set(), set()
    for a, b in order:                           # pairs, not grasps or points: k x g is tiny
        if iou[a, b] < thr:
            break
        if a in used_a or b in used_b:
            continue
        out[a] = b
        used_a.add(a)
        used_b.add(b)
    return out


def scene_arrays(scene, objects, grasps, class_index: dict[str, int], shape_of: dict[str, str],
                 quality: dict | None = None, gt_stability: np.ndarray | None = None,
                 store_images: bool = True, store_gt: bool = True, keep=None) -> dict[str, np.ndarray]:
    """The arrays of one scene (layout ``schemas/dataset/hdf5.v1.json``).

    scene : ``Scene`` (camera with ``table_from_cam``; rgb, depth, optional mask and gt).
    objects : the ``ObjectInput`` list the grasps were made for (boxes in the table frame, m).
    grasps : ``SceneGrasps`` (camera frame, metres) in the order of ``objects``.
    quality : ``analytic_quality`` output for every grasp (or None); gt_stability (n,) M on the
    matched ground-truth box. keep : optional (n,) bool, the grasps to store (e.g. accepted only);
    offsets are recomputed from it.
    """
    cam = scene.camera
    T = np.asarray(cam.table_from_cam, np.float64)
    a: dict[str, np.ndarray] = {
        "camera/K": np.asarray(cam.K, np.float64),
        "camera/size": np.array([cam.width, cam.height], np.int32),
        "camera/table_from_cam": T,
    }
    if cam.base_from_cam is not None:
        a["camera/base_from_cam"] = np.asarray(cam.base_from_cam, np.float64)
    if store_images:
        a["rgb"] = np.ascontiguousarray(scene.rgb, np.uint8)
        a["depth"] = np.ascontiguousarray(scene.depth, np.float32)
        if scene.instance_mask is not None:
            a["instance_mask"] = np.ascontiguousarray(scene.instance_mask, np.int16)
    gt = scene.gt if store_gt else None
    gt_boxes = [o.box_table for o in gt.objects] if gt is not None else []
    gt_index = match_to_gt([o.box_table for o in objects], gt_boxes)
    k = len(objects)
    cats = [o.category for o in objects]
    vf = np.array([gt.objects[j].visible_fraction if j >= 0 else -1.0 for j in gt_index], np.float32) \
        if gt is not None else np.full(k, -1.0, np.float32)
    c, s, R = stack_boxes([o.box_table for o in objects]) if k else (np.zeros((0, 3)), np.zeros((0, 3)),
                                                                       np.zeros((0, 3, 3)))
    n_all = len(grasps.grasps)
    keep = np.ones(n_all, bool) if keep is None else np.asarray(keep, bool)
    # kept grasps per object (an object may have none, the last one too: no reduceat on its offset)
    owner = np.repeat(np.arange(k), np.diff(np.asarray(grasps.offsets, np.int64)))
    counts = np.bincount(owner[keep], minlength=k).astype(np.int64) if n_all and k else np.zeros(k, np.int64)
    a.update({
        "objects/object_id": np.array([o.object_id for o in objects], np.int32),
        # an unknown:<shape_class> box (RCV, no class explains it) has no catalogue index: -1
        "objects/class_id": np.array([class_index[x] if x in class_index or not x.startswith(UNKNOWN_PREFIX)
                                      else UNKNOWN_CLASS_ID for x in cats], np.int16),
        "objects/category": _fixed(cats, 32),
        "objects/shape_class": _fixed([shape_of[x] if x in shape_of or not x.startswith(UNKNOWN_PREFIX)
                                       else x.removeprefix(UNKNOWN_PREFIX) for x in cats], 16),
        "objects/confidence": np.array([o.confidence for o in objects], np.float32),
        "objects/visible_fraction": vf,
        "objects/box_center": np.asarray(c, np.float64).reshape(k, 3),
        "objects/box_size": np.asarray(s, np.float64).reshape(k, 3),
        "objects/box_R": np.asarray(R, np.float64).reshape(k, 3, 3),
        "objects/gt_index": gt_index,
        "objects/n_points": np.array([0 if o.points_table is None else len(o.points_table) for o in objects], np.int32),
        "objects/grasp_offsets": np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
    })
    if gt is not None:
        go = gt.objects
        gc, gs, gR = stack_boxes(gt_boxes) if go else (np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3, 3)))
        a.update({
            "gt_objects/object_id": np.array([o.object_id for o in go], np.int32),
            "gt_objects/class_id": np.array([class_index[o.category] for o in go], np.int16),
            "gt_objects/category": _fixed([o.category for o in go], 32),
            "gt_objects/shape_class": _fixed([str(o.shape_class) for o in go], 16),
            "gt_objects/box_center": np.asarray(gc, np.float64).reshape(-1, 3),
            "gt_objects/box_size": np.asarray(gs, np.float64).reshape(-1, 3),
            "gt_objects/box_R": np.asarray(gR, np.float64).reshape(-1, 3, 3),
            "gt_objects/table_from_obj": np.array([o.table_from_obj for o in go], np.float64).reshape(-1, 4, 4),
            "gt_objects/visible_fraction": np.array([o.visible_fraction for o in go], np.float32),
            "gt_objects/is_target": np.array([o.object_id == gt.target_id for o in go], bool),
        })
    g = grasps.grasps.select(np.flatnonzero(keep))
    ex = g.extra
    a.update({
        "grasps/pose": g.poses.astype(np.float32),
        "grasps/width": g.width.astype(np.float32),
        "grasps/depth": g.depth.astype(np.float32),
        "grasps/kind": g.kind.astype(np.int16),
        "grasps/score": ex["score"].astype(np.float32),
        "grasps/stability": ex["stability"].astype(np.float32),
        "grasps/d1": ex["d1"].astype(np.float32),
        "grasps/d2": ex["d2"].astype(np.float32),
        "grasps/filter_bits": ex["filter_bits"].astype(np.uint8),
    })
    if "perturbed_from" in ex:                    # hard negatives (grasp.perturb): rows renumbered by keep
        new_row = np.cumsum(keep) - 1
        src = np.asarray(ex["perturbed_from"], np.int64)
        ok = src >= 0
        kept_src = np.zeros(len(src), bool)
        kept_src[ok] = keep[src[ok]]
        a["grasps/perturbed_from"] = np.where(kept_src, new_row[np.maximum(src, 0)], -1).astype(np.int32)
    if quality is not None:
        a.update({
            "grasps/quality/success": quality["success_mu04"][keep].astype(bool),
            "grasps/quality/min_mu": quality["min_mu"][keep].astype(np.float32),
            "grasps/quality/collision": quality["collision"][keep].astype(bool),
            "grasps/quality/contact_both": quality["contact_both"][keep].astype(bool),
            "grasps/quality/gt_stability": np.asarray(gt_stability, np.float32)[keep],
        })
        for k in ("contact_left", "contact_right", "normal_left", "normal_right"):
            if k in quality:                         # table frame, metres / unit; NaN where no contact
                a[f"grasps/quality/{k}"] = np.asarray(quality[k], np.float32).reshape(-1, 3)[keep]
    return a


def check_arrays(arrays: dict[str, np.ndarray], where: str = "scene", stroke_m=(0.0, 0.1)) -> list[str]:
    """Problems of one scene's arrays against the layout spec and the invariants: every required
    dataset present with its dtype and shape, dimensions consistent (K, G, N, H, W), rotations
    orthonormal, widths within the gripper stroke ``stroke_m`` (metres; only candidates rejected
    by Eq. 4 may lie outside), CSR offsets consistent, no NaN, the camera above its table (its centre's height in the table
    frame, ``camera/table_from_cam[2, 3]``, > 0). Empty list = valid."""
    from goalgrasp_data.grasp.scene import EQ4_WIDTH

    spec = layout_spec()["datasets"]
    out = []
    dims: dict[str, int] = {}
    for name, sp in spec.items():
        if name not in arrays:
            if not sp.get("optional"):
                out.append(f"{where}/{name}: missing")
            continue
        x = arrays[name]
        if np.dtype(x.dtype) != np.dtype(sp["dtype"]):
            out.append(f"{where}/{name}: dtype {x.dtype}, expected {sp['dtype']}")
        shape = sp["shape"]
        if len(x.shape) != len(shape):
            out.append(f"{where}/{name}: shape {x.shape}, expected {shape}")
            continue
        for n, want in zip(x.shape, shape, strict=True):
            if isinstance(want, int):
                if n != want:
                    out.append(f"{where}/{name}: shape {x.shape}, expected {shape}")
            else:
                key, plus = (want[:-2], 1) if want.endswith("+1") else (want, 0)
                if dims.setdefault(key, n - plus) != n - plus:
                    out.append(f"{where}/{name}: dimension {want} is {n - plus}, elsewhere {dims[key]}")
    for name in set(arrays) - set(spec):
        out.append(f"{where}/{name}: not in layout v1")
    for name, x in arrays.items():
        if name in NAN_ALLOWED:
            continue
        if x.dtype.kind == "f" and np.isnan(x).any():
            out.append(f"{where}/{name}: {int(np.isnan(x).sum())} NaN values")
    P = arrays.get("grasps/pose")
    if P is not None and len(P):
        R = P[:, :3, :3].astype(np.float64)
        err = np.abs(R.transpose(0, 2, 1) @ R - np.eye(3)).max(axis=(1, 2))
        det = np.linalg.det(R)
        bad = (err > 1e-4) | (np.abs(det - 1) > 1e-4)
        if bad.any():
            out.append(f"{where}/grasps/pose: {int(bad.sum())} rotations not orthonormal with det +1 "
                       f"(worst |R^T R - I| {err.max():.2e})")
        if np.abs(P[:, 3] - np.array([0, 0, 0, 1], np.float32)).max() > 0:
            out.append(f"{where}/grasps/pose: last row is not [0, 0, 0, 1]")
    w = arrays.get("grasps/width")
    fb = arrays.get("grasps/filter_bits")
    if w is not None and fb is not None and len(w) == len(fb):
        lo, hi = stroke_m
        bad = ((w < lo - 1e-6) | (w > hi + 1e-6)) & ((fb & EQ4_WIDTH) == 0)
        if bad.any():
            out.append(f"{where}/grasps/width: {int(bad.sum())} widths outside the stroke [{lo}, {hi}] m "
                       "that Eq. 4 did not reject")
    off = arrays.get("objects/grasp_offsets")
    if off is not None and P is not None:
        if len(off) == 0 or off[0] != 0 or np.any(np.diff(off) < 0) or off[-1] != len(P):
            out.append(f"{where}/objects/grasp_offsets: must start at 0, not decrease and end at N={len(P)}, "
                       f"got {off[:3].tolist()}...{off[-1:].tolist()}")
    gi = arrays.get("objects/gt_index")
    ng = len(arrays.get("gt_objects/object_id", []))
    if gi is not None and len(gi) and (gi.max() >= ng or gi.min() < -1):
        out.append(f"{where}/objects/gt_index: values must be in [-1, {ng - 1}], got {gi.min()}..{gi.max()}")
    T = arrays.get("camera/table_from_cam")
    if T is not None and np.shape(T) == (4, 4) and not float(T[2, 3]) > 0:
        out.append(f"{where}/camera/table_from_cam: the camera centre is {abs(float(T[2, 3])):.3f} m "
                   f"{'below' if T[2, 3] < 0 else 'on'} its table (height {float(T[2, 3]):.3f} m in the table frame, "
                   "must be > 0): the table plane is upside down; fix the capture's table_from_cam "
                   "(gg-data plane CAPTURE) and rebuild the scene")
    pf = arrays.get("grasps/perturbed_from")
    if pf is not None and len(pf) and (pf.min() < -1 or pf.max() >= len(pf)):
        out.append(f"{where}/grasps/perturbed_from: values must be -1 or a grasp row 0..{len(pf) - 1}, "
                   f"got {pf.min()}..{pf.max()}")
    so = arrays.get("grasps/sim/outcome")
    if so is not None and len(so):
        from goalgrasp_data.physics.sim import OUTCOMES

        if so.min() < -1 or so.max() >= len(OUTCOMES):
            out.append(f"{where}/grasps/sim/outcome: values must be -1 (not replayed) or an outcome index "
                       f"0..{len(OUTCOMES) - 1}, got {so.min()}..{so.max()}")
    return out
