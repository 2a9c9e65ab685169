"""Render RGB, z-depth, instance mask and visibility of a tabletop with Open3D ray casting.

Pure function of its inputs (meshes in the table frame, camera, light, noise model, rng): no files.
Frames: meshes and light in the table frame (z up, metres); images in the OpenCV camera frame.
Time spent inside Open3D (BVH build + ray queries) is added to ``timings['raycast_s']`` when a
``timings`` dict is passed, so benchmarks can set it against our own code.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from goalgrasp_data.geometry.transforms import invert_rigid
from goalgrasp_data.scene.model import Camera
from goalgrasp_data.synth.exact import transform

INVALID = np.uint32(0xFFFFFFFF)   # RaycastingScene.INVALID_ID


@dataclass(frozen=True)
class NoiseModel:
    """Depth-sensor noise, after the axial model of Nguyen, Izadi & Lovell, "Modeling Kinect Sensor
    Noise for Improved 3D Reconstruction and Tracking" (3DIMPVT 2012):
    ``sigma_z = a + b (z - 0.4)^2 + c / sqrt(z) * theta^2 / (pi/2 - theta)^2`` metres, with their
    coefficients a = 0.0012, b = 0.0019, c = 0.0001 (theta = incidence angle). About 1.4 mm at
    0.7 m, well inside the Azure Kinect DK datasheet bound (random error std <= 17 mm).
    Missing readings: incidence beyond ``grazing_start_deg`` drops pixels with a probability that
    ramps to 1 at ``grazing_end_deg``; pixels beside a depth jump of more than ``edge_jump_m``
    (mixed / flying pixels, which ToF sensors invalidate) are dropped with ``edge_drop_prob``;
    plus random ``dropout_prob``. ``enabled=False`` gives the exact ray-cast depth.
    """

    enabled: bool = True
    sigma_a_m: float = 0.0012
    sigma_b_m: float = 0.0019
    sigma_c_m: float = 0.0001
    grazing_start_deg: float = 72.0
    grazing_end_deg: float = 86.0
    edge_jump_m: float = 0.015
    edge_drop_prob: float = 0.6
    dropout_prob: float = 0.002
    rgb_sigma: float = 2.0            # colour noise, 8-bit levels


@dataclass(frozen=True)
class Light:
    """A directional light: ``direction_table`` (3,) unit vector from the scene towards the light."""

    direction_table: np.ndarray
    ambient: float = 0.35


@dataclass
class RenderOutput:
    rgb: np.ndarray            # (H, W, 3) uint8
    depth: np.ndarray          # (H, W) float32 metres, noisy (0 = no reading)
    depth_clean: np.ndarray    # (H, W) float32 metres, exact ray-cast z-depth (0 = miss)
    mask: np.ndarray           # (H, W) int32 object ids, 0 = table / background
    visible_px: np.ndarray     # (n_objects,) visible pixel count per object
    amodal_px: np.ndarray      # (n_objects,) pixels each object would cover if nothing hid it


_DIRS_CACHE: dict[tuple, np.ndarray] = {}


def _cam_dirs(camera: Camera) -> np.ndarray:
    """(H*W, 3) float32 ray directions in the cam frame (z = 1), row-major; cached per camera."""
    key = (tuple(camera.K.ravel()), camera.width, camera.height)
    if key not in _DIRS_CACHE:
        v, u = np.mgrid[0:camera.height, 0:camera.width]
        K = camera.K
        d = np.stack([(u.ravel() - K[0, 2]) / K[0, 0], (v.ravel() - K[1, 2]) / K[1, 1],
                      np.ones(u.size)], 1).astype(np.float32)
        if len(_DIRS_CACHE) > 8:
            _DIRS_CACHE.clear()
        _DIRS_CACHE[key] = d
    return _DIRS_CACHE[key]


def _cam_inv_norms(camera: Camera) -> np.ndarray:
    """(H*W,) float32 inverse lengths of the cached cam-frame ray directions."""
    key = ("inv", tuple(camera.K.ravel()), camera.width, camera.height)
    if key not in _DIRS_CACHE:
        _DIRS_CACHE[key] = (1.0 / np.linalg.norm(_cam_dirs(camera), axis=1)).astype(np.float32)
    return _DIRS_CACHE[key]


def camera_rays(camera: Camera, table_from_cam: np.ndarray, rows=None, cols=None) -> np.ndarray:
    """Rays (n, 6) float32 in the table frame: origin and direction whose cam-z component is 1,
    so Open3D's ``t_hit`` is the z-depth. Pixels (u = col, v = row) at integer centres; all
    pixels in row-major order by default, or the given flat ``rows``/``cols`` index arrays."""
    d_cam = _cam_dirs(camera)
    if rows is not None:
        d_cam = d_cam[np.asarray(rows) * camera.width + np.asarray(cols)]
    # einsum, not BLAS: the rays (and so every hit) are the same bits on every CPU (synth.exact)
    d_tab = np.einsum("nj,ij->ni", d_cam, np.asarray(table_from_cam, np.float64)[:3, :3].astype(np.float32),
                      optimize=False)
    o = np.broadcast_to(table_from_cam[:3, 3].astype(np.float32), d_tab.shape)
    return np.concatenate([o, d_tab], axis=1)


def _scene(meshes, timings):
    import open3d as o3d

    t0 = time.perf_counter()
    rs = o3d.t.geometry.RaycastingScene()
    for verts, faces in meshes:
        rs.add_triangles(o3d.core.Tensor(np.ascontiguousarray(verts, np.float32)),
                         o3d.core.Tensor(np.ascontiguousarray(faces, np.uint32)))
    _tick(timings, t0)
    return rs


def _tick(timings, t0):
    if timings is not None:
        timings["raycast_s"] = timings.get("raycast_s", 0.0) + time.perf_counter() - t0


def _cast(rs, rays, timings):
    import open3d as o3d

    t0 = time.perf_counter()
    out = rs.cast_rays(o3d.core.Tensor(rays))
    res = {k: out[k].numpy() for k in ("t_hit", "geometry_ids", "primitive_normals")}
    _tick(timings, t0)
    return res


def table_texture(xy: np.ndarray, base_rgb: np.ndarray, seed: int) -> np.ndarray:
    """Procedural wood-like albedo (n, 3) in [0, 1] at table points ``xy`` (n, 2) metres."""
    # float64, put on a 2**-20 grid, then float32: numpy's float32 sine has a SIMD variant per
    # instruction set whose last bits differ; float64's differs far below the grid (synth.exact)
    ph = float(np.float32((seed % 997) * 0.37))
    x, y = xy[:, 0].astype(np.float32).astype(np.float64), xy[:, 1].astype(np.float32).astype(np.float64)
    warp = 0.004 * np.sin(40.0 * y + ph) + 0.002 * np.sin(113.0 * y + 2 * ph)
    grain = 0.5 + 0.5 * np.sin(2 * np.pi * (x + warp) * 55.0 + 3.0 * np.sin(7.0 * y + ph))
    planks = 0.06 * np.sin(2 * np.pi * np.floor(y / 0.12) * 0.618 + ph)
    shade = (np.round((0.85 + 0.12 * grain ** 3 + planks) * 2.0 ** 20) * 2.0 ** -20).astype(np.float32)
    return np.clip(base_rgb.astype(np.float32)[None] * shade[:, None], 0, 1)


_TEXTURES: dict[int, np.ndarray] = {}
TEXTURE_EXTENT_M = 2.048        # texture tile side, metres
TEXTURE_PX = 1024               # 2 mm texels (a power of two)
N_TEXTURES = 4


def table_texture_lookup(xy: np.ndarray, base_rgb: np.ndarray, seed: int) -> np.ndarray:
    """Albedo (n, 3) float32 of the table at points ``xy`` (n, 2) metres, table frame: a nearest-
    texel lookup in a cached tile of ``table_texture`` (one of ``N_TEXTURES`` patterns, chosen by
    ``seed``, which also shifts the tile), tinted by ``base_rgb``. The tile repeats every
    ``TEXTURE_EXTENT_M``."""
    key = int(seed) % N_TEXTURES
    shift = np.array([(seed // 7) % 1000, (seed // 7000) % 1000], dtype=np.float32) * 1e-3 * TEXTURE_EXTENT_M
    if key not in _TEXTURES:
        g = (np.arange(TEXTURE_PX) + 0.5) * (TEXTURE_EXTENT_M / TEXTURE_PX) - TEXTURE_EXTENT_M / 2
        gx, gy = np.meshgrid(g, g)
        tile = table_texture(np.stack([gx.ravel(), gy.ravel()], 1), np.ones(3), key)[:, 0]
        _TEXTURES[key] = tile.reshape(TEXTURE_PX, TEXTURE_PX).astype(np.float32)
    tile = _TEXTURES[key]
    # texel index; the offset keeps values positive so truncation is floor; & wraps (power of 2)
    q = ((xy + shift) * np.float32(TEXTURE_PX / TEXTURE_EXTENT_M) + np.float32(TEXTURE_PX * 64.5))
    q = q.astype(np.int32) & (TEXTURE_PX - 1)
    shade = tile.ravel()[q[:, 1] * TEXTURE_PX + q[:, 0]]
    return shade[:, None] * base_rgb.astype(np.float32)[None]


def visible_and_amodal(object_meshes, camera, table_from_cam, mask, n_objects, timings=None):
    """Visible and amodal pixel counts per object (ids 1..n_objects).

    object_meshes : list of (verts (v,3) table frame, faces) for objects only (no table).
    Amodal counts come from every intersection along each ray (``list_intersections``), over
    the pixels inside the objects' projected bounds, so hidden parts count too.
    """
    import open3d as o3d

    visible = np.bincount(mask.ravel(), minlength=n_objects + 1)[1:n_objects + 1]
    if n_objects == 0:
        return visible, np.zeros(0, np.int64)
    cam_from_table = invert_rigid(np.asarray(table_from_cam, np.float64))
    allv = np.concatenate([v for v, _ in object_meshes])
    pc = transform(cam_from_table, allv)
    pc = pc[pc[:, 2] > 1e-3]
    K = camera.K
    u = K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2]
    v = K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]
    u0, u1 = int(np.clip(np.floor(u.min()), 0, camera.width)), int(np.clip(np.ceil(u.max()) + 1, 0, camera.width))
    v0, v1 = int(np.clip(np.floor(v.min()), 0, camera.height)), int(np.clip(np.ceil(v.max()) + 1, 0, camera.height))
    if u1 <= u0 or v1 <= v0:
        return visible, np.zeros(n_objects, np.int64)
    rr, cc = np.mgrid[v0:v1, u0:u1]
    rays = camera_rays(camera, table_from_cam, rr.ravel(), cc.ravel())
    rs = _scene(object_meshes, timings)
    t0 = time.perf_counter()
    hits = rs.list_intersections(o3d.core.Tensor(rays))
    ray_ids = hits["ray_ids"].numpy().astype(np.int64)
    geom = hits["geometry_ids"].numpy().astype(np.int64)
    _tick(timings, t0)
    seen = np.zeros((len(rays), n_objects), dtype=bool)   # a ray crosses a mesh twice or more
    seen[ray_ids, geom] = True
    amodal = seen.sum(0)
    return visible, amodal


def render_scene(camera: Camera, table_from_cam: np.ndarray, table_mesh, object_meshes,
                 object_colours: np.ndarray, table_rgb: np.ndarray, light: Light,
                 noise: NoiseModel, rng: np.random.Generator, timings: dict | None = None,
                 texture_seed: int = 0, extra_meshes=None, albedo_fn=None) -> RenderOutput:
    """Ray-cast one RGB-D frame.

    camera : intrinsics and size. table_from_cam : (4, 4) camera pose in the table frame.
    table_mesh, object_meshes[i] : (verts (v, 3) float metres in the table frame, faces (f, 3));
    object i gets id i + 1 in the mask. object_colours : (n, 3) albedo in [0, 1].
    extra_meshes : optional further surroundings (verts, faces) rendered like the table (mask 0),
    geometries ``n + 1 ...``; albedo_fn : optional ``f(gid (m,), pts (m, 3) table frame) -> (m, 3)``
    albedo of what is not an object (the table, geometry 0, and the extras), in place of the
    table's wood (``synth.rooms``). Without either the frame is what it always was.
    Returns a ``RenderOutput``: depth is z-depth in metres along the camera's optical axis.
    """
    H, W = camera.height, camera.width
    n = len(object_meshes)
    rays = camera_rays(camera, table_from_cam)
    rs = _scene([table_mesh] + list(object_meshes) + list(extra_meshes or ()), timings)
    hit = _cast(rs, rays, timings)
    gid = hit["geometry_ids"]
    valid = gid != INVALID
    t = np.where(valid, hit["t_hit"], np.float32(0.0)).astype(np.float32)
    mask = np.where(valid, gid, 0).astype(np.int32)                  # table is geometry 0 -> 0
    gid_all = mask
    if extra_meshes:
        gid_all = mask.copy()
        mask[mask > n] = 0                                            # the extras are not objects
    d = np.ascontiguousarray(rays[:, 3:])
    nrm = hit["primitive_normals"]
    np.negative(nrm, out=nrm, where=(np.einsum("ij,ij->i", nrm, d) > 0)[:, None])  # face the camera
    inv = _cam_inv_norms(camera)
    dn = d * inv[:, None]                                             # unit view directions
    cos_inc = np.clip(-np.einsum("ij,ij->i", nrm, d) * inv, 0.0, 1.0) * valid
    pts = table_from_cam[:3, 3].astype(np.float32) + t[:, None] * d
    rgb = _shade(rs, pts, nrm, dn, valid, mask, object_colours, table_rgb, light, timings, texture_seed,
                 (albedo_fn, gid_all) if albedo_fn is not None else None)
    depth_clean = t.reshape(H, W)
    depth = _noisy_depth(depth_clean, cos_inc.reshape(H, W), valid.reshape(H, W), noise, rng)
    if noise.enabled and noise.rgb_sigma > 0:                         # sensor noise, per pixel
        rgb += (rng.standard_normal(H * W, dtype=np.float32) * np.float32(noise.rgb_sigma))[:, None]
    rgb8 = np.clip(rgb + 0.5, 0, 255).astype(np.uint8).reshape(H, W, 3)
    mask = mask.reshape(H, W)
    visible, amodal = visible_and_amodal(object_meshes, camera, table_from_cam, mask, n, timings)
    return RenderOutput(rgb8, depth, depth_clean, mask, visible, amodal)


def _shade(rs, pts, nrm, dn, valid, mask, colours, table_rgb, light, timings, texture_seed, surfaces=None):
    """Lambertian + specular shading with cast shadows at surface points (n, 3) float32, table
    frame. Returns (n, 3) float32 0..255 display values (gamma 2); no surface gives grey 38."""
    import open3d as o3d

    l = np.asarray(light.direction_table, dtype=np.float32)
    l = l / np.sqrt(np.einsum("i,i->", l, l, optimize=False))
    srays = np.concatenate([pts + np.float32(1e-4) * nrm, np.broadcast_to(l, pts.shape)], axis=1)
    t0 = time.perf_counter()
    shadow = rs.test_occlusions(o3d.core.Tensor(srays)).numpy()
    _tick(timings, t0)
    obj = np.flatnonzero(valid & (mask > 0))
    if surfaces is None:
        albedo = table_texture_lookup(pts[:, :2], table_rgb, texture_seed)
    else:                                                   # synth.rooms: parts with their own albedo
        fn, gid = surfaces
        albedo = np.zeros((len(pts), 3), np.float32)
        rest = np.flatnonzero(valid & (mask == 0))
        albedo[rest] = fn(gid[rest], pts[rest])
    albedo[obj] = colours[mask[obj] - 1]
    lit = np.where(shadow, np.float32(0.25), np.float32(1.0))
    shade = light.ambient + (1 - light.ambient) * np.clip(np.einsum("ij,j->i", nrm, l, optimize=False), 0.0, 1.0) * lit
    lin = albedo * shade[:, None]
    half = l[None] - dn[obj]
    half /= np.linalg.norm(half, axis=1, keepdims=True)
    c = np.clip((nrm[obj] * half).sum(1), 0, 1)
    c8 = c * c
    c8 = c8 * c8
    c8 = c8 * c8
    c32 = c8 * c8
    c32 = c32 * c32                                   # c ** 40 by products: no libm power (its
    lin[obj] += (0.25 * (c32 * c8) * lit[obj])[:, None]   # last bits vary with the CPU)
    out = np.float32(255.0) * np.sqrt(np.clip(lin, 0, 1))
    out[~valid] = 38.0
    return out


def _noisy_depth(depth, cos_inc, valid, noise: NoiseModel, rng) -> np.ndarray:
    """Apply the ``NoiseModel`` to a clean z-depth image (H, W) metres; 0 marks no reading."""
    if not noise.enabled:
        return np.where(valid, depth, 0).astype(np.float32)
    z = depth
    # float64 arccos on a 2**-20 grid, then float32: numpy's float32 arccos has SIMD variants (AVX-512)
    # whose last bits differ, and a depth a last bit off can round to another millimetre (synth.exact)
    theta = np.arccos(np.clip(cos_inc.astype(np.float64), 0.0, 1.0))
    theta = (np.round(theta * 2.0 ** 20) * 2.0 ** -20).astype(np.float32)
    ang = np.minimum(theta, np.float32(np.deg2rad(89.0)))
    sigma = (noise.sigma_a_m + noise.sigma_b_m * (z - 0.4) ** 2
             + noise.sigma_c_m / np.sqrt(np.maximum(z, 1e-3)) * ang ** 2 / (np.pi / 2 - ang) ** 2)
    out = z + rng.standard_normal(z.shape, dtype=np.float32) * sigma.astype(np.float32)
    g0, g1 = np.deg2rad(noise.grazing_start_deg), np.deg2rad(noise.grazing_end_deg)
    p_drop = np.clip((theta - g0) / (g1 - g0), 0.0, 1.0)
    far = np.where(valid, z, np.float32(100.0))
    jump = np.zeros_like(z)
    for axis in (0, 1):                                   # 4-neighbour jumps, vectorised per axis
        dz = np.abs(np.diff(far, axis=axis))
        pad = [(0, 0), (0, 0)]
        pad[axis] = (1, 0)
        jump = np.maximum(jump, np.pad(dz, pad))
        pad[axis] = (0, 1)
        jump = np.maximum(jump, np.pad(dz, pad))
    p_drop = np.maximum(p_drop, np.where(jump > noise.edge_jump_m, noise.edge_drop_prob, 0.0))
    p_drop = np.maximum(p_drop, noise.dropout_prob)
    keep = valid & (rng.random(z.shape, dtype=np.float32) >= p_drop) & (out > 0)
    return np.where(keep, out, 0.0).astype(np.float32)



def visible_fraction_candidates(target, candidates, camera: Camera, table_from_cam: np.ndarray,
                                stride: int = 2, timings: dict | None = None) -> np.ndarray:
    """Visible fraction (k,) of ``target`` behind each one of k alternative occluders, alone.

    target, candidates[j] : (verts (v, 3) table frame metres, faces). Rays on every ``stride``-th
    pixel of the target's projected bounds; two Open3D calls in all: the target's own depth, then
    every hit along each ray against all candidates at once (``list_intersections``), so a
    candidate hides a target pixel when it is hit nearer than the target there.
    """
    import open3d as o3d

    verts = target[0]
    cam_from_table = invert_rigid(np.asarray(table_from_cam, np.float64))
    pc = transform(cam_from_table, verts)
    K = camera.K
    u = K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2]
    v = K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]
    u0, u1 = int(max(np.floor(u.min()), 0)), int(min(np.ceil(u.max()) + 1, camera.width))
    v0, v1 = int(max(np.floor(v.min()), 0)), int(min(np.ceil(v.max()) + 1, camera.height))
    k = len(candidates)
    if u1 <= u0 or v1 <= v0 or k == 0:
        return np.zeros(k)
    rr, cc = np.mgrid[v0:v1:stride, u0:u1:stride]
    rays = camera_rays(camera, table_from_cam, rr.ravel(), cc.ravel())
    own = _cast(_scene([target], timings), rays, timings)
    hit = own["geometry_ids"] == 0
    n = int(hit.sum())
    if n == 0:
        return np.zeros(k)
    rays = rays[hit]
    t_target = own["t_hit"][hit]
    rs = _scene(list(candidates), timings)
    t0 = time.perf_counter()
    res = rs.list_intersections(o3d.core.Tensor(rays))
    ray_ids = res["ray_ids"].numpy().astype(np.int64)
    geom = res["geometry_ids"].numpy().astype(np.int64)
    t_hit = res["t_hit"].numpy()
    _tick(timings, t0)
    nearest = np.full((n, k), np.inf, dtype=np.float32)
    np.minimum.at(nearest, (ray_ids, geom), t_hit)
    hidden = nearest < t_target[:, None]
    return 1.0 - hidden.mean(axis=0)
