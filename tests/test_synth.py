"""Synthetic scenes: rendering truth, physical plausibility, determinism, resumable runs."""

import json

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from goalgrasp_data.cli import main
from goalgrasp_data.errors import ConfigError
from goalgrasp_data.geometry import backproject, box_iou_3d, look_at_cam, points_in_boxes, transform_points
from goalgrasp_data.scene.capture_io import read_capture
from goalgrasp_data.scene.model import ShapeClass
from goalgrasp_data.synth.compose import SynthConfig, make_scene
from goalgrasp_data.synth.render import Light, NoiseModel, render_scene
from goalgrasp_data.synth.runner import run_synth
from goalgrasp_data.synth.templates import N_VARIANTS, template

QUIET = NoiseModel(enabled=False)


def table_mesh():
    t = trimesh.creation.box(extents=[2.0, 2.0, 0.03])
    t.apply_translation([0, 0, -0.015])
    return t.vertices, t.faces


def render(cam_pose, objects, noise=QUIET, seed=0):
    cfg = SynthConfig()
    cam = cfg.camera(cam_pose)
    return cam, render_scene(cam, cam_pose, table_mesh(), objects, np.full((max(len(objects), 1), 3), 0.5),
                             np.array([0.6, 0.5, 0.4]), Light(np.array([0.3, 0.2, 0.9])), noise,
                             np.random.default_rng(seed))


def test_plane_at_known_distance_renders_exact_depth():
    # camera 0.7 m straight above the table (a slight tilt keeps look_at well defined)
    pose = look_at_cam([0, 0.0, 0.7], [0, 1e-9, 0], up=(0, 1, 0))
    _, out = render(pose, [])
    assert np.all(out.depth > 0)
    np.testing.assert_allclose(out.depth, 0.7, atol=2e-7)         # float32 ray casting
    np.testing.assert_array_equal(out.depth, out.depth_clean)
    assert np.all(out.mask == 0)


def test_noise_model_statistics():
    pose = look_at_cam([0, 0.0, 0.7], [0, 1e-9, 0], up=(0, 1, 0))
    _, out = render(pose, [], noise=NoiseModel(dropout_prob=0.0, rgb_sigma=0.0))
    ok = out.depth > 0
    err = (out.depth - out.depth_clean)[ok]
    # Nguyen et al. 2012 axial model at z = 0.7, near-normal incidence: ~1.37 mm
    expected = 0.0012 + 0.0019 * (0.7 - 0.4) ** 2
    assert err.std() == pytest.approx(expected, rel=0.1)
    assert abs(err.mean()) < 1e-4
    assert ok.mean() > 0.99


def test_fully_hidden_object_has_zero_visible_fraction():
    pose = look_at_cam([0.0, -0.6, 0.25], [0, 0, 0.05])
    wall = trimesh.creation.box(extents=[0.4, 0.05, 0.4])
    wall.apply_translation([0, 0, 0.2])
    hidden = trimesh.creation.box(extents=[0.03, 0.03, 0.03])
    hidden.apply_translation([0, 0.15, 0.015])
    _, out = render(pose, [(wall.vertices, wall.faces), (hidden.vertices, hidden.faces)])
    assert out.visible_px[1] == 0 and out.amodal_px[1] > 50
    assert out.visible_px[0] == out.amodal_px[0] > 0


def all_scenes(scenes):
    return [s for group in scenes.values() for s in group]


def test_mask_points_lie_in_ground_truth_boxes(scenes):
    for scene, _ in all_scenes(scenes):
        cam = scene.camera
        for o in scene.gt.objects:
            sel = scene.instance_mask == o.object_id
            pts, _ = backproject(scene.depth, cam.K, mask=sel)
            if len(pts) < 20:
                continue
            pts_t = transform_points(cam.table_from_cam, pts)
            b = o.box_table
            exact_in = points_in_boxes(pts_t, [b.center], [b.size], [b.R], margin=0.012)[:, 0]
            # noisy depth (sigma ~1-3 mm) plus missing edges: all but a sliver within 12 mm
            assert exact_in.mean() > 0.99, (scene.name, o.category, exact_in.mean())


def test_clean_depth_points_inside_boxes(catalogue):
    cfg = SynthConfig(noise=QUIET)
    scene, _ = make_scene(catalogue, cfg, seed=5, index=2, mix="multi")
    for o in scene.gt.objects:
        pts, _ = backproject(scene.depth, scene.camera.K, mask=scene.instance_mask == o.object_id)
        pts_t = transform_points(scene.camera.table_from_cam, pts)
        b = o.box_table
        assert points_in_boxes(pts_t, [b.center], [b.size], [b.R], margin=1e-4).all()


def test_objects_rest_on_table_without_interpenetration(scenes):
    for scene, meshes in all_scenes(scenes):
        objs = scene.gt.objects
        for o in objs:
            m = meshes[o.mesh]
            v = transform_points(o.table_from_obj, m.vertices)
            assert v[:, 2].min() == pytest.approx(0.0, abs=1e-9)          # touches the table
            assert o.box_table.center[2] == pytest.approx(o.box_table.size[2] / 2)
            assert points_in_boxes(v, [o.box_table.center], [o.box_table.size], [o.box_table.R],
                                   margin=1e-9).all()                    # amodal box holds the mesh
            assert abs(o.box_table.R[2, 2] - 1) < 1e-12                  # yaw-only
            assert o.box_table.size[0] >= o.box_table.size[1]
        if len(objs) > 1:
            c = np.stack([o.box_table.center for o in objs])
            s = np.stack([o.box_table.size for o in objs])
            R = np.stack([o.box_table.R for o in objs])
            M = box_iou_3d((c, s, R), (c, s, R))
            assert np.allclose(M - np.diag(np.diag(M)), 0)               # boxes never overlap


def test_scene_types(scenes):
    for scene, _ in scenes["single"]:
        assert len(scene.gt.objects) == 1 and scene.gt.objects[0].visible_fraction > 0.97
    for scene, _ in scenes["multi"]:
        assert 2 <= len(scene.gt.objects) <= 8
    for scene, _ in scenes["occluded"]:
        tgt = scene.gt.by_id(scene.gt.target_id)
        assert 0.3 <= tgt.visible_fraction <= 0.7, tgt.visible_fraction
        assert tgt.amodal_px > tgt.visible_px > 0


def test_every_scene_object_is_in_view_and_visible_counts_match_mask(scenes):
    for scene, _ in all_scenes(scenes):
        for o in scene.gt.objects:
            assert o.visible_px == int((scene.instance_mask == o.object_id).sum())
            assert o.amodal_px >= o.visible_px


def test_deterministic(catalogue):
    cfg = SynthConfig()
    a, _ = make_scene(catalogue, cfg, seed=3, index=7)
    b, _ = make_scene(catalogue, cfg, seed=3, index=7)
    c, _ = make_scene(catalogue, cfg, seed=3, index=8)
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(a.depth, b.depth)
    np.testing.assert_array_equal(a.instance_mask, b.instance_mask)
    assert not np.array_equal(a.depth, c.depth)


def test_categories_resemble_their_objects(catalogue):
    import open3d as o3d

    assert len(catalogue.names()) == 15
    classes = {catalogue[n].shape_class for n in catalogue.names()}
    assert classes == set(ShapeClass)

    def first_hit_down(mesh, xy):
        rs = o3d.t.geometry.RaycastingScene()
        rs.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                         o3d.core.Tensor(mesh.faces.astype(np.uint32)))
        top = mesh.bounds[1, 2] + 0.1
        t = rs.cast_rays(o3d.core.Tensor(np.array([[xy[0], xy[1], top, 0, 0, -1]], np.float32)))["t_hit"].numpy()[0]
        return top - t

    for name in catalogue.names():
        tpl = template(catalogue[name], 0)
        assert tpl.mesh.is_watertight, name
        np.testing.assert_allclose(tpl.rest_probs.sum(), 1.0)
    mug = template(catalogue["mug"], 0).mesh
    axis_x = mug.bounds[0, 0] + 0.5 * mug.extents[1]                      # the body's axis (handle at +x)
    assert first_hit_down(mug, (axis_x, 0.0)) < mug.bounds[0, 2] + 0.02    # cavity: ray reaches the bottom
    assert mug.extents[0] > mug.extents[1] + 0.02                          # handle sticks out
    bowl = template(catalogue["bowl"], 0).mesh
    assert first_hit_down(bowl, (0.0, 0.0)) < bowl.bounds[0, 2] + 0.02     # a shell, not a solid
    tape = template(catalogue["tape"], 0).mesh
    assert not np.isfinite(first_hit_down(tape, (0.0, 0.0)))                 # a ring: the centre is empty
    banana = template(catalogue["banana"], 0).mesh
    e = np.sort(banana.extents)
    assert e[1] > 1.5 * e[0]                                               # curved: bends out of line
    for v in range(N_VARIANTS):                                            # upright classes stand up
        assert np.all(template(catalogue["mug"], v).rest_from_obj[:, 2, 2] > 0.98)


def test_run_synth_resumes_and_equals_uninterrupted(tmp_path):
    full = tmp_path / "full"
    part = tmp_path / "part"
    run_synth(full, 3, seed=4, progress=False)
    r1 = run_synth(part, 3, seed=4, progress=False, limit=1)
    assert r1.written == [0]
    (part / ".scene_000001.partial-deadbeef").mkdir()                    # a crash left this
    r2 = run_synth(part, 3, seed=4, progress=False)
    assert r2.written == [1, 2] and r2.skipped == [0]
    assert not list(part.glob(".*partial*"))
    for i in range(3):
        a, b = read_capture(full / f"scene_{i:06d}"), read_capture(part / f"scene_{i:06d}")
        np.testing.assert_array_equal(a.rgb, b.rgb)
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_array_equal(a.instance_mask, b.instance_mask)
        assert (full / f"scene_{i:06d}" / "gt.json").read_text() == (part / f"scene_{i:06d}" / "gt.json").read_text()
    r3 = run_synth(part, 3, seed=4, progress=False)
    assert r3.written == [] and r3.skipped == [0, 1, 2]
    with pytest.raises(ConfigError, match="seed"):
        run_synth(part, 3, seed=5, progress=False)


def test_cli(tmp_path):
    runner = CliRunner()
    res = runner.invoke(main, ["--help"])
    assert res.exit_code == 0 and "synth" in res.output
    res = runner.invoke(main, ["synth", "--help"])
    assert res.exit_code == 0 and "gg-data synth --out" in res.output
    out = tmp_path / "s"
    res = runner.invoke(main, ["synth", "--out", str(out), "--scenes", "2", "--seed", "1", "--quiet",
                               "--mix", "single=1"])
    assert res.exit_code == 0, res.output
    assert "wrote 2 scenes" in res.output
    res = runner.invoke(main, ["synth", "--out", str(out), "--scenes", "2", "--seed", "1", "--quiet",
                               "--mix", "single=1"])
    assert "nothing to do" in res.output
    res = runner.invoke(main, ["info-scenes", str(out), "--json"])
    info = json.loads(res.output)
    assert info["scenes"] == 2 and info["per_mix"] == {"single": 2}
    res = runner.invoke(main, ["synth", "--out", str(out), "--scenes", "2", "--mix", "crowded=1"])
    assert res.exit_code == 2 and "unknown scene type 'crowded'" in res.output


def test_table_estimated_from_a_rendered_scene_matches_truth(scenes):
    from goalgrasp_data.geometry import estimate_table_from_cam

    scene, _ = scenes["multi"][0]
    pts, _ = backproject(scene.depth, scene.camera.K, stride=2)
    est = estimate_table_from_cam(pts, np.random.default_rng(0))
    true_up = scene.camera.table_from_cam[2, :3]                  # table z in cam coordinates
    assert np.degrees(np.arccos(np.clip(est[2, :3] @ true_up, -1, 1))) < 1.0
    # the estimated table frame puts table points at z ~ 0, like the true one
    on_table = (scene.instance_mask == 0) & (scene.depth > 0)
    p, _ = backproject(scene.depth, scene.camera.K, mask=on_table, stride=4)
    assert np.abs(np.median(transform_points(est, p)[:, 2])) < 2e-3
