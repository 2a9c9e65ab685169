"""Analytic label quality of parallel-jaw grasps against known meshes (synthetic scenes).

On synthetic scenes the true object meshes are known, so every grasp label can be checked
without a simulator (DESIGN.md, Grasp generation, last bullet):

* ``collision``: the gripper (two fingers at the grasp width + palm, ``gripper_boxes``) against
  every mesh's volume and the table half-space;
* ``contact_*``: where the closing fingers first touch, and whether both touch the target;
* ``min_mu``: the smallest friction coefficient at which the two contacts are an antipodal
  force-closure grasp (the GraspNet-1Billion / Dex-Net two-point-contact test).

Frames: every array is in one frame ``W`` chosen by the caller (the pipeline uses ``table``:
z up, table surface at ``z = table_z``). Grasp frame (``graspset.py``): X approach, Y closing,
Z = X x Y, origin ``T`` the grasp point; fingertips at ``T + depth * X``; the fingers' inner faces
at ``Y = +-width / 2``. All lengths in metres.

Resolution limits (both set by the keyword arguments of ``analytic_quality``):

* Collision against meshes is sampled, not exact: each gripper box, shrunk by ``tol_m`` on every
  side (so a mesh that only touches the gripper, or penetrates it by less than ``tol_m``, is no
  collision), is sampled on its surface every ``spacing_m`` and in its interior every
  ``2 * spacing_m`` (about 3900 points per grasp at 3 mm); a sample inside a mesh (Open3D
  ray-parity occupancy, 3 rays per point) is a collision. A penetration shallower than about
  ``tol_m + spacing_m / 2`` that falls between samples can be missed (against a box, 3000 random
  grasps: no false collision, 1% of the collisions missed, all shallower than 1.5 mm), and so can
  mesh features thinner than about ``spacing_m`` crossing a box between samples, or objects
  smaller than about ``2 * spacing_m`` wholly inside a box. The table test is exact (the shrunk
  boxes' corners against ``z = table_z``). Meshes must be watertight; overlapping connected
  components (a mug's handle through its wall) are tested one by one, so their union counts.
* Contacts come from 5 x 3 closing rays per finger: X at 5 even steps from the fingertip
  (``depth``) to ``max(depth - finger_length, min(GRAZE_M, depth / 2))`` (the pad is clipped just
  short of the grasp point: material behind it is left to the collision test, and rays in the
  surface plane at T would graze it), Z at ``0, +-0.4 * finger_width``. A feature that lies
  between the rays is not seen as a contact. Hits within ``PATCH_M`` (1.5 mm, pad compliance) of
  a finger's first touch form its contact patch; the contact is the patch centroid and its normal
  the mean face normal.
  Face normals of the mesh are used (faceted meshes give faceted normals).
"""

from __future__ import annotations

import numpy as np

from goalgrasp_data.grasp.gripper import GripperSpec, gripper_boxes

#: default friction coefficients tested for force closure (GraspNet-1Billion's list)
DEFAULT_MUS = (0.2, 0.4, 0.6, 0.8, 1.0, 1.2)
#: the grid of the stored graded label (``grasps/quality/min_mu``, dataset layout 1.4): mu from
#: 0.1 to 1.0 in steps of 0.1, GraspNet-1Billion's annotation grid (Fang et al., "GraspNet-1Billion:
#: A Large-Scale Benchmark for General Object Grasping", CVPR 2020, Sec. 3.3: each grasp is
#: tested at decreasing mu and labelled with the smallest at which it holds; its score there is
#: 1.1 - mu). 0.4 is on the grid, so ``success_mu04`` means the same as on ``DEFAULT_MUS``.
GRADED_MUS = tuple(round(0.1 * k, 1) for k in range(1, 11))
_PAD_X_FRACTIONS = (0.0, 0.25, 0.5, 0.75, 1.0)   # 0: fingertip (X = depth), 1: the pad end nearest T
_PAD_Z_FRACTIONS = (0.0, -0.4, 0.4)       # times finger_width_m
_POINTS_PER_CHUNK = 1_000_000             # collision samples handled per Open3D call


def analytic_quality(poses: np.ndarray, width: np.ndarray, depth: np.ndarray, target: np.ndarray,
                     meshes: list[tuple[np.ndarray, np.ndarray]], gripper: GripperSpec,
                     table_z: float | None = 0.0, mus=DEFAULT_MUS, *, spacing_m: float = 0.003,
                     tol_m: float = 5e-4) -> dict[str, np.ndarray]:
    """Check n grasps against the scene's meshes and table, vectorised over grasps.

    poses : (n, 4, 4) float, ``W_from_grasp`` (X approach, Y closing, Z = X x Y; origin the grasp
        point on the object surface), metres, frame W. width, depth : (n,) float metres, finger
        opening and fingertip depth past the grasp point. target : (n,) int, index into
        ``meshes`` of the object each grasp is for. meshes : list of ``(vertices (v, 3) float
        metres in W, faces (f, 3) int)``, each watertight. gripper : its box sizes.
    table_z : height of the table plane in W (the table fills ``z < table_z``), or None for no
        table. mus : friction coefficients (> 0) tested for force closure.
    spacing_m, tol_m : collision sample spacing and contact / penetration tolerance, metres
        (see the module docstring for what they resolve).

    Returns a dict of arrays, each with first axis n:
    ``collision`` bool, ``contact_both`` bool (each finger's first touch when closing from
    ``width`` is the target, within the opening), ``min_mu`` float64 (smallest ``mus`` at which
    the contacts are antipodal force closure; inf if none or not ``contact_both``),
    ``contact_left`` / ``contact_right`` (n, 3) float64 metres in W (the +Y / -Y finger's
    contact; NaN where that finger does not touch the target first), ``contact_width`` float64
    metres (contact separation along Y; NaN unless ``contact_both``), ``within_stroke`` bool
    (``width`` at most the gripper's largest opening, ``gripper.stroke_m[1]``: a grasp that needs
    the fingers further apart cannot be opened to), ``success_mu04`` bool (``within_stroke &
    ~collision & contact_both & (min_mu <= 0.4)``).
    Raises ValueError listing every malformed input.
    """
    P, w, d, tgt, mus_sorted = _validate(poses, width, depth, target, meshes, gripper, table_z, mus,
                                         spacing_m, tol_m)
    meshes = [(np.asarray(v, np.float64), np.asarray(f, np.int64)) for v, f in meshes]
    if len(P) == 0:
        return _empty_result()
    collision = gripper_collision(P, w, d, meshes, gripper, table_z, spacing_m, tol_m)
    con = closing_contacts(P, w, d, tgt, meshes, gripper, tol_m)
    both = con["ok_left"] & con["ok_right"]
    min_mu = antipodal_min_mu(con["left"], con["right"], con["normal_left"], con["normal_right"], mus_sorted)
    min_mu = np.where(both, min_mu, np.inf)
    nan3 = np.full_like(con["left"], np.nan)
    left = np.where(con["ok_left"][:, None], con["left"], nan3)
    right = np.where(con["ok_right"][:, None], con["right"], nan3)
    n_left = np.where(con["ok_left"][:, None], con["normal_left"], nan3)
    n_right = np.where(con["ok_right"][:, None], con["normal_right"], nan3)
    c_w = np.abs(np.einsum("ni,ni->n", left - right, P[:, :3, 1]))
    # a 101 mm opening closes on an 89 mm box as well as any, but the xArm Gripper opens to 84 mm:
    # 708 of 35,267 analytic successes of a 200-scene build were such rejected candidates
    within = w <= gripper.stroke_m[1] + 1e-9
    return {"collision": collision, "contact_both": both, "min_mu": min_mu, "contact_left": left,
            "contact_right": right, "normal_left": n_left, "normal_right": n_right,
            "contact_width": np.where(both, c_w, np.nan), "within_stroke": within,
            "success_mu04": within & ~collision & both & (min_mu <= 0.4)}


def _empty_result() -> dict[str, np.ndarray]:
    z, z3 = np.zeros(0), np.zeros((0, 3))
    return {"collision": z.astype(bool), "contact_both": z.astype(bool), "min_mu": z, "contact_left": z3,
            "contact_right": z3.copy(), "normal_left": z3.copy(), "normal_right": z3.copy(),
            "contact_width": z.copy(), "within_stroke": z.astype(bool), "success_mu04": z.astype(bool)}


# ---------------------------------------------------------------------------------------------
# validation


def _validate(poses, width, depth, target, meshes, gripper, table_z, mus, spacing_m, tol_m):
    """Check every input, collect all problems and raise one ValueError; return clean arrays."""
    problems = []
    P = np.asarray(poses, dtype=np.float64)
    n = P.shape[0] if P.ndim == 3 else -1
    if P.ndim != 3 or P.shape[1:] != (4, 4):
        problems.append(f"poses must be (n, 4, 4), got {P.shape}")
    elif not np.all(np.isfinite(P)):
        problems.append("poses must be finite")
    elif n and (np.abs(np.einsum("nji,njk->nik", P[:, :3, :3], P[:, :3, :3]) - np.eye(3)).max() > 1e-5
                or np.any(np.linalg.det(P[:, :3, :3]) <= 0)):
        problems.append("poses[:, :3, :3] must be rotations (orthonormal, det +1)")
    w, d = np.asarray(width, np.float64), np.asarray(depth, np.float64)
    for name, a in (("width", w), ("depth", d)):
        if a.shape != (max(n, 0),):
            problems.append(f"{name} must be (n,) = ({max(n, 0)},), got {a.shape}")
        elif not (np.all(np.isfinite(a)) and np.all(a >= 0)):
            problems.append(f"{name} must be finite and >= 0 metres")
    problems += _mesh_problems(meshes)
    tgt = np.asarray(target)
    if tgt.shape != (max(n, 0),) or (tgt.size and tgt.dtype.kind not in "iu"):
        problems.append(f"target must be (n,) = ({max(n, 0)},) integers, got {tgt.shape} {tgt.dtype}")
    elif tgt.size and isinstance(meshes, (list, tuple)) and (tgt.min() < 0 or tgt.max() >= len(meshes)):
        problems.append(f"target must index meshes (0..{len(meshes) - 1}), got {tgt.min()}..{tgt.max()}")
    if not isinstance(gripper, GripperSpec):
        problems.append(f"gripper must be a GripperSpec, got {type(gripper).__name__}")
    if table_z is not None and not np.isfinite(np.float64(table_z)):
        problems.append(f"table_z must be a finite height in metres or None, got {table_z}")
    m = np.asarray(mus, dtype=np.float64)
    if m.ndim != 1 or m.size == 0 or not np.all(np.isfinite(m)) or np.any(m <= 0):
        problems.append(f"mus must be a non-empty 1-D list of finite values > 0, got {mus}")
    if not (np.isfinite(spacing_m) and spacing_m > 0 and np.isfinite(tol_m) and tol_m >= 0):
        problems.append(f"spacing_m must be > 0 and tol_m >= 0 metres, got {spacing_m}, {tol_m}")
    if problems:
        raise ValueError("analytic_quality: " + "; ".join(problems))
    return P, w, d, tgt.astype(np.int64), np.sort(m)


def _mesh_problems(meshes) -> list[str]:
    if not isinstance(meshes, (list, tuple)) or not meshes:
        return ["meshes must be a non-empty list of (vertices (v, 3), faces (f, 3))"]
    problems = []
    for i, mesh in enumerate(meshes):
        if not isinstance(mesh, (list, tuple)) or len(mesh) != 2:
            problems.append(f"meshes[{i}] must be a (vertices, faces) pair")
            continue
        v, f = np.asarray(mesh[0]), np.asarray(mesh[1])
        if v.ndim != 2 or v.shape[1] != 3 or v.dtype.kind not in "iuf" or not np.all(np.isfinite(v)):
            problems.append(f"meshes[{i}] vertices must be finite (v, 3), got {v.shape} {v.dtype}")
        elif f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0 or f.dtype.kind not in "iu":
            problems.append(f"meshes[{i}] faces must be (f, 3) integers with f > 0, got {f.shape} {f.dtype}")
        elif f.min() < 0 or f.max() >= len(v):
            problems.append(f"meshes[{i}] faces index vertices outside 0..{len(v) - 1}")
        elif not _is_watertight(v, f):
            problems.append(f"meshes[{i}] is not watertight (every edge must join exactly two faces)")
    return problems


def _merged_faces(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Faces re-indexed onto unique vertex positions (duplicated vertices merged)."""
    _, inv = np.unique(np.asarray(v, np.float64), axis=0, return_inverse=True)
    return inv.reshape(-1)[f]


def _is_watertight(v: np.ndarray, f: np.ndarray) -> bool:
    """Every undirected edge is shared by exactly two faces (after merging duplicate vertices)."""
    g = _merged_faces(v, f)
    e = np.sort(np.concatenate([g[:, [0, 1]], g[:, [1, 2]], g[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    return bool(np.all(counts == 2))


def _components(v: np.ndarray, f: np.ndarray) -> list[np.ndarray]:
    """Face index arrays of the mesh's connected components (sharing a vertex position)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    g = _merged_faces(v, f)
    nv = int(g.max()) + 1
    rows, cols = np.concatenate([g[:, 0], g[:, 1]]), np.concatenate([g[:, 1], g[:, 2]])
    adj = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(nv, nv))
    k, labels = connected_components(adj, directed=False)
    face_label = labels[g[:, 0]]
    return [np.flatnonzero(face_label == c) for c in range(k)]


# ---------------------------------------------------------------------------------------------
# collision


def _unit_box_samples(max_size: np.ndarray, spacing_m: float) -> np.ndarray:
    """(m, 3) points in the unit box [-0.5, 0.5]^3: its surface on a grid of about ``spacing_m``
    (for a box of ``max_size`` (3,) metres) and its interior on a grid twice as coarse."""
    def grid(step):
        counts = np.maximum(2, np.ceil(max_size / step).astype(int) + 1)
        axes = [np.linspace(-0.5, 0.5, c) for c in counts]
        return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)

    fine, coarse = grid(spacing_m), grid(2 * spacing_m)
    surface = fine[np.any(np.isclose(np.abs(fine), 0.5), axis=1)]
    interior = coarse[np.all(~np.isclose(np.abs(coarse), 0.5), axis=1)]
    return np.concatenate([surface, interior])


def _shrunk_boxes(width, depth, spec: GripperSpec, tol_m: float):
    """Gripper boxes (fingers, palm) in the grasp frame, each shrunk by ``tol_m`` per side:
    centers, sizes (n, 3, 3) metres."""
    centers, sizes = gripper_boxes(width, depth, spec)
    return centers, np.maximum(sizes - 2 * tol_m, 0.0)


def gripper_samples(width: np.ndarray, depth: np.ndarray, spec: GripperSpec, spacing_m: float = 0.003,
                    tol_m: float = 5e-4) -> np.ndarray:
    """Sample points of the gripper boxes (fingers + palm), each shrunk by ``tol_m`` per side.

    width, depth : (n,) metres. Returns (n, m, 3) float64 metres in each grasp frame (the same m
    for every grasp; the palm's grid is sized for the widest grasp).
    """
    centers, sizes = _shrunk_boxes(width, depth, spec, tol_m)       # (n, 3 boxes, 3)
    u_f = _unit_box_samples(sizes[:, 0].max(0), spacing_m)          # fingers share one grid
    u_p = _unit_box_samples(sizes[:, 2].max(0), spacing_m)
    parts = [centers[:, k, None] + u[None] * sizes[:, k, None] for k, u in ((0, u_f), (1, u_f), (2, u_p))]
    return np.concatenate(parts, axis=1)


def table_collision(poses, width, depth, spec: GripperSpec, table_z: float, tol_m: float = 5e-4) -> np.ndarray:
    """(n,) bool, exact: a corner of a gripper box (shrunk by ``tol_m``) lies below ``table_z``.

    poses (n, 4, 4) ``W_from_grasp`` with W's +z up; width, depth (n,) metres.
    """
    centers, sizes = _shrunk_boxes(width, depth, spec, tol_m)
    signs = np.array(np.meshgrid([-0.5, 0.5], [-0.5, 0.5], [-0.5, 0.5], indexing="ij")).reshape(3, -1).T
    corners = centers[:, :, None] + signs[None, None] * sizes[:, :, None]          # (n, 3, 8, 3)
    z = np.einsum("nj,nbcj->nbc", poses[:, 2, :3], corners) + poses[:, 2, 3, None, None]
    return z.reshape(len(poses), -1).min(axis=1) < table_z


def _near_scenes(poses, width, depth, spec: GripperSpec, scenes) -> np.ndarray:
    """(n, s) bool: grasp i's gripper bounding sphere meets the bounds of scene s (W frame)."""
    centers, sizes = gripper_boxes(width, depth, spec)
    lo, hi = (centers - sizes / 2).min(axis=1), (centers + sizes / 2).max(axis=1)  # (n, 3) grasp frame
    mid = np.einsum("nij,nj->ni", poses[:, :3, :3], (lo + hi) / 2) + poses[:, :3, 3]
    radius = np.linalg.norm(hi - lo, axis=1) / 2
    s_lo = np.stack([sc[1] for sc in scenes])
    s_hi = np.stack([sc[2] for sc in scenes])
    gap = np.maximum(np.maximum(s_lo[None] - mid[:, None], mid[:, None] - s_hi[None]), 0.0)
    return np.linalg.norm(gap, axis=-1) <= radius[:, None]


def _occupancy_scenes(meshes) -> list[tuple[object, np.ndarray, np.ndarray]]:
    """One Open3D scene per connected component of every mesh, with its bounds lo, hi (3,)
    float32 metres in W (parity occupancy is only right for non-overlapping closed surfaces)."""
    import open3d as o3d

    out = []
    for v, f in meshes:
        for faces in _components(v, f):
            sub = f[faces]
            used = v[np.unique(sub)]
            sc = o3d.t.geometry.RaycastingScene()
            sc.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(sub.astype(np.uint32)))
            out.append((sc, used.min(0).astype(np.float32), used.max(0).astype(np.float32)))
    return out


def gripper_collision(poses, width, depth, meshes, spec: GripperSpec, table_z: float | None = 0.0,
                      spacing_m: float = 0.003, tol_m: float = 5e-4) -> np.ndarray:
    """(n,) bool: the gripper (fingers at ``width`` + palm) penetrates a mesh or the table by more
    than ``tol_m`` (frame W, metres).

    poses (n, 4, 4) ``W_from_grasp``; width, depth (n,) metres; meshes list of watertight
    (vertices (v, 3) in W, faces (f, 3)); the table fills ``z < table_z`` (None: no table). The
    table test is exact (box corners), the mesh test sampled (module docstring).
    """
    n = len(poses)
    hit = np.zeros(n, bool) if table_z is None else table_collision(poses, width, depth, spec, table_z, tol_m)
    scenes = _occupancy_scenes(meshes)
    near = _near_scenes(poses, width, depth, spec, scenes) & ~hit[:, None]
    todo = np.flatnonzero(near.any(axis=1))
    if len(todo) == 0:
        return hit
    # the palm's sample grid is sized for the widest grasp of a call: grasps wider than the stroke
    # (Eq. 4's rejects, a ball's centre grasps) are sampled apart, so the rest keep a small grid
    wide = width[todo] > spec.stroke_m[1]
    for group in (todo[~wide], todo[wide]):
        if len(group):
            hit[group] |= _sampled_collision(poses[group], width[group], depth[group], scenes, near[group],
                                             spec, spacing_m, tol_m)
    return hit


def _boxes_meet_aabb(poses, centers, sizes, lo, hi, margin_m: float = 1e-5) -> np.ndarray:
    """(n, b) bool, conservative: box b of grasp i (``centers``/``sizes`` (n, b, 3) metres in the
    grasp frame, placed in W by ``poses`` (n, 4, 4)) is not separated from the axis-aligned box
    ``lo``..``hi`` (3,) of W, grown by ``margin_m``, along W's axes or the box's own (6 of the 15
    separating axes: a False is exact, a True may be a near miss)."""
    R = poses[:, :3, :3]
    c = np.einsum("nij,nbj->nbi", R, centers) + poses[:, None, :3, 3]            # (n, b, 3) in W
    h = sizes / 2                                                               # (n, b, 3)
    a_mid, a_half = (np.asarray(lo, np.float64) + hi) / 2, (np.asarray(hi, np.float64) - lo) / 2 + margin_m
    d = c - a_mid                                                               # (n, b, 3)
    absR = np.abs(R)                                                            # W axis i vs box axis j
    # W's axes: the box's extent along W axis i is sum_j |R_ij| h_j
    sep_w = np.abs(d) > a_half + np.einsum("nij,nbj->nbi", absR, h)
    # the box's axes: along box axis j, the AABB's extent is sum_i |R_ij| a_half_i
    sep_b = np.abs(np.einsum("nij,nbi->nbj", R, d)) > h + np.einsum("nij,i->nj", absR, a_half)[:, None]
    return ~(sep_w.any(-1) | sep_b.any(-1))


def _sampled_collision(poses, width, depth, scenes, near, spec: GripperSpec, spacing_m: float,
                       tol_m: float) -> np.ndarray:
    """(n,) bool: sampled points of the gripper boxes (``gripper_samples``' grids, frame W via
    ``poses`` (n, 4, 4), metres) inside an occupancy scene that ``near`` (n, s) pairs them with.

    Only the boxes (fingers, palm) that meet a scene's bounds are sampled against it
    (``_boxes_meet_aabb``): a sample of any other box lies outside those bounds, where the
    occupancy is empty, so the verdicts are those of sampling every box."""
    import open3d as o3d

    n = len(poses)
    hit = np.zeros(n, bool)
    centers, sizes = _shrunk_boxes(width, depth, spec, tol_m)                 # (n, 3, 3) grasp frame
    grids = (_unit_box_samples(sizes[:, 0].max(0), spacing_m),) * 2 + (_unit_box_samples(sizes[:, 2].max(0), spacing_m),)
    R, t = poses[:, :3, :3].astype(np.float32), poses[:, :3, 3].astype(np.float32)
    for k, (sc, lo, hi) in enumerate(scenes):
        cand = np.flatnonzero(near[:, k])
        if len(cand) == 0:
            continue
        meet = _boxes_meet_aabb(poses[cand], centers[cand], sizes[cand], lo, hi)    # (c, 3)
        for b, u in enumerate(grids):
            rows_all = cand[meet[:, b]]
            step = max(1, _POINTS_PER_CHUNK // len(u))
            for s in range(0, len(rows_all), step):
                rows = rows_all[s:s + step]
                rows = rows[~hit[rows]]
                if len(rows) == 0:
                    continue
                local = (centers[rows, b, None] + u[None] * sizes[rows, b, None]).astype(np.float32)   # (r, m, 3)
                p = np.matmul(local, R[rows].transpose(0, 2, 1)) + t[rows, None]                    # in W
                inside_box = np.all((p >= lo) & (p <= hi), axis=-1)
                if not inside_box.any():
                    continue
                occ = sc.compute_occupancy(o3d.core.Tensor(np.ascontiguousarray(p[inside_box])), nsamples=3)
                hit[rows] |= np.bincount(np.nonzero(inside_box)[0], occ.numpy() > 0.5, len(rows)) > 0
    return hit


# ---------------------------------------------------------------------------------------------
# contacts and force closure


def pad_rays(poses, width, depth, spec: GripperSpec, tol_m: float = 5e-4):
    """Closing rays of both fingers in W.

    Returns origins (n, 2, k, 3) and unit directions (n, 2, k, 3), side 0 the +Y ("left") finger
    casting towards -Y, side 1 the -Y ("right") finger casting towards +Y; k = 15 pad lines. The
    origins sit ``tol_m`` behind each inner face (a hit distance minus ``tol_m`` is the distance
    from the face).
    """
    d = np.asarray(depth, np.float64)
    # the pad stops just short of the grasp point: rays exactly in the surface plane at T graze it
    x_lo = np.clip(d - spec.finger_length_m, np.minimum(GRAZE_M, 0.5 * d), d)
    fx, fz = np.meshgrid(_PAD_X_FRACTIONS, _PAD_Z_FRACTIONS, indexing="ij")
    x = d[:, None] - fx.reshape(1, -1) * (d - x_lo)[:, None]                       # (n, k)
    z = np.broadcast_to(fz.reshape(1, -1) * spec.finger_width_m, x.shape)
    y = 0.5 * np.asarray(width, np.float64)[:, None] + tol_m
    local = np.stack([np.stack([x, y + 0 * x, z], -1), np.stack([x, -y + 0 * x, z], -1)], 1)
    R, t = poses[:, :3, :3], poses[:, :3, 3]
    origins = np.einsum("nij,nskj->nski", R, local) + t[:, None, None]
    Y = R[:, :, 1]
    dirs = np.stack([-Y, Y], 1)[:, :, None].repeat(local.shape[2], axis=2)
    return origins, dirs


def _cast_all(meshes, origins, dirs):
    """First hits of rays (..., 3) against all meshes: t (...), mesh index (...) (-1 = miss),
    face normals (..., 3) flipped to point along the ray (into the object at an entry hit)."""
    import open3d as o3d

    sc = o3d.t.geometry.RaycastingScene()
    ids = [sc.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
           for v, f in meshes]
    lut = np.full(max(ids) + 1, -1, dtype=np.int64)
    lut[ids] = np.arange(len(meshes))
    rays = np.concatenate([origins, dirs], -1).astype(np.float32)
    out = sc.cast_rays(o3d.core.Tensor(rays.reshape(-1, 6)))
    t = out["t_hit"].numpy().astype(np.float64).reshape(origins.shape[:-1])
    gid = out["geometry_ids"].numpy().astype(np.int64).reshape(t.shape)
    hit = np.isfinite(t) & (gid >= 0) & (gid < len(lut))
    mesh_idx = np.where(hit, lut[np.where(hit, gid, 0)], -1)
    nrm = out["primitive_normals"].numpy().astype(np.float64).reshape(origins.shape)
    nrm = nrm / np.maximum(np.linalg.norm(nrm, axis=-1, keepdims=True), 1e-12)
    nrm = np.where(np.einsum("...i,...i->...", nrm, dirs)[..., None] < 0, -nrm, nrm)
    return np.where(hit, t, np.inf), mesh_idx, nrm


#: rays of the pad nearer than this to the grasp point's plane are moved back to it, metres
GRAZE_M = 0.002
#: hits within this distance of a finger's first touch form its contact patch (pad compliance)
PATCH_M = 0.0015


def closing_contacts(poses, width, depth, target, meshes, spec: GripperSpec, tol_m: float = 5e-4,
                     patch_m: float = PATCH_M) -> dict:
    """Where each finger first touches when closing from ``width`` (frame W, metres).

    Returns ``ok_left``/``ok_right`` (n,) bool (that finger's first touch, over its 15 pad lines and
    all meshes, is the target and lies within the opening), ``left``/``right`` (n, 3) contact
    points (patch centroids: hits on the target within ``patch_m`` of the first touch, a stand-in
    for the compliance of real finger pads, which spread a contact over curved or thin walls) and
    ``normal_left``/``normal_right`` (n, 3) unit inward normals (into the target); values where
    ok is False are meaningless.
    """
    origins, dirs = pad_rays(poses, width, depth, spec, tol_m)
    t, mid, nrm = _cast_all(meshes, origins, dirs)                  # (n, 2, k)
    tgt = np.asarray(target)[:, None, None]
    first = t.min(axis=2)                                           # (n, 2)
    j = t.argmin(axis=2)
    first_mesh = np.take_along_axis(mid, j[..., None], axis=2)[..., 0]
    ok = np.isfinite(first) & (first - tol_m <= np.asarray(width)[:, None]) & (first_mesh == tgt[..., 0])
    patch = (mid == tgt) & (t <= first[..., None] + patch_m)
    wgt = patch / np.maximum(patch.sum(axis=2, keepdims=True), 1)
    pts = origins + np.where(np.isfinite(t), t, 0.0)[..., None] * dirs
    c = np.einsum("nsk,nski->nsi", wgt, pts)
    nm = np.einsum("nsk,nski->nsi", wgt, nrm)
    nm = nm / np.maximum(np.linalg.norm(nm, axis=-1, keepdims=True), 1e-12)
    return {"ok_left": ok[:, 0], "ok_right": ok[:, 1], "left": c[:, 0], "right": c[:, 1],
            "normal_left": nm[:, 0], "normal_right": nm[:, 1]}


def antipodal_min_mu(c1: np.ndarray, c2: np.ndarray, n1: np.ndarray, n2: np.ndarray, mus=DEFAULT_MUS) -> np.ndarray:
    """Smallest friction coefficient in ``mus`` for two-point antipodal force closure.

    c1, c2 : (n, 3) contact points; n1, n2 : (n, 3) unit inward normals (into the object) at them.
    With ``a = (c2 - c1) / |c2 - c1|`` the grasp is force closure at mu iff
    ``angle(n1, a) <= atan(mu)`` and ``angle(n2, -a) <= atan(mu)``. Returns (n,) float64: the
    smallest qualifying mu, inf if none (or the contacts coincide or are not finite).
    """
    m = np.sort(np.asarray(mus, np.float64))
    a = np.asarray(c2, np.float64) - np.asarray(c1, np.float64)
    L = np.linalg.norm(a, axis=1)
    a = a / np.maximum(L, 1e-12)[:, None]
    cos = np.minimum(np.einsum("ni,ni->n", n1, a), -np.einsum("ni,ni->n", n2, a))
    good = np.isfinite(cos) & (cos > 0) & (L > 1e-9)
    c = np.where(good, np.clip(cos, 1e-12, 1.0), 1.0)
    need = np.where(good, np.sqrt(np.maximum(1.0 - c * c, 0.0)) / c, np.inf)   # tan(max angle)
    idx = np.searchsorted(m, need * (1 - 1e-9), side="left")
    return np.where(idx < len(m), m[np.minimum(idx, len(m) - 1)], np.inf)
