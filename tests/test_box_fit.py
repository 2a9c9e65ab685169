"""Footprint fits of detected boxes (geometry.box_fit): a cuboid's surface points as a camera in
front of the table sees them, with depth noise, and the box a detector gave turned and grown."""

import numpy as np

from goalgrasp_data.geometry.box3d import canonical_yaw_box
from goalgrasp_data.geometry.box_fit import fit_footprint

CAM = np.array([0.0, -0.45, 0.45])            # table frame, metres: a camera in front, 45 deg down


def _cuboid_points(c, size, yaw, rng, n=8000, noise=0.001):
    """Surface samples of a cuboid (centre c (x, y) on the table, size (3,), yaw rad) whose faces
    face the camera, with noise along the ray."""
    size = np.asarray(size, float)
    faces = []
    for ax in range(3):
        for sgn in (-1.0, 1.0):
            if ax == 2 and sgn < 0:
                continue                         # the bottom lies on the table
            k = n // 5
            loc = rng.uniform(-0.5, 0.5, (k, 3)) * size
            loc[:, ax] = 0.5 * sgn * size[ax]
            nrm = np.zeros((k, 3))
            nrm[:, ax] = sgn
            faces.append((loc, nrm))
    loc = np.vstack([f[0] for f in faces])
    nrm = np.vstack([f[1] for f in faces])
    cz, sz = np.cos(yaw), np.sin(yaw)
    R = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    P = loc @ R.T + np.r_[c, 0.5 * size[2]]
    N = nrm @ R.T
    ray = P - CAM
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    front = (N * ray).sum(1) < -0.05
    return P[front] + rng.normal(0, noise, (front.sum(), 1)) * ray[front]


def _yaw_err_deg(a, b):
    return abs((np.degrees(a - b) + 45) % 90 - 45)


def test_a_flat_box_boxed_turned_and_wide_gets_its_rectangle_back():
    """Seed 101 scene 36's small box: 0.125 x 0.089 x 0.031 m lying flat, detected 11 degrees off
    and 0.134 x 0.114 m. The fit turns it back within 1 degree and to within 3 mm of each side."""
    rng = np.random.default_rng(0)
    size, yaw, c = np.array([0.125, 0.089, 0.031]), np.radians(-46.0), np.array([-0.007, -0.149])
    pts = _cuboid_points(c, size, yaw, rng)
    det = canonical_yaw_box(np.r_[c + [0.004, 0.003], 0.016], [0.134, 0.114], 0.032, yaw + np.radians(11))
    fit, info = fit_footprint(det, pts)
    assert info["fitted"], info
    assert _yaw_err_deg(fit.yaw, yaw) < 1.0
    assert np.allclose(fit.size[:2], size[:2], atol=0.003), fit.size
    assert np.linalg.norm(fit.center[:2] - c) < 0.002
    assert fit.size[2] == det.size[2] and fit.center[2] == det.center[2]        # height stands
    assert _yaw_err_deg(det.yaw, yaw) > 10                                      # it had been off


def test_a_lower_neighbour_inside_the_detected_box_does_not_pull_the_fit():
    """A pen (12 mm tall) beside the box, partly inside the detected box: its points lie below the
    box's upper part and do not widen the rectangle."""
    rng = np.random.default_rng(1)
    size, yaw, c = np.array([0.125, 0.089, 0.031]), 0.3, np.array([0.0, 0.0])
    pts = _cuboid_points(c, size, yaw, rng)
    along = np.array([np.cos(yaw), np.sin(yaw)])
    side = np.array([-np.sin(yaw), np.cos(yaw)])
    t = rng.uniform(-0.08, 0.08, 800)
    pen = np.c_[(c + 0.052 * side)[None] + t[:, None] * along[None], rng.uniform(0.004, 0.012, 800)]
    det = canonical_yaw_box([0.0, 0.005, 0.016], [0.14, 0.115], 0.032, yaw + 0.15)
    fit, info = fit_footprint(det, np.vstack([pts, pen]))
    assert info["fitted"]
    assert _yaw_err_deg(fit.yaw, yaw) < 1.0 and np.allclose(fit.size[:2], size[:2], atol=0.003)


def test_points_that_do_not_fill_a_rectangle_or_are_too_few_leave_the_box():
    """Two boxes' upper points in one detected box make an L that fills too little of its
    rectangle; a handful of points is no evidence. The box stays as it was."""
    rng = np.random.default_rng(2)
    a = _cuboid_points(np.array([0.0, 0.0]), [0.12, 0.03, 0.04], 0.0, rng)
    b = _cuboid_points(np.array([0.045, 0.06]), [0.03, 0.09, 0.04], 0.0, rng)
    det = canonical_yaw_box([0.02, 0.03, 0.02], [0.13, 0.12], 0.04, 0.2)
    fit, info = fit_footprint(det, np.vstack([a, b]))
    assert not info["fitted"] and "fill" in info["reason"] and fit is det
    fit, info = fit_footprint(det, a[:30])
    assert not info["fitted"] and "upper points" in info["reason"] and fit is det
    line = np.c_[np.linspace(-0.05, 0.05, 200), np.zeros(200), np.full(200, 0.035)]   # a ridge seen edge-on
    fit, info = fit_footprint(det, line)
    assert not info["fitted"] and "across" in info["reason"] and fit is det


# --- bars (fit_bar): pens and screws lying on the table ---------------------------------------

def _bar_points(c, length, diameter, yaw, rng, n=6000, noise=0.0007, head=None):
    """Surface samples of a round bar lying on the table along ``yaw`` (centre c (x, y), table
    frame, metres) that face the camera, with noise along the ray. ``head`` (diameter, length):
    a screw's head at the +x end, the screw resting on its head and its tip."""
    r = 0.5 * diameter
    t = rng.uniform(-0.5, 0.5, n) * length
    # a screw rests on its head and its tip: its axis rises from r at the tip to the head's radius
    axis_z = r + (0.5 * head[0] - r) * (t / length + 0.5) if head else np.full(n, r)
    rad = np.full(n, r)
    if head:
        on_head = t > 0.5 * length - head[1]
        rad[on_head] = 0.5 * head[0]
    th = rng.uniform(0, 2 * np.pi, n)
    u, v = np.array([np.cos(yaw), np.sin(yaw), 0.0]), np.array([-np.sin(yaw), np.cos(yaw), 0.0])
    nrm = np.cos(th)[:, None] * v + np.sin(th)[:, None] * np.array([0, 0, 1.0])
    P = np.c_[np.tile(c, (n, 1)), axis_z] + t[:, None] * u + rad[:, None] * nrm
    ray = P - CAM
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    front = ((nrm * ray).sum(1) < -0.05) & (P[:, 2] > 0.0)
    return P[front] + rng.normal(0, noise, (front.sum(), 1)) * ray[front]


def _in_box(P, box, margin=0.005):
    from goalgrasp_data.geometry.box3d import points_in_boxes

    return P[points_in_boxes(P, [box.center], [box.size], [box.R], margin=margin)[:, 0]]


def test_a_pen_boxed_short_and_across_itself_is_boxed_along_its_line():
    """Seed 101 scene 8: a pen 0.150 x 0.011 m was boxed 0.148 x 0.053 m across itself (90
    degrees off), its box holding a 5 cm piece of it; scene 36: one boxed 0.102 m of its 0.162.
    The points in the box give the line, the scene's points along it give the length back; the
    bar stands on the table, as high as its points and as wide as it is high."""
    from goalgrasp_data.geometry.box_fit import fit_bar

    rng = np.random.default_rng(11)
    c, yaw, L, D = np.array([0.05, 0.10]), np.radians(30.0), 0.150, 0.012
    pen = _bar_points(c, L, D, yaw, rng)
    neighbour = _cuboid_points(c + [0.0, -0.09], [0.06, 0.04, 0.05], 0.3, rng)   # not on the line
    scene = np.vstack([pen, neighbour])
    across = canonical_yaw_box(np.r_[c + [0.004, -0.004], 0.007], [0.148, 0.053], 0.014, yaw + np.pi / 2)
    pts = _in_box(scene, across)
    fit, info = fit_bar(across, pts, scene, max_length=0.173, max_width=0.018)
    assert info["fitted"], info
    assert _yaw_err_deg(fit.yaw, yaw) < 1.0
    assert abs(fit.size[0] - L) < 0.005 and info["grown_m"] > 0.08
    assert abs(fit.size[1] - D) < 0.002 and abs(fit.size[2] - D) < 0.002
    assert abs(fit.center[2] - 0.5 * fit.size[2]) < 1e-9                  # on the table
    assert np.linalg.norm(fit.center[:2] - c) < 0.003
    # without the scene's points the bar is only what its box held
    short, info = fit_bar(across, pts)
    assert info["fitted"] and short.size[0] < 0.07
    # a second pen in line 2 cm past the tip is not part of this one
    other = _bar_points(c + (0.5 * L + 0.02 + 0.07) * np.array([np.cos(yaw), np.sin(yaw)]), 0.14, D, yaw, rng)
    fit2, info2 = fit_bar(across, pts, np.vstack([scene, other]), max_length=0.4, max_width=0.018)
    assert info2["fitted"] and abs(fit2.size[0] - L) < 0.005


def test_bar_fit_refuses_what_is_not_one_thin_line():
    """A small box lying flat, two pieces of a pen with a 3 cm gap between them, a bar wider than
    the class allows and a handful of points all keep the box they came with."""
    from goalgrasp_data.geometry.box_fit import fit_bar

    rng = np.random.default_rng(12)
    c, yaw = np.array([0.0, 0.1]), np.radians(-20.0)
    box = canonical_yaw_box(np.r_[c, 0.01], [0.12, 0.03], 0.02, yaw)
    flat = _cuboid_points(c, [0.11, 0.089, 0.035], yaw, rng)
    u = np.array([np.cos(yaw), np.sin(yaw)])
    pieces = np.vstack([_bar_points(c - 0.035 * u, 0.04, 0.012, yaw, rng),
                        _bar_points(c + 0.035 * u, 0.04, 0.012, yaw, rng)])
    wide = _bar_points(c, 0.15, 0.03, yaw, rng)
    for pts, kw, why in ((flat, {}, "near one line"), (pieces, {}, "of the line"), (wide, {"max_width": 0.018}, "wide"),
                         (pieces[:20], {}, "points")):
        out, info = fit_bar(box, pts, **kw)
        assert not info["fitted"] and why in info["reason"], (why, info)
        assert out is box
