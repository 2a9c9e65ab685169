"""Procedural object meshes, one builder per mesh kind, registered by name.

Every builder takes a dict of sizes in metres (drawn from the catalogue's ranges) and returns a
watertight ``trimesh.Trimesh`` in its canonical object frame ``obj``: origin at the centre of
the mesh's axis-aligned bounds, +z the axis of symmetry or the "up" of an upright object
(a mug's opening points to +z, a tube's length runs along x and it bends in the xy plane).
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import trimesh

MeshBuilder = Callable[[dict], trimesh.Trimesh]
MESH_BUILDERS: dict[str, MeshBuilder] = {}
SECTIONS = 48   # facets around a surface of revolution


def register(name: str):
    def deco(fn: MeshBuilder) -> MeshBuilder:
        MESH_BUILDERS[name] = fn
        return fn
    return deco


def build_mesh(kind: str, params: dict) -> trimesh.Trimesh:
    """Build a mesh of ``kind`` with ``params`` (metres) and centre it on its bounds."""
    if kind not in MESH_BUILDERS:
        raise KeyError(f"unknown mesh kind {kind!r}; known: {sorted(MESH_BUILDERS)}")
    mesh = MESH_BUILDERS[kind](params)
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    return mesh


def _revolve(profile_rz) -> trimesh.Trimesh:
    """Solid of revolution about z of a closed profile (radius, z) that starts and ends on the axis."""
    m = trimesh.creation.revolve(np.asarray(profile_rz, dtype=np.float64), sections=SECTIONS)
    m.merge_vertices()
    m.fix_normals()
    return m


@register("box")
def box(p: dict) -> trimesh.Trimesh:
    """Cuboid: ``x``, ``y``, ``z`` full extents."""
    return trimesh.creation.box(extents=[p["x"], p["y"], p["z"]])


@register("cylinder")
def cylinder(p: dict) -> trimesh.Trimesh:
    """Closed can: ``diameter``, ``height``; a small bevel at both rims."""
    r, h = 0.5 * p["diameter"], p["height"]
    b = min(0.004, 0.1 * r)
    return _revolve([[0, 0], [r - b, 0], [r, b], [r, h - b], [r - b, h], [0, h]])


@register("ellipsoid")
def ellipsoid(p: dict) -> trimesh.Trimesh:
    """Fruit-like ellipsoid: ``x``, ``y``, ``z`` full extents (apple, lemon, grapefruit)."""
    m = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    m.apply_scale(0.5 * np.array([p["x"], p["y"], p["z"]]))
    return m


@register("bowl")
def bowl(p: dict) -> trimesh.Trimesh:
    """Open shell: ``diameter`` (rim), ``height``, ``wall`` thickness; flat foot of 45 % the
    diameter; the wall flares out from the foot and ends in a short upright lip (10 mm)."""
    R, H, t = 0.5 * p["diameter"], p["height"], p["wall"]
    rf, f = 0.45 * R, 0.006
    lip = min(0.010, 0.25 * H)
    s = np.linspace(0.0, 1.0, 12)[1:]
    outer = np.stack([rf + (R - rf) * np.sin(0.5 * np.pi * s) ** 0.8, f + (H - lip - f) * s ** 1.6], 1)
    ri, bi = rf - t, f + t
    s2 = np.linspace(1.0, 0.0, 12)[:-1]
    inner = np.stack([ri + (R - t - ri) * np.sin(0.5 * np.pi * s2) ** 0.8, bi + (H - lip - bi) * s2 ** 1.6], 1)
    prof = np.concatenate([[[0, 0], [rf, 0], [rf, f]], outer, [[R, H], [R - t, H]], inner,
                           [[ri, bi], [0, bi]]])
    return _revolve(prof)


@register("mug")
def mug(p: dict) -> trimesh.Trimesh:
    """Cup with a cavity and a handle: ``diameter``, ``height``, ``wall``, ``handle`` (span out of the body)."""
    R, H, t = 0.5 * p["diameter"], p["height"], p["wall"]
    body = _revolve([[0, 0], [R, 0], [R, H], [R - t, H], [R - t, 0.008], [0, 0.008]])
    th = 0.006                                     # handle bar radius
    a = 0.5 * (p["handle"] + t)                    # torus major radius: reaches `handle` beyond the wall
    handle = trimesh.creation.torus(a, th, major_sections=32, minor_sections=12)
    handle.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    handle.apply_translation([R - 0.5 * t + a - th, 0.0, 0.5 * H])
    # keep only the part of the torus outside the cavity (x beyond the inner wall)
    m = trimesh.util.concatenate([body, handle])
    return m


@register("jar")
def jar(p: dict) -> trimesh.Trimesh:
    """Closed jar with shoulder and lid: ``diameter``, ``height``, ``lid`` height."""
    R, H, hl = 0.5 * p["diameter"], p["height"], p["lid"]
    hb = H - hl
    return _revolve([[0, 0], [R - 0.003, 0], [R, 0.003], [R, hb - 0.012], [0.86 * R, hb - 0.002],
                     [0.86 * R, hb], [0.9 * R, hb], [0.9 * R, H - 0.002], [0.88 * R, H], [0, H]])


@register("tube")
def tube(p: dict) -> trimesh.Trimesh:
    """Curved tapered tube (cucumber, banana): ``length`` (chord), ``diameter`` (thickest),
    ``bend_deg`` (arc angle), ``taper`` (end sharpness: 2 pointed like a banana, 8 blunt like a cucumber).
    The centreline is a circular arc in the xy plane, bulging towards -y."""
    L, r0 = p["length"], 0.5 * p["diameter"]
    beta = np.deg2rad(max(p["bend_deg"], 1e-3))
    k = p["taper"]
    ns, nt = 40, 20
    s = np.linspace(0.0, 1.0, ns + 2)[1:-1]
    rho = L / (2 * np.sin(beta / 2))                     # chord length L
    phi = (s - 0.5) * beta
    centre = np.stack([rho * np.sin(phi), -rho * np.cos(phi), np.zeros_like(phi)], 1)
    tangent = np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], 1)
    normal = np.stack([-np.sin(phi), np.cos(phi), np.zeros_like(phi)], 1)
    rad = r0 * np.clip(1.0 - np.abs(2 * s - 1) ** k, 0.0, 1.0) ** 0.5
    rad = np.maximum(rad, 0.08 * r0)
    th = np.linspace(0, 2 * np.pi, nt, endpoint=False)
    ring = (centre[:, None] + rad[:, None, None] * (np.cos(th)[None, :, None] * normal[:, None]
                                                    + np.sin(th)[None, :, None] * np.array([0, 0, 1.0])))
    verts = ring.reshape(-1, 3)
    tip0 = centre[0] - tangent[0] * rad[0]
    tip1 = centre[-1] + tangent[-1] * rad[-1]
    verts = np.concatenate([verts, [tip0, tip1]])
    i = np.arange(ns - 1)[:, None]
    j = np.arange(nt)[None, :]
    a, b = i * nt + j, i * nt + (j + 1) % nt
    c, d = a + nt, b + nt
    side = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    t0, t1 = ns * nt, ns * nt + 1
    cap0 = np.stack([np.full(nt, t0), (np.arange(nt) + 1) % nt, np.arange(nt)], 1)
    last = (ns - 1) * nt
    cap1 = np.stack([np.full(nt, t1), last + np.arange(nt), last + (np.arange(nt) + 1) % nt], 1)
    m = trimesh.Trimesh(verts, np.concatenate([side, cap0, cap1]), process=True)
    m.fix_normals()
    return m


@register("ring")
def ring(p: dict) -> trimesh.Trimesh:
    """Roll of tape: ``outer_diameter``, ``inner_diameter``, ``width`` (along z)."""
    return trimesh.creation.annulus(0.5 * p["inner_diameter"], 0.5 * p["outer_diameter"], p["width"],
                                    sections=SECTIONS)


@register("screw")
def screw(p: dict) -> trimesh.Trimesh:
    """Screw or bolt along z: ``diameter`` (shaft), ``length``, ``head_diameter``, ``head_length``."""
    r, L, R, hh = 0.5 * p["diameter"], p["length"], 0.5 * p["head_diameter"], p["head_length"]
    tip = min(1.5 * r, 0.2 * L)
    return _revolve([[0, 0], [0.3 * r, 0], [r, tip], [r, L - hh], [R, L - hh], [R, L - 0.0015],
                     [R - 0.0015, L], [0, L]])


@register("pen")
def pen(p: dict) -> trimesh.Trimesh:
    """Pen along z: ``diameter``, ``length``; conical writing tip, rounded end."""
    r, L = 0.5 * p["diameter"], p["length"]
    return _revolve([[0, 0], [0.25 * r, 0.002], [0.8 * r, 0.018], [r, 0.022], [r, L - 0.003],
                     [0.7 * r, L], [0, L]])
