"""Arithmetic whose bits do not depend on the machine, for the synthetic generator's decision path.

Why: the same seed must give the same scene bytes on every x86-64 Linux machine with the pinned
wheels (docs/synth.md, "What is promised"). Two things break that in plain numpy code:

- ``@`` / ``np.dot`` / ``np.linalg`` go to OpenBLAS, whose kernel is picked per CPU (and by
  ``OPENBLAS_CORETYPE``): an FMA kernel rounds differently from an SSE one, so a pose, a box or a
  stable pose differs in its last bits, and a placement or a tie between equal probabilities then
  goes the other way (seen: ``OPENBLAS_CORETYPE=Prescott`` changed the objects of most scenes);
- the transcendental functions (glibc's float64 ``sin``/``cos``/``atan2``, numpy's own SIMD
  float32 ones) have variants per instruction set that differ in the last bit.

So the generator multiplies matrices with ``np.einsum(..., optimize=False)`` (numpy's own loops,
compiled for the baseline instruction set, never BLAS; bit-identical under every
``OPENBLAS_CORETYPE``, thread count and ``NPY_DISABLE_CPU_FEATURES``, tested), and puts every
value that came out of a transcendental function or a library it does not control (trimesh,
qhull) on a fixed dyadic grid (``snap``, ``GRID`` = 2**-32, about 2.3e-10 in the value's unit)
before anything decides on it. Snapping is exact arithmetic (a power of two times an integer), so
two machines that agree to well under the grid agree exactly afterwards; they disagree only when
a value lies within its last-bit noise of a grid boundary (odds about 1e-6 per value).
"""

from __future__ import annotations

import numpy as np

#: the dyadic grid that values are put on before a decision (metres for lengths, plain for
#: rotation entries and probabilities)
GRID = 2.0 ** -32


def snap(x) -> np.ndarray:
    """``x`` (float64) rounded to the nearest multiple of ``GRID`` (ties to even); -0 becomes 0."""
    return np.round(np.asarray(x, dtype=np.float64) / GRID) * GRID + 0.0


def mm(a, b) -> np.ndarray:
    """Matrix product ``a @ b`` of (..., n, k) and (..., k, m) float64, without BLAS."""
    return np.einsum("...ij,...jk->...ik", np.asarray(a, np.float64), np.asarray(b, np.float64), optimize=False)


def mv(a, v) -> np.ndarray:
    """``a @ v`` of (n, k) and (k,), without BLAS."""
    return np.einsum("ij,j->i", np.asarray(a, np.float64), np.asarray(v, np.float64), optimize=False)


def transform(T, points) -> np.ndarray:
    """Points (n, 3) mapped by the rigid ``T`` (4, 4): ``points @ T[:3, :3].T + T[:3, 3]``, without BLAS."""
    T = np.asarray(T, np.float64)
    P = np.asarray(points, np.float64).reshape(-1, 3)
    return np.einsum("ij,nj->ni", T[:3, :3], P, optimize=False) + T[:3, 3]


def norm(v) -> float:
    """Euclidean length of a vector, without BLAS."""
    v = np.asarray(v, np.float64).ravel()
    return float(np.sqrt(np.einsum("i,i->", v, v, optimize=False)))


def rot_z(yaw: float) -> np.ndarray:
    """(3, 3) rotation about +z by ``yaw`` radians, its entries snapped (``snap``)."""
    c, s = snap(np.cos(float(yaw))), snap(np.sin(float(yaw)))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def snap_box(box):
    """A ``Box3D`` with its centre, size and rotation snapped (``snap``)."""
    from goalgrasp_data.geometry.box3d import Box3D

    return Box3D.trusted(snap(box.center), snap(box.size), snap(box.R))


def openblas_state() -> dict:
    """``{"kernel": name, "threads": n}`` of the OpenBLAS that numpy's wheel bundles (the kernel
    ``OPENBLAS_CORETYPE`` or the CPU chose), or Nones where it cannot be asked. For records of
    which kernel a run used (the reproducibility test, ``benchmarks/bench_synth.py``); the scenes
    do not depend on it."""
    import ctypes
    import glob
    import os

    for lib in sorted(glob.glob(os.path.join(os.path.dirname(np.__file__) + ".libs", "libscipy_openblas*.so"))):
        try:
            L = ctypes.CDLL(lib)
        except OSError:
            continue
        for suffix in ("64_", ""):
            f = getattr(L, f"scipy_openblas_get_corename{suffix}", None)
            n = getattr(L, f"scipy_openblas_get_num_threads{suffix}", None)
            if f is not None and n is not None:
                f.restype = ctypes.c_char_p
                return {"kernel": f().decode(), "threads": int(n())}
    return {"kernel": None, "threads": None}
