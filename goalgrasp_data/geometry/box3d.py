"""Oriented 3D boxes: corners, volume, points-in-box, point-to-box distance, exact oriented IoU.

A box is ``center (3)`` metres, ``size (3)`` metres (full extents along its own axes) and
``R (3, 3)`` whose columns are the box axes, all expressed in one frame (the frame of the
caller's choice; RCV and ground truth boxes live in the table frame, yaw-only). The box frame
``obj`` has its origin at the centre and axes along the columns of R: ``frame_from_obj = [R | center]``.

Corner order (``CORNER_SIGNS``, the same as pytorch3d's ``iou_box3d``): corners 0-3 are the
bottom face (-z of the box) counter-clockwise seen from +z starting at (-x, -y), 4-7 the top face
in the same order, so corner ``k + 4`` is straight above corner ``k``::

        7 -------- 6
       /|         /|       z
      4 -------- 5 |       |  y
      | 3 -------|-2       | /
      |/         |/        |/
      0 -------- 1         +---- x

Batched functions take arrays ``centers (m, 3)``, ``sizes (m, 3)``, ``Rs (m, 3, 3)`` and never
loop in Python over boxes or points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from goalgrasp_data.geometry.transforms import rot_z

CORNER_SIGNS = np.array(
    [[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1],
     [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]], dtype=np.float64,
)
#: the 12 edges as pairs of corner indices (bottom ring, top ring, verticals)
EDGES = np.array(
    [[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4],
     [0, 4], [1, 5], [2, 6], [3, 7]], dtype=np.int64,
)


@dataclass(frozen=True)
class Box3D:
    """An oriented box in some frame F (say which in the variable name: ``box_table``).

    center : (3,) float64 metres in F.  size : (3,) float64 metres, full extents along the box
    axes.  R : (3, 3) float64, columns are the box axes in F (``F_from_obj`` rotation).
    """

    center: np.ndarray
    size: np.ndarray
    R: np.ndarray

    def __post_init__(self):
        c = np.asarray(self.center, dtype=np.float64).reshape(3)
        s = np.asarray(self.size, dtype=np.float64).reshape(3)
        R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(s)) and np.all(np.isfinite(R))):
            raise ValueError("Box3D: center, size and R must be finite")
        if np.any(s < 0):
            raise ValueError(f"Box3D: size must be non-negative metres, got {s.tolist()}")
        if np.abs(R.T @ R - np.eye(3)).max() > 1e-5 or np.linalg.det(R) < 0:
            raise ValueError("Box3D: R must be a rotation matrix (orthonormal, det +1)")
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "size", s)
        object.__setattr__(self, "R", R)

    @classmethod
    def trusted(cls, center: np.ndarray, size: np.ndarray, R: np.ndarray) -> "Box3D":
        """Build from float64 arrays already known to be valid (internal fast path: no checks)."""
        box = object.__new__(cls)
        object.__setattr__(box, "center", center)
        object.__setattr__(box, "size", size)
        object.__setattr__(box, "R", R)
        return box

    @classmethod
    def from_yaw(cls, center, size, yaw: float) -> "Box3D":
        """Yaw-only box: R is a rotation by ``yaw`` radians about the frame's +z (table up)."""
        return cls(center, size, rot_z(float(yaw)))

    @property
    def yaw(self) -> float:
        """Rotation about +z of the box x axis, radians (meaningful for yaw-only boxes)."""
        return float(np.arctan2(self.R[1, 0], self.R[0, 0]))

    @property
    def frame_from_obj(self) -> np.ndarray:
        """(4, 4) float64 pose of the box frame in F."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R, self.center
        return T

    def corners(self) -> np.ndarray:
        """(8, 3) float64 corners in F, in the order of ``CORNER_SIGNS``."""
        return box_corners(self.center[None], self.size[None], self.R[None])[0]

    def volume(self) -> float:
        return float(np.prod(self.size))

    def transformed(self, a_from_f: np.ndarray) -> "Box3D":
        """The same box expressed in frame a, given ``a_from_f`` (4, 4)."""
        T = np.asarray(a_from_f, dtype=np.float64)
        return Box3D(T[:3, :3] @ self.center + T[:3, 3], self.size, T[:3, :3] @ self.R)

    def to_dict(self) -> dict:
        return {"center": self.center.tolist(), "size": self.size.tolist(), "R": self.R.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "Box3D":
        return cls(d["center"], d["size"], d["R"])


def stack_boxes(boxes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stack a sequence of Box3D into ``(centers (m,3), sizes (m,3), Rs (m,3,3))``."""
    boxes = list(boxes)
    if not boxes:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3, 3))
    return (np.stack([b.center for b in boxes]), np.stack([b.size for b in boxes]),
            np.stack([b.R for b in boxes]))


def _as_boxes(centers, sizes, Rs):
    c = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    s = np.asarray(sizes, dtype=np.float64).reshape(-1, 3)
    R = np.asarray(Rs, dtype=np.float64).reshape(-1, 3, 3)
    if not (len(c) == len(s) == len(R)):
        raise ValueError(f"centers, sizes, Rs disagree in length: {len(c)}, {len(s)}, {len(R)}")
    return c, s, R


def box_corners(centers, sizes, Rs) -> np.ndarray:
    """Corners of m boxes: (m, 8, 3) float64, same frame as the inputs, order ``CORNER_SIGNS``."""
    c, s, R = _as_boxes(centers, sizes, Rs)
    local = CORNER_SIGNS[None] * (0.5 * s)[:, None, :]            # (m, 8, 3) in obj frame
    return np.einsum("mij,mkj->mki", R, local) + c[:, None, :]


def box_volume(sizes) -> np.ndarray:
    """Volumes (m,) in cubic metres."""
    return np.prod(np.asarray(sizes, dtype=np.float64).reshape(-1, 3), axis=1)


def _to_local(points, c, R):
    """points (n, 3) in F -> (n, m, 3) in each box frame."""
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return np.einsum("mji,nmj->nmi", R, P[:, None, :] - c[None, :, :])


def points_in_boxes(points, centers, sizes, Rs, margin: float = 0.0) -> np.ndarray:
    """Which points lie inside which boxes: (n, m) bool.

    points : (n, 3) metres, same frame as the boxes. ``margin`` metres grows (>0) or shrinks (<0)
    every box on all sides. Points on the boundary count as inside.
    """
    c, s, R = _as_boxes(centers, sizes, Rs)
    q = _to_local(points, c, R)
    return np.all(np.abs(q) <= 0.5 * s[None] + margin, axis=-1)


def point_box_distance(points, centers, sizes, Rs, signed: bool = False) -> np.ndarray:
    """Exact Euclidean distance from each point to each oriented box: (n, m) float64 metres.

    Outside points get the distance to the box surface. Inside points get 0, or with
    ``signed=True`` minus their distance to the nearest face (so the value is a signed distance
    field, negative inside).
    """
    c, s, R = _as_boxes(centers, sizes, Rs)
    q = np.abs(_to_local(points, c, R)) - 0.5 * s[None]            # (n, m, 3)
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    if not signed:
        return outside
    return outside + np.minimum(q.max(axis=-1), 0.0)


def _planes(c, s, R):
    """Face planes of m boxes: normals (m, 6, 3) outward and offsets (m, 6); n.p <= o inside.

    Face order: +x, -x, +y, -y, +z, -z.
    """
    axes = np.swapaxes(R, 1, 2)                                    # (m, 3 axes, 3)
    normals = np.stack([axes[:, 0], -axes[:, 0], axes[:, 1], -axes[:, 1], axes[:, 2], -axes[:, 2]], 1)
    h = 0.5 * s
    half = np.stack([h[:, 0], h[:, 0], h[:, 1], h[:, 1], h[:, 2], h[:, 2]], 1)
    offsets = np.einsum("mfk,mk->mf", normals, c) + half
    return normals, offsets


def _edge_plane_points(corners, normals, offsets):
    """Crossings of the 12 edges of box A with the 6 face planes of box B (per pair).

    corners (p, 8, 3) of A; normals (p, 6, 3), offsets (p, 6) of B.
    Returns points (p, 72, 3) and a mask (p, 72) of edges that cross the plane.
    """
    p0 = corners[:, EDGES[:, 0]]                                   # (p, 12, 3)
    p1 = corners[:, EDGES[:, 1]]
    s0 = np.einsum("pef,pqf->peq", p0, normals) - offsets[:, None]  # (p, 12, 6)
    s1 = np.einsum("pef,pqf->peq", p1, normals) - offsets[:, None]
    denom = s0 - s1
    cross = (s0 * s1 < 0) & (np.abs(denom) > 0)
    t = np.where(cross, s0 / np.where(cross, denom, 1.0), 0.0)
    pts = p0[:, :, None] + t[..., None] * (p1 - p0)[:, :, None]     # (p, 12, 6, 3)
    return pts.reshape(len(pts), 72, 3), cross.reshape(len(pts), 72)


def _polygon_areas(points, on_plane, u, v):
    """Area of the convex polygon formed by the masked points on each plane.

    points (p, k, 3); on_plane (p, f, k) bool; u, v (p, f, 3) orthonormal in-plane axes.
    Returns (p, f) areas; fewer than 3 points give 0. The masked points are first packed into
    the smallest slot count that holds every polygon, so the angular sort stays short.
    """
    p, f, k = on_plane.shape
    cnt = on_plane.sum(-1)
    slots = max(int(cnt.max(initial=0)), 1)
    ip, jf, kk = np.nonzero(on_plane)
    rank = (np.cumsum(on_plane, axis=-1) - 1)[ip, jf, kk]
    packed = np.zeros((p, f, slots, 3))
    packed[ip, jf, rank] = points[ip, kk]
    valid = np.arange(slots)[None, None] < cnt[..., None]
    x = np.einsum("pfkc,pfc->pfk", packed, u)
    y = np.einsum("pfkc,pfc->pfk", packed, v)
    safe = np.maximum(cnt, 1)
    cx = np.where(valid, x, 0).sum(-1) / safe
    cy = np.where(valid, y, 0).sum(-1) / safe
    x = x - cx[..., None]
    y = y - cy[..., None]
    ang = np.where(valid, np.arctan2(y, x), np.inf)
    order = np.argsort(ang, axis=-1)
    xs = np.take_along_axis(x, order, -1)
    ys = np.take_along_axis(y, order, -1)
    kidx = np.arange(slots)[None, None]
    nxt = np.where(kidx + 1 < cnt[..., None], kidx + 1, 0)
    xn = np.take_along_axis(xs, nxt, -1)
    yn = np.take_along_axis(ys, nxt, -1)
    area = 0.5 * np.where(valid, xs * yn - xn * ys, 0.0).sum(-1)
    return np.where(cnt >= 3, np.abs(area), 0.0)


def _intersection_volume(ca, sa, Ra, cb, sb, Rb):
    """Exact volume of the intersection of paired boxes (p each): (p,) cubic metres.

    The intersection of two convex polyhedra is convex; its vertices are A's corners inside B,
    B's corners inside A and the crossings of each box's edges with the other's faces. Its faces
    lie on the 12 face planes; volume = sum over faces of area * distance(interior point, plane) / 3.
    """
    p = len(ca)
    scale = np.maximum(np.maximum(sa.max(1), sb.max(1)), 1e-12)
    # tolerance of "on a plane": 1e-6 of the box size (0.1 um for a 10 cm box). Rotations read
    # back from JSON are orthonormal only to ~1e-9, which puts a corner ~1e-10 m off its own
    # face; a tighter tolerance (1e-9 of the size) lost every vertex and gave IoU 0 for equal boxes
    eps = 1e-6 * scale
    cor_a = box_corners(ca, sa, Ra)
    cor_b = box_corners(cb, sb, Rb)
    na, oa = _planes(ca, sa, Ra)
    nb, ob = _planes(cb, sb, Rb)
    e_ab, m_ab = _edge_plane_points(cor_a, nb, ob)
    e_ba, m_ba = _edge_plane_points(cor_b, na, oa)
    pts = np.concatenate([cor_a, cor_b, e_ab, e_ba], axis=1)        # (p, 160, 3)
    cand = np.concatenate([np.ones((p, 16), bool), m_ab, m_ba], axis=1)
    normals = np.concatenate([na, nb], 1)                          # (p, 12, 3)
    offsets = np.concatenate([oa, ob], 1)                          # (p, 12)
    sd = pts @ np.swapaxes(normals, 1, 2) - offsets[:, None, :]
    sd = np.swapaxes(sd, 1, 2)  # (p, 12, 160)
    valid = cand & np.all(sd <= eps[:, None, None], axis=1)
    # a face of B lying on a face of A (same outward normal and offset) would count twice
    same = (np.einsum("pic,pjc->pij", nb, na) > 1 - 1e-9) & (
        np.abs(ob[:, :, None] - oa[:, None, :]) <= eps[:, None, None])
    use_plane = np.concatenate([np.ones((p, 6), bool), ~same.any(-1)], 1)
    on_plane = valid[:, None, :] & (np.abs(sd) <= eps[:, None, None]) & use_plane[..., None]
    ax_a, ax_b = np.swapaxes(Ra, 1, 2), np.swapaxes(Rb, 1, 2)
    uv_idx = np.array([[1, 2], [1, 2], [2, 0], [2, 0], [0, 1], [0, 1]])
    u = np.concatenate([ax_a[:, uv_idx[:, 0]], ax_b[:, uv_idx[:, 0]]], 1)
    v = np.concatenate([ax_a[:, uv_idx[:, 1]], ax_b[:, uv_idx[:, 1]]], 1)
    area = _polygon_areas(pts, on_plane, u, v)
    nvalid = valid.sum(-1)
    interior = np.where(valid[..., None], pts, 0).sum(1) / np.maximum(nvalid, 1)[:, None]
    height = offsets - np.einsum("pfc,pc->pf", normals, interior)
    vol = (area * np.maximum(height, 0)).sum(-1) / 3.0
    return np.where(nvalid >= 4, vol, 0.0)


def box_iou_3d(boxes_a, boxes_b, chunk: int = 4096) -> np.ndarray:
    """Exact oriented 3D IoU between every box of A and every box of B: (a, b) float64.

    boxes_a, boxes_b : tuples ``(centers (m,3), sizes (m,3), Rs (m,3,3))`` (see ``stack_boxes``),
    same frame and units. Arbitrary orientations are handled, not only yaw. Computed for all
    pairs at once (in chunks of ``chunk`` pairs to bound memory).
    """
    ca, sa, Ra = _as_boxes(*boxes_a)
    cb, sb, Rb = _as_boxes(*boxes_b)
    ia, ib = np.meshgrid(np.arange(len(ca)), np.arange(len(cb)), indexing="ij")
    ia, ib = ia.ravel(), ib.ravel()
    inter = np.zeros(len(ia))
    # boxes whose bounding spheres do not meet cannot intersect: skip them
    ra = 0.5 * np.linalg.norm(sa, axis=1)
    rb = 0.5 * np.linalg.norm(sb, axis=1)
    near = np.linalg.norm(ca[ia] - cb[ib], axis=1) <= ra[ia] + rb[ib]
    idx = np.flatnonzero(near)
    for start in range(0, len(idx), chunk):                       # chunks of pairs, not per box
        j = idx[start:start + chunk]
        inter[j] = _intersection_volume(ca[ia[j]], sa[ia[j]], Ra[ia[j]], cb[ib[j]], sb[ib[j]], Rb[ib[j]])
    union = box_volume(sa)[ia] + box_volume(sb)[ib] - inter
    iou = np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)
    return np.clip(iou, 0.0, 1.0).reshape(len(ca), len(cb))


def canonical_yaw_box(center, size_xy, height, yaw: float) -> Box3D:
    """A yaw-only box in canonical form: ``size[0] >= size[1]``, yaw in [-pi/2, pi/2)."""
    ext = np.asarray(size_xy, dtype=np.float64)
    a = float(yaw)
    if ext[1] > ext[0]:
        ext = ext[::-1]
        a += np.pi / 2
    a = (a + np.pi / 2) % np.pi - np.pi / 2
    return Box3D.trusted(np.asarray(center, dtype=np.float64), np.array([ext[0], ext[1], height]), rot_z(a))


def yaw_box_at(points_table: np.ndarray, yaw: float, z_min: float | None = None) -> Box3D:
    """The yaw-only box with axes at ``yaw`` (radians about table +z) holding all points (n, 3),
    table frame, metres; height from ``z_min`` (or the lowest point) to the top. Canonical form."""
    P = np.asarray(points_table, dtype=np.float64).reshape(-1, 3)
    c, s = np.cos(yaw), np.sin(yaw)
    u = P[:, 0] * c + P[:, 1] * s                # elementwise, not BLAS: the same bits on every CPU
    w = P[:, 1] * c - P[:, 0] * s
    cu, cw = 0.5 * (u.max() + u.min()), 0.5 * (w.max() + w.min())
    z0 = P[:, 2].min() if z_min is None else float(z_min)
    z1 = P[:, 2].max()
    center = np.array([cu * c - cw * s, cu * s + cw * c, 0.5 * (z0 + z1)])
    return canonical_yaw_box(center, [u.max() - u.min(), w.max() - w.min()], z1 - z0, yaw)


def yaw_box_from_points(points_table: np.ndarray, z_min: float | None = None) -> Box3D:
    """Smallest-footprint yaw-only box around points, in the table frame (z up).

    points_table : (n, 3) metres, table frame. The footprint is the minimum-area rectangle of the
    xy convex hull (rotating calipers, vectorised over hull edges); the height spans the points'
    z range, or ``[z_min, max z]`` when ``z_min`` is given (0 for objects resting on the table).
    Canonical form: ``size[0] >= size[1]`` and yaw in [-pi/2, pi/2).
    """
    from scipy.spatial import ConvexHull, QhullError

    P = np.asarray(points_table, dtype=np.float64).reshape(-1, 3)
    if len(P) == 0:
        raise ValueError("yaw_box_from_points: no points")
    xy = P[:, :2]
    try:
        hull = xy[ConvexHull(xy).vertices]
    except (QhullError, ValueError):
        hull = xy
    edges = np.roll(hull, -1, axis=0) - hull
    ang = np.unique(np.mod(np.arctan2(edges[:, 1], edges[:, 0]), np.pi / 2))
    c, s = np.cos(ang), np.sin(ang)
    u = hull[:, :1] * c + hull[:, 1:] * s                         # (h, e) along edge direction
    w = hull[:, 1:] * c - hull[:, :1] * s                         # (elementwise, not BLAS: same bits on every CPU)
    area = (u.max(0) - u.min(0)) * (w.max(0) - w.min(0))
    # equal areas (a regular polygon's edges) must not be told apart by rounding noise: compare
    # on a grid of 1e-12 of the smallest, the lowest angle wins a tie
    k = int(np.argmin(np.round(area / max(float(area.min()), 1e-300) * 1e12)))
    a = ang[k]
    cu = 0.5 * (u[:, k].max() + u[:, k].min())
    cw = 0.5 * (w[:, k].max() + w[:, k].min())
    ext = np.array([u[:, k].max() - u[:, k].min(), w[:, k].max() - w[:, k].min()])
    center_xy = cu * np.array([c[k], s[k]]) + cw * np.array([-s[k], c[k]])
    z0 = P[:, 2].min() if z_min is None else float(z_min)
    z1 = P[:, 2].max()
    return canonical_yaw_box([center_xy[0], center_xy[1], 0.5 * (z0 + z1)], ext, z1 - z0, a)


def boxes_overlap(boxes_a, boxes_b) -> np.ndarray:
    """Whether oriented boxes intersect, pairwise: (a, b) bool (touching counts as overlap).

    Separating-axis test over the 15 candidate axes (3 + 3 face normals, 9 edge cross products),
    vectorised over the pairs whose bounding spheres meet (the others cannot overlap). Inputs as
    ``(centers, sizes, Rs)``, same frame.
    """
    ca, sa, Ra = _as_boxes(*boxes_a)
    cb, sb, Rb = _as_boxes(*boxes_b)
    out = np.zeros((len(ca), len(cb)), dtype=bool)
    ra, rb = 0.5 * np.linalg.norm(sa, axis=1), 0.5 * np.linalg.norm(sb, axis=1)
    near = np.linalg.norm(ca[:, None] - cb[None], axis=-1) <= ra[:, None] + rb[None]
    i, j = np.nonzero(near)
    if len(i) == 0:
        return out
    A, B = np.swapaxes(Ra[i], 1, 2), np.swapaxes(Rb[j], 1, 2)          # (p, 3 axes, 3)
    cross = np.cross(A[:, :, None, :], B[:, None, :, :]).reshape(len(i), 9, 3)
    axes = np.concatenate([A, B, cross], axis=1)                      # (p, 15, 3)
    d = cb[j] - ca[i]
    sep = np.abs(np.einsum("pkc,pc->pk", axes, d))
    proj_a = np.abs(np.einsum("pkc,pjc->pkj", axes, A))                # (p, 15, 3): |L . A_k| (einsum: no BLAS)
    proj_b = np.abs(np.einsum("pkc,pjc->pkj", axes, B))
    r = np.einsum("pkj,pj->pk", proj_a, 0.5 * sa[i]) + np.einsum("pkj,pj->pk", proj_b, 0.5 * sb[j])
    out[i, j] = ~np.any(sep > r + 1e-12, axis=1)
    return out
