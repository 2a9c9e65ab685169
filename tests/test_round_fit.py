"""Round-body fits of detected boxes (geometry.round_fit): points as a camera sees them, one
side of the body only, with depth noise; the box a detector gave a few millimetres off."""

import numpy as np
import pytest

from goalgrasp_data.geometry.box3d import canonical_yaw_box
from goalgrasp_data.geometry.round_fit import fit_round_box, round_axis

CAM = np.array([0.0, -0.45, 0.45])            # table frame, metres: a camera in front, 45 deg down


def _seen(P, N, rng, noise=0.001):
    """The surface samples P (n, 3) whose normals N face the camera, with noise along the ray."""
    ray = P - CAM
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    front = (N * ray).sum(1) < -0.05
    return P[front] + rng.normal(0, noise, (front.sum(), 1)) * ray[front]


def _cylinder_points(c, r, h, rng, n=6000, lid=None):
    """Visible side wall and top face of an upright cylinder of radius r (m), height h, axis at c (x, y)."""
    phi = rng.uniform(0, 2 * np.pi, n)
    z = rng.uniform(0, h, n)
    rad = np.full(n, r)
    if lid is not None:                        # a jar's lid: the top ``lid`` metres are 0.9 r
        rad[z > h - lid] = 0.9 * r
    side = np.stack([c[0] + rad * np.cos(phi), c[1] + rad * np.sin(phi), z], 1)
    ns = np.stack([np.cos(phi), np.sin(phi), np.zeros(n)], 1)
    rr = (0.9 * r if lid is not None else r) * np.sqrt(rng.uniform(0, 1, n // 2))
    ph2 = rng.uniform(0, 2 * np.pi, n // 2)
    top = np.stack([c[0] + rr * np.cos(ph2), c[1] + rr * np.sin(ph2), np.full(n // 2, h)], 1)
    nt = np.tile([0.0, 0.0, 1.0], (n // 2, 1))
    return _seen(np.vstack([side, top]), np.vstack([ns, nt]), rng)


def test_upright_cylinder_moves_to_the_wall_its_points_show():
    rng = np.random.default_rng(0)
    c, r, h = np.array([0.05, 0.02]), 0.035, 0.11
    pts = _cylinder_points(c, r, h, rng)
    # the detector's box: 4 mm too near the camera, 3 mm too narrow, 10 mm too tall (so the top
    # face lies well below the box's top and must not count as wall)
    box = canonical_yaw_box(np.array([c[0], c[1] - 0.004, (h + 0.01) / 2]), [2 * r - 0.003] * 2, h + 0.01, 0.3)
    out, info = fit_round_box(box, pts, "cylinder")
    assert info["fitted"], info["reason"]
    assert np.linalg.norm(out.center[:2] - c) < 0.001
    assert abs(out.size[0] / 2 - r) < 0.001 and abs(out.size[1] / 2 - r) < 0.001
    assert out.center[2] - out.size[2] / 2 == pytest.approx(0.0, abs=1e-9)      # still on the table
    assert out.size[2] == pytest.approx(box.size[2])                             # the height stands


def test_a_lid_and_stray_points_do_not_pull_the_fit():
    rng = np.random.default_rng(1)
    c, r, h = np.array([-0.02, 0.01]), 0.037, 0.12
    pts = _cylinder_points(c, r, h, rng, lid=0.02)
    stray = np.column_stack([rng.uniform(-0.06, 0.02, 800), rng.uniform(0.02, 0.05, 800), rng.uniform(0, 0.05, 800)])
    box = canonical_yaw_box(np.array([c[0] + 0.003, c[1] - 0.003, h / 2]), [2 * r, 2 * r], h, 0.0)
    out, info = fit_round_box(box, np.vstack([pts, stray]), "cylinder")
    assert info["fitted"], info["reason"]
    assert np.linalg.norm(out.center[:2] - c) < 0.0015
    assert abs(out.size[0] / 2 - r) < 0.0015


def test_ellipsoid_centre_radius_and_height_from_one_side():
    rng = np.random.default_rng(2)
    a = np.array([0.04, 0.038, 0.034])                       # an apple-sized ellipsoid on the table
    c = np.array([0.03, -0.01, a[2]])
    u = rng.normal(size=(8000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    P = c + u * a
    N = u / a
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    pts = _seen(P, N, rng)
    box = canonical_yaw_box(np.array([c[0] + 0.001, c[1] - 0.003, (2 * a[2] - 0.003) / 2]),
                            2 * a[:2] - 0.003, 2 * a[2] - 0.003, 0.0)
    out, info = fit_round_box(box, pts, "ellipsoid")
    assert info["fitted"], info["reason"]
    assert np.linalg.norm(out.center[:2] - c[:2]) < 0.001
    assert np.allclose(np.sort(out.size[:2]), np.sort(2 * a[:2]), atol=0.0015)
    assert out.size[2] == pytest.approx(2 * a[2], abs=0.0015)
    assert out.center[2] - out.size[2] / 2 == pytest.approx(0.0, abs=1e-9)


def test_lying_cylinder_lateral_centre_and_radius():
    rng = np.random.default_rng(3)
    r, L, yaw = 0.033, 0.24, 0.4
    axis = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    lat = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
    c = np.array([0.0, 0.05, r])
    t = rng.uniform(-L / 2, L / 2, 8000)
    phi = rng.uniform(0, 2 * np.pi, 8000)
    radial = np.cos(phi)[:, None] * lat + np.sin(phi)[:, None] * np.array([0, 0, 1.0])
    pts = _seen(c + t[:, None] * axis + r * radial, radial, rng)
    pts = pts[pts[:, 2] > 0.002]
    box = canonical_yaw_box(c - 0.004 * lat + np.array([0, 0, -0.002]), [L, 2 * r - 0.004], 2 * r - 0.004, yaw)
    assert round_axis(box.size) in (0, 1)
    out, info = fit_round_box(box, pts, "cylinder")
    assert info["fitted"], info["reason"]
    assert np.linalg.norm(out.center - c) < 0.0015
    assert sorted(out.size)[:2] == pytest.approx([2 * r, 2 * r], abs=0.002)
    assert out.center[2] - out.size[2] / 2 == pytest.approx(0.0, abs=1e-9)


def test_lying_cylinder_boxed_short_and_turned_gets_its_axis_back():
    """A can (r 33 mm, 90 mm long, half of it hidden) whose detected box is 66 x 60 mm and 23
    degrees off its axis (seed 101, scene 10): the fit along both box axes finds the one it lies
    along and turns it onto the body's axis; ``info['axis']`` names that axis of the output box."""
    rng = np.random.default_rng(7)
    r, yaw = 0.033, np.deg2rad(-64)
    axis = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    lat = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
    c = np.array([0.03, 0.01, r])
    t = rng.uniform(-0.045, 0.005, 6000)                         # the far half hidden
    phi = rng.uniform(0, 2 * np.pi, 6000)
    radial = np.cos(phi)[:, None] * lat + np.sin(phi)[:, None] * np.array([0, 0, 1.0])
    pts = _seen(c + t[:, None] * axis + r * radial, radial, rng)
    pts = pts[pts[:, 2] > 0.002]
    box = canonical_yaw_box(c + 0.008 * axis - 0.004 * lat - np.array([0, 0, 0.0]), [0.066, 0.06], 2 * r, yaw + np.deg2rad(23))
    out, info = fit_round_box(box, pts, "cylinder")
    assert info["fitted"], info["reason"]
    a = info["axis"]
    along = out.R[:, a]
    assert abs(along @ axis) > np.cos(np.deg2rad(3))             # the body's axis, within 3 degrees
    assert abs(info["axis_turn_deg"]) == pytest.approx(23, abs=3)
    assert out.size[1 - a] == pytest.approx(2 * r, abs=0.003) and out.size[2] == pytest.approx(2 * r, abs=0.003)
    d = out.center - c
    assert abs(d @ lat) < 0.002                                   # across the axis it sits on the body


def test_rim_places_an_open_bowl_and_takes_its_outer_diameter():
    """A bowl boxed 4 mm narrow and 5 mm off: the rim's circle places it and its rim points'
    ``RIM_OUTER_PCT`` percentile gives the outer diameter; the height stands."""
    rng = np.random.default_rng(4)
    c, R, h = np.array([0.01, 0.0]), 0.08, 0.05
    phi = rng.uniform(0, 2 * np.pi, 4000)
    rr = rng.uniform(R - 0.004, R, 4000)                      # the rim's flat top, 4 mm wide
    rim = np.column_stack([c[0] + rr * np.cos(phi), c[1] + rr * np.sin(phi), np.full(4000, h)])
    inside = np.column_stack([c[0] + rng.uniform(-0.04, 0.04, 3000), c[1] + rng.uniform(-0.04, 0.04, 3000),
                              rng.uniform(0.005, 0.02, 3000)])      # the bowl's floor, far below the rim
    box = canonical_yaw_box(np.array([c[0], c[1] - 0.005, h / 2]), [2 * R - 0.004, 2 * R - 0.004], h, 0.0)
    out, info = fit_round_box(box, np.vstack([rim, inside]), "rim")
    assert info["fitted"], info["reason"]
    assert np.linalg.norm(out.center[:2] - c) < 0.001
    assert out.size[:2] == pytest.approx([2 * R, 2 * R], abs=0.0015)
    assert info["diameter_m"] == pytest.approx(2 * R, abs=0.0015) and out.size[2] == box.size[2]


def test_a_box_shaped_body_or_too_few_points_leave_the_box():
    rng = np.random.default_rng(5)
    box = canonical_yaw_box(np.array([0.0, 0.0, 0.05]), [0.08, 0.08, 0.1], 0.1, 0.0)
    # a cube's visible faces: not a cylinder
    f1 = np.column_stack([rng.uniform(-0.04, 0.04, 3000), np.full(3000, -0.04), rng.uniform(0, 0.1, 3000)])
    f2 = np.column_stack([np.full(3000, 0.04), rng.uniform(-0.04, 0.04, 3000), rng.uniform(0, 0.1, 3000)])
    out, info = fit_round_box(box, np.vstack([f1, f2]), "cylinder")
    assert not info["fitted"] and info["reason"]
    assert out is box
    out, info = fit_round_box(box, f1[:10], "ellipsoid")
    assert not info["fitted"] and "points" in info["reason"] and out is box
    with pytest.raises(ValueError, match="kind"):
        fit_round_box(box, f1, "cone")


def test_handle_rim_moves_a_mug_box_onto_its_body():
    rng = np.random.default_rng(6)
    c, R, h, handle = np.array([0.02, -0.01]), 0.04, 0.09, 0.035      # body centre, radius, height, handle reach
    phi = rng.uniform(0, 2 * np.pi, 3000)
    rr = rng.uniform(R - 0.005, R, 3000)
    rim = np.column_stack([c[0] + rr * np.cos(phi), c[1] + rr * np.sin(phi), np.full(3000, h)])
    t = rng.uniform(0, 1, 600)                                      # the handle, at +x, below the rim
    hand = np.column_stack([c[0] + R + handle * np.sin(np.pi * t), c[1] + rng.uniform(-0.005, 0.005, 600),
                            0.02 + 0.055 * t])
    wall = np.column_stack([c[0] + R * np.cos(phi[:1500]), c[1] + R * np.sin(phi[:1500]),
                            rng.uniform(0.0, h - 0.012, 1500)])
    L = 2 * R + handle
    true_centre = np.array([c[0] - R + L / 2, c[1], h / 2])
    box = canonical_yaw_box(true_centre + np.array([0.004, -0.004, 0.0]), [L, 2 * R], h, 0.0)
    out, info = fit_round_box(box, np.vstack([rim, hand, wall]), "handle_rim")
    assert info["fitted"], info["reason"]
    assert np.linalg.norm(out.center[:2] - true_centre[:2]) < 0.0015
    assert np.allclose(out.size, box.size, atol=0.0015)
    # boxed 4 mm narrow (its body 76 mm of 80, what made grasps across it open 79 mm and touch
    # it): the body's width comes from its rim, and the handle's reach from its points
    narrow = canonical_yaw_box(box.center, [L - 0.004, 2 * R - 0.004], h, 0.0)
    out_n, info_n = fit_round_box(narrow, np.vstack([rim, hand, wall]), "handle_rim")
    assert info_n["fitted"], info_n["reason"]
    assert out_n.size[1] == pytest.approx(2 * R, abs=0.0015)
    assert out_n.size[0] == pytest.approx(L, abs=0.0015)
    # RCV's mug boxes held the body where it is but the handle 10-20 mm short and up to 90
    # degrees off (seed 303): the handle's points turn the box onto it and give its reach
    for turn, short in ((25.0, 0.015), (80.0, 0.02)):
        u = np.array([np.cos(np.radians(turn)), np.sin(np.radians(turn)), 0.0])
        body_end = np.r_[c + [0.002, 0.003], h / 2]
        off = canonical_yaw_box(body_end + u * ((L - short) / 2 - R), [L - short, 2 * R], h, np.radians(turn))
        out_t, info_t = fit_round_box(off, np.vstack([rim, hand, wall]), "handle_rim")
        assert info_t["fitted"], info_t["reason"]
        assert abs((np.degrees(out_t.yaw) + 90) % 180 - 90) < 3.0, np.degrees(out_t.yaw)
        assert np.linalg.norm(out_t.center[:2] - true_centre[:2]) < 0.002
        assert out_t.size[:2] == pytest.approx([L, 2 * R], abs=0.002)
    # the handle hidden (no points beyond the wall): the box keeps its yaw and reach
    out_h, info_h = fit_round_box(off, np.vstack([rim, wall]), "handle_rim")
    assert info_h["fitted"] and out_h.yaw == pytest.approx(off.yaw) and out_h.size[0] - out_h.size[1] == \
        pytest.approx(off.size[0] - off.size[1], abs=1e-9)
    # with the handle to the -x side the body is at the other end: the same box turned half a turn
    flip = canonical_yaw_box(2 * np.array([c[0], c[1], 0]) - true_centre * [1, 1, -1] + [0.004, -0.004, 0.0],
                             [L, 2 * R], h, 0.0)
    mirrored = np.vstack([rim, hand, wall]) * [-1, -1, 1] + [2 * c[0], 2 * c[1], 0]
    out2, info2 = fit_round_box(flip, mirrored, "handle_rim")
    assert info2["fitted"], info2["reason"]
    assert np.linalg.norm(out2.center[:2] - (2 * c - true_centre[:2])) < 0.0015


def test_a_jar_lid_and_shoulder_do_not_shrink_the_body():
    """A third of the wall is the lid and shoulder, 3.5-5 mm inside the body's radius (the
    catalogue's jar: lid at 0.9 r): the fitted radius is the body's, per height bin."""
    rng = np.random.default_rng(7)
    c, r, h = np.array([0.0, 0.03]), 0.04, 0.1
    pts = _cylinder_points(c, r, h, rng, lid=0.033)
    box = canonical_yaw_box(np.array([c[0], c[1] - 0.003, h / 2]), [2 * r - 0.004] * 2, h, 0.0)
    out, info = fit_round_box(box, pts, "cylinder")
    assert info["fitted"], info["reason"]
    assert abs(out.size[0] / 2 - r) < 0.0006
    assert np.linalg.norm(out.center[:2] - c) < 0.0008


def test_ring_fits_the_outer_wall_not_the_inner_one_seen_through_the_hole():
    rng = np.random.default_rng(8)
    c, R, ri, w = np.array([0.03, 0.0]), 0.05, 0.036, 0.048         # a roll of tape lying flat
    n = 6000
    phi = rng.uniform(0, 2 * np.pi, n)
    z = rng.uniform(0, w, n)
    outer = np.column_stack([c[0] + R * np.cos(phi), c[1] + R * np.sin(phi), z])
    n_out = np.column_stack([np.cos(phi), np.sin(phi), np.zeros(n)])
    inner = np.column_stack([c[0] + ri * np.cos(phi), c[1] + ri * np.sin(phi), z])
    n_in = -n_out                                                   # faces the axis
    rr = np.sqrt(rng.uniform(ri ** 2, R ** 2, n))
    top = np.column_stack([c[0] + rr * np.cos(phi), c[1] + rr * np.sin(phi), np.full(n, w)])
    pts = _seen(np.vstack([outer, inner, top]), np.vstack([n_out, n_in, np.tile([0, 0, 1.0], (n, 1))]), rng)
    box = canonical_yaw_box(np.array([c[0] + 0.002, c[1] - 0.004, w / 2]), [2 * R - 0.004] * 2, w, 0.0)
    out, info = fit_round_box(box, pts, "ring")
    assert info["fitted"], info["reason"]
    assert np.linalg.norm(out.center[:2] - c) < 0.001
    assert abs(out.size[0] / 2 - R) < 0.001


def _tube_points(c, yaw, length, r, bend, rng, n=8000):
    """Visible surface of a tube of radius r (m) lying on the table, its centreline bent in the
    table plane (lateral offset ``bend`` (a^2 - 1/3) at a = -1..1 along ``length``), centred at c."""
    a = rng.uniform(-1, 1, n)
    phi = rng.uniform(0, 2 * np.pi, n)
    u = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    v = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
    t = u + (2 * bend * a / (length / 2))[:, None] * v            # tangent, then the section's normal
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    side = np.cross(np.array([0.0, 0.0, 1.0]), t)
    axis = c + (a * length / 2)[:, None] * u + (bend * (a * a - 1 / 3))[:, None] * v + np.array([0, 0, r])
    N = np.cos(phi)[:, None] * side + np.sin(phi)[:, None] * np.array([0.0, 0.0, 1.0])
    return _seen(axis + r * N, N, rng), axis


def test_tube_fits_a_bent_body_the_box_cut_too_narrow():
    """A cucumber lying across the view, bent by 6 mm: the detector's box is 7 mm too narrow and
    3 mm off towards the camera (as RCV's cucumber boxes on seed 101); the fit widens the box to
    the swept section and centres it on the body."""
    rng = np.random.default_rng(5)
    c, yaw, L, r, bend = np.array([0.02, 0.01, 0.0]), 0.2, 0.24, 0.022, 0.006
    pts, axis = _tube_points(c, yaw, L, r, bend, rng)
    true_lo = (axis[:, :2] - c[:2]) @ np.array([-np.sin(yaw), np.cos(yaw)])
    width_true = true_lo.max() - true_lo.min() + 2 * r
    mid_true = 0.5 * (true_lo.max() + true_lo.min())
    v = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
    box = canonical_yaw_box(c + v * (mid_true - 0.003) + np.array([0, 0, r]), [L, width_true - 0.007], 2 * r, yaw)
    out, info = fit_round_box(box, pts, "tube")
    assert info["fitted"], info["reason"]
    assert abs(out.size[1] - width_true) < 0.002                   # was 7 mm short
    assert abs((out.center - c) @ v - mid_true) < 0.0015            # was 3 mm off
    assert abs(out.size[2] - 2 * r) < 0.002
    assert out.size[0] == pytest.approx(L)                          # the length stands
    assert out.center[2] - out.size[2] / 2 == pytest.approx(0.0, abs=1e-9)


def test_tube_refuses_a_bend_a_quadratic_cannot_hold():
    rng = np.random.default_rng(6)
    c, yaw, L, r = np.array([0.0, 0.0, 0.0]), 0.0, 0.18, 0.016
    pts, _ = _tube_points(c, yaw, L, r, 0.05, rng)                  # 50 mm: a banana's arc
    box = canonical_yaw_box(c + np.array([0, 0, r]), [L, 0.07], 2 * r, yaw)
    out, info = fit_round_box(box, pts, "tube")
    assert not info["fitted"] and "bend" in info["reason"]
    assert out is box
