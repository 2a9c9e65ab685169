"""The synthetic renderer's opt-in camera poses (straight down, rolled 180 deg, steep) and bin
scenes (a tray whose walls are rendered, not objects), and the table plane fitted right on all of
them. The default pose and scene kinds draw what they always drew."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from goalgrasp_data.geometry.box3d import box_corners
from goalgrasp_data.geometry.pointcloud import backproject
from goalgrasp_data.geometry.transforms import rot_z, transform_points
from goalgrasp_data.scene.capture_io import read_capture
from goalgrasp_data.scene.points import table_from_cam_of
from goalgrasp_data.synth.compose import SynthConfig, make_scene

GG = [str(Path(sys.executable).with_name("gg-data"))]


def _fit_angle(scene) -> tuple[float, np.ndarray]:
    """Angle (degrees) of the plane fitted from depth alone against the true table normal."""
    from dataclasses import replace

    blind = replace(scene, camera=scene.camera.with_table(None))
    T = table_from_cam_of(blind)
    true = scene.camera.table_from_cam
    return float(np.rad2deg(np.arccos(np.clip(T[2, :3] @ true[2, :3], -1, 1)))), T


def _openblas_core() -> str | None:
    """The kernel family OpenBLAS picked for this CPU (``Haswell``, ``SkylakeX``, ...), or None."""
    import ctypes
    import glob
    import os

    for lib in glob.glob(os.path.join(os.path.dirname(np.__file__), "..", "numpy.libs", "*openblas*")):
        for fn in ("scipy_openblas_get_corename64_", "openblas_get_corename64_", "openblas_get_corename"):
            f = getattr(ctypes.CDLL(lib), fn, None)
            if f is not None:
                f.restype = ctypes.c_char_p
                return f().decode()
    return None


def test_default_scenes_are_what_they_were(catalogue):
    # seed 0, scenes 0 and 5 as drawn before the new poses and the bin kind existed. Scene 0's
    # objects after the bowl depend on the last bits of the templates' stable poses (trimesh's
    # matrix products go through OpenBLAS, whose kernels round differently per CPU family: a
    # banana fits beside the bowl or does not); recorded with OpenBLAS's Haswell kernels and on
    # the machine this test was written on (AVX-512)
    scene0 = (["small_cylinder", "tape", "bowl", "small_box"] if _openblas_core() == "Haswell"
              else ["small_cylinder", "tape", "bowl", "banana", "jar"])
    want = {0: ("multi", scene0, [0.418274766, 0.043593059, 0.438983064]),
            5: ("multi", ["mug", "large_box", "screw", "small_cylinder", "small_cylinder", "jar", "small_cylinder"],
                [-0.263669874, 0.284686013, 0.605422449])}
    for i, (mix, cats, eye) in want.items():
        scene, _ = make_scene(catalogue, SynthConfig(), 0, i)
        assert scene.gt.mix == mix and [o.category for o in scene.gt.objects] == cats
        assert np.allclose(scene.camera.table_from_cam[:3, 3], eye, atol=1e-8)
        assert "bin" not in scene.gt.extra
    a, _ = make_scene(catalogue, SynthConfig(camera_pose="stand"), 0, 5)
    assert np.array_equal(a.depth, scene.depth) and np.array_equal(a.rgb, scene.rgb)


@pytest.mark.parametrize("pose", ["down", "rolled", "steep"])
def test_camera_poses_and_the_plane_fit(catalogue, pose):
    scene, _ = make_scene(catalogue, SynthConfig(camera_pose=pose, mix=(("multi", 1.0),)), 3, 0)
    T = scene.camera.table_from_cam
    axis, img_down = T[:3, 2], T[:3, 1]                # optical axis, image's y, in the table frame
    el = np.rad2deg(np.arcsin(-axis[2]))
    if pose == "down":
        assert el == pytest.approx(90.0, abs=1e-6)
    elif pose == "steep":
        assert 75.0 <= el <= 89.0
    else:                                              # rolled: the image's down points up the scene
        assert 45.0 <= el <= 75.0 and img_down[2] > 0.2
    assert T[2, 3] > 0.3 and len(scene.gt.objects) >= 2 and (scene.instance_mask > 0).mean() > 0.01
    ang, T_fit = _fit_angle(scene)
    assert ang < 2.0
    assert T_fit[2, 3] == pytest.approx(T[2, 3], abs=0.01)


@pytest.mark.parametrize("pose", ["stand", "down", "steep"])
def test_bin_scenes_have_walls_and_the_floor_is_the_table(catalogue, pose):
    cfg = SynthConfig(camera_pose=pose, mix=(("bin", 1.0),))
    scene, meshes = make_scene(catalogue, cfg, 4, 1)
    b = scene.gt.extra["bin"]
    assert scene.gt.mix == "bin" and len(meshes) == len(scene.gt.objects) >= 1
    assert cfg.bin_wall_height_m[0] <= b["wall_height_m"] <= cfg.bin_wall_height_m[1]
    # every object stands inside the walls
    for o in scene.gt.objects:
        c = box_corners(o.box_table.center[None], o.box_table.size[None], o.box_table.R[None])[0][:, :2]
        local = c @ rot_z(b["yaw_rad"])[:2, :2]
        assert np.all(np.abs(local) <= 0.5 * np.asarray(b["inner_m"]))
    # the walls are in the depth image but not in the mask: background pixels standing above the table
    pts, pix = backproject(scene.depth, scene.camera.K)
    h = transform_points(scene.camera.table_from_cam, pts)[:, 2]
    bg = scene.instance_mask[pix[:, 1], pix[:, 0]] == 0
    walls = bg & (h > 0.02) & (h < b["wall_height_m"] + 0.01)
    assert walls.sum() > 500
    above = bg & (h > b["wall_height_m"] + 0.02)             # nothing else stands there (noise tails aside)
    assert above.sum() < 1e-3 * bg.sum(), (above.sum(), np.sort(h[above])[-5:])
    ang, T_fit = _fit_angle(scene)
    assert ang < 2.0 and T_fit[2, 3] == pytest.approx(scene.camera.table_from_cam[2, 3], abs=0.01)


def test_synth_cli_camera_and_bin(tmp_path):
    out = tmp_path / "bins"
    res = subprocess.run(GG + ["synth", "--out", str(out), "--scenes", "1", "--mix", "bin=1", "--camera", "down",
                               "--quiet"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    cam = json.loads((out / "scene_000000" / "camera.json").read_text())
    assert np.asarray(cam["table_from_cam"])[2, 2] == pytest.approx(-1.0)   # looking straight down
    assert json.loads((out / "synth.json").read_text())["camera"] == "down"
    scene = read_capture(out / "scene_000000")            # the capture schemas know bins
    assert scene.gt.mix == "bin" and "bin" in scene.gt.extra
    res = subprocess.run(GG + ["synth", "--out", str(out), "--scenes", "1", "--mix", "bin=1", "--quiet"],
                         capture_output=True, text=True)
    assert res.returncode == 2 and "camera" in res.stderr
    res = subprocess.run(GG + ["synth", "--out", str(tmp_path / "x"), "--scenes", "1", "--camera", "sideways"],
                         capture_output=True, text=True)
    assert res.returncode == 2 and "sideways" in res.stderr


def test_pipeline_source_names_the_camera_and_the_bin(tmp_path):
    from goalgrasp_data.dataset.pipeline import pipeline_from_dict
    from goalgrasp_data.errors import ConfigError
    from goalgrasp_data.synth.source import synth_config_of

    raw = {"schema_version": "1.0", "name": "bins", "seed": 0, "source": {"kind": "synth", "scenes": 2, "mix": {"bin": 1.0}, "camera": "down"},
           "boxes": "gt"}
    p = pipeline_from_dict(raw, tmp_path)
    cfg = synth_config_of(p.raw["source"])
    assert cfg.camera_pose == "down" and cfg.mix == (("bin", 1.0),)
    assert synth_config_of({"kind": "synth", "scenes": 1}).camera_pose == "stand"
    with pytest.raises(ConfigError, match="camera"):
        pipeline_from_dict(dict(raw, source=dict(raw["source"], camera="sideways")), tmp_path)
