"""Hard negatives and dense positives: perturbations of accepted grasps, labelled by the same checks.

A dataset's rejected candidates are mostly easy (half of them wider than the stroke), and an
object's accepted grasps nearly all succeed, so a network sees few grasps near the boundaries it
must learn. ``perturb`` makes, for each accepted grasp, ``per_grasp`` copies moved a little
(vectorised over all of them at once): the grasp point shifted along the closing axis Y and the
finger axis Z by up to ``shift_m``, the approach X tilted about Z (within the closing plane) and
about Y by up to ``tilt_rad``, and the opening changed by up to ``width_m``. ``label`` runs the
checks every generated candidate gets (``grasp.scene``: refinement where the grasp config asks,
Eq. 2-5, the gripper and observed-geometry bits, the stability score), so a perturbed grasp is
accepted or rejected for the same reasons as any other, and the dataset's analytic quality labels
it like any other. Each copy records the row of the grasp it came from (``perturbed_from``).

Frames: the grasps are in the camera frame (OpenCV), metres; rotations keep the grasp's
convention (columns X approach, Y closing, Z = X x Y).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from goalgrasp_data.grasp.graspset import GraspSet


@dataclass(frozen=True)
class PerturbConfig:
    """How far a perturbed copy may move (uniform in each range, metres and radians)."""

    per_grasp: int = 2
    shift_m: float = 0.01
    tilt_rad: float = float(np.deg2rad(15.0))
    width_m: float = 0.01
    min_width_m: float = 0.002

    def __post_init__(self):
        bad = [f"{k}: {v!r}" for k, v in (("per_grasp", self.per_grasp),) if not (isinstance(v, int) and v >= 0)]
        bad += [f"{k}: {v!r}" for k, v in (("shift_m", self.shift_m), ("tilt_rad", self.tilt_rad),
                                            ("width_m", self.width_m), ("min_width_m", self.min_width_m))
                if not (np.isfinite(v) and v >= 0)]
        if bad:
            raise ValueError("PerturbConfig: " + "; ".join(bad) + " (per_grasp a whole number >= 0, the rest "
                             "finite and >= 0)")

    @classmethod
    def from_dict(cls, d: dict | None) -> "PerturbConfig":
        d = dict(d or {})
        if "tilt_deg" in d:
            d["tilt_rad"] = float(np.deg2rad(d.pop("tilt_deg")))
        return cls(**d)


def _axis_rotations(axes: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """(n, 3, 3) rotations by ``angles`` (n,) about unit ``axes`` (n, 3) (Rodrigues)."""
    k = axes / np.linalg.norm(axes, axis=1, keepdims=True)
    K = np.zeros((len(k), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(angles)[:, None, None], np.cos(angles)[:, None, None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def perturb(grasps: GraspSet, rng: np.random.Generator, cfg: PerturbConfig = PerturbConfig()) -> GraspSet:
    """``cfg.per_grasp`` perturbed copies of every grasp of ``grasps`` (any frame), copies of grasp
    i in rows ``i * per_grasp ...``; extra ``perturbed_from`` (int64, the source row). Other
    extras are not carried over (a copy is labelled anew)."""
    n, k = len(grasps), int(cfg.per_grasp)
    src = np.repeat(np.arange(n), k)
    m = len(src)
    if m == 0:
        out = GraspSet.empty(grasps.frame)
        out.extra["perturbed_from"] = np.zeros(0, np.int64)
        return out
    R, T = grasps.R[src].astype(np.float64), grasps.T[src].astype(np.float64)
    Y, Z = R[:, :, 1], R[:, :, 2]
    u = rng.uniform(-1.0, 1.0, size=(m, 5))
    T = T + (u[:, 0] * cfg.shift_m)[:, None] * Y + (u[:, 1] * cfg.shift_m)[:, None] * Z
    # tilt about Z (the approach leans within the closing plane) then about the new Y
    Rz = _axis_rotations(Z, u[:, 2] * cfg.tilt_rad)
    R = Rz @ R
    Ry = _axis_rotations(R[:, :, 1], u[:, 3] * cfg.tilt_rad)
    R = Ry @ R
    w = np.maximum(grasps.width[src] + u[:, 4] * cfg.width_m, cfg.min_width_m)
    out = GraspSet(R, T, w, grasps.depth[src].astype(np.float64), grasps.kind[src].astype(np.int16), grasps.frame)
    out.extra["perturbed_from"] = src.astype(np.int64)
    return out


def label(g_cam: GraspSet, obj, others: list, table_from_cam: np.ndarray, gripper, cfg, observation=None) -> GraspSet:
    """Filter bits, stability, d1, d2 and score of grasps ``g_cam`` (camera frame, metres) of object
    ``obj`` (``grasp.scene.ObjectInput``; ``others`` the scene's other objects; ``table_from_cam``
    (4, 4) metres) by the same checks as the grasps they were made from
    (``grasp.scene.label_grasps``)."""
    from goalgrasp_data.grasp.scene import label_grasps

    return label_grasps(g_cam, obj, others, table_from_cam, gripper, cfg, observation)


def with_perturbations(res, objects: list, table_from_cam: np.ndarray, gripper, cfg, observation,
                       pcfg: PerturbConfig, seed: int):
    """``res`` (``grasp.scene.SceneGrasps``, camera frame) with ``pcfg.per_grasp`` labelled
    perturbations of each object's accepted grasps appended after that object's own grasps (the
    CSR offsets follow). Extra ``perturbed_from``: -1 for a generated grasp, else the row (within
    the returned set) of the grasp a copy came from. ``objects``: every object of the scene (the
    others' boxes are obstacles, as in ``scene_grasps``); object j's copies draw from a seed of
    (``seed``, its id)."""
    from goalgrasp_data.grasp.scene import SceneGrasps

    sets, counts = [], []
    start = 0
    for j, obj in enumerate(res.objects):
        own = res.of(j)
        own.extra["perturbed_from"] = np.full(len(own), -1, np.int64)
        acc = np.flatnonzero(own.extra["filter_bits"] == 0)
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x7065, int(obj.object_id)]))
        p = perturb(own.select(acc), rng, pcfg)
        src = acc[p.extra["perturbed_from"]] + start if len(p) else np.zeros(0, np.int64)
        if len(p):
            p = label(p, obj, [o for o in objects if o is not obj], table_from_cam, gripper, cfg, observation)
        p.extra["perturbed_from"] = np.asarray(src, np.int64)
        part = GraspSet.concat([own, p]) if len(p) else own
        sets.append(part)
        counts.append(len(part))
        start += len(part)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    if not sets:                                       # no objects: nothing to perturb
        res.grasps.extra["perturbed_from"] = np.full(len(res.grasps), -1, np.int64)
        return res
    return SceneGrasps(GraspSet.concat(sets), offsets, res.objects)
