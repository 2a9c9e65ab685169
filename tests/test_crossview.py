"""Cross-view projections: exact pixel <-> metre maps, z-buffer, box projection and lifting."""

import numpy as np
import pytest

from goalgrasp_data.geometry import Box3D, backproject, box_iou_3d, look_at_cam, transform_points
from goalgrasp_data.rcv import box_to_view_aabb, box_to_view_obb, lift_box, render_view, view_axes, views_for_points


def test_view_axes_follow_the_camera():
    T = look_at_cam([0.6, 0.0, 0.5], [0, 0, 0])              # camera on +x looking towards -x
    ax = view_axes(T)
    for a in ax.values():
        np.testing.assert_allclose(a @ a.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(a) == pytest.approx(1.0)
    np.testing.assert_allclose(ax["top"][2], [0, 0, -1])    # looking down gravity
    np.testing.assert_allclose(ax["top"][1], [1, 0, 0])     # image down = towards the camera
    np.testing.assert_allclose(ax["side"][1], [0, 0, -1])   # image down = down
    assert abs(ax["side"][2] @ T[:3, 2]) < 1e-12            # side view looks across the camera's view


def test_pixel_metre_map_round_trip(rng):
    T = look_at_cam([0.3, -0.5, 0.6], [0, 0, 0])
    pts = rng.uniform(-0.2, 0.2, (500, 3))
    views = views_for_points(pts, T, scale_m=0.002, size_px=256)
    for v in views.values():
        uv, d = v.table_to_px(pts)
        np.testing.assert_allclose(v.px_to_table(uv, d), pts, atol=1e-12)
        c_uv, _ = v.table_to_px(v.center_table[None])
        np.testing.assert_allclose(c_uv[0], [127.5, 127.5])
        # fixed metric scale: 10 pixels along u are 2 cm
        p0 = v.px_to_table(np.array([[100.0, 50.0]]), np.zeros(1))
        p1 = v.px_to_table(np.array([[110.0, 50.0]]), np.zeros(1))
        assert np.linalg.norm(p1 - p0) == pytest.approx(0.02)


def test_zbuffer_keeps_the_nearest_and_ignores_order(rng):
    T = look_at_cam([0.5, 0.0, 0.5], [0, 0, 0])
    xy = rng.uniform(-0.05, 0.05, (3000, 2))
    low = np.c_[xy, np.full(3000, 0.01)]                   # a red layer under a green one
    high = np.c_[xy, np.full(3000, 0.05)]
    pts = np.concatenate([low, high])
    cols = np.concatenate([np.tile([255, 0, 0], (3000, 1)), np.tile([0, 255, 0], (3000, 1))]).astype(np.uint8)
    v = views_for_points(pts, T, size_px=128)["top"]
    out = render_view(pts, cols, v)
    filled = out.index >= 0
    assert filled.sum() > 500
    assert np.all(out.index[filled] >= 3000)                # only the upper layer is seen from above
    assert np.all(out.image[filled][:, 1] > 0) and np.all(out.image[filled][:, 0] == 0)
    perm = rng.permutation(len(pts))
    again = render_view(pts[perm], cols[perm], v)
    np.testing.assert_array_equal(again.image, out.image)
    np.testing.assert_array_equal(again.depth, out.depth)


def test_zbuffer_matches_a_sorted_reference(rng):
    # reference: sort every (point, pixel) entry by pixel, depth, coordinates, colour; the first
    # entry of each pixel wins. Half the points share depths exactly (ties broken by coordinates)
    T = look_at_cam([0.45, -0.2, 0.5], [0, 0, 0])
    n = 4000
    pts = rng.uniform(-0.06, 0.06, (n, 3))
    pts[: n // 2, 2] = rng.choice([0.0, 0.02, 0.04], n // 2)           # layers: exact depth ties
    cols = rng.integers(0, 256, (n, 3)).astype(np.uint8)
    for name, v in views_for_points(pts, T, size_px=96).items():
        out = render_view(pts, cols, v)
        uv, d = v.table_to_px(pts)
        base = np.floor(uv + 0.5 - 0.5).astype(np.int64)
        U = (base[:, :1] + np.array([0, 0, 1, 1])).ravel()
        V = (base[:, 1:] + np.array([0, 1, 0, 1])).ravel()
        pid = np.repeat(np.arange(n), 4)
        ok = (U >= 0) & (U < v.width) & (V >= 0) & (V < v.height)
        px, q = (V * v.width + U)[ok], pid[ok]
        o = np.lexsort((cols[q, 2], cols[q, 1], cols[q, 0], pts[q, 2], pts[q, 1], pts[q, 0], d[q], px))
        first = np.ones(len(o), bool)
        first[1:] = px[o][1:] != px[o][:-1]
        ref = np.full(v.width * v.height, -1)
        ref[px[o][first]] = q[o][first]
        assert (ref >= 0).sum() > 1000, name
        np.testing.assert_array_equal(out.index.ravel(), ref, err_msg=name)
        if name == "top":                  # looking straight down, the layers tie at many pixels
            nxt = np.r_[~first[1:], False]
            assert np.sum(first & nxt & (d[q[o]] == np.r_[d[q[o]][1:], np.nan])) > 100


def test_rendered_points_lie_inside_the_projected_box(scenes):
    scene, _ = scenes["single"][0]
    o = scene.gt.objects[0]
    pts, px = backproject(scene.depth, scene.camera.K, mask=scene.instance_mask == o.object_id)
    pts_t = transform_points(scene.camera.table_from_cam, pts)
    cols = scene.rgb[px[:, 1], px[:, 0]]
    views = views_for_points(pts_t, scene.camera.table_from_cam, size_px=256)
    for name, v in views.items():
        cv = render_view(pts_t, cols, v, splat=1)
        u0, v0, u1, v1 = box_to_view_aabb(o.box_table, v)
        vv, uu = np.nonzero(cv.index >= 0)
        assert len(uu) > 50
        inside = (uu >= u0 - 4) & (uu <= u1 + 4) & (vv >= v0 - 4) & (vv <= v1 + 4)   # 8 mm of noise
        assert inside.mean() > 0.99, name


def test_lift_recovers_the_box():
    T = look_at_cam([0.4, -0.45, 0.55], [0, 0, 0])
    box = Box3D.from_yaw([0.03, -0.02, 0.045], [0.12, 0.07, 0.09], 0.6)
    views = views_for_points(box.corners(), T, scale_m=0.002, size_px=256)
    top, side = views["top"], views["side"]
    obb = box_to_view_obb(box, top)
    aabb = box_to_view_aabb(box, side)
    lifted = lift_box(obb, aabb, top, side)
    iou = box_iou_3d(([box.center], [box.size], [box.R]), ([lifted.center], [lifted.size], [lifted.R]))[0, 0]
    assert iou > 1 - 1e-9
    # a one-pixel error in the top view's width costs about 2 mm of box
    obb[2] += 1
    wider = lift_box(obb, aabb, top, side)
    assert wider.size.max() - box.size.max() == pytest.approx(0.002, abs=1e-9)
    with pytest.raises(ValueError, match="top view only"):
        box_to_view_obb(box, side)
