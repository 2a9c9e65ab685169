"""Algorithm 2: grasps for every object of a scene (or one target), filtered (Eq. 2-5) and
scored (Eq. 6 x confidence), grouped by object.

Inputs are boxes in the table frame (yaw-only, z up), categories, confidences and object points;
outputs are in the camera frame (OpenCV), the frame consumers and GraspNet export expect.
Filters use the scene's gravity ``g_cam = cam_from_table[:3, :3] @ [0, 0, -1]``, never a fixed axis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from goalgrasp_data.errors import ConfigError
from goalgrasp_data.geometry.box3d import Box3D, box_corners, boxes_overlap, point_box_distance, stack_boxes
from goalgrasp_data.geometry.transforms import invert_rigid
from goalgrasp_data.grasp.generators import GraspConfig, GraspRegistry, ShapeInput, default_registry
from goalgrasp_data.grasp.graspset import GraspSet
from goalgrasp_data.grasp.gripper import GripperSpec, gripper_boxes

#: a candidate's filter bits: set where it FAILS the criterion (0 = survives all)
EQ2_APPROACH = 1      # 1 - cos(X, g) >= TH0: approaching upwards
EQ3_HEIGHT = 2        # grasp point not TH1 above the object's lowest point
EQ4_WIDTH = 4         # width >= w_max
EQ5_CLEARANCE = 8     # within TH2 of another object's box
# beyond the paper ("additional criteria can be extracted", Sec. III-B), on by default
# (GraspConfig.gripper_filters): the gripper model itself against the table and the other boxes
TABLE_CLEARANCE = 16  # a finger or the palm would reach below the supporting plane
BOX_COLLISION = 32    # a finger or the palm overlaps another object's box
# beyond the paper, with the depth image (GraspConfig.observed_filters; grasp.observed)
OBS_COLLISION = 64    # fingers, palm or approach sweep within observed_margin_m of an observed point
OBS_EMPTY = 128       # fewer than empty_min_points of the target's observed points between the pads
POINT_MARGIN_M = 0.005   # object points kept within this distance outside their box
FILTER_NAMES = {EQ2_APPROACH: "eq2_approach", EQ3_HEIGHT: "eq3_height", EQ4_WIDTH: "eq4_width",
                EQ5_CLEARANCE: "eq5_clearance", TABLE_CLEARANCE: "table_clearance",
                BOX_COLLISION: "box_collision", OBS_COLLISION: "observed_collision", OBS_EMPTY: "observed_empty"}


@dataclass(frozen=True)
class ObjectInput:
    """One detected (or ground-truth) object.

    box_table : Box3D in the table frame, metres (yaw-only for RCV and ground truth).
    category : catalogue name. confidence : detection confidence in [0, 1] (1 for ground truth).
    points_table : (n, 3) metres, table frame, the object's points (RCV's obj_pcs), or None.
    object_id : the id to report grasps under.
    neighbour : a box known only by the extent of the points no target holds (RCV mode 2,
    ``rcv.detect.neighbour_boxes``): it takes part in the other objects' Eq. 5 and gripper
    filters, is never a target and gets no grasps; its category is not used ("" is fine).
    """

    box_table: Box3D
    category: str
    confidence: float = 1.0
    points_table: np.ndarray | None = None
    object_id: int = 0
    neighbour: bool = False

    def __post_init__(self):
        if not np.all(self.box_table.size > 0):
            raise ValueError(f"object {self.object_id} ({self.category}): box size must be > 0 metres, "
                             f"got {self.box_table.size.tolist()}")
        if not 0.0 <= float(self.confidence) <= 1.0:
            raise ValueError(f"object {self.object_id}: confidence must be in [0, 1], got {self.confidence}")
        if self.points_table is not None:
            P = np.asarray(self.points_table)
            if P.ndim != 2 or P.shape[1] != 3:
                raise ValueError(f"object {self.object_id}: points_table must be (n, 3), got {P.shape}")
            if not np.all(np.isfinite(P)):
                raise ValueError(f"object {self.object_id} ({self.category}): points_table contains NaN or inf; "
                                 "drop invalid depth pixels before back-projection")


def filter_bits(grasps_cam: GraspSet, box_cam: Box3D, others_cam: list[Box3D], gravity_cam: np.ndarray,
                gripper: GripperSpec, cfg: GraspConfig) -> np.ndarray:
    """Eq. 2-5 for grasps (camera frame) of one object: (n,) uint8 bits of failed criteria.

    Eq. 2: ``1 - cos(X, g) < TH0``. Eq. 3: the grasp point lies more than TH1 above the box's
    lowest corner, measured against gravity (the paper's ``max(BBox[:,1]) - T_y`` for g = +y);
    for objects lower than 2 TH1 (a pen lying down is 12 mm tall) the threshold becomes half the
    object's height, so their top grasps survive and grasps at their sides still fail.
    Eq. 4: ``w_max - w > 0``. Eq. 5: exact distance from T to every other oriented box > TH2.
    """
    g = np.asarray(gravity_cam, float)
    g = g / np.linalg.norm(g)
    bits = rotation_width_bits(grasps_cam, g, gripper, cfg)
    lowest = (box_corners(box_cam.center[None], box_cam.size[None], box_cam.R[None])[0] @ g).max()
    height = lowest - grasps_cam.T @ g
    tall = lowest - (box_corners(box_cam.center[None], box_cam.size[None], box_cam.R[None])[0] @ g).min()
    th1 = min(cfg.th1_m, 0.5 * tall)
    bits |= np.where(height <= th1, EQ3_HEIGHT, 0).astype(np.uint8)
    if others_cam:
        dist = point_box_distance(grasps_cam.T, *stack_boxes(others_cam)).min(axis=1)
        bits |= np.where(dist <= cfg.th2_m, EQ5_CLEARANCE, 0).astype(np.uint8)
    if cfg.gripper_filters and len(grasps_cam):
        bits |= gripper_bits(grasps_cam, lowest, others_cam, g, gripper, cfg)
    return bits


def rotation_width_bits(grasps_cam: GraspSet, gravity_unit: np.ndarray, gripper: GripperSpec,
                        cfg: GraspConfig) -> np.ndarray:
    """Eq. 2 (``1 - cos(X, g) >= TH0``, the rotation alone) and Eq. 4 (``w >= w_max``, the width
    alone) of grasps in the camera frame, ``gravity_unit`` (3,) a unit vector in that frame:
    (n,) uint8 bits. Refinement never changes R and only widens, so a grasp failing either fails
    whatever refinement does (``observed_checks`` does not refine it)."""
    X = grasps_cam.approach
    dcos = 1.0 - X @ gravity_unit / np.linalg.norm(X, axis=1)
    bits = np.where(dcos >= cfg.th0, EQ2_APPROACH, 0).astype(np.uint8)
    bits |= np.where(grasps_cam.width >= gripper.w_max_m, EQ4_WIDTH, 0).astype(np.uint8)
    return bits


def gripper_parts(grasps: GraspSet, gripper: GripperSpec):
    """The gripper's collision boxes (fingers, palm) posed at each grasp, in the grasps' frame:
    ``centers (n, 3, 3)``, ``sizes (n, 3, 3)``, ``Rs (n, 3, 3, 3)`` (part k of grasp i)."""
    c_loc, s_loc = gripper_boxes(grasps.width, grasps.depth, gripper)
    centers = grasps.T[:, None] + np.einsum("nij,nkj->nki", grasps.R, c_loc)
    Rs = np.broadcast_to(grasps.R[:, None], (len(grasps), 3, 3, 3))
    return centers, s_loc, Rs


def gripper_bits(grasps_cam: GraspSet, support: float, others_cam: list[Box3D], gravity: np.ndarray,
                 gripper: GripperSpec, cfg: GraspConfig) -> np.ndarray:
    """TABLE_CLEARANCE where a gripper part comes nearer than ``table_clearance_m`` to the
    supporting plane (or below it) (through the target box's lowest corner, normal to gravity); BOX_COLLISION
    where a part overlaps another object's box (exact separating-axis test)."""
    n = len(grasps_cam)
    c, sz, R = gripper_parts(grasps_cam, gripper)
    cor = box_corners(c.reshape(-1, 3), sz.reshape(-1, 3), R.reshape(-1, 3, 3)).reshape(n, -1, 3)
    below = (cor @ gravity).max(axis=1) - support          # how far the lowest corner is below
    bits = np.where(below > -cfg.table_clearance_m, TABLE_CLEARANCE, 0).astype(np.uint8)
    if others_cam:
        hit = boxes_overlap((c.reshape(-1, 3), sz.reshape(-1, 3), R.reshape(-1, 3, 3)), stack_boxes(others_cam))
        bits |= np.where(hit.reshape(n, -1).any(axis=1), BOX_COLLISION, 0).astype(np.uint8)
    return bits


def stability(grasps_cam: GraspSet, box_cam: Box3D, alpha: float):
    """Eq. 6 with the box centre as the COG: returns ``(M, d1, d2)``, each (n,).

    d1 : distance (m) from the COG to the gripper plane (the plane through T spanned by X and Y,
    normal Z). d2 : distance (m) from the touch point to the COG, the touch point being the
    centre of the finger pads' reach, ``T + (d / 2) X`` (the fingers touch the object between the
    grasp point and their tips; the paper does not define it further). Both normalised by half
    the box diagonal: ``M = alpha (1 - d1 / (l/2)) + (1 - alpha) (1 - d2 / (l/2))``, clipped to [0, 1].
    """
    c = box_cam.center
    half = 0.5 * float(np.linalg.norm(box_cam.size))
    Z = grasps_cam.R[:, :, 2]
    d1 = np.abs(np.einsum("ij,ij->i", c[None] - grasps_cam.T, Z))
    touch = grasps_cam.T + 0.5 * grasps_cam.depth[:, None] * grasps_cam.approach
    d2 = np.linalg.norm(touch - c, axis=1)
    M = alpha * (1 - d1 / half) + (1 - alpha) * (1 - d2 / half)
    return np.clip(M, 0.0, 1.0), d1, d2


@dataclass
class SceneGrasps:
    """All grasps of a scene in the camera frame, grouped by object (CSR).

    grasps : GraspSet (frame "cam") with extras ``score``, ``stability``, ``d1``, ``d2``,
    ``filter_bits``, ``object_id``. offsets : (k+1,) grasps of object j are
    ``grasps[offsets[j]:offsets[j+1]]``. objects : the k ObjectInputs, in that order.
    """

    grasps: GraspSet
    offsets: np.ndarray
    objects: list[ObjectInput]

    def of(self, j: int) -> GraspSet:
        return self.grasps.select(slice(self.offsets[j], self.offsets[j + 1]))

    @property
    def survivors(self) -> np.ndarray:
        return self.grasps.extra["filter_bits"] == 0


def object_rng(seed: int, object_id: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), 0x6772, int(object_id)]))


def observed_checks(g_cam: GraspSet, obj: ObjectInput, cam_from_table: np.ndarray, observation,
                    eq_args: tuple, gripper: GripperSpec, cfg: GraspConfig) -> tuple[GraspSet, np.ndarray]:
    """Refinement, then Eq. 2-5 (``filter_bits(g, *eq_args)``) and the observed-geometry bits
    (``grasp.observed``) of one object's grasps, camera frame. Returns the (refined) grasps with
    extras ``refined``, ``points_between_pads`` (-1 where not counted), ``unknown_share`` (NaN
    where not evaluated), and their filter bits.

    Each stage runs on the grasps the earlier ones leave in play, so a rejected grasp keeps its
    first failing reason and its earlier-stage bits: a grasp failing Eq. 2 or Eq. 4 is not refined
    (neither can change by refinement), and ``observed_empty``, ``observed_collision`` and
    ``unknown_share`` are evaluated for the grasps that pass every box filter (bits 1-32) only."""
    from goalgrasp_data.grasp import observed as ob

    n = len(g_cam)
    pts = None if obj.points_table is None or not len(obj.points_table) else ob.thin_points(
        np.asarray(obj.points_table, float) @ cam_from_table[:3, :3].T + cam_from_table[:3, 3], ob.VOXEL_M)
    g_unit = np.asarray(eq_args[2], float) / np.linalg.norm(eq_args[2])
    live = np.flatnonzero(rotation_width_bits(g_cam, g_unit, gripper, cfg) == 0)
    refined = np.zeros(n, bool)
    inside = np.full(n, -1, np.int64)
    R, T, w, d = g_cam.R, g_cam.T, g_cam.width, g_cam.depth
    if cfg.refine_openings and pts is not None:
        T_r, w_r, refined[live], inside[live] = ob.refine_openings(R[live], T[live], w[live], d[live], gripper, pts,
                                                                   cfg, cfg.empty_min_points)
        T, w = T.copy(), w.copy()
        T[live], w[live] = T_r, w_r
        g_cam = GraspSet(R, T, w, d, g_cam.kind, g_cam.frame, dict(g_cam.extra))
    else:
        inside[live] = ob.points_between_pads(R[live], T[live], w[live], d[live], gripper, pts)
    bits = filter_bits(g_cam, *eq_args, gripper, cfg)
    live = np.flatnonzero(bits == 0)
    hit = ob.collision_hits(R[live], T[live], w[live], d[live], gripper, observation,
                            cfg.observed_margin_m, cfg.approach_sweep_m, cfg.observed_min_points)
    bits[live[hit]] |= OBS_COLLISION
    if obj.points_table is not None:              # an object given without points is not judged empty
        empty = live[inside[live] < cfg.empty_min_points]
        bits[empty] |= OBS_EMPTY
    unknown = np.full(n, np.nan)
    unknown[live] = ob.unknown_share(R[live], T[live], w[live], d[live], gripper, observation, cfg.unseen_tol_m)
    g_cam.extra.update(refined=refined, points_between_pads=inside, unknown_share=unknown)
    return g_cam, bits


def object_grasps(obj: ObjectInput, others: list[ObjectInput], table_from_cam: np.ndarray, catalogue,
                  gripper: GripperSpec, cfg: GraspConfig, registry: GraspRegistry, rng,
                  observation=None) -> GraspSet:
    """Generate, filter and score the grasps of one object; returns them in the camera frame.
    ``observation`` (``grasp.observed.Observation``, camera frame) adds the observed checks."""
    cat = catalogue[obj.category]
    table_from_obj = obj.box_table.frame_from_obj
    obj_from_table = invert_rigid(table_from_obj)
    pts = None
    if obj.points_table is not None and len(obj.points_table):
        P = np.asarray(obj.points_table, float)
        pts = P @ obj_from_table[:3, :3].T + obj_from_table[:3, 3]
        # the box defines the object: points beyond it (flying pixels, a neighbour's edge) are noise
        pts = pts[np.all(np.abs(pts) <= 0.5 * obj.box_table.size + POINT_MARGIN_M, axis=1)]
    shape = ShapeInput(obj.box_table.size, pts, obj.category, cat.grasp or {})
    g_obj = registry[cat.shape_class](shape, gripper, cfg, rng)
    cam_from_table = invert_rigid(table_from_cam)
    g_cam = g_obj.transformed(cam_from_table @ table_from_obj, "cam")
    return label_grasps(g_cam, obj, others, table_from_cam, gripper, cfg, observation)


def label_grasps(g_cam: GraspSet, obj: ObjectInput, others: list[ObjectInput], table_from_cam: np.ndarray,
                 gripper: GripperSpec, cfg: GraspConfig, observation=None) -> GraspSet:
    """Filter bits, stability, d1, d2 and score of the grasps ``g_cam`` (camera frame, metres) of
    ``obj`` (``others``: the scene's other objects; boxes in the table frame, ``table_from_cam``
    (4, 4) camera -> table, metres): the observed checks (with their refinement) where
    ``observation`` is given and the config enables them, else Eq. 2-5 and the gripper bits.
    Returns the grasps (refined ones where the observed checks moved them) with those fields in
    ``extra``. Used by ``object_grasps`` and for the perturbed copies (``grasp.perturb``)."""
    cam_from_table = invert_rigid(np.asarray(table_from_cam, np.float64))
    box_cam = obj.box_table.transformed(cam_from_table)
    others_cam = [o.box_table.transformed(cam_from_table) for o in others]
    gravity_cam = cam_from_table[:3, :3] @ np.array([0.0, 0.0, -1.0])
    if observation is not None and cfg.observed_filters:
        g_cam, bits = observed_checks(g_cam, obj, cam_from_table, observation,
                                      (box_cam, others_cam, gravity_cam), gripper, cfg)
    else:
        bits = filter_bits(g_cam, box_cam, others_cam, gravity_cam, gripper, cfg)
    M, d1, d2 = stability(g_cam, box_cam, cfg.alpha)
    g_cam.extra.update(filter_bits=bits, stability=M, d1=d1, d2=d2, score=M * float(obj.confidence),
                       object_id=np.full(len(g_cam), obj.object_id, np.int32))
    return g_cam


def select_targets(objects: list[ObjectInput], target=None) -> list[int]:
    """Mode 1 (``target`` None): all objects. Mode 2: the objects of a category name, or the one
    with an integer object id. Neighbour boxes (``ObjectInput.neighbour``) are never targets.
    Raises ``ConfigError`` when nothing matches."""
    if target is None:
        return [i for i, o in enumerate(objects) if not o.neighbour]
    if isinstance(target, (int, np.integer)) or (isinstance(target, str) and target.isdigit()):
        idx = [i for i, o in enumerate(objects) if o.object_id == int(target) and not o.neighbour]
    else:
        idx = [i for i, o in enumerate(objects) if o.category == target and not o.neighbour]
    if not idx:
        raise ConfigError(f"target {target!r} matches no object; the scene has "
                          f"{sorted({(o.object_id, o.category) for o in objects if not o.neighbour})}")
    return idx


def scene_grasps(objects: list[ObjectInput], table_from_cam: np.ndarray, catalogue,
                 gripper: GripperSpec | None = None, cfg: GraspConfig | None = None,
                 registry: GraspRegistry | None = None, seed: int = 0, target=None,
                 observation=None) -> SceneGrasps:
    """Algorithm 2 over a scene. Every object's grasps are filtered against all the others' boxes;
    ``target`` picks mode 2 (see ``select_targets``). Object j's rng derives from (seed, id).
    ``observation`` (``grasp.observed.observation_from_scene``, camera frame): the depth image's
    points and camera for the observed-geometry checks; None keeps the box-only filters."""
    gripper = gripper or GripperSpec()
    cfg = cfg or GraspConfig()
    registry = registry or default_registry()
    for o in objects:
        if not o.neighbour:
            catalogue[o.category]                              # unknown category: clear error
    sets, objs = [], []
    for i in select_targets(objects, target):                  # per object, not per grasp
        others = [o for j, o in enumerate(objects) if j != i]
        sets.append(object_grasps(objects[i], others, table_from_cam, catalogue, gripper, cfg, registry,
                                  object_rng(seed, objects[i].object_id), observation))
        objs.append(objects[i])
    offsets = np.concatenate([[0], np.cumsum([len(s) for s in sets])]).astype(np.int64)
    if sets:
        allg = GraspSet.concat(sets)
    else:                                            # no objects (e.g. nothing detected): empty, same fields
        allg = GraspSet.empty("cam")
        allg.extra.update(filter_bits=np.zeros(0, np.uint8), stability=np.zeros(0), d1=np.zeros(0),
                          d2=np.zeros(0), score=np.zeros(0), object_id=np.zeros(0, np.int32))
    return SceneGrasps(allg, offsets, objs)
