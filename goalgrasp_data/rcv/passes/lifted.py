"""Whether the points of a box lifted from points (a point proposal or an ``unknown:`` box) are an
object standing on the table (``fragment_reason``): read by ``rcv.passes.fragments`` (the
``no_fragments`` pass) and ``rcv.passes.unknown`` (which boxes a segment may claim).
"""

from __future__ import annotations

import numpy as np

#: the points' lowest 3 % must lie within this of the table (table frame z, metres): the blob
#: stands on it (a rim's or a wall's upper part does not)
STAND_M = 0.03
#: points within this (95th percentile, metres) of their best-fit plane are a thin slab ...
THIN_M = 0.01
#: ... a planar fragment where they also spread across the plane (95th percentile along its
#: second axis at least PLANE_SPREAD times THIN_M: a line, a bar lying down, is not a plane) ...
PLANE_SPREAD = 2.5
#: ... and the plane is tilted at least this far from horizontal (degrees): a wall, tilted or
#: not; a flat object's top seen from above is horizontal, and a banana's or a bar's upper side
#: lying on the table leans less (34 deg in a render with 8 mm thickness)
TILT_DEG = 50.0

def fragment_reason(points_table: np.ndarray) -> str | None:
    """Why the points (n, 3; table frame, metres) of a box lifted from points are no object on the
    table, or None: "not standing on the table" where their lowest 3 % lie more than ``STAND_M``
    above it; "a thin planar fragment" where they lie within ``THIN_M`` (95th percentile) of one
    plane tilted at least ``TILT_DEG`` from horizontal and spread across it (``PLANE_SPREAD``).
    Vectorised over points."""
    P = np.asarray(points_table, float)
    if P.ndim != 2 or P.shape[1] != 3 or len(P) < 3:
        return None
    if float(np.percentile(P[:, 2], 3)) > STAND_M:
        return f"not standing on the table: its points' lowest 3 % lie over {STAND_M * 100:.0f} cm above it"
    d = P - P.mean(0)
    _, _, Vt = np.linalg.svd(d, full_matrices=False)
    proj = np.abs(d @ Vt.T)                       # (n, 3) along the principal axes
    thick = float(np.percentile(proj[:, 2], 95))
    spread = float(np.percentile(proj[:, 1], 95))
    tilt = np.degrees(np.arccos(min(abs(float(Vt[2, 2])), 1.0)))   # normal from vertical = plane from horizontal
    if thick <= THIN_M and spread >= PLANE_SPREAD * THIN_M and tilt >= TILT_DEG:
        return (f"a thin planar fragment (a wall or a rim): its points lie within {thick * 1000:.0f} mm of one "
                f"plane {tilt:.0f} deg from horizontal")
    return None
