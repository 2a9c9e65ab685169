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


@dataclass(frozen=True)
class PlaneCandidate:
    """One large plane of a capture, camera frame: ``normal . p + offset = 0`` with the unit
    ``normal`` facing the camera (``offset`` > 0 is the camera centre's height above the plane,
    metres); ``inliers`` (n,) bool over the points given; ``below`` the share of all points more
    than ``BELOW_TOL_M`` below it (parallel planes further down, such as a floor, not counted);
    ``facing_deg`` how far the optical axis points down onto it (90 = straight down);
    ``objects`` how many points on no large plane stand on it (up to ``OBJECT_HEIGHT_M`` above)."""

    normal: np.ndarray
    offset: float
    inliers: np.ndarray
    below: float
    facing_deg: float
    objects: int = 0

    @property
    def supporting(self) -> bool:
        return bool(self.below <= MAX_BELOW and self.facing_deg >= MIN_FACING_DEG)


#: a table holds up what the camera sees: at most this share of the points lies below it
MAX_BELOW = 0.05
#: points more than this far under a plane (metres) count as below it (depth noise and a tray's
#: floor a few mm thick stay within it)
BELOW_TOL_M = 0.02
#: the camera looks down at its table: its optical axis meets the table at least this steeply
#: (degrees); a wall seen edge-on from above does not qualify
MIN_FACING_DEG = 10.0
#: a plane candidate must hold this share of the (cropped) points
MIN_PLANE_FRACTION = 0.05
#: points on no large plane up to this height over a plane (metres) are objects standing on it
OBJECT_HEIGHT_M = 0.35


def _crop(points: np.ndarray, crop) -> np.ndarray:
    """Points (n, 3) within the camera-frame box ``crop = (lo (3,), hi (3,))`` metres (None: all)."""
    if crop is None:
        return np.ones(len(points), dtype=bool)
    lo, hi = (np.asarray(c, dtype=np.float64).reshape(3) for c in crop)
    if np.any(lo >= hi):
        raise GeometryError(f"workspace crop: each lower bound must be below its upper bound, got {lo} .. {hi}")
    return np.all((points >= lo) & (points <= hi), axis=1)


def plane_candidates(points_cam: np.ndarray, rng: np.random.Generator, threshold: float = 0.006,
                     max_planes: int = 4, crop=None) -> list[PlaneCandidate]:
    """The large planes of camera-frame points (n, 3) metres, largest first, by sequential RANSAC
    (each fit on what the earlier ones left), each oriented towards the camera (the camera is
    above its table) and scored as a support (``PlaneCandidate``). ``crop`` limits the points to a
    camera-frame box (lo, hi) metres first; ``inliers`` are over the points given."""
    P = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    finite = np.all(np.isfinite(P), axis=1)
    keep = finite & _crop(np.where(finite[:, None], P, 0.0), crop)
    idx = np.flatnonzero(keep)
    Q = P[idx]
    n = len(Q)
    need = max(300, int(MIN_PLANE_FRACTION * n))
    rest = np.ones(n, dtype=bool)
    fits = []
    for _ in range(max_planes):
        if rest.sum() < need:
            break
        sub = np.flatnonzero(rest)
        try:
            normal, offset, inl = fit_plane_ransac(Q[sub], rng, threshold=threshold, min_inlier_fraction=0.0,
                                                   min_inliers=need)
        except GeometryError:
            break
        if offset < 0:                                   # face the camera: it is above its table
            normal, offset = -normal, -offset
        if offset < 1e-3:
            break                                        # a plane through the camera: not a table
        mask = np.zeros(n, dtype=bool)
        mask[sub[inl]] = True
        fits.append((normal, float(offset), mask))
        rest &= ~mask
    out = []
    residual = ~np.logical_or.reduce([m for _, _, m in fits]) if fits else np.ones(n, dtype=bool)
    for i, (normal, offset, mask) in enumerate(fits):
        h = Q @ normal + offset
        below = (h < -BELOW_TOL_M) & ~mask
        objects = int((residual & (h > 2 * threshold) & (h <= OBJECT_HEIGHT_M)).sum())
        for j, (n2, o2, m2) in enumerate(fits):         # a floor under a table is not "below" it
            if j != i and n2 @ normal > np.cos(np.deg2rad(10.0)) and o2 > offset:
                below &= ~m2
        full = np.zeros(len(P), dtype=bool)
        full[idx[mask]] = True
        facing = float(np.rad2deg(np.arcsin(np.clip(-normal[2], -1.0, 1.0))))
        out.append(PlaneCandidate(normal, offset, full, float(below.sum() / max(n, 1)), facing, objects))
    return out


def choose_support(cands: list[PlaneCandidate], n_points: int) -> PlaneCandidate:
    """The supporting plane among ``cands``, the one under the objects: of the supporting ones
    (few points below, facing the camera), those with at least 90% of the most objects standing
    on them (a table rather than the floor under it or a box top on it), and of those the one with
    the most inliers (a bin's floor rather than its far wall). Raises ``GeometryError`` naming
    the planes seen, and how to give one, when none supports."""
    sup = [c for c in cands if c.supporting]
    if not sup:
        seen = "; ".join(f"{int(c.inliers.sum())} points, {100 * c.below:.0f}% of the points below it, "
                         f"optical axis {c.facing_deg:.0f} deg onto it" for c in cands) or "none"
        raise GeometryError(
            f"no supporting table plane found among {n_points} points (planes seen: {seen}); a table has "
            f"at most {100 * MAX_BELOW:.0f}% of the points below it and the camera looks down onto it at least "
            f"{MIN_FACING_DEG:.0f} deg; crop the workspace, or " + HOW_TO_GIVE)
    most = max(c.objects for c in sup)
    under = [c for c in sup if c.objects >= 0.9 * most]
    return max(under, key=lambda c: int(c.inliers.sum()))


def table_from_cam_of_plane(normal: np.ndarray, offset: float, points_cam: np.ndarray,
                            inliers: np.ndarray) -> np.ndarray:
    """``table_from_cam`` (4, 4) of the plane ``normal . p + offset = 0`` (camera frame, metres,
    unit normal facing the camera): +z the normal, origin where the optical axis meets the plane
    (or the inliers' centroid projected onto it if the axis misses it), +x the camera's x axis
    projected onto the plane."""
    normal = np.asarray(normal, dtype=np.float64)
    z_dir = np.array([0.0, 0.0, 1.0])
    denom = normal @ z_dir
    if abs(denom) > 1e-6 and -offset / denom > 0:
        origin = z_dir * (-offset / denom)
    else:
        c = np.asarray(points_cam, dtype=np.float64)[inliers].mean(0)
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
                         crop=None) -> tuple[np.ndarray, PlaneCandidate, list[PlaneCandidate]]:
    """``(table_from_cam (4, 4), the chosen plane, all candidates)`` from camera-frame points
    (n, 3) metres; see ``estimate_table_from_cam``."""
    P = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    cands = plane_candidates(P, rng, threshold=threshold, crop=crop)
    finite = np.all(np.isfinite(P), axis=1)
    n = int((finite & _crop(np.where(finite[:, None], P, 0.0), crop)).sum())
    if not cands:
        where = " within the workspace crop" if crop is not None else ""
        raise GeometryError(f"no table plane found: no plane holds {100 * MIN_PLANE_FRACTION:.0f}% (and 300) of the "
                            f"{n} valid points{where} (is the table in view and the depth valid?); " + HOW_TO_GIVE)
    best = choose_support(cands, n)
    return table_from_cam_of_plane(best.normal, best.offset, P, best.inliers), best, cands


def estimate_table_from_cam(points_cam: np.ndarray, rng: np.random.Generator,
                            threshold: float = 0.006, crop=None) -> np.ndarray:
    """Estimate ``table_from_cam`` (4, 4) float64 from camera-frame points (n, 3) metres, for any
    camera pose above the table (tilted, straight down, rolled).

    The table is the supporting plane among the large planes (``plane_candidates``): the camera
    is above it (its normal is oriented towards the camera centre, never by the image's up), at
    most ``MAX_BELOW`` of the points lie below it, and the camera looks down onto it; of those,
    the one under the objects (``choose_support``: a table over a floor, a bin's floor). ``crop`` = (lo (3,), hi (3,)) camera-frame
    metres keeps only the workspace's points. The table frame (docs/frames.md): +z the plane
    normal facing the camera, the origin where the optical axis meets the plane, +x the camera's
    x axis projected onto the plane. Raises ``GeometryError`` saying how to give the plane when
    no supporting plane is found.
    """
    return estimate_table_plane(points_cam, rng, threshold=threshold, crop=crop)[0]
