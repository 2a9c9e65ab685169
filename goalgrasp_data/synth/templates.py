"""Object templates: a category's mesh at fixed sizes plus its stable resting poses.

Each category has ``N_VARIANTS`` templates whose sizes are drawn (seeded by the category name and
the variant index only) from the catalogue ranges. An object is a template times a uniform
scale kept inside the ranges: uniform scaling leaves the quasi-static stable poses and their
probabilities unchanged, so they are computed once per template (trimesh
``compute_stable_poses``: the convex hull's resting faces whose support holds the centre of mass).

Templates are built only when a scene draws them, and kept on disk (``disk cache`` below) so
that later processes (build workers, the next ``gg-data synth``) load them in milliseconds
instead of recomputing the stable poses (0.01-1.6 s per template).

Disk cache: one ``.npz`` per template in ``cache_root()/templates`` (``$GG_DATA_CACHE`` or
``~/.cache/goalgrasp-data``), named by the SHA-256 of what the template depends on (the
catalogue entry's name, mesh kind, size ranges and rest mode, the variant, and the template
code's version: ``TEMPLATE_VERSION`` plus the source of this module and ``meshes``, and
trimesh's version). Plain arrays only (read with ``allow_pickle=False``), written to a
temporary file in the same folder and renamed into place, so concurrent writers (build workers
sharing the folder) never leave a half-written entry and the last rename wins with the same
bytes. Each entry carries its key and a SHA-256 of its arrays; an entry that fails to read, has
another key, fails the checksum or has arrays of the wrong shape is rebuilt and replaced, never
used. ``GG_DATA_TEMPLATE_CACHE=off`` turns the disk cache off (templates are then built in
memory per process, as before); an unwritable cache folder only costs the rebuild.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from goalgrasp_data.resources import cache_root
from goalgrasp_data.synth import meshes as _meshes
from goalgrasp_data.synth.catalogue import Category
from goalgrasp_data.synth.meshes import build_mesh

log = logging.getLogger(__name__)

N_VARIANTS = 8
UPRIGHT_COS = np.cos(np.deg2rad(10.0))
_SCALE_FREE = ("bend_deg", "taper")      # parameters that do not scale with size
#: bump when a template's content changes without a change to this module's or meshes' source
TEMPLATE_VERSION = 2
CACHE_ENV = "GG_DATA_TEMPLATE_CACHE"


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


#: stable poses whose resting normals agree to this (unit vector components) are one pose
NORMAL_Q = 1e-6
#: probabilities are compared and ordered on this grid
PROB_Q = 2.0 ** -30


def stable_poses(mesh: trimesh.Trimesh, com) -> tuple[np.ndarray, np.ndarray]:
    """Resting poses ``(k, 4, 4)`` (obj -> table, the mesh touching z = 0 from above) and their
    probabilities ``(k,)`` (summing to 1), the same bits on every machine.

    trimesh's ``compute_stable_poses`` finds the resting faces of the convex hull (the centre of
    mass ``com`` projecting inside them) and their quasi-static probabilities, but its arithmetic
    goes through BLAS, so its last bits depend on the CPU's BLAS kernel, and it orders poses by
    ``argsort`` of those probabilities: the equal probabilities of a symmetric object (a box's
    opposite faces, a can's 48 sides) came out in another order on another kernel, and the same
    random draw then picked another pose. Here the result is put in a canonical form: poses whose
    resting normals agree to ``NORMAL_Q`` are merged (their probabilities summed in the order of
    the normals), the probabilities are put on the ``PROB_Q`` grid, the poses are ordered by
    descending probability and then by the normal's components (a tie-break by value, not by
    noise), and each pose is rebuilt from its snapped normal with BLAS-free arithmetic
    (``synth.exact``): the same rotation trimesh builds (z = -normal, x horizontal), lifted so
    the lowest vertex rests on z = 0."""
    from goalgrasp_data.synth.exact import snap

    poses, probs = trimesh.poses.compute_stable_poses(mesh, center_mass=com)
    poses, probs = np.asarray(poses, float).reshape(-1, 4, 4), np.asarray(probs, float).ravel()
    normals = -poses[:, 2, :3]                       # the resting face's outward normal, obj frame
    keys = np.round(normals / NORMAL_Q).astype(np.int64)
    order = np.lexsort(keys.T[::-1])                 # by the normal's (x, y, z) on the grid
    merged: dict[tuple, list] = {}
    for i in order:
        k = tuple(int(v) for v in keys[i])
        if k in merged:
            merged[k][1] += probs[i]
        else:
            merged[k] = [normals[i], float(probs[i])]
    uniq = sorted(merged)                            # keys in lexicographic order
    p = np.round(np.array([merged[k][1] for k in uniq]) / PROB_Q) * PROB_Q
    keep = p > 0
    if not keep.any():
        keep[:] = True
        p[:] = 1.0
    uniq = [k for k, m in zip(uniq, keep, strict=True) if m]
    p = p[keep]
    rank = sorted(range(len(uniq)), key=lambda j: (-p[j], uniq[j]))
    V = np.asarray(mesh.vertices, np.float64)
    out = np.zeros((len(rank), 4, 4))
    for r, j in enumerate(rank):
        n = snap(merged[uniq[j]][0])
        z = -n / np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
        x = np.array([-z[1], z[0], 0.0])
        lx = np.sqrt(x[0] * x[0] + x[1] * x[1])
        x = np.array([1.0, 0.0, 0.0]) if lx == 0.0 else x / lx
        y = np.array([z[1] * x[2] - z[2] * x[1], z[2] * x[0] - z[0] * x[2], z[0] * x[1] - z[1] * x[0]])
        y = y / np.sqrt(y[0] * y[0] + y[1] * y[1] + y[2] * y[2])
        R = snap(np.stack([x, y, z]))
        out[r, :3, :3] = R
        out[r, :3, 3] = [0.0, 0.0, -float(np.einsum("nj,j->n", V, R[2], optimize=False).min())]
        out[r, 3, 3] = 1.0
    pr = p[rank]
    return out, pr / pr.sum()


def _make_template(category: Category, variant: int) -> Template:
    from goalgrasp_data.synth.exact import snap

    params = category.draw_params(_variant_rng(category.name, variant))
    mesh = build_mesh(category.mesh, params)
    # the builders' trigonometry and trimesh's transforms differ in the last bits from machine to
    # machine: the vertices (and so the hull, the centre of mass, every pose) start from a grid
    mesh = trimesh.Trimesh(snap(mesh.vertices), np.asarray(mesh.faces), process=False)
    com = snap(mesh.center_mass if mesh.is_volume else mesh.bounds.mean(0))
    poses, probs = stable_poses(mesh, com)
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


#: this process's template work: templates built (and seconds), loaded from disk (and seconds),
#: seconds spent writing entries, cache entries found bad and rebuilt. Benchmarks and build timings read it.
STATS = {"built": 0, "build_s": 0.0, "loaded": 0, "load_s": 0.0, "write_s": 0.0, "rejected": 0}


def template_seconds() -> float:
    """Seconds this process has spent on templates so far (building, loading, writing)."""
    return STATS["build_s"] + STATS["load_s"] + STATS["write_s"]


def _code_version() -> str:
    """SHA-256 of what the template code is: ``TEMPLATE_VERSION``, the source of this module and
    of ``meshes``, and trimesh's version (its stable poses are the cached arrays)."""
    h = hashlib.sha256(f"{TEMPLATE_VERSION}|{trimesh.__version__}".encode())
    for f in (__file__, _meshes.__file__):
        try:
            h.update(Path(f).read_bytes())
        except OSError:                      # no source file (a frozen install): the constants decide
            h.update(str(f).encode())
    return h.hexdigest()


_CODE_VERSION = _code_version()


def cache_key(category: Category, variant: int) -> str:
    """The disk cache key (hex SHA-256) of template ``variant`` of ``category``: the catalogue
    entry's fields a template depends on (name, which seeds its sizes; mesh kind; size ranges;
    rest mode), the variant and the code version (colours and grasp parameters do not enter)."""
    entry = {"name": category.name, "mesh": category.mesh, "rest": category.rest, "variant": int(variant),
             "size": {k: [float(a), float(b)] for k, (a, b) in sorted(category.size.items())},
             "n_variants": N_VARIANTS, "code": _CODE_VERSION}
    return hashlib.sha256(json.dumps(entry, sort_keys=True).encode()).hexdigest()


def template_cache_dir() -> Path | None:
    """The template cache folder, or None when ``GG_DATA_TEMPLATE_CACHE`` is ``off`` (or 0/no/false)."""
    if os.environ.get(CACHE_ENV, "").strip().lower() in ("off", "0", "no", "false"):
        return None
    return cache_root() / "templates"


def _entry_path(folder: Path, category: Category, variant: int, key: str) -> Path:
    slug = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in category.name)[:40]
    return folder / f"{slug}-v{int(variant)}-{key[:24]}.npz"


_ARRAYS = ("vertices", "faces", "rest_from_obj", "rest_probs", "scale_range", "param_values")


def _checksum(arrays: dict) -> str:
    h = hashlib.sha256()
    for k in _ARRAYS + ("param_names",):
        a = np.ascontiguousarray(arrays[k])
        h.update(f"{k}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _to_arrays(t: Template, key: str) -> dict:
    names = [k for k, _ in t.params]
    arrays = {"vertices": np.asarray(t.mesh.vertices, np.float64), "faces": np.asarray(t.mesh.faces, np.int64),
              "rest_from_obj": np.asarray(t.rest_from_obj, np.float64), "rest_probs": np.asarray(t.rest_probs, np.float64),
              "scale_range": np.asarray(t.scale_range, np.float64),
              "param_values": np.array([v for _, v in t.params], np.float64),
              "param_names": np.array(names, dtype=f"<U{max([len(n) for n in names] + [1])}")}
    arrays["key"] = np.array(key)
    arrays["sha256"] = np.array(_checksum(arrays))
    return arrays


def _from_arrays(z, category: Category, variant: int, key: str) -> Template:
    """The Template of a cache entry's arrays; raises ``ValueError`` saying what is wrong with them."""
    missing = [k for k in _ARRAYS + ("param_names", "key", "sha256") if k not in z]
    if missing:
        raise ValueError(f"lacks {missing}")
    a = {k: z[k] for k in _ARRAYS + ("param_names", "key", "sha256")}
    if str(a["key"]) != key:
        raise ValueError("holds another template (key mismatch)")
    if str(a["sha256"]) != _checksum(a):
        raise ValueError("checksum mismatch")
    V, F, P, p = a["vertices"], a["faces"], a["rest_from_obj"], a["rest_probs"]
    k = len(p)
    shapes_ok = (V.ndim == 2 and V.shape[1] == 3 and len(V) >= 4 and F.ndim == 2 and F.shape[1] == 3 and len(F) >= 4
                 and P.shape == (k, 4, 4) and p.shape == (k,) and k >= 1 and a["scale_range"].shape == (2,)
                 and a["param_values"].shape == a["param_names"].shape and F.dtype.kind == "i")
    if not shapes_ok:
        raise ValueError("arrays of the wrong shape")
    if not (np.isfinite(V).all() and np.isfinite(P).all() and F.min() >= 0 and F.max() < len(V)
            and np.all(p >= 0) and abs(p.sum() - 1.0) < 1e-9):
        raise ValueError("values out of range")
    params = tuple((str(n), float(v)) for n, v in zip(a["param_names"], a["param_values"], strict=True))
    mesh = trimesh.Trimesh(V, F, process=False)
    return Template(category, int(variant), params, mesh, P, p, (float(a["scale_range"][0]), float(a["scale_range"][1])))


def _write_atomic(path: Path, arrays: dict) -> None:
    """Write ``arrays`` as an .npz at ``path`` atomically (``atomic_io.write_npz_atomic``), so a
    reader sees the old entry, the new one or none."""
    from goalgrasp_data.atomic_io import write_npz_atomic

    write_npz_atomic(path, arrays)


def _load_or_build(category: Category, variant: int) -> Template:
    folder = template_cache_dir()
    if folder is None:
        return _timed_build(category, variant)
    key = cache_key(category, variant)
    path = _entry_path(folder, category, variant, key)
    if path.is_file():
        t0 = time.perf_counter()
        try:
            with np.load(path, allow_pickle=False) as z:
                tpl = _from_arrays(z, category, variant, key)
            STATS["loaded"] += 1
            STATS["load_s"] += time.perf_counter() - t0
            return tpl
        except Exception as e:               # truncated, not a zip, pickled, wrong content: never trusted
            STATS["rejected"] += 1
            log.warning("template cache entry %s is unusable (%s: %s); rebuilding it", path, type(e).__name__, e)
    tpl = _timed_build(category, variant)
    t0 = time.perf_counter()
    try:
        _write_atomic(path, _to_arrays(tpl, key))
        STATS["write_s"] += time.perf_counter() - t0
    except OSError as e:                     # a read-only or full cache folder costs only the rebuild
        log.warning("cannot write the template cache entry %s (%s); set GG_DATA_CACHE to a writable folder "
                    "or GG_DATA_TEMPLATE_CACHE=off", path, e)
    return tpl


def _timed_build(category: Category, variant: int) -> Template:
    t0 = time.perf_counter()
    tpl = _make_template(category, variant)
    STATS["built"] += 1
    STATS["build_s"] += time.perf_counter() - t0
    return tpl


def template(category: Category, variant: int) -> Template:
    """The template ``variant`` of ``category``; deterministic across runs and processes. Kept in
    memory for this process and on disk for the next (see the module docstring)."""
    variant = int(variant) % N_VARIANTS
    key = (category.name, category.mesh, tuple(sorted(category.size.items())), category.rest, variant)
    if key not in _CACHE:
        _CACHE[key] = _load_or_build(category, variant)
    return _CACHE[key]


def clear_memory_cache() -> None:
    """Forget this process's templates (the disk cache stays): the next use loads or builds them."""
    _CACHE.clear()


def warm_up(catalogue, names=None) -> None:
    """Build (or load) every template of the categories ``names`` (default: all of the
    catalogue's) and the table textures now, instead of on first use."""
    from goalgrasp_data.synth.render import N_TEXTURES, table_texture_lookup

    for name in (catalogue.names() if names is None else names):
        for v in range(N_VARIANTS):
            template(catalogue[name], v)
    for k in range(N_TEXTURES):
        table_texture_lookup(np.zeros((1, 2)), np.ones(3), k)
