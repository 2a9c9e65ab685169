"""Table-plane estimation by RANSAC, giving ``table_from_cam`` when no calibration is supplied."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from goalgrasp_data.errors import GeometryError


def fit_plane_ransac(points: np.ndarray, rng: np.random.Generator, threshold: float = 0.006,
                     iterations: int = 256, sample: int = 4000,
                     normal_hint: np.ndarray | None = None, max_angle_deg: float = 60.0,
                     min_inlier_fraction: float = 0.15, min_inliers: int = 300):
    """Fit the dominant plane to points with RANSAC, vectorised over all hypotheses.

    points : (n, 3) metres, any frame. ``threshold`` metres is the inlier distance. When
    ``normal_hint`` (3,) is given, planes whose normal is more than ``max_angle_deg`` from it
    (either sign) are ignored, so a wall is not taken for the table.
    Returns ``(normal (3,), offset, inliers (n,) bool)`` with ``normal . p + offset = 0`` on the
    plane and the normal flipped to agree with the hint (or to face the frame origin).
    Raises ``GeometryError`` if fewer than ``max(min_inliers, min_inlier_fraction * n)`` points fit.
    """
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    P = P[np.all(np.isfinite(P), axis=1)]
    n = len(P)
    if n < 3:
        raise GeometryError(f"no table plane found: only {n} valid points (need depth readings on the table)")
    sub = P[rng.choice(n, size=min(sample, n), replace=False)]
    tri = P[rng.integers(0, n, size=(iterations, 3))]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(normals, axis=1)
    ok = norm > 1e-12
    normals = normals / np.where(ok, norm, 1.0)[:, None]
    offsets = -np.einsum("hc,hc->h", normals, tri[:, 0])
    if normal_hint is not None:
        hint = np.asarray(normal_hint, dtype=np.float64)
        hint = hint / np.linalg.norm(hint)
        ok &= np.abs(normals @ hint) >= np.cos(np.deg2rad(max_angle_deg))
    counts = (np.abs(sub @ normals.T + offsets) < threshold).sum(0)
    counts = np.where(ok, counts, -1)
    best = int(np.argmax(counts))
    need = max(min_inliers, int(min_inlier_fraction * n))
    inl = np.abs(P @ normals[best] + offsets[best]) < threshold
    if counts[best] <= 0 or inl.sum() < need:
        raise GeometryError(
            f"no table plane found: best plane holds {int(inl.sum())} of {n} points, need {need}; "
            "make sure the table is in view, or supply table_from_cam in camera.json")
    # least-squares refinement on the inliers (smallest singular vector), twice
    for _ in range(2):
        Q = P[inl]
        centroid = Q.mean(0)
        normal = np.linalg.svd(Q - centroid, full_matrices=False)[2][-1]
        offset = -normal @ centroid
        inl = np.abs(P @ normal + offset) < threshold
    ref = (np.asarray(normal_hint, dtype=np.float64) if normal_hint is not None else -centroid)
    if normal @ ref < 0:
        normal, offset = -normal, -offset
    return normal, float(offset), inl


#: how to give the plane where it cannot be estimated (every "no table plane" error says it)
HOW_TO_GIVE = ("give the table plane yourself: `gg-data plane CAPTURE --write` once its picture (--out) "
               "looks right, a table_from_cam (4x4, camera -> table) in the capture's camera.json, or "
               "--table-from-cam FILE on the command")
#: the flags of ``gg-data plane`` that settle a plane the depth alone does not decide
HOW_TO_SETTLE = ("settle it with `gg-data plane CAPTURE --out PICTURE.png` and then one of: `--pick N` (the "
                 "candidate N of the picture), `--up X,Y,Z` (the up direction, against gravity, in the camera "
                 "frame), `--crop XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX` (camera-frame metres around the table) or "
                 "`--workspace MASK.png` (the table's pixels), each with `--write` to keep the plane")


@dataclass(frozen=True, eq=False)
class PlaneCandidate:
    """One large plane of a capture, camera frame: ``normal . p + offset = 0`` with the unit
    ``normal`` facing the camera (``offset`` > 0 is the camera centre's height above the plane,
    metres); ``inliers`` (n,) bool over the points given; ``below`` the share of the points more
    than ``BELOW_TOL_M`` below it (points on parallel candidates further down, such as a floor,
    and on candidates or walls (``_structure_fits``) across it, such as a wall reaching down past it, not counted); ``facing_deg`` how far the optical axis points down onto it (90 = straight down);
    ``objects`` how many points on no candidate, or on a smaller candidate across it (more than
    45 deg) shorter than ``STRUCTURE_EXTENT_M`` (a box's side, a tote's wall; not a shelf's floor
    and sides in front of its back wall, nor a table top over the front of its slab), stand on it (up to ``OBJECT_HEIGHT_M`` above);
    ``resting`` how many of those touch it (``2 threshold`` .. ``CONTACT_M`` above: the feet of
    what stands on it); ``up_deg`` the angle between its normal and the given up direction (None:
    none given); ``under`` the index of a parallel candidate between it and the camera that holds
    what rests (a table over this floor), or None; ``levelled`` whether its normal is the given up
    direction (a support barely seen, ``WEAK_SHARE``) rather than its own fit; ``part_of`` the
    index of a larger candidate whose plane its points lie on (``COPLANAR_M``: two patches of one
    bowed tote floor), or None; ``share`` its inliers' share of the (cropped) points that are not
    on a parallel candidate more than 5 cm under it (a floor under a table does not count); ``faint``
    a level plane found with ``up`` under ``MIN_PLANE_FRACTION`` (``_more_levels``): never chosen
    by itself, but a rival of the best when what touches it does not clearly lose."""

    normal: np.ndarray
    offset: float
    inliers: np.ndarray
    below: float
    facing_deg: float
    objects: int = 0
    resting: int = 0
    up_deg: float | None = None
    under: int | None = None
    levelled: bool = False
    part_of: int | None = None
    share: float = 1.0
    faint: bool = False

    @property
    def gates(self) -> list[str]:
        """Why this plane cannot be the support (empty: it can)."""
        out = []
        if self.below > MAX_BELOW:
            out.append(f"{100 * self.below:.0f}% of the points below it")
        if self.up_deg is None and self.facing_deg < MIN_FACING_DEG:
            out.append(f"the optical axis only {self.facing_deg:.0f} deg onto it")
        if self.up_deg is None and self.share < MIN_SUPPORT_SHARE:
            out.append(f"only {100 * self.share:.0f}% of the points on it")
        if self.up_deg is not None and self.up_deg > MAX_UP_DEG:
            out.append(f"{self.up_deg:.0f} deg from up")
        if self.under is not None:
            out.append(f"under candidate #{self.under + 1}, which holds what rests")
        if self.part_of is not None:
            out.append(f"part of candidate #{self.part_of + 1}")
        if self.faint:
            out.append(f"under {100 * MIN_PLANE_FRACTION:.0f}% of the points (pick it with --pick if it is the table)")
        return out

    @property
    def supporting(self) -> bool:
        return not self.gates

    def describe(self, i: int) -> str:
        """One line for messages: candidate ``i + 1``, its size, what rests on it, its gates."""
        gates = self.gates
        return (f"#{i + 1}: {int(self.inliers.sum())} points, {self.resting} touching it, {self.objects} standing on "
                f"it, camera {self.offset:.2f} m above, optical axis {self.facing_deg:.0f} deg onto it"
                + (f", {self.up_deg:.0f} deg from up" if self.up_deg is not None else "")
                + (" (levelled to up: few of its points are seen)" if self.levelled else "")
                + (f" (not a support: {'; '.join(gates)})" if gates else ""))


class PlaneRefused(GeometryError):
    """The depth does not decide the supporting plane. ``candidates`` (list of PlaneCandidate,
    inliers over ``points`` (n, 3) camera-frame metres) are what a picture of the refusal shows."""

    def __init__(self, message: str, candidates: list, points: np.ndarray):
        super().__init__(message)
        self.candidates = candidates
        self.points = points


#: a table holds up what the camera sees: at most this share of the points lies below it (a
#: desk's front panel, a chair and the floor's clutter under it, the next shelf under a shelf
#: bin, 16% in tests/data/real/apc_shelf_00, stay within it; a shelf top with a room under it
#: does not)
MAX_BELOW = 0.2
#: points more than this far under a plane (metres) count as below it (depth noise and a tray's
#: floor a few mm thick stay within it)
BELOW_TOL_M = 0.02
#: the camera looks down at its table: its optical axis meets the table at least this steeply
#: (degrees); a wall seen edge-on from above does not qualify. Not used where the up direction
#: is known (a camera looking horizontally into a shelf sees its floor edge-on)
MIN_FACING_DEG = 10.0
#: with a known up direction, the support's normal is within this many degrees of it (the ARC
#: tote's floor is 4.7 deg from its camera pose's up: tests/data/real/arc_parallel_0)
MAX_UP_DEG = 15.0
#: with a known up direction, a support seen by fewer than this share of the points (a shelf
#: bin's floor edge-on under its items: 9-12% in tests/data/real/apc_shelf_*) takes its tilt from
#: the up direction and only its height from its points
WEAK_SHARE = 0.2
#: without a known up direction, a support holds at least this share of the (cropped) points not
#: on a floor under it: the top of an item in a full tote (7-14% in
#: tests/data/real/arc_suction_tote) is no table; the tables and totes of tests/data/real hold 35-95%
MIN_SUPPORT_SHARE = 0.2
#: a plane candidate must hold this share of the (cropped) points
MIN_PLANE_FRACTION = 0.05
#: points on no large plane up to this height over a plane (metres) are objects standing on it
OBJECT_HEIGHT_M = 0.35
#: points on no large plane up to this height over a plane (metres) touch it: the feet of the
#: objects resting on it (a wall behind a desk or a floor under a table has few)
CONTACT_M = 0.04
#: the support is clear when what touches it is this many times what touches the next candidate
CLEAR_RATIO = 2.0
#: ... and at least this many points touch it (with fewer, nothing is seen resting anywhere)
MIN_RESTING = 40
#: a plane the camera barely faces, or small, still competes with the best support when it holds
#: this share of the best's points (a shelf bin's floor, 41-47% of its back wall's in
#: tests/data/real/apc_shelf_*, without their poses; a box's face on a carpet, 14%, does not)
RIVAL_SHARE = 0.25
#: a support with this many points standing over it but fewer than ``MIN_RESTING`` touching it is
#: a wall behind the objects rather than what holds them
NO_TOUCH_OBJECTS = 400
#: candidates within this many degrees of each other are parallel (a table and the floor under it)
PARALLEL_DEG = 10.0
#: a floor lies at least this far (metres) under the table over it (tables stand 0.6-0.8 m high);
#: two parallel supports nearer than this that both hold objects (a step, a shelf over another)
#: compete, and the depth alone does not settle them
FLOOR_GAP_M = 0.4
#: a candidate whose points lie within this median distance (metres) of a larger parallel one is
#: part of it (a tote floor bowed by 1-2 cm: tests/data/real/arc_parallel_*)
COPLANAR_M = 0.02
#: without a known up direction, a candidate the optical axis meets at least ``STEEP_DEG`` with
#: one across it (more than 45 deg) that it meets at under ``GRAZING_DEG`` and that
#: ``NO_TOUCH_OBJECTS`` points stand over, wins only with ``ACROSS_CLEAR_RATIO`` times what
#: touches that one (a shelf's back wall against the bin's floor: 1.6-4.7 times in the shelf
#: renders of benchmarks/plane_rooms.py; no real capture has such a pair)
STEEP_DEG = 60.0
GRAZING_DEG = 25.0
ACROSS_CLEAR_RATIO = 5.0
#: a support meeting another candidate in an outer edge (``_convex_partner``) must have more than
#: this many times its touching points standing over it: the front of a slab under a table top
#: has only the top's edge in front of it (1.0-1.1 times in the room renders); the real captures'
#: supports have 1.47 (a white bowl, a white mug) to 10.8
LEDGE_RATIO = 1.25
#: walls that are no candidate (a room's walls, a slab's front, a furniture side, with ``up`` all
#: that is not level) are fitted down to this share of the (cropped) points (and 300), at most
#: ``STRUCTURE_PLANES`` of them, and kept where they extend at least ``STRUCTURE_EXTENT_M``
#: (metres; a mug's side fitted as a plane does not): their points are not "below" a candidate.
#: A candidate across another that extends this far is no object standing on it either
STRUCTURE_FRACTION = 0.01
STRUCTURE_PLANES = 6
STRUCTURE_EXTENT_M = 0.4
#: with a known up direction, level planes under ``MIN_PLANE_FRACTION`` are still sought down to
#: this share of the points (``_more_levels``: a shelf bin's floor under its items, 3-11% in the
#: shelf renders), when ``STRUCTURE_EXTENT_M`` long and this far (metres) from the other candidates;
#: such a plane is never taken by itself, only a rival (``PlaneCandidate.faint``)
LEVEL_FRACTION = 0.015
LEVEL_SEP_M = 0.05


def _crop(points: np.ndarray, crop) -> np.ndarray:
    """Points (n, 3) within the camera-frame box ``crop = (lo (3,), hi (3,))`` metres (None: all)."""
    if crop is None:
        return np.ones(len(points), dtype=bool)
    lo, hi = (np.asarray(c, dtype=np.float64).reshape(3) for c in crop)
    if np.any(lo >= hi):
        raise GeometryError(f"workspace crop: each lower bound must be below its upper bound, got {lo} .. {hi}")
    return np.all((points >= lo) & (points <= hi), axis=1)


def _unit_up(up) -> np.ndarray | None:
    """``up`` (3,) as a unit vector, or None; a zero or non-finite vector is refused."""
    if up is None:
        return None
    u = np.asarray(up, dtype=np.float64).reshape(3)
    n = np.linalg.norm(u)
    if not np.all(np.isfinite(u)) or n < 1e-9:
        raise GeometryError(f"up direction {u.tolist()}: give three finite numbers, not all zero (camera frame)")
    return u / n


def _sequential_fits(Q: np.ndarray, rng, threshold: float, max_planes: int, need: int, up):
    """Up to ``max_planes`` planes ``(normal, offset, inliers over Q)`` of points ``Q`` (n, 3)
    camera metres, each fitted (RANSAC) on what the earlier ones left. Without ``up`` each faces
    the camera; with ``up`` only planes within ``MAX_UP_DEG`` of it are sought, their normal along
    ``up`` (a plane the camera is under, a shelf's ceiling, is fitted and then dropped)."""
    n = len(Q)
    rest = np.ones(n, dtype=bool)
    fits = []
    for _ in range(max_planes):
        if rest.sum() < need:
            break
        sub = np.flatnonzero(rest)
        try:
            normal, offset, inl = fit_plane_ransac(Q[sub], rng, threshold=threshold, min_inlier_fraction=0.0,
                                                   min_inliers=need, normal_hint=up, max_angle_deg=MAX_UP_DEG)
        except GeometryError:
            break
        mask = np.zeros(n, dtype=bool)
        mask[sub[inl]] = True
        rest &= ~mask
        if up is None and offset < 0:                    # face the camera: it is above its table
            normal, offset = -normal, -offset
        if offset < 1e-3:
            continue                                     # through the camera, or above it: not a table
        fits.append((normal, float(offset), mask))
    return fits


def _level_weak(Q: np.ndarray, fits, up) -> tuple[list, list[bool]]:
    """With a known ``up`` (unit, camera frame), each fit holding under ``WEAK_SHARE`` of the
    points ``Q`` (n, 3) camera metres gets ``up`` as its normal and the median of its inliers'
    heights along it as its offset; returns the fits and which were levelled."""
    if up is None:
        return fits, [False] * len(fits)
    out, levelled = [], []
    for normal, offset, mask in fits:
        weak = mask.sum() < WEAK_SHARE * len(Q)
        if weak:
            normal, offset = up.copy(), float(-np.median(Q[mask] @ up))
        out.append((normal, offset, mask))
        levelled.append(bool(weak))
    return out, levelled


def _extent(P: np.ndarray) -> float:
    """The longest extent (metres) of points ``P`` (n, 3) on a plane: the 2nd..98th percentile
    range along their principal direction."""
    c = P - P.mean(0)
    d = np.linalg.svd(c[:: max(1, len(c) // 2000)], full_matrices=False)[2][0]
    t = c @ d
    lo, hi = np.percentile(t, [2.0, 98.0])
    return float(hi - lo)


def _structure_fits(Q: np.ndarray, fits, rng, threshold: float, up) -> list:
    """The walls of a capture that are no candidate: planes ``(normal, offset, inliers over Q)``
    of the points ``Q`` (n, 3) camera metres on no candidate in ``fits``, fitted in any direction
    (sequential RANSAC) down to ``STRUCTURE_FRACTION`` of the points (and 300), kept where they
    are more than 45 deg from every candidate (with ``up``: from up): a wall, a shelf's back or
    side, a slab's front, a furniture side. What lies on them is not below a candidate."""
    rest = ~np.logical_or.reduce([m for _, _, m in fits]) if fits else np.ones(len(Q), dtype=bool)
    idx = np.flatnonzero(rest)
    need = max(300, int(STRUCTURE_FRACTION * len(Q)))
    if len(idx) < need:
        return []
    out = []
    for normal, offset, m in _sequential_fits(Q[idx], rng, threshold, STRUCTURE_PLANES, need, None):
        refs = [up] if up is not None else [n2 for n2, _, _ in fits]
        if all(abs(normal @ r) < np.cos(np.deg2rad(45.0)) for r in refs) and _extent(Q[idx[m]]) >= STRUCTURE_EXTENT_M:
            mask = np.zeros(len(Q), dtype=bool)
            mask[idx[m]] = True
            out.append((normal, offset, mask))
    return out


def _more_levels(Q: np.ndarray, fits, walls, threshold: float, up) -> list:
    """With a known ``up`` (unit, camera frame): more level planes ``(normal, offset, inliers
    over Q)`` among the points ``Q`` (n, 3) camera metres on no fit and no wall: peaks of their
    heights along ``up`` (``2 threshold`` bins, three times the bins 3-8 away) of at least
    ``LEVEL_FRACTION`` of the points (and 300), at most three, each at least ``STRUCTURE_EXTENT_M``
    long (an item's top is not) and ``LEVEL_SEP_M`` above or below every fit along ``up``: a
    shelf bin's floor seen edge-on under its items, whose points are too few for a candidate
    while the floor of the bin below is one."""
    used = np.logical_or.reduce([m for _, _, m in [*fits, *walls]])
    rest = np.flatnonzero(~used)
    need = max(300, int(LEVEL_FRACTION * len(Q)))
    if len(rest) < need:
        return []
    heights = [float(np.median(Q[m] @ up)) for _, _, m in fits]
    out = []
    t = Q[rest] @ up                                      # heights along up: a level plane is a peak
    b = np.floor((t - t.min()) / (2 * threshold)).astype(int)
    cnt = np.bincount(b)
    peaks = []
    for k in np.argsort(cnt)[::-1][:12]:
        if cnt[k] < need or len(peaks) >= 3:
            break
        ring = np.r_[cnt[max(0, k - 8):max(0, k - 2)], cnt[k + 3:k + 9]]   # a wall adds to every height alike
        if len(ring) and cnt[k] < 3 * np.median(ring):
            continue
        tk = float(np.median(t[b == k]))
        peaks.append((up.copy(), -tk, np.abs(t - tk) < threshold))
    for normal, offset, m in peaks:
        pts = Q[rest[m]]
        h = float(np.median(pts @ up))
        if _extent(pts) < STRUCTURE_EXTENT_M or any(abs(h - h2) < LEVEL_SEP_M for h2 in heights):
            continue
        mask = np.zeros(len(Q), dtype=bool)
        mask[rest[m]] = True
        out.append((normal, offset, mask))
    return out


def _score(Q: np.ndarray, fits, threshold: float, up, walls=()) -> list[dict]:
    """Per fit: ``below``, ``objects``, ``resting``, ``facing_deg``, ``up_deg`` (see
    ``PlaneCandidate``) over the points ``Q`` (n, 3) camera metres; vectorised over points.
    ``walls``: the planes of ``_structure_fits``, whose points are not below a fit (a wall
    reaching down past a table, which with ``up`` is no candidate)."""
    n = len(Q)
    residual = ~np.logical_or.reduce([m for _, _, m in fits])
    extents = [_extent(Q[m]) for _, _, m in fits]
    out = []
    for i, (normal, offset, mask) in enumerate(fits):
        h = Q @ normal + offset
        below = (h < -BELOW_TOL_M) & ~mask
        for j, (n2, o2, m2) in enumerate([*fits, *walls]):   # a floor under a table is not "below" it,
            if j != i and ((n2 @ normal > np.cos(np.deg2rad(PARALLEL_DEG)) and o2 > offset)   # nor a wall
                           or abs(n2 @ normal) < np.cos(np.deg2rad(45.0))):                # reaching down past it
                below &= ~m2
        standing = residual.copy()                       # on no plane, or on a smaller one across it (a box's
        for j, (n2, _, m2) in enumerate(fits):           # side; not a shelf's floor in front of its back wall)
            if (j != i and abs(n2 @ normal) < np.cos(np.deg2rad(45.0)) and m2.sum() < mask.sum()
                    and extents[j] < STRUCTURE_EXTENT_M):
                standing |= m2
        above = standing & (h > 2 * threshold)
        out.append({"below": float(below.sum() / max(n, 1)),
                    "objects": int((above & (h <= OBJECT_HEIGHT_M)).sum()),
                    "resting": int((above & (h <= CONTACT_M)).sum()),
                    "facing_deg": float(np.rad2deg(np.arcsin(np.clip(-normal[2], -1.0, 1.0)))),
                    "up_deg": None if up is None else float(np.rad2deg(np.arccos(np.clip(normal @ up, -1.0, 1.0))))})
    return out


def _under(fits, scores) -> list[int | None]:
    """For each fit, a parallel fit at least ``FLOOR_GAP_M`` nearer the camera (between it and
    what stands above it), with at most ``MAX_BELOW`` of the points below it, that holds at least
    ``MIN_RESTING`` resting points and 30% of this one's: the table over a floor. None where there
    is none."""
    out = []
    for i, (normal, offset, _) in enumerate(fits):
        hit = None
        for j, (n2, o2, _) in enumerate(fits):
            if (j != i and n2 @ normal > np.cos(np.deg2rad(PARALLEL_DEG)) and o2 < offset - FLOOR_GAP_M
                    and scores[j]["below"] <= MAX_BELOW
                    and scores[j]["resting"] >= max(MIN_RESTING, 0.3 * scores[i]["resting"])):
                hit = j
                break
        out.append(hit)
    return out


def _part_of(Q: np.ndarray, fits) -> list[int | None]:
    """For each fit, an earlier (larger) parallel fit that its inliers (over ``Q`` (n, 3) camera
    metres) lie within ``COPLANAR_M`` of (median distance): the same support seen as two patches."""
    out = []
    for i, (normal, _, mask) in enumerate(fits):
        hit = None
        for j, (n2, o2, m2) in enumerate(fits[:i]):
            if (n2 @ normal > np.cos(np.deg2rad(PARALLEL_DEG)) and m2.sum() >= mask.sum()
                    and np.median(np.abs(Q[mask] @ n2 + o2)) < COPLANAR_M):
                hit = j
                break
        out.append(hit)
    return out


def _share(fits, normal: np.ndarray, offset: float, mask: np.ndarray) -> float:
    """The share of the points (``mask`` (n,) bool, this fit's inliers) on this fit, among those
    not on a parallel fit more than 5 cm under it."""
    floors = [m2.sum() for n2, o2, m2 in fits
              if n2 @ normal > np.cos(np.deg2rad(PARALLEL_DEG)) and o2 > offset + 0.05]
    return float(mask.sum() / max(len(mask) - sum(floors), 1))


def plane_candidates(points_cam: np.ndarray, rng: np.random.Generator, threshold: float = 0.006,
                     max_planes: int = 6, crop=None, up=None) -> list[PlaneCandidate]:
    """The large planes of camera-frame points (n, 3) metres, in the order found (largest
    first), by sequential RANSAC (each fit on what the earlier ones left), each oriented towards
    the camera (the camera is above its table) and scored as a support (``PlaneCandidate``).
    ``crop`` limits the points to a camera-frame box (lo, hi) metres first; ``up`` (3,) the up
    direction (against gravity) in the camera frame, when known (an IMU, a camera pose): then
    only planes within ``MAX_UP_DEG`` of it are candidates. ``inliers`` are over the points given."""
    P = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    up = _unit_up(up)
    finite = np.all(np.isfinite(P), axis=1)
    keep = finite & _crop(np.where(finite[:, None], P, 0.0), crop)
    idx = np.flatnonzero(keep)
    Q = P[idx]
    need = max(300, int(MIN_PLANE_FRACTION * len(Q)))
    fits, levelled = _level_weak(Q, _sequential_fits(Q, rng, threshold, max_planes, need, up), up)
    if not fits:
        return []
    walls = _structure_fits(Q, fits, rng, threshold, up)
    faint = [False] * len(fits)
    if up is not None:                                   # level supports barely seen (a shelf bin's floor)
        more = _level_weak(Q, _more_levels(Q, fits, walls, threshold, up), up)
        fits, levelled, faint = fits + more[0], levelled + more[1], faint + [True] * len(more[0])
    scores = _score(Q, fits, threshold, up, walls)
    under, part = _under(fits, scores), _part_of(Q, fits)
    out = []
    for (normal, offset, mask), sc, u, lv, pt, ft in zip(fits, scores, under, levelled, part, faint, strict=True):
        full = np.zeros(len(P), dtype=bool)
        full[idx[mask]] = True
        out.append(PlaneCandidate(normal, offset, full, under=u, levelled=lv, part_of=pt,
                                  share=_share(fits, normal, offset, mask), faint=ft, **sc))
    return out


def choose_support(cands: list[PlaneCandidate], n_points: int, points: np.ndarray | None = None,
                   pick: int | None = None) -> PlaneCandidate:
    """The supporting plane among ``cands``: the one the objects rest on. Of the candidates that
    can support (``PlaneCandidate.gates``: few points below, the camera looking onto it or the up
    direction agreeing, no table between it and what rests), the one most points touch
    (``resting``); it must win clearly (``CLEAR_RATIO`` times the next, and at least
    ``MIN_RESTING``) unless it is the only one. ``pick`` (1-based) takes that candidate whatever
    its score. Without ``up`` it also refuses a steeply seen best with a grazing candidate across it
    that objects stand over (``ACROSS_CLEAR_RATIO``: a shelf's back wall and floor) and a best that
    meets a candidate in an outer edge with nothing taller than ``CONTACT_M`` over it
    (``LEDGE_RATIO``: a slab's front). Raises ``PlaneRefused`` (a ``GeometryError`` carrying the candidates, so a caller
    can draw them) naming each candidate and the flags that settle it, when none wins."""
    if pick is not None:
        if not 1 <= pick <= len(cands):
            raise PlaneRefused(f"--pick {pick}: there are {len(cands)} plane candidates (1 .. {len(cands)}); "
                               "see them with `gg-data plane CAPTURE --out PICTURE.png`", cands, points)
        return cands[pick - 1]
    sup = sorted((c for c in cands if c.supporting), key=lambda c: c.resting, reverse=True)
    seen = "; ".join(c.describe(i) for i, c in enumerate(cands)) or "none"
    if not sup:
        raise PlaneRefused(
            f"no supporting table plane found among {n_points} points (planes seen: {seen}); a table has at most "
            f"{100 * MAX_BELOW:.0f}% of the points below it and the camera looks down onto it at least "
            f"{MIN_FACING_DEG:.0f} deg (or it is within {MAX_UP_DEG:.0f} deg of the up direction given); "
            + HOW_TO_SETTLE + "; or " + HOW_TO_GIVE, cands, points)
    best = sup[0]
    # rivals: the other supports, and the planes that are not a floor under a table nor part of a
    # larger one nor have much below them, and hold at least RIVAL_SHARE of the best's points:
    # one the camera barely faces or that is small still competes (a shelf bin's floor seen
    # edge-on that the objects touch, against its back wall; not a box's face on a carpet), or
    # that more points touch clearly than the best however small it is (a tote's floor over the
    # floor the tote stands on, which fills the view), or a faint level plane (a shelf bin's floor
    # under its items, over the floor of the bin below)
    rivals = sorted((c for c in cands if c is not best and (c.supporting or (
        c.below <= MAX_BELOW and c.under is None and c.part_of is None
        and (c.inliers.sum() >= RIVAL_SHARE * best.inliers.sum() or c.faint or (c.resting > CLEAR_RATIO * best.resting
             and (c.up_deg is None or c.up_deg <= MAX_UP_DEG)))))), key=lambda c: c.resting, reverse=True)
    a = cands.index(best) + 1
    if rivals and (best.resting < MIN_RESTING or best.resting < CLEAR_RATIO * rivals[0].resting):
        b = cands.index(rivals[0]) + 1
        raise PlaneRefused(
            f"the table plane is not clear among {n_points} points: candidates #{a} and #{b} could both hold the "
            f"objects ({best.resting} and {rivals[0].resting} points touching them; planes seen: {seen}); "
            + HOW_TO_SETTLE + "; or " + HOW_TO_GIVE, cands, points)
    # a plane the camera faces steeply with objects standing over it, and across it a plane seen at
    # a grazing angle that objects stand over too: a shelf's back wall and the bin's floor look
    # like a tote's floor and its wall; without up only a clear win in what touches settles it
    across = [c for c in cands if c is not best and abs(c.normal @ best.normal) < np.cos(np.deg2rad(45.0))
              and c.objects >= NO_TOUCH_OBJECTS and c.below <= MAX_BELOW and c.under is None and c.part_of is None
              and c.up_deg is None and c.facing_deg < GRAZING_DEG]
    if best.up_deg is None and best.facing_deg >= STEEP_DEG and across:
        c = max(across, key=lambda c: c.resting)
        if best.resting < ACROSS_CLEAR_RATIO * c.resting:
            b = cands.index(c) + 1
            raise PlaneRefused(
                f"the table plane is not clear among {n_points} points: the camera looks {best.facing_deg:.0f} deg onto "
                f"candidate #{a} and {c.facing_deg:.0f} deg onto candidate #{b} across it, and objects stand over both "
                f"({best.resting} and {c.resting} points touching them): a shelf's back wall and its floor, or a "
                f"tote's floor and its wall? (planes seen: {seen}); " + HOW_TO_SETTLE + "; or " + HOW_TO_GIVE,
                cands, points)
    edge = _convex_partner(best, cands, points)
    if edge is not None and best.objects < LEDGE_RATIO * best.resting:
        b = cands.index(edge) + 1
        raise PlaneRefused(
            f"the table plane is not clear among {n_points} points: candidate #{a} meets candidate #{b} in an outer "
            f"edge (each lies behind the other) and what stands over #{a} is all within {100 * CONTACT_M:.0f} cm of it "
            f"(the front of a slab under a table top?; planes seen: {seen}); " + HOW_TO_SETTLE + "; or " + HOW_TO_GIVE,
            cands, points)
    if best.resting < MIN_RESTING and best.objects >= NO_TOUCH_OBJECTS:
        raise PlaneRefused(
            f"the table plane is not clear among {n_points} points: {best.objects} points stand over candidate #{a} "
            f"but only {best.resting} touch it (a wall behind the objects?; planes seen: {seen}); "
            + HOW_TO_SETTLE + "; or " + HOW_TO_GIVE, cands, points)
    return best


def _convex_partner(best: PlaneCandidate, cands: list[PlaneCandidate], points) -> PlaneCandidate | None:
    """A candidate across ``best`` (more than 45 deg) meeting it in an outer edge, as a box's top
    meets its side: the median of each one's inliers lies more than ``BELOW_TOL_M`` behind the
    other plane (``points`` (n, 3) camera metres, the candidates' inliers over them); None if none."""
    if points is None:
        return None
    P = np.asarray(points, dtype=np.float64)
    for c in cands:
        if c is best or abs(c.normal @ best.normal) >= np.cos(np.deg2rad(45.0)):
            continue
        if (np.median(P[c.inliers] @ best.normal + best.offset) < -BELOW_TOL_M
                and np.median(P[best.inliers] @ c.normal + c.offset) < -BELOW_TOL_M):
            return c
    return None


def table_from_cam_of_plane(normal: np.ndarray, offset: float, points_cam: np.ndarray,
                            inliers: np.ndarray) -> np.ndarray:
    """``table_from_cam`` (4, 4) of the plane ``normal . p + offset = 0`` (camera frame, metres,
    unit normal facing the camera): +z the normal, origin where the optical axis meets the plane
    (or the inliers' centroid projected onto it if the axis misses it or meets it beyond all of
    its points: a camera looking level into a shelf bin met the bin's floor 1.6 km away), +x the
    camera's x axis projected onto the plane."""
    normal = np.asarray(normal, dtype=np.float64)
    z_dir = np.array([0.0, 0.0, 1.0])
    denom = normal @ z_dir
    pts = np.asarray(points_cam, dtype=np.float64)[inliers]
    far = 1.25 * float(np.linalg.norm(pts, axis=1).max()) if len(pts) else np.inf
    if abs(denom) > 1e-6 and 0 < -offset / denom <= far:
        origin = z_dir * (-offset / denom)
    else:
        c = pts.mean(0)
        origin = c - (normal @ c + offset) * normal
    x = np.array([1.0, 0.0, 0.0]) - normal[0] * normal
    if np.linalg.norm(x) < 1e-6:
        x = np.array([0.0, 0.0, 1.0]) - normal[2] * normal
    x /= np.linalg.norm(x)
    y = np.cross(normal, x)
    R = np.stack([x, y, normal], axis=1)                 # cam_from_table rotation
    table_from_cam = np.eye(4)
    table_from_cam[:3, :3] = R.T
    table_from_cam[:3, 3] = -R.T @ origin
    return table_from_cam


def estimate_table_plane(points_cam: np.ndarray, rng: np.random.Generator, threshold: float = 0.006,
                         crop=None, up=None, pick: int | None = None
                         ) -> tuple[np.ndarray, PlaneCandidate, list[PlaneCandidate]]:
    """``(table_from_cam (4, 4), the chosen plane, all candidates)`` from camera-frame points
    (n, 3) metres; see ``estimate_table_from_cam``. ``pick`` (1-based) takes that candidate."""
    P = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    cands = plane_candidates(P, rng, threshold=threshold, crop=crop, up=up)
    finite = np.all(np.isfinite(P), axis=1)
    n = int((finite & _crop(np.where(finite[:, None], P, 0.0), crop)).sum())
    if not cands:
        where = " within the workspace crop" if crop is not None else ""
        seek = f" within {MAX_UP_DEG:.0f} deg of the up direction given" if up is not None else ""
        raise PlaneRefused(f"no table plane found: no plane{seek} holds {100 * MIN_PLANE_FRACTION:.0f}% (and 300) of "
                           f"the {n} valid points{where} (is the table in view and the depth valid?); " + HOW_TO_GIVE,
                           [], P)
    best = choose_support(cands, n, P, pick=pick)
    return table_from_cam_of_plane(best.normal, best.offset, P, best.inliers), best, cands


def points_in_crop(points_cam: np.ndarray, crop=None) -> int:
    """How many of the points (n, 3) camera metres are finite and inside ``crop`` (lo, hi)."""
    P = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    finite = np.all(np.isfinite(P), axis=1)
    return int((finite & _crop(np.where(finite[:, None], P, 0.0), crop)).sum())


def up_of_camera(camera) -> np.ndarray | None:
    """The up direction (3,) in the camera frame that a capture's camera knows, or None: the +z
    axis of its ``base_from_cam`` (a robot base or world frame, +z up for a floor- or
    table-mounted robot and for the world frames of the poses in tests/data/real)."""
    T = getattr(camera, "base_from_cam", None)
    if T is None:
        return None
    return np.asarray(T, dtype=np.float64)[2, :3].copy()


def estimate_table_from_cam(points_cam: np.ndarray, rng: np.random.Generator,
                            threshold: float = 0.006, crop=None, up=None) -> np.ndarray:
    """Estimate ``table_from_cam`` (4, 4) float64 from camera-frame points (n, 3) metres, for any
    camera pose above the table (tilted, straight down, rolled, horizontal into a shelf when
    ``up`` is known).

    The table is the supporting plane among the large planes (``plane_candidates``): the camera
    is above it (its normal is oriented towards the camera centre, never by the image's up), at
    most ``MAX_BELOW`` of the points lie below it, the camera looks down onto it (or, with
    ``up`` (3,) the up direction in the camera frame, its normal is within ``MAX_UP_DEG`` of
    it), no parallel plane holding the objects lies between it and the camera (a floor under a
    table), and of those the one the objects touch, clearly (``choose_support``). ``crop`` =
    (lo (3,), hi (3,)) camera-frame metres keeps only the workspace's points. The table frame
    (docs/frames.md): +z the plane normal facing the camera, the origin where the optical axis
    meets the plane, +x the camera's x axis projected onto the plane. Raises ``PlaneRefused`` (a
    ``GeometryError``) naming the candidates and the flags that settle it when no plane wins.
    """
    return estimate_table_plane(points_cam, rng, threshold=threshold, crop=crop, up=up)[0]
