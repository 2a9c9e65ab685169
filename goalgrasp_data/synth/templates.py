"""Object templates: a category's mesh at fixed sizes plus its stable resting poses.

Each category has ``N_VARIANTS`` templates whose sizes are drawn (seeded by the category name and
the variant index only) from the catalogue ranges. An object is a template times a uniform
scale kept inside the ranges: uniform scaling leaves the quasi-static stable poses and their
probabilities unchanged, so they are computed once per template (trimesh
``compute_stable_poses``: the convex hull's resting faces whose support holds the centre of mass).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np
import trimesh

from goalgrasp_data.synth.catalogue import Category
from goalgrasp_data.synth.meshes import build_mesh

N_VARIANTS = 8
UPRIGHT_COS = np.cos(np.deg2rad(10.0))
_SCALE_FREE = ("bend_deg", "taper")      # parameters that do not scale with size


@dataclass(frozen=True)
class Template:
    """A category's mesh (obj frame, metres) and its resting poses.

    rest_from_obj : (k, 4, 4) rigid poses that set the mesh on the plane z = 0 (table frame up to
    a yaw and an xy shift). rest_probs : (k,) probabilities, summing to 1.
    scale_range : (lo, hi) uniform scales that keep every size inside the catalogue ranges.
    """

    category: Category
    variant: int
    params: tuple[tuple[str, float], ...]
    mesh: trimesh.Trimesh
    rest_from_obj: np.ndarray
    rest_probs: np.ndarray
    scale_range: tuple[float, float]


def _variant_rng(name: str, variant: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([zlib.crc32(name.encode()), variant]))


_CACHE: dict[tuple, Template] = {}


def _make_template(category: Category, variant: int) -> Template:
    params = category.draw_params(_variant_rng(category.name, variant))
    mesh = build_mesh(category.mesh, params)
    com = mesh.center_mass if mesh.is_volume else mesh.bounds.mean(0)
    poses, probs = trimesh.poses.compute_stable_poses(mesh, center_mass=com)
    poses, probs = np.asarray(poses, float), np.asarray(probs, float)
    if category.rest == "upright":
        keep = poses[:, 2, 2] >= UPRIGHT_COS          # obj +z maps to table +z
        if not keep.any():
            up = np.eye(4)
            up[2, 3] = -mesh.bounds[0, 2]
            poses, probs = up[None], np.ones(1)
        else:
            poses, probs = poses[keep], probs[keep]
    probs = probs / probs.sum()
    lo, hi = [], []
    for k, v in params.items():
        if k in _SCALE_FREE or v <= 0:
            continue
        a, b = category.size[k]
        lo.append(a / v)
        hi.append(b / v)
    s_lo, s_hi = (max(lo), min(hi)) if lo else (1.0, 1.0)
    if s_lo > s_hi:
        s_lo = s_hi = 1.0
    return Template(category, variant, tuple(sorted(params.items())), mesh, poses, probs, (s_lo, s_hi))


def template(category: Category, variant: int) -> Template:
    """The (cached) template ``variant`` of ``category``; deterministic across runs and processes."""
    variant = int(variant) % N_VARIANTS
    key = (category.name, category.mesh, tuple(sorted(category.size.items())), category.rest, variant)
    if key not in _CACHE:
        _CACHE[key] = _make_template(category, variant)
    return _CACHE[key]


def warm_up(catalogue) -> None:
    """Build every template of every category now (they are otherwise built on first use)."""
    from goalgrasp_data.synth.render import N_TEXTURES, table_texture_lookup

    for name in catalogue.names():
        for v in range(N_VARIANTS):
            template(catalogue[name], v)
    for k in range(N_TEXTURES):
        table_texture_lookup(np.zeros((1, 2)), np.ones(3), k)
