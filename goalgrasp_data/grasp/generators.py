"""Heuristic grasp generators, one per shape class, registered by name (STYLE.md habit 7).

Every generator is pure and vectorised: it takes a ``ShapeInput`` (the box size, the object's
points in the box frame when enough are visible, the category's grasp parameters), the gripper
and an rng, and returns a ``GraspSet`` in the **box frame** ``obj``: origin at the box centre,
axes along the box axes; for RCV and ground-truth boxes (yaw-only in the table frame) +z is up.
Lengths in metres, angles in radians. The caller moves grasps into the table or camera frame.

The box generator is the paper's Algorithm 1. The paper's supplementary material with the other
six is not public; ours follow DESIGN.md's proposals (``docs/grasp_generators.md`` shows each).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from goalgrasp_data.errors import ConfigError
from goalgrasp_data.grasp.graspset import GraspSet, frames_from_xy, kind_code, rotate_about_closing
from goalgrasp_data.grasp.gripper import GripperSpec
from goalgrasp_data.scene.model import ShapeClass


@dataclass(frozen=True)
class GraspConfig:
    """Sampling and filter parameters (all from the pipeline config, none hard-coded in code).

    samples : grasp points per sampling trajectory or per ring (box: Alg. 1's N).
    tilt_rad : the random tilt about Y of Alg. 1, drawn in [-tilt_rad, tilt_rad] (paper: pi/4).
    th0 : Eq. 2 threshold on 1 - cos(X, g) (DESIGN.md: 1.05). th1_m : Eq. 3 height above the
    table (0.015 m). th2_m : Eq. 5 clearance to other boxes (0.03 m). alpha : Eq. 6 weight (0.5).
    min_points : object points needed to use them instead of the box alone.
    clearance_m : extra opening beyond an object's extent for grasps sized from points or from
    round bodies' boxes (``opening_for``).
    box_clearance_m : the same for Alg. 1's box grasps (default 0.012, beyond the paper); 0 keeps
    the paper's width, the box's exact extent along Y. A detected box fitted to the faces the
    camera saw is within a few millimetres of the body either way, and the exact width then puts
    a finger into it (docs/grasp_generators.md).
    rim_width_m : finger opening for rim and handle grasps (straddles a wall or bar).
    rim_depth_m : how far the fingers reach over a container's rim.
    rim_tilt_rad : random tilt about Y of rim grasps (containers, rings), in [-r, r].
    line_tilt_rad : random tilt about the centreline of curved and tool grasps, in [-r, r].
    gripper_filters : also reject grasps whose gripper model (fingers, palm) comes nearer than
    ``table_clearance_m`` to the table or overlaps another object's box (beyond the paper).
    observed_filters : where the depth image is given (``scene_grasps(observation=...)``), also
    reject grasps whose gripper (fingers, palm, approach sweep of ``approach_sweep_m`` from the
    pre-grasp pose) comes within ``observed_margin_m`` of ``observed_min_points`` observed points
    above the table (a few, as depth noise at grazing incidence scatters single points), and
    grasps with fewer than ``empty_min_points`` of the target's points between the pads
    (``grasp.observed``); the fingers' share of volume the camera did not see as free (samples
    behind the surface by more than ``unseen_tol_m``) is stored as ``unknown_share``.
    refine_openings : before filtering, widen openings to the target's observed points between
    the pads plus ``clearance_m`` (never past Eq. 4) and mark them ``refined``.
    fingertip_max_mu : the friction coefficient the fingertip grasps of round bodies wider than
    ``w_max`` may rely on: where their two contacts are not in force closure at it, the candidate
    stays the paper's grasp through the centre at the body's width, which Eq. 4 rejects (0.4,
    the value ``grasp.quality`` judges success at; set it to your pads).
    """

    samples: int = 20
    tilt_rad: float = np.pi / 4
    th0: float = 1.05
    th1_m: float = 0.015
    th2_m: float = 0.03
    alpha: float = 0.5
    min_points: int = 60
    clearance_m: float = 0.012
    box_clearance_m: float = 0.012
    rim_width_m: float = 0.022
    rim_depth_m: float = 0.012
    rim_tilt_rad: float = 0.2
    line_tilt_rad: float = 0.4
    gripper_filters: bool = True
    table_clearance_m: float = 0.001
    observed_filters: bool = True
    observed_margin_m: float = 0.0
    observed_min_points: int = 5
    approach_sweep_m: float = 0.05
    empty_min_points: int = 5
    unseen_tol_m: float = 0.005
    refine_openings: bool = True
    fingertip_max_mu: float = 0.4

    def __post_init__(self):
        if self.samples < 1:
            raise ConfigError(f"grasp.samples must be >= 1, got {self.samples}")
        if not 0 <= self.alpha <= 1:
            raise ConfigError(f"grasp.alpha must be in [0, 1], got {self.alpha}")
        for f in ("th1_m", "th2_m", "clearance_m", "box_clearance_m", "rim_width_m", "tilt_rad", "table_clearance_m",
                  "observed_margin_m", "observed_min_points", "approach_sweep_m", "empty_min_points", "unseen_tol_m",
                  "fingertip_max_mu"):
            if getattr(self, f) < 0:
                raise ConfigError(f"grasp.{f} must be >= 0, got {getattr(self, f)}")


@dataclass(frozen=True)
class ShapeInput:
    """What a generator sees of one object.

    size : (3,) box extents, metres, along the box axes. points : (n, 3) object points in the box
    frame, metres, or None. category : catalogue name. params : the category's ``grasp`` entry
    from the catalogue (e.g. ``open_top``, ``handle``, ``inner_ratio``).
    """

    size: np.ndarray
    points: np.ndarray | None = None
    category: str = ""
    params: dict = field(default_factory=dict)

    def usable_points(self, cfg: GraspConfig) -> np.ndarray | None:
        p = self.points
        return p if p is not None and len(p) >= cfg.min_points else None


Generator = Callable[[ShapeInput, GripperSpec, GraspConfig, np.random.Generator], GraspSet]


class GraspRegistry:
    """Maps a shape class to its generator. An instance, not a global: tests build empty ones."""

    def __init__(self):
        self._gens: dict[ShapeClass, Generator] = {}

    def register(self, shape_class: ShapeClass):
        def deco(fn: Generator) -> Generator:
            self._gens[ShapeClass(shape_class)] = fn
            return fn
        return deco

    def __getitem__(self, shape_class) -> Generator:
        try:
            return self._gens[ShapeClass(shape_class)]
        except (KeyError, ValueError):
            raise ConfigError(f"no grasp generator for shape class {shape_class!r}; "
                              f"known: {sorted(str(k) for k in self._gens)}") from None

    def __contains__(self, shape_class) -> bool:
        try:
            return ShapeClass(shape_class) in self._gens
        except ValueError:
            return False

    def names(self) -> list[str]:
        return sorted(str(k) for k in self._gens)


def _make(R, T, w, d, kind: str) -> GraspSet:
    n = len(T)
    return GraspSet(R, T, np.broadcast_to(np.asarray(w, float), (n,)).copy(),
                    np.broadcast_to(np.asarray(d, float), (n,)).copy(), np.full(n, kind_code(kind), np.int16))


def opening_for(extent, gripper: GripperSpec, cfg: GraspConfig, clearance_m: float | None = None):
    """The finger opening (m) for a body ``extent`` (m) across the closing direction: the extent
    plus ``clearance_m`` (default ``cfg.clearance_m``), but no more than ``OPENING_SPARE_M`` short of w_max (never less than
    the extent), so a body that fits keeps passing Eq. 4. Grasps sized from a box need the room:
    a detected box a few millimetres short of the body would otherwise put the fingers into it."""
    e = np.asarray(extent, float)
    c = cfg.clearance_m if clearance_m is None else clearance_m
    return np.minimum(e + c, np.maximum(e, gripper.w_max_m - OPENING_SPARE_M))


def _perpendicular(X: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A random unit vector perpendicular to each row of X (n, 3)."""
    r = rng.normal(size=X.shape)
    r -= np.einsum("ij,ij->i", r, X)[:, None] * X
    return r / np.linalg.norm(r, axis=1, keepdims=True)


def extent_along(size: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Extent (n,) of a box of ``size`` (3,) along unit directions ``dirs`` (n, 3) in its frame:
    sum_i size_i |dir_i| (our reading of Alg. 1's width formula, see docs/grasp_generators.md)."""
    return np.abs(dirs) @ np.asarray(size, float)


# ----------------------------------------------------------------------------------------------
# box: the paper's Algorithm 1
# ----------------------------------------------------------------------------------------------

#: the 12 sampling trajectories ST_0 of Alg. 1 in box coordinates: (face axis, face side, line
#: axis). Face axis a on side s (-1 min, +1 max); the line runs along `line` through the face's
#: middle. The paper lists them with coordinates 0..max; centred here.
ST0 = np.array([
    (1, -1, 2), (1, +1, 2), (0, -1, 2), (0, +1, 2),     # z lines on the y and x faces
    (2, -1, 1), (2, +1, 1), (0, -1, 1), (0, +1, 1),     # y lines on the z and x faces
    (2, -1, 0), (2, +1, 0), (1, -1, 0), (1, +1, 0),     # x lines on the z and y faces
])


def box_grasps(shape: ShapeInput, gripper: GripperSpec, cfg: GraspConfig, rng) -> GraspSet:
    """Alg. 1: for each of the 12 trajectories, N random points p on the line; X from p into the
    box (the inward face normal), Y perpendicular to the line and to X, Z = X x Y; width = the box's
    extent along Y; depth = min(l_x/2, l_y/2, l_z/2, gd); plus a copy rotated about Y by
    U(-tilt, tilt)."""
    s = np.asarray(shape.size, float)
    h = s / 2
    N = cfg.samples
    face, side, line = ST0[:, 0], ST0[:, 1], ST0[:, 2]
    other = 3 - face - line                                     # the third axis
    E = np.eye(3)
    t = rng.uniform(-1.0, 1.0, (12, N)) * h[line][:, None]     # position along each line
    p = np.zeros((12, N, 3))
    p[np.arange(12)[:, None], np.arange(N)[None], face[:, None]] = (side * h[face])[:, None]
    p[np.arange(12)[:, None], np.arange(N)[None], line[:, None]] = t
    X = np.repeat((-side[:, None] * E[face])[:, None], N, axis=1).reshape(-1, 3)
    Y = np.repeat(E[other][:, None], N, axis=1).reshape(-1, 3)
    R = frames_from_xy(X, Y)
    T = p.reshape(-1, 3)
    w = extent_along(s, Y)
    if cfg.box_clearance_m > 0:
        w = opening_for(w, gripper, cfg, cfg.box_clearance_m)
    d = min(h.min(), gripper.finger_depth_m)
    tilt = rotate_about_closing(R, rng.uniform(-cfg.tilt_rad, cfg.tilt_rad, len(R)))
    return _make(np.concatenate([R, tilt]), np.concatenate([T, T]), np.concatenate([w, w]), d, "box_face")


# ----------------------------------------------------------------------------------------------
# sphere: X through the centre, random roll, width = the ellipsoid's extent along Y
# ----------------------------------------------------------------------------------------------

#: an opening sized from an extent stops this short of w_max (m), so Eq. 4 keeps what fits
OPENING_SPARE_M = 0.001
#: a fingertip grasp's fingers stop where they clear the body by this much on each side (m)
FINGERTIP_MARGIN_M = 0.006


def sphere_grasps(shape: ShapeInput, gripper: GripperSpec, cfg: GraspConfig, rng) -> GraspSet:
    """Points p on the ellipsoid inscribed in the box (semi-axes size/2), X = -p/|p| through the
    centre, Y a random roll about X; width = the ellipsoid's extent along Y,
    2 sqrt(sum (a_i Y_i)^2), opened by ``opening_for``; depth
    min(|p|, gd). Where that width exceeds w_max, a fingertip
    grasp instead: opening 0.9 w_max, the fingertips at the depth where the ellipsoid's
    half-width along Y is ``FINGERTIP_MARGIN_M`` less than half the opening; but only where the
    ellipsoid's normals at the two fingertip contacts lie within the friction cone of
    ``cfg.fingertip_max_mu`` about the closing line (a chord of a large ball meets its surface
    obliquely: a grapefruit of 0.105 m needs mu >= 0.84, docs/eval_grasps.md). Elsewhere the
    candidate keeps the centre grasp at the body's width (rejected by Eq. 4, as in the paper)."""
    a = np.asarray(shape.size, float) / 2
    n = 12 * cfg.samples
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    p = u * a
    r = np.linalg.norm(p, axis=1)
    X = -p / r[:, None]
    Y = _perpendicular(X, rng)
    R = frames_from_xy(X, Y)
    w = 2 * np.sqrt(((a * R[:, :, 1]) ** 2).sum(1))
    d = np.minimum(r, gripper.finger_depth_m)
    wide = w >= gripper.w_max_m
    # open wider than the body by the clearance, as far as the gripper allows (a lemon's pointed
    # ends stick out of the inscribed ellipsoid)
    w = np.where(wide, w, opening_for(w, gripper, cfg))
    opening = 0.9 * gripper.w_max_m
    # fingertips where the body's half-width along Y is the half opening less a margin: the
    # smallest delta >= 0 with p + delta X +- h Y on the ellipsoid, h = opening / 2 - margin
    # (a quadratic in delta; a sphere's r - sqrt(r^2 - h^2) understated it on flattened bodies)
    h = opening / 2 - FINGERTIP_MARGIN_M
    Xa = R[:, :, 0] / a
    A = (Xa ** 2).sum(1)
    delta = np.full(n, np.inf)
    for side in (-1.0, 1.0):                       # both fingers clear: the shallower of the two
        q = (p + side * h * R[:, :, 1]) / a
        B, C = 2 * (q * Xa).sum(1), (q ** 2).sum(1) - 1
        delta = np.minimum(delta, (-B - np.sqrt(np.maximum(B ** 2 - 4 * A * C, 0.0))) / (2 * A))
    d_tip = np.clip(delta, 1e-3, gripper.finger_depth_m)
    # the contacts where the closing fingertips meet the body: on the ellipsoid at that depth, its
    # half-width along Y (at least the margin short of h); force closure needs each normal within
    # atan(mu) of the closing line (an antipodal pair, grasp.quality.antipodal_min_mu)
    c0 = p + d_tip[:, None] * R[:, :, 0]
    Ya = R[:, :, 1] / a
    qa, qb = (Ya ** 2).sum(1), 2 * ((c0 / a) * Ya).sum(1)
    qc = ((c0 / a) ** 2).sum(1) - 1
    disc = np.sqrt(np.maximum(qb ** 2 - 4 * qa * qc, 0.0))
    cos_min = np.ones(n)
    for t in ((-qb + disc) / (2 * qa), (-qb - disc) / (2 * qa)):
        nrm = (c0 + t[:, None] * R[:, :, 1]) / a ** 2
        cos_min = np.minimum(cos_min, np.abs((nrm * R[:, :, 1]).sum(1)) / np.linalg.norm(nrm, axis=1))
    holds = cos_min >= np.cos(np.arctan(cfg.fingertip_max_mu))
    tip = wide & holds
    w = np.where(tip, opening, w)
    d = np.where(tip, d_tip, d)
    out = _make(R, p, w, d, "sphere")
    out.kind[tip] = kind_code("sphere_fingertip")
    return out


# ----------------------------------------------------------------------------------------------
# cylinder: side rings (X radial, Y tangent), end caps, and axial grasps for short ones
# ----------------------------------------------------------------------------------------------

def cylinder_axis(size: np.ndarray) -> int:
    """The box axis along a cylinder: the one whose two other extents are most alike (the round
    cross-section). Ties go to z (an upright can). The same rule RCV's round fit uses
    (``geometry.round_fit.round_axis``), so a fitted box and its grasps agree on the axis."""
    from goalgrasp_data.geometry.round_fit import round_axis

    return round_axis(size)


def _ring_grasps(axis: int, radius: float, length: float, centre_shift, gripper, cfg, rng,
                 positions: np.ndarray, kind: str, width: float, skip_dir=None):
    """Grasps around a circular cross-section: for each axial position and angle phi, T on the
    surface, X radially inward, Y tangent (so the fingers close across the diameter)."""
    E = np.eye(3)
    ax = E[axis]
    b1, b2 = E[(axis + 1) % 3], E[(axis + 2) % 3]
    m = cfg.samples
    phi = rng.uniform(0, 2 * np.pi, (len(positions), m))
    radial = np.cos(phi)[..., None] * b1 + np.sin(phi)[..., None] * b2     # (k, m, 3)
    T = (np.asarray(centre_shift, float) + positions[:, None, None] * ax + radius * radial).reshape(-1, 3)
    X = -radial.reshape(-1, 3)
    Y = np.cross(ax, X)
    keep = np.ones(len(X), bool)
    if skip_dir is not None:                                  # e.g. a mug's handle side
        keep = -(X @ skip_dir) < np.cos(np.deg2rad(40))
    R = frames_from_xy(X[keep], Y[keep])
    d = min(radius, gripper.finger_depth_m)
    return _make(R, T[keep], opening_for(width, gripper, cfg), d, kind)


def cylinder_grasps(shape: ShapeInput, gripper: GripperSpec, cfg: GraspConfig, rng) -> GraspSet:
    """Side grasps on rings at 5 positions over the middle 60 % of the length (X radial, Y
    tangent, width = diameter), cap grasps at both end centres (X along the axis into the body, Y
    a random roll, width = diameter), and, when the length fits the gripper, axial grasps closing
    along the length from the side (X radial, Y along the axis, width = length)."""
    s = np.asarray(shape.size, float)
    k = cylinder_axis(s)
    others = [a for a in range(3) if a != k]
    diam = float(np.mean(s[others]))
    L = float(s[k])
    pos = np.linspace(-0.3, 0.3, 5) * L
    side = _ring_grasps(k, diam / 2, L, np.zeros(3), gripper, cfg, rng, pos, "cylinder_side", diam)
    E = np.eye(3)
    m = cfg.samples
    caps = []
    for sign in (-1, 1):
        X = np.repeat(-sign * E[k][None], m, axis=0)
        R = frames_from_xy(X, _perpendicular(X, rng))
        caps.append(_make(R, np.repeat(sign * L / 2 * E[k][None], m, 0), opening_for(diam, gripper, cfg),
                          min(L / 2, gripper.finger_depth_m), "cylinder_cap"))
    sets = [side] + caps
    if L < gripper.w_max_m:
        ax = _ring_grasps(k, diam / 2, L, np.zeros(3), gripper, cfg, rng, np.zeros(1), "cylinder_axial", L)
        ax.R = frames_from_xy(ax.R[:, :, 0], np.repeat(E[k][None], len(ax), 0))
        sets.append(ax)
    return GraspSet.concat(sets)


# ----------------------------------------------------------------------------------------------
# container: rim, body, handle, lid
# ----------------------------------------------------------------------------------------------

def _body_axis_xy(shape: ShapeInput, cfg) -> tuple[np.ndarray, float, np.ndarray | None]:
    """Centre (3,) of a round container's body in the box frame, its radius, and the unit
    direction of its handle (or None). A handle makes the box longer along x; the body sits at
    the end away from it. Which end, from the points: the slab of the box's length beyond the
    body (``s_x - 2 r`` from either end) holds only the thin handle on the handle's side, but the
    body's far cap, points wide of the axis (``|y| > r / 2``), on the body's side; the end with
    clearly more wide points is the body. Without a clear count the points' median x leans to the
    body (a weak cue: a view from the handle's side sees the handle and the body's near half,
    which put the median near 0); without points +x is taken for the handle."""
    s = np.asarray(shape.size, float)
    radius = s[1] / 2
    centre = np.zeros(3)
    handle = None
    if shape.params.get("handle") and s[0] > 1.12 * s[1]:
        sign = 1.0
        pts = shape.usable_points(cfg)
        if pts is not None:
            end = s[0] / 2 - (s[0] - 2 * radius)          # where the slab beyond the body starts
            wide = np.abs(pts[:, 1]) > 0.5 * radius
            plus = int(np.count_nonzero(wide & (pts[:, 0] > end)))
            minus = int(np.count_nonzero(wide & (pts[:, 0] < -end)))
            if max(plus, minus) >= 2 * min(plus, minus) + HANDLE_SIDE_MIN_POINTS:
                sign = -1.0 if plus > minus else 1.0
            elif np.median(pts[:, 0]) > 0:
                sign = -1.0
        handle = np.array([sign, 0.0, 0.0])
        centre = -handle * (s[0] / 2 - radius)
    else:
        radius = min(s[0], s[1]) / 2
    return centre, radius, handle


#: wide points (body, not handle) one end of a mug's box needs beyond twice the other's to tell
#: the body's end (``_body_axis_xy``)
HANDLE_SIDE_MIN_POINTS = 10
#: a rim grasp's tilt about Y swings its fingertips along the wall by depth x sin(tilt); on a
#: curved wall a swing past this (m) makes the pad inside the ring touch at one end only, far
#: along the wall from the outer finger's contact (tape rims, 30 mm deep, at 0.2 rad: 6 mm)
RIM_SWAY_M = 0.003


def rim_tilt(depth: float, cfg: GraspConfig) -> float:
    """The largest tilt about Y (rad) of rim grasps ``depth`` (m) deep: ``cfg.rim_tilt_rad``, less
    where the fingertips would swing more than ``RIM_SWAY_M`` along the wall."""
    return float(min(cfg.rim_tilt_rad, np.arcsin(min(1.0, RIM_SWAY_M / max(depth, 1e-9)))))


#: margin (m) around a mug handle's box that body grasps' fingers and palm keep clear of
HANDLE_MARGIN_M = 0.002


def _meets_handle(g: GraspSet, size, centre, radius, handle, params, gripper: GripperSpec) -> np.ndarray:
    """(n,) bool: grasp i's gripper (fingers, palm; ``gripper_boxes``, exact separating-axis test)
    meets the box around a mug's handle (box frame): from the body's wall out to the box's end
    along the handle, the bar's thickness across it, the loop's height (about its span) about
    mid-height, grown by ``HANDLE_MARGIN_M``. Body grasps beside the handle (X 40-90 degrees off
    it) close along it, and one finger came down on the handle's root."""
    from goalgrasp_data.geometry.box3d import boxes_overlap
    from goalgrasp_data.grasp.gripper import gripper_boxes

    n = len(g)
    if n == 0:
        return np.zeros(0, bool)
    span = size[0] - 2 * radius
    bar = float(params.get("handle_bar_m", 0.012))
    lo = np.array([radius - float(params.get("wall_m", 0.005)), -bar / 2, -(span + bar) / 2]) - HANDLE_MARGIN_M
    hi = np.array([radius + span, bar / 2, (span + bar) / 2]) + HANDLE_MARGIN_M
    axes = np.stack([handle, np.cross([0, 0, 1.0], handle), [0, 0, 1.0]], 1)      # (u, v, z) as columns
    hbox = (centre + axes @ (0.5 * (lo + hi)))[None], (hi - lo)[None], axes[None]
    c_loc, s_loc = gripper_boxes(g.width, g.depth, gripper)     # grasp frame; scene.gripper_parts would be an import cycle
    c = g.T[:, None] + np.einsum("nij,nkj->nki", g.R, c_loc)     # box frame
    Rs = np.repeat(g.R[:, None], 3, axis=1)
    hit = boxes_overlap((c.reshape(-1, 3), s_loc.reshape(-1, 3), Rs.reshape(-1, 3, 3)), hbox)
    return hit.reshape(n, 3).any(axis=1)


def container_grasps(shape: ShapeInput, gripper: GripperSpec, cfg: GraspConfig, rng) -> GraspSet:
    """Open containers (``open_top``): rim grasps, X down onto the rim, Y radial, the fingers
    straddling the wall (opening ``rim_width_m``). All containers: body side grasps as a
    cylinder's (skipping the handle side) and, for closed ones, lid grasps from the top centre.
    Mugs (``handle``): grasps from above on the top of the handle loop, closing across its bar."""
    s = np.asarray(shape.size, float)
    centre, radius, handle = _body_axis_xy(shape, cfg)
    H = s[2]
    m = 3 * cfg.samples
    sets = []
    if shape.params.get("open_top", False):
        phi = rng.uniform(0, 2 * np.pi, m)
        radial = np.stack([np.cos(phi), np.sin(phi), np.zeros(m)], 1)
        if handle is not None:
            keep = radial @ handle < np.cos(np.deg2rad(30))
            radial = radial[keep]
        wall = float(shape.params.get("wall_m", 0.005))
        T = centre + (radius - wall / 2) * radial + np.array([0, 0, H / 2])
        X = np.repeat(np.array([[0, 0, -1.0]]), len(T), 0)
        R = frames_from_xy(X, radial)
        # shallow: the fingers pinch the rim band, not the sloping wall below it
        d_rim = min(gripper.finger_depth_m, cfg.rim_depth_m, 0.8 * H)
        tilt = rim_tilt(d_rim, cfg)
        R = rotate_about_closing(R, rng.uniform(-tilt, tilt, len(R)))
        sets.append(_make(R, T, cfg.rim_width_m, d_rim, "container_rim"))
    pos = np.linspace(-0.2, 0.2, 3) * H
    body = _ring_grasps(2, radius, H, centre, gripper, cfg, rng, pos, "container_body", 2 * radius, skip_dir=handle)
    if handle is not None:
        body = body.select(np.flatnonzero(~_meets_handle(body, s, centre, radius, handle, shape.params, gripper)))
    sets.append(body)
    if not shape.params.get("open_top", False):
        X = np.repeat(np.array([[0, 0, -1.0]]), cfg.samples, 0)
        R = frames_from_xy(X, _perpendicular(X, rng))
        lid = float(shape.params.get("lid_ratio", 0.9)) * 2 * radius
        sets.append(_make(R, np.repeat((centre + [0, 0, H / 2])[None], len(R), 0), lid,
                          min(gripper.finger_depth_m, float(shape.params.get("lid_m", 0.015))), "container_lid"))
    if handle is not None:
        span = s[0] - 2 * radius                                   # handle reach beyond the body
        bar = float(shape.params.get("handle_bar_m", 0.012))
        # a loop of about the span's height centred at mid-height: its top bar sits half a span
        # above the middle, half a span out from the body wall
        top = radius + 0.5 * span - 0.5 * bar                      # out from the body's axis
        # along the handle over +-span / 4 about the loop's top, but the fingers, finger_width
        # wide along the handle, stay off the body's wall (nearer, they pinched the wall)
        lo = max(top - 0.25 * span, radius + 0.5 * gripper.finger_width_m)
        hi = top + 0.25 * span
        n = cfg.samples if hi > lo else 0
        out = lo + rng.uniform(0.0, 1.0, (n, 1)) * (hi - lo)
        T = centre + out * handle + np.array([0, 0, 0.5 * span + 0.5 * bar])
        X = np.repeat(np.array([[0, 0, -1.0]]), n, 0)
        Y = np.repeat(np.cross([0, 0, 1.0], handle)[None], n, 0)
        # no tilt about Y here: it would swing the fingers along the handle into the body
        R = frames_from_xy(X, Y)
        sets.append(_make(R, T, cfg.rim_width_m, gripper.finger_depth_m / 2, "container_handle"))
    return GraspSet.concat(sets)


# ----------------------------------------------------------------------------------------------
# curved (banana, cucumber) and tool (screw, pen): along a centreline from above
# ----------------------------------------------------------------------------------------------

def _centreline(shape: ShapeInput, cfg, bins: int = 12, degree: int = 2):
    """Centreline samples (k, 3), unit tangents (k, 3) and local thickness (k,) across the line,
    in the box frame (metres). From the points: bins along the points' main horizontal direction
    (PCA), each bin's silhouette middle and top z, thickness from the spread across the line; the
    middles are then fitted by a polynomial of ``degree`` (1: a straight tool, 2: a curved body)
    that gives the line and its tangents. Without enough points: the box's long axis at the top,
    thickness the smaller of the box's y and z extents."""
    s = np.asarray(shape.size, float)
    pts = shape.usable_points(cfg)
    if pts is None:
        t = np.linspace(-0.4, 0.4, bins) * s[0]
        c = np.stack([t, np.zeros(bins), np.full(bins, s[2] / 2)], 1)
        tan = np.repeat(np.array([[1.0, 0, 0]]), bins, 0)
        # a lying body is about as thick as it is tall; the box's width also holds its bend
        return c, tan, np.full(bins, min(s[1], s[2]))
    xy = pts[:, :2] - pts[:, :2].mean(0)
    u = np.linalg.svd(xy, full_matrices=False)[2][0]
    v = np.array([-u[1], u[0]])
    a = xy @ u
    lo, hi = np.percentile(a, [3, 97])
    edges = np.linspace(lo, hi, bins + 1)
    idx = np.clip(np.searchsorted(edges, a) - 1, 0, bins - 1)
    cnt = np.bincount(idx, minlength=bins)
    ok = cnt >= 3
    mean_xy = np.stack([np.bincount(idx, weights=pts[:, j], minlength=bins) for j in range(2)], 1) / np.maximum(cnt, 1)[:, None]
    top = np.full(bins, -np.inf)
    np.maximum.at(top, idx, pts[:, 2])
    across = (pts[:, :2] - mean_xy[idx]) @ v
    wmax = np.full(bins, -np.inf)
    wmin = np.full(bins, np.inf)
    np.maximum.at(wmax, idx, across)
    np.minimum.at(wmin, idx, across)
    # the middle of each slice's across extent (silhouette edges), not the mean of the points,
    # which leans towards the camera since only the near side is seen
    mid_off = np.where(ok, 0.5 * (np.where(ok, wmax, 0) + np.where(ok, wmin, 0)), 0.0)
    mid_xy = mean_xy + mid_off[:, None] * v[None]
    c = np.concatenate([mid_xy, top[:, None]], 1)[ok]
    thick = (wmax - wmin)[ok]
    if len(c) < 2:                       # too few slices hold points: the box's axis instead
        return _centreline(ShapeInput(shape.size, None, shape.category, shape.params), cfg, bins, degree)
    # a smooth line through the slice middles: a least-squares polynomial of the across offset
    # in the along coordinate (degree 1, a straight line, for tools; 2 for curved bodies), whose
    # derivative gives the tangents. Finite differences of the slices jittered by a millimetre
    # or so, which turned the closing direction several degrees off a pen's axis.
    mean = pts[:, :2].mean(0)
    al, ac = (c[:, :2] - mean) @ u, (c[:, :2] - mean) @ v
    coef = np.polyfit(al, ac, min(degree, len(c) - 1))
    ac = np.polyval(coef, al)
    slope = np.polyval(np.polyder(coef), al) if len(coef) > 1 else np.zeros(len(al))
    c[:, :2] = mean + al[:, None] * u + ac[:, None] * v
    tan = np.concatenate([u[None] + slope[:, None] * v[None], np.zeros((len(c), 1))], 1)
    tan /= np.maximum(np.linalg.norm(tan, axis=1, keepdims=True), 1e-9)
    # visible points see only the near side: the body is at least as thick as it stands high
    # there (each slice's top above the table, the box bottom: a tool's handle under a wider
    # head is as thick as the handle stands, not as the head)
    height = np.clip(c[:, 2] + s[2] / 2, 0.0, s[2])
    thick = np.maximum(thick, np.minimum(height, s[1]))
    # the visible silhouette leans towards the camera; a body of this thickness lies inside the
    # box, so its middle is at most (box width - thickness) / 2 off the box's axis across the line
    k = int(np.argmax(np.abs(v)))
    half = np.maximum(s[k] - thick, 0.0) / 2
    c[:, k] = np.clip(c[:, k], -half, half)
    # each slice's top is its highest point, which depth noise lifts by millimetres: not above the box
    c[:, 2] = np.minimum(c[:, 2], s[2] / 2)
    return c, tan, thick


#: line grasps keep the fingertips at least this many section radii past the grasp point
PAST_AXIS = 1.05


def _top_line_grasps(c, tan, thick, shape, gripper, cfg, rng, kind, central: float):
    """Grasps from above along a centreline: T at line samples in the central fraction, X down
    tilted about the line by U(-tilt, tilt) (so also from the sides), Y across the line. Up to
    6 x ``samples`` grasps: three times as many are drawn, and the first that reach past the
    bar's axis kept (``PAST_AXIS``)."""
    k = len(c)
    keep = np.abs(np.linspace(-1, 1, k)) <= central
    c, tan, thick = c[keep], tan[keep], thick[keep]
    m = cfg.samples
    j = rng.integers(0, len(c), 3 * 2 * m * 3)
    ang = rng.uniform(-cfg.line_tilt_rad, cfg.line_tilt_rad, len(j))
    up = np.array([0, 0, 1.0])
    across = np.cross(up, tan[j])
    across /= np.linalg.norm(across, axis=1, keepdims=True)
    X = -(np.cos(ang)[:, None] * up + np.sin(ang)[:, None] * across)
    Y = np.cross(tan[j], X)                                   # across the line, perpendicular to X
    h = np.asarray(shape.size, float)[2]
    # T on the body's surface where X enters: the line's top moved around the section
    r = np.minimum(thick[j], h) / 2
    T = c[j] - np.array([0, 0, 1.0]) * r[:, None] - X * r[:, None]
    R = frames_from_xy(X, Y)
    w = thick[j] + cfg.clearance_m
    # fingertips a little past the widest section (pinching round bars at their equator), but the
    # lower finger's lowest corner stays 3 mm above the table (the box bottom, z = -h/2)
    lift = (T[:, 2] + h / 2 - 0.003 - (w / 2 + gripper.finger_thickness_m) * np.abs(R[:, 2, 1])
            - 0.5 * gripper.finger_width_m * np.abs(R[:, 2, 2]))
    d_table = lift / np.maximum(-R[:, 2, 0], 1e-6)
    d = np.clip(np.minimum(1.5 * r, d_table), 1e-3, gripper.finger_depth_m)
    # a round bar is pinched on its widest line across Y, which is its axis, r past T: grasps
    # whose fingertips stop short of it (steep tilts near the table) only touch its upper flanks
    ok = np.flatnonzero(d >= PAST_AXIS * r)[:2 * m * 3]
    return _make(R[ok], T[ok], w[ok], d[ok], kind)


def curved_grasps(shape: ShapeInput, gripper: GripperSpec, cfg: GraspConfig, rng) -> GraspSet:
    """Along the centreline of the object's points (PCA + bins; the box's long axis under
    occlusion), over the central 80 %: X down (tilted about the line by up to ``line_tilt_rad``), Y normal to the tangent,
    width = the local thickness plus clearance."""
    c, tan, thick = _centreline(shape, cfg)
    return _top_line_grasps(c, tan, thick, shape, gripper, cfg, rng, "curved_top", central=0.8)


def tool_grasps(shape: ShapeInput, gripper: GripperSpec, cfg: GraspConfig, rng) -> GraspSet:
    """Along the long axis near the centre (central 60 %): X down (tilted about the axis), Y
    across, width = the local thickness plus clearance. A tool standing on an end (a screw on its
    head: the box at least 1.5 times taller than wide) gets side grasps around its upright body
    instead, on rings over the middle 60 % of its height (X radial, Y tangent)."""
    s = np.asarray(shape.size, float)
    if s[2] >= 1.5 * max(s[0], s[1]):
        diam = float(np.mean(s[:2]))
        return _ring_grasps(2, diam / 2, float(s[2]), np.zeros(3), gripper, cfg, rng,
                            np.linspace(-0.3, 0.3, 5) * s[2], "tool_side", diam)
    c, tan, thick = _centreline(shape, cfg, degree=1)
    return _top_line_grasps(c, tan, thick, shape, gripper, cfg, rng, "tool_top", central=0.6)


# ----------------------------------------------------------------------------------------------
# ring (tape): rim of a flat one, across a standing one
# ----------------------------------------------------------------------------------------------

def ring_grasps(shape: ShapeInput, gripper: GripperSpec, cfg: GraspConfig, rng) -> GraspSet:
    """Flat ring (axis up: the box is wider than tall): rim grasps, X down onto the wall, Y
    radial, straddling the wall (opening: wall + clearance; the inner radius from the points'
    radial distribution, else ``inner_ratio`` of the outer). Standing ring (axis horizontal):
    X down onto the top of the ring, Y along the ring's axis, width = the ring's width."""
    s = np.asarray(shape.size, float)
    m = 3 * cfg.samples
    flat = s[2] < 0.8 * min(s[0], s[1])
    if flat:
        R_out = min(s[0], s[1]) / 2
        R_in = float(shape.params.get("inner_ratio", 0.72)) * R_out
        pts = shape.usable_points(cfg)
        if pts is not None:
            rad = np.linalg.norm(pts[:, :2], axis=1)
            top = pts[:, 2] > s[2] / 2 - 0.01
            if top.sum() >= 20:
                R_in = float(np.clip(np.percentile(rad[top], 2), 0.3 * R_out, 0.97 * R_out))
        phi = rng.uniform(0, 2 * np.pi, m)
        radial = np.stack([np.cos(phi), np.sin(phi), np.zeros(m)], 1)
        T = 0.5 * (R_in + R_out) * radial + [0, 0, s[2] / 2]
        X = np.repeat(np.array([[0, 0, -1.0]]), m, 0)
        R = frames_from_xy(X, radial)
        d = min(gripper.finger_depth_m, s[2])
        tilt = rim_tilt(d, cfg)
        R = rotate_about_closing(R, rng.uniform(-tilt, tilt, m))
        return _make(R, T, (R_out - R_in) + cfg.clearance_m + 0.004, d, "ring_rim")
    axis = 1 if s[1] < s[0] else 0                                # the ring's axis: its thin side
    other = 1 - axis
    E = np.eye(3)
    t = rng.uniform(-0.3, 0.3, m) * s[other]
    T = t[:, None] * E[other] + np.array([0, 0, s[2] / 2])
    X = np.repeat(np.array([[0, 0, -1.0]]), m, 0)
    R = frames_from_xy(X, np.repeat(E[axis][None], m, 0))
    R = rotate_about_closing(R, rng.uniform(-cfg.tilt_rad / 2, cfg.tilt_rad / 2, m))
    return _make(R, T, opening_for(s[axis], gripper, cfg), min(gripper.finger_depth_m, s[2] / 2), "ring_across")


def default_registry() -> GraspRegistry:
    """The seven shape classes and their generators, in one readable list."""
    reg = GraspRegistry()
    for sc, fn in [(ShapeClass.BOX, box_grasps), (ShapeClass.SPHERE, sphere_grasps),
                   (ShapeClass.CYLINDER, cylinder_grasps), (ShapeClass.CONTAINER, container_grasps),
                   (ShapeClass.CURVED, curved_grasps), (ShapeClass.TOOL, tool_grasps),
                   (ShapeClass.RING, ring_grasps)]:
        reg.register(sc)(fn)
    return reg
