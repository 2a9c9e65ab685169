"""A detected box corrected by the round body its points show (pure array functions).

A box from a detector is a few millimetres off where the camera sees only one side of an object:
on the 40 scenes of seed 101, RCV's box centres of round objects sit 2-5 mm too near the camera
(median), and a top-down grasp on an apple that just fits the gripper then puts a finger into
it. The points the camera saw lie on the body's surface; for a body of revolution that surface
is known up to its centre and radius, so the points fix both even from one side.

``fit_round_box`` moves the box onto the body its points show: an ellipsoid inscribed in the box
(spheres), a vertical cylinder (an upright can or jar), a horizontal one (a can on its side), a
ring's outer wall (a roll of tape), or an open container's rim (a bowl; a mug's at the end of its
box away from the handle). It solves for the centre across the round section and its radius (per
height bin for an upright cylinder; an ellipsoid's height too) by Gauss-Newton over all points at
once, with a weak prior holding them near the detected box and graduated trimming so that a lid,
an inner wall or a neighbour's stray points do not pull, and keeps the box where the fit is not
trusted. Frames: the box and the points in the table frame (z up, the table at z = 0), metres.
"""

from __future__ import annotations

import numpy as np

from goalgrasp_data.geometry.box3d import Box3D, canonical_yaw_box

#: kinds of round body ``fit_round_box`` fits
ROUND_KINDS = ("ellipsoid", "cylinder", "ring", "rim", "handle_rim", "tube")
#: a tube (a curved body lying on the table: a cucumber, a banana) is fitted on the points of
#: this central share of its length (its ends taper)
TUBE_CENTRAL = 0.7
#: a tube's bend (the centreline's quadratic term, metres at the box's ends) is trusted up to
#: this many radii
TUBE_MAX_BEND_R = 2.0
#: a lying cylinder's axis may turn this far from the box axis it is fitted along (degrees); the
#: fit is tried along both horizontal box axes (a can boxed short and 23 degrees off on seed 101)
LYING_MAX_TURN_DEG = 40.0
#: a ring's (a roll of tape's) outer wall: the points farther than this share of the box's radius
#: from its axis (the inner wall, seen through the hole, is nearer: the catalogue's tape 0.72)
RING_OUTER_SHARE = 0.86
#: an upright cylinder's radius is fitted per height bin of this size (metres); the body's is
#: the widest bin holding at least PROFILE_MIN_SHARE of the wall's points
PROFILE_BIN_M = 0.01
PROFILE_MIN_SHARE = 0.08
#: an open container's rim: the points this far below the highest ones (metres) are its rim
RIM_DEPTH_M = 0.008
#: an open container's outer diameter: this percentile of its rim points' distances from the
#: fitted axis, twice (the circle through the rim's points runs mid-wall, 5-6 mm inside the outer
#: wall of the catalogue's mugs and bowls). Measured on the RCV boxes of 26 mugs and 23 bowls
#: (seeds 101 / 202 / 303): outer diameter error median 0.3 / 0.2 mm, at most 1.2 / 1.4 mm,
#: against 1.9 / 2.6 mm, at most 8.7 / 20.4 mm, for the lifted box
RIM_OUTER_PCT = 94.0
#: rim points farther than this share of the box's radius from the fitted axis are not the rim's
RIM_NEAR_SHARE = 1.2
#: fewer surface points than this leave the box as it is
MIN_POINTS = 40
#: more points than this are thinned to every k-th (a fit from 1500 depth points is as good as
#: from 5000: the noise averages out long before; it costs a third of the time)
MAX_POINTS = 1500
#: the depth noise the fit expects on a surface point (metres); with ``PRIOR_M`` it weighs the
#: points against the detected box
POINT_SIGMA_M = 0.0015
#: how far the detected box's centre and radius are trusted (metres, one sigma)
PRIOR_M = 0.006
#: after each Gauss-Newton step, points farther than this from the fitted surface (metres) are
#: not the body's (a lid, a handle, an inner wall, a neighbour); the last value holds thereafter
TRIM_SCHEDULE_M = (0.02, 0.01, 0.006, 0.004, 0.003)
#: a fit is kept only when its inliers are this share of the points at least ...
MIN_INLIER_SHARE = 0.5
#: ... they lie this close to the surface (RMS, metres) ...
MAX_RMS_M = 0.0025
#: ... the centre moves at most this share of the radius and the radius scales within these bounds
MAX_SHIFT_SHARE = 0.4
SCALE_RANGE = (0.8, 1.3)
#: side-wall points only: this far from a cylinder's flat ends (metres), the ends where its points
#: stop (1st / 99th percentile along the axis; an upright body's bottom is the table)
END_MARGIN_M = 0.006


def round_axis(size) -> int:
    """The box axis along a cylinder of box ``size`` (3,): the one whose two other extents are most
    alike (its round cross-section); ties within 5 % go to z (upright)."""
    s = np.asarray(size, float)
    diff = np.array([abs(s[i] - s[j]) / max(s[i], s[j], 1e-9) for i, j in ((1, 2), (0, 2), (0, 1))])
    return 2 if diff[2] <= diff.min() + 0.05 else int(np.argmin(diff))


def _residuals(params: np.ndarray, q: np.ndarray, kind: str, half: np.ndarray, axis: int,
               bins: np.ndarray | None = None) -> np.ndarray:
    """Signed distances (metres, approximately) of the points ``q`` (n, 3), box frame, to the
    body with ``params`` (k, 4) rows [d0, d1, s, sz] (shift of the centre across the round
    section, scale of its radius, and for an ellipsoid the scale of its vertical semi-axis, its
    centre following so it rests on the table), for each of the k rows at once: (k, n).
    ``tube``: [d0, d1, s, sz] are the centreline's lateral offset, slope and bend (metres: d0 + d1
    a + sz (a^2 - 1/3) at a = -1..1 along the box) and the scale of the radius, half the box's height.
    ``axis``: a cylinder's or a tube's axis (2 upright, a rim's too; 0 or 1 lying, its section then (the other
    horizontal axis, z) and its centre height following the radius, since it rests on the table).
    ``bins`` (n,) int: an upright cylinder's radius is then each height bin's own (the points' mean
    distance from the axis in that bin, so a lid or a shoulder narrower than the body fits too),
    and ``s`` is not used."""
    d0, d1, s, sz = params[:, 0:1], params[:, 1:2], params[:, 2:3], params[:, 3:4]
    if kind == "tube":                               # lying along ``axis``, bent in the table plane
        lat = 1 - axis
        a = q[None, :, axis] / half[axis]            # -1 .. 1 along the box
        mid = d0 + d1 * a + sz * (a * a - 1.0 / 3.0)  # the centreline's lateral offset (metres)
        r = s * half[2]                              # radius: half the height ...
        return np.hypot(q[None, :, lat] - mid, q[None, :, 2] - (r - half[2])) - r   # ... resting on the table
    if kind == "ellipsoid":
        ax, ay, az = s * half[0], s * half[1], sz * half[2]
        u = (q[None, :, 0] - d0) / ax
        v = (q[None, :, 1] - d1) / ay
        w = (q[None, :, 2] + half[2] - az) / az
        mean_r = (ax + ay + az) / 3
        return (np.sqrt(u * u + v * v + w * w) - 1.0) * mean_r
    if axis == 2:
        r0 = 0.5 * (half[0] + half[1])
        dist = np.hypot(q[None, :, 0] - d0, q[None, :, 1] - d1)
        if bins is None:
            return dist - s * r0
        nb = int(bins.max()) + 1
        cnt = np.maximum(np.bincount(bins, minlength=nb), 1)
        means = np.stack([np.bincount(bins, weights=row, minlength=nb) / cnt for row in dist])   # k rows
        return dist - means[:, bins]
    lat = 1 - axis                                   # lying: the round section is (lat, z)
    r0 = 0.5 * (half[lat] + half[2])
    cz = s * r0 - half[2]                            # on the table: the centre s r0 above the bottom
    return np.hypot(q[None, :, lat] - d0, q[None, :, 2] - cz) - s * r0


def fit_round_box(box: Box3D, points_table: np.ndarray, kind: str, iters: int = 10,
                  _axis: int | None = None, lying: bool | None = None) -> tuple[Box3D, dict]:
    """The yaw box ``box`` (table frame, metres, resting on the table) moved and rescaled onto the
    round body its points ``points_table`` (n, 3) table frame show, or ``box`` itself where the fit
    is not trusted. ``kind``: ``ellipsoid`` (the ellipsoid inscribed in the box; its horizontal
    centre and the scale of its horizontal semi-axes are fitted, the height stands) or
    ``cylinder`` along ``round_axis(box.size)``: upright, its horizontal centre and radius from the
    side-wall points (not the top or bottom face); lying, its lateral centre and radius from the
    points off its end caps, the centre height following the radius so it stays on the table;
    a lying cylinder is fitted as a straight tube along each horizontal box axis, its axis's
    direction fitted too (up to ``LYING_MAX_TURN_DEG``), and along its ridge's direction
    (``ridge_yaw``), and the fit nearer its points is kept. ``lying`` (cylinders): True fits a
    lying cylinder whatever the box's proportions (a half-hidden one boxed as a cube), False an
    upright one; None decides by ``round_axis``.

    ``ring``: a cylinder fitted to the outer wall's points alone (``RING_OUTER_SHARE``).
    ``rim``: an open container, its rim's circle (the points within ``RIM_DEPTH_M`` of the highest)
    places the box, and the ``RIM_OUTER_PCT`` percentile of those points' distances from its axis
    gives the box's width (the outer diameter; ``info["diameter_m"]``), where it is within
    ``SCALE_RANGE`` of the box's; the height stands. ``handle_rim``: the same for a container with a handle
    along the box's x axis (a mug: the body of diameter ``size[1]`` at one end, the handle
    beyond it): the rim is fitted from each end's body position, the end whose circle holds more
    points is the body's, and the box moves so that its body sits on that circle.

    ``tube``: a curved body lying along the box's longer horizontal axis (a cucumber, a banana):
    a round section of radius about half the box's height, its centreline a quadratic in the table
    plane, fitted on the central ``TUBE_CENTRAL`` of its length; the box's width becomes the
    swept section's (bend + diameter) and its height the diameter, its length stands.

    Returns ``(box, info)``: ``info`` has ``fitted`` (bool), ``reason`` (why not, or "ok"),
    ``shift_m`` (3,) the centre's move in the table frame, ``scale``, ``rms_m`` and ``inliers``;
    a fitted lying cylinder also ``axis`` (the output box's axis it lies along, 0 or 1) and
    ``axis_turn_deg``."""
    if kind not in ROUND_KINDS and kind != "line":
        raise ValueError(f"kind must be one of {ROUND_KINDS}, got {kind!r}")
    if kind == "handle_rim":
        return _fit_handle_rim(box, points_table, iters)
    if kind == "cylinder" and _axis is None and (round_axis(box.size) != 2 if lying is None else lying):
        fits = [_fit_lying(box, points_table, a, iters) for a in (0, 1)]
        yaw = ridge_yaw(points_table)
        if yaw is not None:                           # and along its ridge, the box turned onto it
            turned = canonical_yaw_box(box.center, [max(box.size[:2]), min(box.size[:2])], box.size[2], yaw)
            fits.append(_fit_lying(turned, points_table, 0, iters))
        ok = [f for f in fits if f[1]["fitted"]]
        # none fits: the box as it came (the first two fits return it unturned), with the info of
        # the axis its proportions suggest
        return min(ok, key=lambda f: f[1]["rms_m"]) if ok else fits[min(int(round_axis(box.size)), 1)]
    ring = kind == "ring"
    if ring:                                          # a cylinder fitted to the outer wall alone
        kind = "cylinder"
    info = {"fitted": False, "reason": "", "shift_m": np.zeros(3), "scale": 1.0, "rms_m": float("nan"), "inliers": 0}
    P = np.asarray(points_table, float).reshape(-1, 3)
    if len(P) > MAX_POINTS:                           # every k-th point: the same fit, a third of the time
        P = P[::-(-len(P) // MAX_POINTS)]
    half = 0.5 * np.asarray(box.size, float)
    q = (P - box.center) @ box.R                      # box frame
    line = kind == "line"                             # a straight tube: a lying cylinder along _axis
    if line:
        kind = "tube"
    tube = kind == "tube"
    axis = round_axis(box.size) if kind == "cylinder" else (int(box.size[1] > box.size[0]) if tube else 2)
    if _axis is not None:
        axis = int(_axis)
    if tube and len(q):
        q = q[np.abs(q[:, axis]) <= TUBE_CENTRAL * half[axis]]
    kind_r = "cylinder" if kind == "rim" else kind    # a rim: a circle through its points
    if kind == "rim" and len(q):
        q = q[q[:, 2] > np.percentile(q[:, 2], 99) - RIM_DEPTH_M]
    if kind == "cylinder" and len(q):
        # side-wall points only: off the flat ends the points themselves show (a detected box
        # a few millimetres taller than the can would keep its top face, which lies inside the
        # circle and shrinks it); an upright body's bottom is the table
        a = q[:, axis]
        lo, hi = np.percentile(a, 1), np.percentile(a, 99)
        if axis == 2:
            lo = -half[2]
        q = q[(a > lo + END_MARGIN_M) & (a < hi - END_MARGIN_M)]
        if ring:
            sec = [i for i in range(3) if i != axis]
            rr = 0.5 * (half[sec[0]] + half[sec[1]])
            off = np.zeros(3)
            if axis != 2:
                off[2] = rr - half[2]                 # a standing ring's axis is rr above its bottom
            q = q[np.hypot(*(q - off)[:, sec].T) > RING_OUTER_SHARE * rr]
    if len(q) < MIN_POINTS:
        info["reason"] = f"{len(q)} surface points (need {MIN_POINTS})"
        return box, info
    bins = None
    if kind == "cylinder" and axis == 2:              # the radius profile, in bins of PROFILE_BIN_M
        z = q[:, 2]
        nb = max(1, int((z.max() - z.min()) / PROFILE_BIN_M))
        bins = np.minimum(((z - z.min()) / max(z.max() - z.min(), 1e-9) * nb).astype(int), nb - 1)
    r0 = float(np.mean(half[:2])) if axis == 2 else 0.5 * float(half[1 - axis] + half[2])
    x0 = np.array([0.0, 0.0, 1.0, 1.0])
    # prior rows: the detected centre and radius, PRIOR_M against POINT_SIGMA_M, in metres
    prior_scale = np.array([1.0, 1.0, r0, half[2]])
    if tube:                                          # no bend, the lateral offset and slope 0
        r0 = float(half[2])
        x0 = np.array([0.0, 0.0, 1.0, 0.0])
        prior_scale = np.array([1.0, 1.0, r0, 1.0])
    x = x0.copy()
    keep = np.ones(len(q), bool)
    eps = np.array([1e-5, 1e-5, 1e-4, 1e-5 if tube else 1e-4])
    wp = POINT_SIGMA_M / PRIOR_M
    for it in range(iters):
        if keep.sum() < MIN_POINTS:
            break
        probe = np.vstack([x, x + np.diag(eps)])                     # value and numeric Jacobian
        res = _residuals(probe, q[keep], kind_r, half, axis, None if bins is None else bins[keep])
        J = (res[1:] - res[:1]).T / eps                              # (n, 4)
        J = np.vstack([J, wp * np.diag(prior_scale)])
        f = np.concatenate([res[0], wp * (x - x0) * prior_scale])
        step = np.linalg.lstsq(J, -f, rcond=None)[0]
        if line:
            step[3] = 0.0                             # no bend
        x = x + step
        done = it >= len(TRIM_SCHEDULE_M) and np.abs(step[:2]).max() < 1e-5 and np.abs(step[2:]).max() < eps[2:].max()
        # graduated trimming: the points far from the body drop out step by step, so a lid,
        # an inner wall or a neighbour's stray points cannot hold the fit where they are
        r_all = _residuals(x[None], q, kind_r, half, axis, bins)[0]
        keep = np.abs(r_all) <= TRIM_SCHEDULE_M[min(it, len(TRIM_SCHEDULE_M) - 1)]
        if done:                                      # converged once the trimming has settled
            break
    r_in = _residuals(x[None], q[keep], kind_r, half, axis, None if bins is None else bins[keep])[0]
    if bins is not None and keep.any():
        # the body's radius: the widest height bin that holds a fair share of the wall's points
        d = np.hypot(q[keep, 0] - x[0], q[keep, 1] - x[1])
        b = bins[keep]
        cnt = np.bincount(b)
        means = np.bincount(b, weights=d) / np.maximum(cnt, 1)
        fair = cnt >= PROFILE_MIN_SHARE * keep.sum()
        x[2] = float(means[fair].max() if fair.any() else means[np.argmax(cnt)]) / r0
    rms = float(np.sqrt(np.mean(r_in ** 2))) if len(r_in) else float("inf")
    info.update(rms_m=rms, inliers=int(keep.sum()), scale=float(x[2]))
    shift = abs(x[0]) if tube else np.hypot(x[0], x[1])
    if keep.mean() < MIN_INLIER_SHARE:
        info["reason"] = f"{keep.mean():.2f} of the points fit (need {MIN_INLIER_SHARE})"
    elif rms > MAX_RMS_M:
        info["reason"] = f"points {rms * 1000:.1f} mm RMS from the body (at most {MAX_RMS_M * 1000:.1f})"
    elif shift > MAX_SHIFT_SHARE * r0:
        info["reason"] = f"centre would move {shift * 1000:.1f} mm (at most {MAX_SHIFT_SHARE} x radius)"
    elif line and np.degrees(np.arctan2(abs(x[1]), half[axis])) > LYING_MAX_TURN_DEG:
        info["reason"] = f"axis would turn {np.degrees(np.arctan2(abs(x[1]), half[axis])):.0f} deg (at most {LYING_MAX_TURN_DEG:.0f})"
    elif tube and abs(x[3]) > TUBE_MAX_BEND_R * x[2] * r0:
        info["reason"] = f"bend {x[3] * 1000:.1f} mm (at most {TUBE_MAX_BEND_R} radii)"
    elif not (SCALE_RANGE[0] <= x[2] <= SCALE_RANGE[1] and (tube or SCALE_RANGE[0] <= x[3] <= SCALE_RANGE[1])):
        info["reason"] = f"radius would scale by {x[2]:.2f}, height by {x[3]:.2f} (outside {SCALE_RANGE})"
    if info["reason"]:
        return box, info
    loc = np.zeros(3)
    size = np.asarray(box.size, float).copy()
    yaw = box.yaw
    if line:                                          # the axis turns onto the fitted line
        lat = 1 - axis
        loc[lat] = x[0]
        size[lat] = size[2] = 2 * x[2] * r0
        turn = np.arctan2(x[1], half[axis])
        yaw = yaw + (turn if axis == 0 else -turn)
    elif kind == "ellipsoid":
        loc[:2] = x[:2]
        size[:2] *= x[2]
        size[2] *= x[3]
    elif tube:                                        # the swept section over the box's length
        lat = 1 - axis
        a = np.linspace(-1.0, 1.0, 41)
        mid = x[0] + x[1] * a + x[3] * (a * a - 1.0 / 3.0)
        r = x[2] * r0
        lo_l, hi_l = mid.min() - r, mid.max() + r
        loc[lat] = 0.5 * (lo_l + hi_l)
        size[lat] = hi_l - lo_l
        size[2] = 2 * r
    elif kind == "rim":                               # the rim places the body and gives its width
        loc[:2] = x[:2]
        dist = np.hypot(q[:, 0] - x[0], q[:, 1] - x[1])
        dist = dist[dist < RIM_NEAR_SHARE * r0]        # not a handle's or a neighbour's points
        diameter = 2.0 * float(np.percentile(dist, RIM_OUTER_PCT)) if len(dist) >= MIN_POINTS else 0.0
        if SCALE_RANGE[0] <= diameter / (2 * r0) <= SCALE_RANGE[1]:
            size[:2] = diameter
            info["diameter_m"] = diameter
    elif axis == 2:
        loc[:2] = x[:2]
        size[:2] = 2 * x[2] * r0
    else:
        lat = 1 - axis
        loc[lat] = x[0]
        size[lat] = size[2] = 2 * x[2] * r0
    center = box.center + box.R @ loc
    center[2] = (box.center[2] - half[2]) + 0.5 * size[2]             # the bottom stays where it was
    out = canonical_yaw_box(center, size[:2], size[2], yaw)
    info.update(fitted=True, reason="ok", shift_m=out.center - box.center)
    if line:                                          # which axis of the output box the body lies along
        along = yaw + (0.0 if axis == 0 else np.pi / 2)
        info["axis"] = int(abs(np.cos(out.yaw - along)) < np.cos(np.pi / 4))
        info["axis_turn_deg"] = float(np.degrees((yaw - box.yaw + np.pi / 2) % np.pi - np.pi / 2))
    return out, info


#: a lying cylinder's ridge: its points within this of its top (metres) lie along its axis
RIDGE_DEPTH_M = 0.003
#: the ridge gives a direction where its footprint is at least this many times as long as wide
RIDGE_MIN_RATIO = 1.8


def ridge_yaw(points_table: np.ndarray) -> float | None:
    """The yaw (radians about table +z) of the ridge of a body lying on the table: the principal
    axis in the table plane of its points (n, 3, table frame, metres) within ``RIDGE_DEPTH_M`` of
    the highest (99th percentile). A lying cylinder's ridge runs along its axis however much of
    its length is hidden or its footprint looks square. None where the ridge has fewer than
    ``MIN_POINTS`` points or is not ``RIDGE_MIN_RATIO`` times as long as wide."""
    P = np.asarray(points_table, float).reshape(-1, 3)
    if len(P) < MIN_POINTS:
        return None
    top = np.percentile(P[:, 2], 99)
    q = P[np.abs(P[:, 2] - top) <= RIDGE_DEPTH_M, :2]
    if len(q) < MIN_POINTS:
        return None
    q = q - q.mean(axis=0)
    w, v = np.linalg.eigh(q.T @ q)
    if w[1] < RIDGE_MIN_RATIO ** 2 * max(w[0], 1e-12):
        return None
    return float(np.arctan2(v[1, 1], v[0, 1]))


def _fit_lying(box: Box3D, points_table: np.ndarray, axis: int, iters: int, passes: int = 3) -> tuple[Box3D, dict]:
    """A lying cylinder fitted as a straight tube along ``box``'s horizontal ``axis`` (table frame,
    metres). The tube's slope is a shear of the box frame, which falls short of a large turn, so
    the fit is repeated from the turned box (``passes`` at most, until it turns by under a degree);
    the turns add up, within ``LYING_MAX_TURN_DEG``."""
    out, info = fit_round_box(box, points_table, "line", iters, _axis=axis)
    last = info.get("axis_turn_deg", 0.0)
    for _ in range(passes - 1):
        if not info["fitted"] or abs(last) < 1.0:
            break
        nxt, more = fit_round_box(out, points_table, "line", iters, _axis=info["axis"])
        last = more.get("axis_turn_deg", 0.0)
        total = info["axis_turn_deg"] + last
        if not more["fitted"] or abs(total) > LYING_MAX_TURN_DEG:
            break
        more.update(axis_turn_deg=total, shift_m=nxt.center - box.center)
        out, info = nxt, more
    return out, info


def _fit_handle_rim(box: Box3D, points_table: np.ndarray, iters: int) -> tuple[Box3D, dict]:
    """``fit_round_box``'s ``handle_rim``: the rim fit of a body box (the mug's body alone, of
    diameter ``size[1]``) at either end of ``box``'s x axis; the end whose fit keeps more points
    wins, and ``box`` moves by that fit's shift (table frame, metres)."""
    half = 0.5 * np.asarray(box.size, float)
    r = half[1]
    if half[0] < 1.05 * r:                          # no room for a handle: the box is the body
        return fit_round_box(box, points_table, "rim", iters)
    best = None
    for sign in (-1.0, 1.0):
        c = box.center + box.R @ np.array([sign * (half[0] - r), 0.0, 0.0])
        body = canonical_yaw_box(c, [2 * r, 2 * r], box.size[2], box.yaw)
        out, info = fit_round_box(body, points_table, "rim", iters)
        if info["fitted"] and (best is None or info["inliers"] > best[1]["inliers"]):
            best = (out, info)
    if best is None:
        info["reason"] = f"no end of the box holds a rim ({info['reason']})"
        return box, info
    size = np.asarray(box.size, float).copy()
    if "diameter_m" in best[1]:                     # the body's width from its rim; the handle stands
        grow = best[1]["diameter_m"] - size[1]
        size[:2] = size[0] + grow, best[1]["diameter_m"]
    fitted = canonical_yaw_box(box.center + best[1]["shift_m"], size[:2], box.size[2], box.yaw)
    return _handle_from_points(fitted, best[0].center, 0.5 * size[1], points_table), best[1]


#: a mug's handle points lie this far (m) beyond its body's wall, at most ``HANDLE_MAX_REACH_M``
HANDLE_GAP_M = 0.004
HANDLE_MAX_REACH_M = 0.06
#: handle points needed to take the handle's direction and reach from them, and how closely their
#: directions from the body's axis must agree (mean resultant length: 0.9 is a spread of ~26 deg)
HANDLE_MIN_POINTS = 20
HANDLE_MIN_AGREEMENT = 0.9
#: the percentile of the handle points' reach along its direction that gives the box's end
HANDLE_REACH_PCT = 98.0


def _handle_from_points(box: Box3D, body_centre: np.ndarray, radius: float, points_table: np.ndarray) -> Box3D:
    """A mug's box (table frame, metres: the body of ``radius`` about ``body_centre`` at one end
    of its x axis) turned and stretched onto the handle its points show. The points between
    ``HANDLE_GAP_M`` beyond the body's wall and ``HANDLE_MAX_REACH_M``, over the box's height,
    are the handle's; where at least ``HANDLE_MIN_POINTS`` of them agree on a direction from the
    body's axis (``HANDLE_MIN_AGREEMENT``), the box's x axis points there and reaches their
    ``HANDLE_REACH_PCT`` percentile. RCV's lifted boxes held the handle 10-20 mm short and up to
    90 degrees off (seed 303's mugs), and the handle grasps placed on them all failed. Otherwise
    (the handle hidden, a neighbour's points) the box stays."""
    P = np.asarray(points_table, float).reshape(-1, 3)
    d = P[:, :2] - np.asarray(body_centre, float)[:2]
    dist = np.linalg.norm(d, axis=1)
    top = box.center[2] + 0.5 * box.size[2]
    near = ((dist > radius + HANDLE_GAP_M) & (dist < radius + HANDLE_MAX_REACH_M)
            & (P[:, 2] > top - box.size[2]) & (P[:, 2] < top))
    if near.sum() < HANDLE_MIN_POINTS:
        return box
    unit = d[near] / dist[near, None]
    mean = unit.mean(axis=0)
    if np.linalg.norm(mean) < HANDLE_MIN_AGREEMENT:
        return box
    u = mean / np.linalg.norm(mean)
    reach = float(np.percentile(d[near] @ u, HANDLE_REACH_PCT))
    if reach < radius + HANDLE_GAP_M:                # no handle beyond the body along u
        return box
    length = reach + radius
    centre = np.r_[np.asarray(body_centre, float)[:2] + u * 0.5 * (reach - radius), box.center[2]]
    return canonical_yaw_box(centre, [length, 2 * radius], box.size[2], float(np.arctan2(u[1], u[0])))
