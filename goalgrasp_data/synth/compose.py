"""Compose synthetic tabletop scenes: camera, objects at rest, occlusion, render, ground truth.

Pure: ``make_scene(catalogue, config, seed, index)`` returns the Scene and its meshes and depends
only on its arguments (the rng is derived from ``(seed, index)``), so a resumed or parallel run
writes exactly what an uninterrupted serial one does.

Placement: each object takes a stable resting pose of its template (quasi-static, see
``templates``), a uniform random yaw and a position, and is accepted only if its footprint
rectangle (plus a margin) overlaps no other object's and its whole amodal box projects into the
image. Objects rest on the table, never on each other, so no physics settle is needed: the
stable pose is exact, contacts are exact, and there is no interpenetration by construction.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import trimesh

from goalgrasp_data.errors import GGDataError
from goalgrasp_data.geometry.box3d import (
    Box3D, box_corners, boxes_overlap, canonical_yaw_box, stack_boxes, yaw_box_at, yaw_box_from_points,
)
from goalgrasp_data.geometry.transforms import invert_rigid, look_at_cam
from goalgrasp_data.scene.model import Camera, ObjectGT, Scene, SceneGT
from goalgrasp_data.synth import exact
from goalgrasp_data.synth.catalogue import Catalogue, Category
from goalgrasp_data.synth.render import Light, NoiseModel, render_scene, visible_fraction_candidates
from goalgrasp_data.synth.templates import N_VARIANTS, template

MIXES = ("single", "multi", "occluded", "bin")
#: camera poses: ``stand`` (the default: a camera on a stand 45-75 deg above the horizon, rolled
#: +-4 deg), ``down`` (straight down, the usual bin-picking mount), ``rolled`` (a stand pose
#: rolled 180 deg about the optical axis: the image is upside down), ``steep`` (75-89 deg), and
#: ``any`` (one of the four, drawn per scene)
CAMERAS = ("stand", "down", "rolled", "steep", "any")


@dataclass(frozen=True)
class SynthConfig:
    """Settings of the synthetic generator (lengths in metres, angles in degrees where named _deg).

    The default camera imitates an Azure Kinect DK depth camera in NFOV unbinned mode (640 x 576;
    focal length about 504 px), with colour registered to depth.
    """

    width: int = 640
    height: int = 576
    fx: float = 504.0
    fy: float = 504.0
    cx: float = 319.5
    cy: float = 287.5
    distance_m: tuple[float, float] = (0.5, 0.9)       # camera to the look-at point on the table
    elevation_deg: tuple[float, float] = (45.0, 75.0)  # optical axis below the horizon
    roll_deg: float = 4.0                              # +- roll about the optical axis
    table_size_m: tuple[float, float] = (2.0, 1.6)
    mix: tuple[tuple[str, float], ...] = (("single", 0.3), ("multi", 0.4), ("occluded", 0.3))
    multi_objects: tuple[int, int] = (2, 8)
    occluded_visible: tuple[float, float] = (0.3, 0.7)  # target visible fraction ("about half")
    footprint_margin_m: float = 0.006
    image_margin_px: int = 4
    noise: NoiseModel = field(default_factory=NoiseModel)
    camera_pose: str = "stand"                         # one of CAMERAS
    bin_inner_m: tuple[float, float] = (0.26, 0.40)    # bin scenes: inner side lengths drawn here
    bin_wall_height_m: tuple[float, float] = (0.06, 0.14)
    bin_wall_thickness_m: float = 0.012
    #: clutter outside a workspace (``add_clutter``): the scene's objects define the workspace (a
    #: crop box, ``Scene.workspace``); a tall "robot arm" cylinder stands just beyond its far side
    #: and one or two more objects lie outside it
    clutter: bool = False
    arm_radius_m: float = 0.045
    arm_height_m: tuple[float, float] = (0.45, 0.65)
    arm_gap_m: tuple[float, float] = (0.03, 0.05)      # arm surface to the workspace's edge
    workspace_margin_m: float = 0.04                   # workspace box around the objects' footprints
    #: what real rooms have (``synth.rooms.RoomConfig``): scene kinds (a finite table above a
    #: floor with walls and furniture, a tote, a shelf bin, a textured table) and a real sensor's
    #: depth artefacts; None (the default) renders the tabletop scenes exactly as before
    room: object = None

    def __post_init__(self):
        names = [m for m, _ in self.mix]
        if set(names) - set(MIXES) or not names:
            raise ValueError(f"mix names must be among {MIXES}, got {names}")
        if self.camera_pose not in CAMERAS:
            raise ValueError(f"camera_pose must be one of {CAMERAS}, got {self.camera_pose!r}")
        if any(w < 0 for _, w in self.mix) or sum(w for _, w in self.mix) <= 0:
            raise ValueError(f"mix weights must be >= 0 and not all 0, got {dict(self.mix)}")
        if self.room is not None and self.clutter and {k for k, w in self.room.kinds if w > 0} - {"table", "textured"}:
            raise ValueError("clutter goes with the room kinds table and textured only (its arm and objects stand "
                             "on a table wider than the view)")
        lo, hi = self.multi_objects
        if not 1 <= lo <= hi:
            raise ValueError(f"multi_objects must be 1 <= low <= high, got {self.multi_objects}")

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def camera(self, table_from_cam=None) -> Camera:
        return Camera(self.K, self.width, self.height, 1000.0, table_from_cam)


@dataclass
class Placed:
    """An object set on the table: its scaled mesh (obj frame) and pose ``table_from_obj``."""

    category: Category
    mesh: trimesh.Trimesh
    table_from_obj: np.ndarray
    verts_table: np.ndarray
    box: Box3D


def scene_rng(seed: int, index: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index)]))


def sample_camera(cfg: SynthConfig, rng: np.random.Generator, target=(0.0, 0.0, 0.0),
                  low_half: bool = False) -> np.ndarray:
    """``table_from_cam`` (4, 4, metres): a camera looking down at ``target`` (table frame), posed
    as ``cfg.camera_pose`` says (``CAMERAS``). ``low_half`` keeps the elevation of a stand camera
    in the lower half of its range (occluded scenes: from a steep view an object in front hides
    little of what stands behind it). The default ``stand`` draws exactly what it always drew."""
    if cfg.camera_pose != "stand":
        return _sample_other_camera(cfg, rng, target, low_half)
    r = rng.uniform(*cfg.distance_m)
    e0, e1 = cfg.elevation_deg
    el = np.deg2rad(rng.uniform(e0, 0.5 * (e0 + e1) if low_half else e1))
    az = rng.uniform(0, 2 * np.pi)
    eye = np.asarray(target) + r * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    T = look_at_cam(eye, target)
    roll = np.eye(4)
    roll[:3, :3] = exact.rot_z(np.deg2rad(rng.uniform(-cfg.roll_deg, cfg.roll_deg)))
    return exact.snap(exact.mm(exact.snap(T), roll))     # the same bits on every machine (synth.exact)


def _sample_other_camera(cfg: SynthConfig, rng, target, low_half: bool) -> np.ndarray:
    """``table_from_cam`` of the opt-in poses (``down``, ``rolled``, ``steep``, ``any``)."""
    kind = cfg.camera_pose
    if kind == "any":
        kind = ("stand", "down", "rolled", "steep")[int(rng.integers(4))]
    r = rng.uniform(*cfg.distance_m)
    az = rng.uniform(0, 2 * np.pi)
    if kind == "down":
        el = np.pi / 2
    elif kind == "steep":
        el = np.deg2rad(rng.uniform(75.0, 89.0))
    else:                                              # stand or rolled: the stand's elevations
        e0, e1 = cfg.elevation_deg
        el = np.deg2rad(rng.uniform(e0, 0.5 * (e0 + e1) if low_half else e1))
    horiz = np.array([np.cos(az), np.sin(az), 0.0])
    eye = np.asarray(target) + r * np.array([np.cos(el) * horiz[0], np.cos(el) * horiz[1], np.sin(el)])
    # the image's up is the horizontal direction towards the camera's foot, so a vertical axis
    # stays well defined (straight down: any yaw, drawn by ``az``)
    T = look_at_cam(eye, target, up=(0.0, 0.0, 1.0) if el < np.deg2rad(89.5) else -horiz)
    roll_deg = rng.uniform(-cfg.roll_deg, cfg.roll_deg) + (180.0 if kind == "rolled" else 0.0)
    roll = np.eye(4)
    roll[:3, :3] = exact.rot_z(np.deg2rad(roll_deg))
    return exact.snap(exact.mm(exact.snap(T), roll))


def _make_placed(cat: Category, rng, xy, yaw) -> Placed:
    tpl = template(cat, int(rng.integers(N_VARIANTS)))
    s = rng.uniform(*tpl.scale_range)
    k = int(rng.choice(len(tpl.rest_probs), p=tpl.rest_probs))
    rest = tpl.rest_from_obj[k].copy()
    rest[:3, 3] *= s                                   # the scaled mesh rests the same way
    place = np.eye(4)
    place[:3, :3] = exact.rot_z(yaw)
    place[:2, 3] = exact.snap(xy)
    # BLAS-free products of snapped factors, snapped again (synth.exact): the pose, the
    # vertices and the box are the same bits on every machine, and so is every decision on them
    table_from_obj = exact.snap(exact.mm(place, rest))
    mesh = trimesh.Trimesh(exact.snap(tpl.mesh.vertices * s), tpl.mesh.faces, process=False)
    verts = exact.transform(table_from_obj, mesh.vertices)
    z_low = verts[:, 2].min()
    verts[:, 2] -= z_low                               # exact contact with z = 0
    table_from_obj[2, 3] -= z_low
    verts = exact.snap(verts)
    if cat.rest == "upright":
        # an upright object's own axes are yaw-only: its box follows them (a mug's box runs
        # along its handle, 0.116 x 0.080 as DESIGN.md lists it, not the diagonal
        # minimum-area rectangle that a thin handle allows)
        box = yaw_box_at(verts, float(exact.snap(np.arctan2(table_from_obj[1, 0], table_from_obj[0, 0]))), z_min=0.0)
    else:
        box = yaw_box_from_points(verts, z_min=0.0)
    return Placed(cat, mesh, table_from_obj, verts, exact.snap_box(box))


def _grown(boxes: list[Box3D], margin: float):
    """Stacked ``(centers, sizes, Rs)`` of boxes grown by ``margin`` metres on every side in x, y."""
    c, sz, R = stack_boxes(boxes)
    return c, sz + np.array([2 * margin, 2 * margin, 0.0]), R


def _rects_overlap(box: Box3D, others: list[Box3D], margin: float) -> bool:
    """Whether ``box``'s footprint (grown by ``margin``) overlaps any of ``others``'. All boxes
    rest on the table (z from 0), so the 3D separating-axis test decides the footprints."""
    return bool(others) and bool(boxes_overlap(_grown([box], margin), _grown(others, margin)).any())


def _in_view(box: Box3D, cam: Camera, cam_from_table, margin_px: int) -> bool:
    corners = box_corners(box.center[None], box.size[None], box.R[None])[0]
    pc = exact.transform(cam_from_table, corners)
    if np.any(pc[:, 2] < 0.15):
        return False
    u = cam.K[0, 0] * pc[:, 0] / pc[:, 2] + cam.K[0, 2]
    v = cam.K[1, 1] * pc[:, 1] / pc[:, 2] + cam.K[1, 2]
    return bool(u.min() >= margin_px and v.min() >= margin_px and u.max() <= cam.width - 1 - margin_px
                and v.max() <= cam.height - 1 - margin_px)


def place_random(cat, rng, placed, cam, cam_from_table, cfg, radius, centre=(0.0, 0.0), tries=40, support=None):
    """Rejection-sample a free, fully visible resting pose within ``radius`` of ``centre``
    (and, given ``support(box) -> bool``, one that stands on the support)."""
    for _ in range(tries):
        rad = radius * np.sqrt(rng.random())
        ang = rng.uniform(0, 2 * np.pi)
        xy = np.asarray(centre) + rad * exact.snap([np.cos(ang), np.sin(ang)])
        p = _make_placed(cat, rng, xy, rng.uniform(-np.pi, np.pi))
        if _in_view(p.box, cam, cam_from_table, cfg.image_margin_px) and not _rects_overlap(
                p.box, [q.box for q in placed], cfg.footprint_margin_m) and (support is None or support(p.box)):
            return p
    return None


def _vf(target: Placed, occluders: list[Placed], cam, table_from_cam, timings) -> float:
    """Visible fraction of ``target`` with all ``occluders`` present together."""
    starts = np.cumsum([0] + [len(o.verts_table) for o in occluders[:-1]])
    verts = np.concatenate([o.verts_table for o in occluders])
    faces = np.concatenate([o.mesh.faces + k for o, k in zip(occluders, starts, strict=True)])
    return float(visible_fraction_candidates((target.verts_table, target.mesh.faces),
                                             [(verts, faces)], cam, table_from_cam, timings=timings)[0])


def place_occluder(catalogue, target: Placed, rng, cam, cam_from_table, table_from_cam, cfg, timings,
                   tries: int = 8):
    """Put an object between the camera and ``target`` so that about half the target is hidden.

    The occluder stands on the camera side of the target (footprints apart by their bounding
    circles) and slides sideways; the lateral offset whose visible fraction is nearest the middle
    of ``cfg.occluded_visible`` wins. Returns the occluder or None.
    """
    lo, hi = cfg.occluded_visible
    goal = 0.5 * (lo + hi)
    t_xy = target.box.center[:2]
    to_cam = table_from_cam[:2, 3] - t_xy
    u = exact.snap(to_cam / max(exact.norm(to_cam), 1e-9))
    v = np.array([-u[1], u[0]])
    t_h = target.box.size[2]
    names = [n for n in catalogue.names() if catalogue[n].nominal_height() >= 1.1 * t_h] or catalogue.names()
    r_t = 0.5 * exact.norm(target.box.size[:2])
    for _ in range(tries):
        cat = catalogue[names[int(rng.integers(len(names)))]]
        probe = _make_placed(cat, rng, np.zeros(2), rng.uniform(-np.pi, np.pi))
        for _ in range(6):                    # its resting pose must stand taller than the target
            if probe.box.size[2] >= 1.1 * t_h:
                break
            cat = catalogue[names[int(rng.integers(len(names)))]]
            probe = _make_placed(cat, rng, np.zeros(2), rng.uniform(-np.pi, np.pi))
        else:
            continue
        r_o = 0.5 * exact.norm(probe.box.size[:2])
        offsets = np.linspace(-(r_t + r_o), r_t + r_o, 13)
        gap = cfg.footprint_margin_m + rng.uniform(0.0, 0.02)
        lat = offsets[:, None] * v[None]
        dist = _closest_free(probe, target, u, lat, r_t + r_o, cfg) + gap
        cands = [_shift(probe, t_xy + di * u + li) for di, li in zip(dist, lat, strict=True)]
        cands = [c for c in cands if _in_view(c.box, cam, cam_from_table, cfg.image_margin_px)]
        if not cands:
            continue
        vf = visible_fraction_candidates((target.verts_table, target.mesh.faces),
                                         [(c.verts_table, c.mesh.faces) for c in cands],
                                         cam, table_from_cam, timings=timings)
        ok = (vf >= lo) & (vf <= hi)
        # visible fractions are ratios of pixel counts: exact, and the first of equal ones wins
        best = cands[int(np.argmin(np.where(ok, np.abs(vf - goal), np.inf)))] if ok.any() else None
        if best is not None:
            return best
    return None


def _closest_free(probe: Placed, target: Placed, u, laterals, d_max, cfg) -> np.ndarray:
    """Smallest distances (k,) along ``u`` at which ``probe`` shifted sideways by each of
    ``laterals`` (k, 2) clears ``target``'s footprint; bisection, all k at once."""
    m = cfg.footprint_margin_m
    k = len(laterals)
    pc, ps, pR = _grown([probe.box], m)
    tgt = _grown([target.box], m)
    c0 = target.box.center[:2] + laterals
    lo, hi = np.zeros(k), np.full(k, d_max + 2 * m)
    for _ in range(12):
        mid = 0.5 * (lo + hi)
        centers = np.repeat(pc, k, axis=0)
        centers[:, :2] = c0 + mid[:, None] * u
        hit = boxes_overlap((centers, np.repeat(ps, k, 0), np.repeat(pR, k, 0)), tgt)[:, 0]
        lo, hi = np.where(hit, mid, lo), np.where(hit, hi, mid)
    return hi


def _shift(p: Placed, xy) -> Placed:
    T = p.table_from_obj.copy()
    delta = np.asarray(xy) - p.box.center[:2]
    T[:2, 3] += delta
    verts = p.verts_table.copy()
    verts[:, :2] += delta
    box = Box3D.trusted(np.r_[p.box.center[:2] + delta, p.box.center[2]], p.box.size, p.box.R)
    return Placed(p.category, p.mesh, T, verts, box)


def _compose(mix, catalogue, cfg, rng, cam, table_from_cam, timings, support=None):
    cam_from_table = invert_rigid(table_from_cam)
    dist = exact.norm(table_from_cam[:3, 3])
    radius = 0.3 * dist
    names = catalogue.names()
    pick = lambda: catalogue[names[int(rng.integers(len(names)))]]   # noqa: E731
    placed: list[Placed] = []
    target_idx = None
    if mix == "single":
        p = place_random(pick(), rng, placed, cam, cam_from_table, cfg, 0.4 * radius, support=support)
        return ([p], None) if p is not None else (None, None)
    if mix == "multi":
        k = int(rng.integers(cfg.multi_objects[0], cfg.multi_objects[1] + 1))
        for _ in range(k):
            p = place_random(pick(), rng, placed, cam, cam_from_table, cfg, radius, support=support)
            if p is not None:
                placed.append(p)
        return (placed, None) if len(placed) >= min(2, k) else (None, None)
    if mix == "bin":
        return _compose_bin(catalogue, cfg, rng, cam, cam_from_table, radius)
    # occluded: a target, an occluder in front of it, and up to two distractors behind or beside
    tgt = place_random(pick(), rng, [], cam, cam_from_table, cfg, 0.3 * radius, support=support)
    if tgt is None:
        return None, None
    occ = place_occluder(catalogue, tgt, rng, cam, cam_from_table, table_from_cam, cfg, timings)
    if occ is None:
        return None, None
    placed = [tgt, occ]
    target_idx = 0
    for _ in range(int(rng.integers(0, 3))):
        p = place_random(pick(), rng, placed, cam, cam_from_table, cfg, radius, support=support)
        if p is not None and cfg.occluded_visible[0] <= _vf(tgt, placed[1:] + [p], cam, table_from_cam, timings):
            placed.append(p)
    return placed, target_idx


@dataclass(frozen=True)
class Bin:
    """A tray standing on the table around the look-at point (table frame, metres): inner side
    lengths ``inner`` (2,), wall ``height`` and ``thickness``, turned by ``yaw`` (radians) about
    the table's z axis. Its floor is the table; its walls are rendered (depth, colour) but are not
    objects (no mask id, no ground-truth box)."""

    inner: np.ndarray
    height: float
    thickness: float
    yaw: float

    def walls_mesh(self) -> trimesh.Trimesh:
        """The four walls as one mesh, table frame."""
        a, b = 0.5 * self.inner
        t, h = self.thickness, self.height
        parts = []
        for ext, xy in (((2 * a + 2 * t, t, h), (0.0, b + t / 2)), ((2 * a + 2 * t, t, h), (0.0, -b - t / 2)),
                        ((t, 2 * b, h), (a + t / 2, 0.0)), ((t, 2 * b, h), (-a - t / 2, 0.0))):
            w = trimesh.creation.box(extents=ext)
            w.apply_translation([xy[0], xy[1], h / 2])
            parts.append(w)
        m = trimesh.util.concatenate(parts)
        T = np.eye(4)
        T[:3, :3] = exact.rot_z(self.yaw)
        return trimesh.Trimesh(exact.snap(exact.transform(T, m.vertices)), m.faces, process=False)

    def holds(self, box: Box3D, margin: float) -> bool:
        """Whether ``box``'s footprint lies inside the walls with ``margin`` metres to spare."""
        c = box_corners(box.center[None], box.size[None], box.R[None])[0][:, :2]
        local = exact.mm(c, exact.rot_z(self.yaw)[:2, :2])  # table xy -> bin xy
        return bool(np.all(np.abs(local) <= 0.5 * self.inner - margin))


def _compose_bin(catalogue, cfg, rng, cam, cam_from_table, radius):
    """A ``bin`` scene: a tray around the look-at point and 1..``multi_objects[1]`` objects inside."""
    lo, hi = cfg.bin_inner_m
    tray = Bin(np.sort(rng.uniform(lo, hi, 2))[::-1].copy(), float(rng.uniform(*cfg.bin_wall_height_m)),
               cfg.bin_wall_thickness_m, float(rng.uniform(-np.pi, np.pi)))
    names = catalogue.names()
    k = int(rng.integers(1, cfg.multi_objects[1] + 1))
    placed: list[Placed] = []
    for _ in range(k):
        for _ in range(40):
            cat = catalogue[names[int(rng.integers(len(names)))]]
            xy = (rng.random(2) - 0.5) * tray.inner
            xy = exact.mv(exact.rot_z(tray.yaw)[:2, :2], xy)
            p = _make_placed(cat, rng, xy, rng.uniform(-np.pi, np.pi))
            if (tray.holds(p.box, cfg.footprint_margin_m) and _in_view(p.box, cam, cam_from_table, cfg.image_margin_px)
                    and not _rects_overlap(p.box, [q.box for q in placed], cfg.footprint_margin_m)):
                placed.append(p)
                break
    return (placed, None, tray) if placed else (None, None, None)


@dataclass(frozen=True)
class Arm:
    """A "robot arm": an upright cylinder standing on the table at ``xy`` (table frame, metres),
    rendered like the table (no mask id, no ground-truth box), an obstacle outside the workspace."""

    xy: np.ndarray
    radius: float
    height: float

    def mesh(self) -> trimesh.Trimesh:
        m = trimesh.creation.cylinder(radius=self.radius, height=self.height, sections=32)
        m.apply_translation([self.xy[0], self.xy[1], self.height / 2])
        return trimesh.Trimesh(exact.snap(m.vertices), m.faces, process=False)


def _footprint(boxes: list[Box3D]) -> tuple[np.ndarray, np.ndarray]:
    c = np.concatenate([box_corners(b.center[None], b.size[None], b.R[None])[0][:, :2] for b in boxes])
    return c.min(0), c.max(0)


def add_clutter(placed: list[Placed], catalogue, cfg: SynthConfig, rng, cam, table_from_cam):
    """Clutter outside a workspace (``SynthConfig.clutter``). The workspace is the axis-aligned
    box (table frame, metres) around the footprints of ``placed`` grown by ``workspace_margin_m``,
    z from -0.05 to 0.5 m. Returns ``(workspace (lo (3,), hi (3,)), arm or None, outside objects)``:
    an ``Arm`` standing ``arm_gap_m`` beyond the workspace side farthest from the camera (the
    nearest other side in view if not), and up to two catalogue objects placed wholly outside the
    workspace box, in view, free of the others."""
    cam_from_table = invert_rigid(table_from_cam)
    lo, hi = _footprint([p.box for p in placed])
    lo, hi = lo - cfg.workspace_margin_m, hi + cfg.workspace_margin_m
    ws = (np.r_[lo, -0.05], np.r_[hi, 0.5])
    mid = 0.5 * (lo + hi)
    away = mid - table_from_cam[:2, 3]               # from the camera's foot towards the objects
    sides = sorted([(0, 1.0), (0, -1.0), (1, 1.0), (1, -1.0)], key=lambda t: -t[1] * away[t[0]])
    r, height = cfg.arm_radius_m, float(rng.uniform(*cfg.arm_height_m))
    gap = float(rng.uniform(*cfg.arm_gap_m))
    arm = None
    for ax, sign in sides:
        xy = mid.copy()
        xy[ax] = (hi[ax] if sign > 0 else lo[ax]) + sign * (r + gap)
        base = canonical_yaw_box(np.r_[xy, 0.05], (2 * r, 2 * r), 0.1, 0.0)
        if _in_view(base, cam, cam_from_table, cfg.image_margin_px):
            arm = Arm(xy, r, height)
            break
    outside: list[Placed] = []
    arm_box = [canonical_yaw_box(np.r_[arm.xy, height / 2], (2 * r, 2 * r), height, 0.0)] if arm is not None else []
    names = catalogue.names()
    for _ in range(2):
        for _ in range(40):
            cat = catalogue[names[int(rng.integers(len(names)))]]
            ax, sign = sides[1 + int(rng.integers(3))]
            xy = np.array([rng.uniform(lo[0], hi[0]), rng.uniform(lo[1], hi[1])])
            xy[ax] = (hi[ax] if sign > 0 else lo[ax]) + sign * rng.uniform(0.08, 0.2)
            p = _make_placed(cat, rng, xy, rng.uniform(-np.pi, np.pi))
            plo, phi = _footprint([p.box])
            clear = np.any(plo > hi) or np.any(phi < lo)            # wholly outside the workspace
            if clear and _in_view(p.box, cam, cam_from_table, cfg.image_margin_px) and not _rects_overlap(
                    p.box, [q.box for q in placed + outside] + arm_box, cfg.footprint_margin_m):
                outside.append(p)
                break
    return ws, arm, outside


def make_scene(catalogue: Catalogue, cfg: SynthConfig, seed: int, index: int,
               timings: dict | None = None, mix: str | None = None) -> tuple[Scene, dict[str, trimesh.Trimesh]]:
    """Generate scene ``index`` of the synthetic set with ``seed``.

    Returns the Scene (rgb, depth in metres, camera with exact ``table_from_cam``, instance mask,
    ground truth with amodal yaw boxes in the table frame and visible fractions) and its meshes
    (``{"meshes/<id>.ply": mesh in the obj frame}``). Raises ``GGDataError`` if no layout is found,
    ``ConfigError`` if a category of the catalogue has no mesh (``Catalogue.require_meshes``).
    """
    catalogue.require_meshes()
    rng = scene_rng(seed, index)
    names = [m for m, _ in cfg.mix]
    w = np.array([x for _, x in cfg.mix], dtype=float)
    drawn = names[int(rng.choice(len(names), p=w / w.sum()))]
    mix = mix or drawn
    if cfg.room is not None:
        return _make_room_scene(catalogue, cfg, seed, index, rng, mix, timings)
    t0 = time.perf_counter()
    for _ in range(12):
        table_from_cam = sample_camera(cfg, rng, low_half=(mix == "occluded"))
        cam = cfg.camera(table_from_cam)
        placed, target_idx, *tray = _compose(mix, catalogue, cfg, rng, cam, table_from_cam, timings)
        if placed:
            break
    else:
        raise GGDataError(f"scene {index} (seed {seed}, mix {mix}): no valid layout found in 12 tries")
    clutter = None
    if cfg.clutter:
        ws, arm, outside = add_clutter(placed, catalogue, cfg, rng, cam, table_from_cam)
        clutter = (ws, arm, len(placed), len(outside))
        placed = placed + outside
    t1 = time.perf_counter()
    out = _render(placed, target_idx, mix, cfg, rng, cam, table_from_cam, seed, index, timings,
                  tray[0] if tray else None, clutter)
    if timings is not None:
        timings["compose_s"] = timings.get("compose_s", 0.0) + t1 - t0
        timings["render_s"] = timings.get("render_s", 0.0) + time.perf_counter() - t1
    return out


def _render(placed, target_idx, mix, cfg, rng, cam, table_from_cam, seed, index, timings, tray=None,
            clutter=None, room=None):
    tw, tl = cfg.table_size_m
    table = trimesh.creation.box(extents=[tw, tl, 0.03])
    table.apply_translation([0, 0, -0.015])
    layout = room[1] if room is not None else None
    if layout is not None and layout.parts:            # the room's own support is geometry 0
        table = layout.parts[0].mesh
    if tray is not None:                               # the walls render with the table (mask 0)
        table = trimesh.util.concatenate([table, tray.walls_mesh()])
    if clutter is not None and clutter[1] is not None:  # so does the arm
        table = trimesh.util.concatenate([table, clutter[1].mesh()])
    colours = np.stack([np.clip(np.asarray(p.category.colours[int(rng.integers(len(p.category.colours)))])
                                + rng.uniform(-0.05, 0.05, 3), 0, 1) for p in placed])
    table_rgb = np.array([0.62, 0.45, 0.30]) * rng.uniform(0.8, 1.15) + rng.uniform(-0.04, 0.04, 3)
    el, az = np.deg2rad(rng.uniform(40, 80)), rng.uniform(0, 2 * np.pi)
    light = Light(exact.snap([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]))
    extras, albedo_fn = None, None
    texture_seed = int(rng.integers(1 << 30))
    if room is not None:
        from goalgrasp_data.synth import rooms

        kind, layout, rrng = room
        own = rooms.light_of(kind, table_from_cam, rrng)
        if own is not None:
            light = Light(own)
        extras = [(p.mesh.vertices, p.mesh.faces) for p in layout.parts[1:]] or None
        if layout.parts or layout.table_texture is not None:
            albedo_fn = rooms.surface_albedo(layout, np.clip(table_rgb, 0, 1), texture_seed, len(placed))
    object_meshes = [(p.verts_table, p.mesh.faces) for p in placed]
    out = render_scene(cam, table_from_cam, (table.vertices, table.faces),
                       object_meshes, colours, np.clip(table_rgb, 0, 1),
                       light, cfg.noise, rng, timings, texture_seed=texture_seed, extra_meshes=extras,
                       albedo_fn=albedo_fn)
    depth = out.depth
    if room is not None:
        rec = rooms.support_record(kind, table_from_cam, layout)
        if cfg.room.depth_noise is not None:
            depth, counts = rooms.apply_depth_noise(out.depth, out.depth_clean, cam, table_from_cam,
                                                    [(table.vertices, table.faces)] + object_meshes + list(extras or ()),
                                                    cfg.room.depth_noise, rrng, timings)
            rec["depth_noise"] = counts
    objects, meshes = [], {}
    for i, p in enumerate(placed):
        oid = i + 1
        vis, amo = int(out.visible_px[i]), int(out.amodal_px[i])
        rel = f"meshes/{oid}.ply"
        meshes[rel] = p.mesh
        objects.append(ObjectGT(oid, p.category.name, p.category.shape_class, p.box, p.table_from_obj, rel,
                                float(vis / amo) if amo else 0.0, vis, amo))
    extra = {"light_direction_table": light.direction_table.tolist()}
    if room is not None:
        extra["room"] = rec
    if tray is not None:
        extra["bin"] = {"inner_m": tray.inner.tolist(), "wall_height_m": tray.height,
                        "wall_thickness_m": tray.thickness, "yaw_rad": tray.yaw}
    workspace = None
    if clutter is not None:
        from goalgrasp_data.scene.workspace import Workspace

        (lo, hi), arm, n_in, n_out = clutter
        workspace = Workspace(lo, hi, None, "synthetic clutter")
        extra["clutter"] = {"workspace_box_table": {"min": lo.tolist(), "max": hi.tolist()},
                            "arm": None if arm is None else {"xy_m": arm.xy.tolist(), "radius_m": arm.radius,
                                                             "height_m": arm.height},
                            "outside_ids": list(range(n_in + 1, n_in + n_out + 1))}
    gt = SceneGT(tuple(objects), mix, int(seed), int(index), None if target_idx is None else target_idx + 1, extra)
    scene = Scene(out.rgb, depth, cam, out.mask, gt, name=f"scene_{index:06d}", workspace=workspace)
    return scene, meshes


def _make_room_scene(catalogue, cfg: SynthConfig, seed, index, rng, mix, timings):
    """``make_scene`` with ``cfg.room`` (``synth.rooms``): the kind, layout, colours and depth
    artefacts come from ``room_rng(seed, index)``, the camera and objects from ``rng``. A room
    table's objects stand inside its edges (a ``bin`` mix there is ``multi``); a tote's and a
    shelf's are 1..min(multi_objects high, 6 or 5) objects inside the container (mix ``bin``)."""
    from goalgrasp_data.synth import rooms

    rrng = rooms.room_rng(seed, index)
    kind = rooms.draw_kind(cfg.room, rrng)
    if kind == "room" and mix == "bin":
        mix = "multi"
    if kind in ("tote", "shelf"):
        mix = "bin"
    t0 = time.perf_counter()
    tray, clutter = None, None
    for _ in range(12):
        if kind in ("table", "textured"):
            table_from_cam = sample_camera(cfg, rng, low_half=(mix == "occluded"))
        else:
            table_from_cam = rooms.room_camera(kind, rng, cfg.roll_deg)
        cam = cfg.camera(table_from_cam)
        layout = rooms.layout_of(kind, table_from_cam, rrng, cfg.room)
        if kind in ("tote", "shelf"):
            placed, target_idx = _compose_inside(layout, catalogue, cfg, rng, cam, invert_rigid(table_from_cam)), None
        else:
            on = None if layout.support is None else (lambda b, r=layout.support: r.holds(b, 0.01))
            placed, target_idx, *tr = _compose(mix, catalogue, cfg, rng, cam, table_from_cam, timings, support=on)
            tray = tr[0] if tr else None
            if placed and on is not None and not all(on(p.box) for p in placed):
                placed = None                          # an occluder off the table's edge
        if placed:
            break
    else:
        raise GGDataError(f"scene {index} (seed {seed}, room kind {kind}, mix {mix}): no valid layout found in 12 tries")
    if kind == "room":
        _room_distractors(layout, catalogue, rrng)
    if cfg.clutter:
        ws, arm, outside = add_clutter(placed, catalogue, cfg, rng, cam, table_from_cam)
        clutter = (ws, arm, len(placed), len(outside))
        placed = placed + outside
    t1 = time.perf_counter()
    out = _render(placed, target_idx, mix, cfg, rng, cam, table_from_cam, seed, index, timings, tray, clutter,
                  room=(kind, layout, rrng))
    if timings is not None:
        timings["compose_s"] = timings.get("compose_s", 0.0) + t1 - t0
        timings["render_s"] = timings.get("render_s", 0.0) + time.perf_counter() - t1
    return out


def _compose_inside(layout, catalogue, cfg, rng, cam, cam_from_table):
    """Objects inside a tote or a shelf bin (``layout.support``), free of each other, in view and
    (a shelf) lower than the board above."""
    rect = layout.support
    names = catalogue.names()
    k = int(rng.integers(1, min(cfg.multi_objects[1], layout.max_objects) + 1))
    placed: list[Placed] = []
    for _ in range(k):
        for _ in range(40):
            cat = catalogue[names[int(rng.integers(len(names)))]]
            xy = rect.center + exact.mv(exact.rot_z(rect.yaw)[:2, :2], (rng.random(2) - 0.5) * 2 * rect.half)
            p = _make_placed(cat, rng, xy, rng.uniform(-np.pi, np.pi))
            if (rect.holds(p.box, cfg.footprint_margin_m)
                    and (layout.max_height is None or p.box.size[2] <= layout.max_height)
                    and _in_view(p.box, cam, cam_from_table, cfg.image_margin_px)
                    and not _rects_overlap(p.box, [q.box for q in placed], cfg.footprint_margin_m)):
                placed.append(p)
                break
    return placed or None


def _room_distractors(layout, catalogue, rrng):
    """Catalogue objects beyond a room's table (rendered as parts of the room: mask 0, no box, not
    objects of the table's scene): one on each piece of furniture with probability 0.6, and one on
    the floor beside the table with probability 0.5."""
    from goalgrasp_data.synth.rooms import Part

    names = catalogue.names()
    spots = [(np.asarray(f["xy_m"]), f["top_z_m"], 0.08) for f in layout.record["furniture"] if rrng.random() < 0.6]
    if rrng.random() < 0.5:
        t = layout.record["table"]
        a = np.array([np.cos(t["yaw_rad"]), np.sin(t["yaw_rad"])])
        b = np.array([-a[1], a[0]])
        side = 1.0 if rrng.random() < 0.5 else -1.0
        spots.append((np.asarray(t["center_xy_m"]) + b * side * (t["size_m"][1] / 2 + 0.2), layout.record["floor_z_m"], 0.05))
    layout.record["distractor_objects"] = []
    for xy, z, jitter in spots:
        cat = catalogue[names[int(rrng.integers(len(names)))]]
        p = _make_placed(cat, rrng, xy + rrng.uniform(-jitter, jitter, 2), rrng.uniform(-np.pi, np.pi))
        m = trimesh.Trimesh(p.verts_table + np.array([0.0, 0.0, z]), p.mesh.faces, process=False)
        rgb = np.clip(np.asarray(cat.colours[int(rrng.integers(len(cat.colours)))], dtype=float), 0, 1)
        layout.parts.append(Part("distractor object", m, rgb))
        layout.record["distractor_objects"].append({"category": cat.name, "xy_m": [float(v) for v in p.box.center[:2]],
                                                    "z_m": float(z)})
