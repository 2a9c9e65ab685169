"""Convex decomposition of concave object meshes for the physics replay, cached on disk.

MuJoCo collides a mesh geom through its convex hull, so a bowl, a mug or a roll of tape would be
solid where it is hollow. A concave mesh (its hull's volume over its own above ``CONCAVE_RATIO``)
is split by CoACD (Wei et al., "Approximate Convex Decomposition for 3D Meshes with
Collision-Aware Concavity and Tree Search", SIGGRAPH 2022; the ``coacd`` package) into convex
parts, one MuJoCo geom each.

Cache: CoACD takes seconds to a minute per mesh, and the synthetic scenes reuse a few template
meshes at different uniform scales. The key is the SHA-256 of the mesh scaled to a unit bounding
box diagonal (float32 vertices, int32 faces, the settings); the parts are stored in that unit
scale and scaled back, since a uniform scale maps a convex decomposition to one of the scaled
mesh (CoACD normalises its input too). One ``.npz`` per key under ``cache_dir()``, written to a
temporary file and renamed into place (a crash leaves no half file; two writers race harmlessly).

Frames and units: vertices in the mesh's own (object) frame, metres.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np

from goalgrasp_data.errors import GGDataError

#: hull volume / mesh volume above which a mesh is decomposed (a jar is 1.02, a cucumber 1.01,
#: a banana 1.4, tape 2.9, a mug 3.5, a bowl 5.2)
CONCAVE_RATIO = 1.1
#: CoACD settings: its concavity threshold (0.05 is its documented default), at most this many parts
THRESHOLD = 0.05
MAX_PARTS = 32
_VERSION = 1                    # bump when the settings or the file layout change


def cache_dir() -> Path:
    """``$GG_DATA_CACHE/convex`` (default ``~/.cache/goalgrasp-data/convex``)."""
    return Path(os.environ.get("GG_DATA_CACHE", Path.home() / ".cache" / "goalgrasp-data")) / "convex"


def _unit(V: np.ndarray) -> float:
    return float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))


def mesh_key(V: np.ndarray, F: np.ndarray) -> str:
    """Content hash of a mesh up to uniform scale (and the decomposition settings)."""
    s = _unit(V)
    h = hashlib.sha256()
    h.update(f"v{_VERSION} t{THRESHOLD} p{MAX_PARTS}".encode())
    h.update(np.ascontiguousarray(np.round(V / s, 6), np.float32).tobytes())
    h.update(np.ascontiguousarray(F, np.int32).tobytes())
    return h.hexdigest()[:32]


def concavity(V: np.ndarray, F: np.ndarray) -> float:
    """Convex hull volume over the mesh's own volume (1 for a convex solid)."""
    import trimesh

    m = trimesh.Trimesh(V, F, process=False)
    vol = abs(float(m.volume))
    return float(m.convex_hull.volume / vol) if vol > 0 else 1.0


def _run_coacd(V: np.ndarray, F: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    try:
        import coacd
    except ImportError as e:
        raise GGDataError("the physics replay decomposes concave meshes with CoACD: pip install coacd==1.0.14 "
                          "(pinned in pyproject.toml)") from e
    coacd.set_log_level("error")
    parts = coacd.run_coacd(coacd.Mesh(np.asarray(V, np.float64), np.asarray(F, np.int64)), threshold=THRESHOLD,
                            max_convex_hull=MAX_PARTS, preprocess_mode="off", seed=0)
    return [(np.asarray(v, np.float64), np.asarray(f, np.int64)) for v, f in parts]


def _write_atomic(path: Path, arrays: dict):
    from goalgrasp_data.atomic_io import write_npz_atomic

    write_npz_atomic(path, arrays)


def convex_parts(V: np.ndarray, F: np.ndarray, stats: dict | None = None) -> list[np.ndarray]:
    """Vertex arrays (each (k, 3), object frame, metres) of convex pieces covering the mesh:
    the mesh itself when it is convex enough (``CONCAVE_RATIO``), else its cached CoACD parts.
    ``stats`` (optional) counts ``hits`` / ``misses`` of the cache."""
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    if concavity(V, F) <= CONCAVE_RATIO:
        return [V]
    s = _unit(V)
    path = cache_dir() / f"{mesh_key(V, F)}.npz"
    parts = None
    if path.is_file():
        try:
            with np.load(path) as z:
                verts, off = z["vertices"], z["offsets"]
            parts = [verts[off[i]:off[i + 1]] * s for i in range(len(off) - 1)]
            if stats is not None:
                stats["hits"] = stats.get("hits", 0) + 1
        except (OSError, ValueError, KeyError):
            parts = None                              # a damaged file is recomputed and replaced
    if parts is None:
        pieces = _run_coacd(V / s, F)
        verts = np.concatenate([v for v, _ in pieces]).astype(np.float64)
        off = np.cumsum([0] + [len(v) for v, _ in pieces])
        _write_atomic(path, {"vertices": verts, "offsets": off})
        parts = [v * s for v, _ in pieces]
        if stats is not None:
            stats["misses"] = stats.get("misses", 0) + 1
    return parts
