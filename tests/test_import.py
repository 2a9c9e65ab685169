"""`gg-data import`: each foreign layout, written here as small files in that layout, becomes a
capture folder of ours; every bad input exits 2 naming the file."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from goalgrasp_data.scene.capture_io import read_capture, write_capture
from tests.test_foreign_io import (CAM0_FROM_CAM1, H, K_TRUE, TABLE_FROM_CAM0, W, _label, _plane_mm, _rgb,
                                   _write_rgb, make_azure, make_graspnet)

BIN = Path(sys.executable).parent


def gg(*args):
    return subprocess.run([str(BIN / "gg-data"), "import", *map(str, args)], capture_output=True, text=True)


def ok(*args) -> dict:
    r = gg(*args, "--json")
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def bad(path, *args, match: str = ""):
    r = gg(*args)
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert str(path) in r.stderr, r.stderr
    assert match in r.stderr, r.stderr
    return r


def _generic(tmp_path, depth: np.ndarray, ext: str = ".npy", K=K_TRUE, kfmt: str = "npy"):
    d = tmp_path / "in"
    d.mkdir(exist_ok=True)
    _write_rgb(d / "rgb.png", _rgb(0))
    dp = d / f"depth{ext}"
    if ext == ".npy":
        np.save(dp, depth)
    else:
        assert cv2.imwrite(str(dp), depth)
    if kfmt == "npy":
        kp = d / "camK.npy"
        np.save(kp, np.asarray(K))
    else:
        kp = d / "intrinsics.json"
        kp.write_text(json.dumps(kfmt))
    return d / "rgb.png", dp, kp


# ------------------------------------------------------------------------------------------------
def test_graspnet_view_with_and_without_label(tmp_path):
    scene = make_graspnet(tmp_path)
    s = ok(scene, "--from", "graspnet", "--view", 1, "--out", tmp_path / "gn1")
    assert s["instance_mask"] and s["table_from_cam"] and s["width"] == W
    cap = read_capture(tmp_path / "gn1")
    raw = cv2.imread(str(scene / "kinect" / "depth" / "0001.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_allclose(cap.depth, raw / 1000.0, atol=1e-6)
    np.testing.assert_array_equal(cap.instance_mask, _label())
    np.testing.assert_allclose(cap.camera.table_from_cam, TABLE_FROM_CAM0 @ CAM0_FROM_CAM1, atol=1e-6)
    np.testing.assert_array_equal(cap.rgb, _rgb(1))
    # GraspNet's own example view: no label/ folder at all
    import shutil

    shutil.rmtree(scene / "kinect" / "label")
    s = ok(scene, "--from", "graspnet", "--out", tmp_path / "gn0")
    assert not s["instance_mask"] and not (tmp_path / "gn0" / "mask.png").exists()
    bad(scene / "kinect" / "rgb" / "0005.png", scene, "--from", "graspnet", "--view", 5, "--out", tmp_path / "gn5", match="not found")
    assert not (tmp_path / "gn5").exists()


def test_azure_kinect_frame_by_name_and_index(tmp_path):
    folder = make_azure(tmp_path, n_frames=3)
    ok(folder, "--from", "azure-kinect", "--frame", "00002", "--out", tmp_path / "a2")
    ok(folder, "--from", "azure-kinect", "--frame", "1", "--out", tmp_path / "a1")
    for name, i in (("a2", 2), ("a1", 1)):
        cap = read_capture(tmp_path / name)
        np.testing.assert_allclose(cap.depth, _plane_mm(i) / 1000.0, atol=1e-6)
        np.testing.assert_allclose(cap.camera.K, K_TRUE)
        assert cap.camera.table_from_cam is None
    (folder / "depth" / "00000.png").unlink()
    bad(folder / "depth" / "00000.png", folder, "--from", "azure-kinect", "--out", tmp_path / "a0", match="missing")


@pytest.mark.parametrize("kind", ["uint16-png", "uint16-npy", "float32-npy", "float32-tiff", "float64-npy-nan"])
def test_generic_depth_kinds(tmp_path, kind):
    mm = _plane_mm(0)
    m = mm / 1000.0
    depth, ext = {"uint16-png": (mm, ".png"), "uint16-npy": (mm, ".npy"),
                  "float32-npy": (m.astype(np.float32), ".npy"), "float32-tiff": (m.astype(np.float32), ".tiff"),
                  "float64-npy-nan": (np.where(np.arange(W)[None] < 3, np.nan, m), ".npy")}[kind]
    rgb, dp, kp = _generic(tmp_path, depth, ext)
    s = ok(rgb, "--from", "generic", "--depth", dp, "--intrinsics", kp, "--out", tmp_path / "cap")
    cap = read_capture(tmp_path / "cap")
    want = np.where(np.isnan(depth), 0, m) if kind.endswith("nan") else m
    np.testing.assert_allclose(cap.depth, want, atol=5e-4)            # stored in whole mm
    assert s["depth_scale"] == 1000.0 and cap.camera.depth_scale == 1000.0
    if kind.endswith("nan"):
        assert (cap.depth[:, :3] == 0).all()                       # NaN = no reading


@pytest.mark.parametrize("kfmt", [
    {"K": K_TRUE.tolist(), "width": W, "height": H},
    {"fx": 50.0, "fy": 51.0, "cx": 31.5, "cy": 23.5},
    {"width": W, "height": H, "intrinsic_matrix": K_TRUE.flatten(order="F").tolist()},   # Open3D
])
def test_generic_intrinsics_json_forms(tmp_path, kfmt):
    rgb, dp, kp = _generic(tmp_path, _plane_mm(0), ".png", kfmt=kfmt)
    ok(rgb, "--from", "generic", "--depth", dp, "--intrinsics", kp, "--out", tmp_path / "cap")
    np.testing.assert_allclose(read_capture(tmp_path / "cap").camera.K, K_TRUE)


def test_ours_is_verified_and_copied(tmp_path, catalogue):
    from goalgrasp_data.synth.compose import SynthConfig, make_scene

    scene, meshes = make_scene(catalogue, SynthConfig(), seed=8, index=0, mix="single")
    src = tmp_path / "src"
    write_capture(scene, src, meshes=meshes)
    (src / "labels.json").write_text("{}")
    s = ok(src, "--from", "ours", "--out", tmp_path / "copy")
    assert s["gt"] and s["table_from_cam"]
    for f in src.rglob("*"):
        if f.is_file():
            assert (tmp_path / "copy" / f.relative_to(src)).read_bytes() == f.read_bytes()
    # an existing --out that is not an unchanged import is refused; --overwrite replaces it
    (tmp_path / "copy" / "notes.txt").write_text("mine")
    bad(tmp_path / "copy", src, "--from", "ours", "--out", tmp_path / "copy", match="--overwrite")
    ok(src, "--from", "ours", "--out", tmp_path / "copy", "--overwrite")
    (src / "camera.json").write_text("{\"schema_version\": \"1.0.0\"}")
    bad(src / "camera.json", src, "--from", "ours", "--out", tmp_path / "copy2", match="schema")
    assert not (tmp_path / "copy2").exists()
    assert not list(tmp_path.glob(".copy2*"))                     # no partial folder left


def test_generic_bad_inputs_name_the_file(tmp_path):
    mm = _plane_mm(0)
    rgb, dp, kp = _generic(tmp_path, mm, ".png")
    out = tmp_path / "cap"
    base = (rgb, "--from", "generic", "--out", out)
    # missing depth
    bad(tmp_path / "in" / "nope.png", *base, "--depth", tmp_path / "in" / "nope.png", "--intrinsics", kp,
        match="missing")
    # wrong shape: depth of another size than the colour image
    np.save(tmp_path / "in" / "small.npy", mm[:-8])
    bad(tmp_path / "in" / "small.npy", *base, "--depth", tmp_path / "in" / "small.npy", "--intrinsics", kp,
        match="register depth")
    # three-channel depth
    np.save(tmp_path / "in" / "rgbdepth.npy", np.dstack([mm] * 3))
    bad(tmp_path / "in" / "rgbdepth.npy", *base, "--depth", tmp_path / "in" / "rgbdepth.npy", "--intrinsics", kp,
        match="single-channel")
    # 8-bit depth (a visualisation)
    assert cv2.imwrite(str(tmp_path / "in" / "vis.png"), (mm // 8).astype(np.uint8))
    bad(tmp_path / "in" / "vis.png", *base, "--depth", tmp_path / "in" / "vis.png", "--intrinsics", kp,
        match="8-bit")
    # NaN intrinsics
    K = K_TRUE.copy()
    K[0, 0] = np.nan
    np.save(tmp_path / "in" / "nanK.npy", K)
    bad(tmp_path / "in" / "nanK.npy", *base, "--depth", dp, "--intrinsics", tmp_path / "in" / "nanK.npy",
        match="NaN")
    (tmp_path / "in" / "nanK.json").write_text('{"fx": NaN, "fy": 51, "cx": 31.5, "cy": 23.5}')
    bad(tmp_path / "in" / "nanK.json", *base, "--depth", dp, "--intrinsics", tmp_path / "in" / "nanK.json")
    # intrinsics for another resolution
    (tmp_path / "in" / "k1280.json").write_text(json.dumps({"K": K_TRUE.tolist(), "width": 1280, "height": 720}))
    bad(tmp_path / "in" / "k1280.json", *base, "--depth", dp, "--intrinsics", tmp_path / "in" / "k1280.json",
        match="another resolution")
    # a 3x3 that is not a pinhole matrix (transposed)
    np.save(tmp_path / "in" / "KT.npy", K_TRUE.T)
    bad(tmp_path / "in" / "KT.npy", *base, "--depth", dp, "--intrinsics", tmp_path / "in" / "KT.npy",
        match="transpose")
    # depth in the wrong unit: float millimetres read as metres, uint16 metres*1 read as mm
    np.save(tmp_path / "in" / "mm_float.npy", mm.astype(np.float32))
    r = bad(tmp_path / "in" / "mm_float.npy", *base, "--depth", tmp_path / "in" / "mm_float.npy", "--intrinsics",
            kp, match="another unit")
    assert "--depth-scale 1000" in r.stderr
    # ... and with the scale it suggests, it imports
    ok(*base, "--depth", tmp_path / "in" / "mm_float.npy", "--intrinsics", kp, "--depth-scale", 1000)
    np.testing.assert_allclose(read_capture(out).depth, mm / 1000.0, atol=1e-6)
    np.save(tmp_path / "in" / "dm.npy", (mm // 100).astype(np.uint16))      # decimetres as uint16
    bad(tmp_path / "in" / "dm.npy", *base, "--overwrite", "--depth", tmp_path / "in" / "dm.npy", "--intrinsics", kp,
        match="another unit")
    # no depth at all
    np.save(tmp_path / "in" / "zero.npy", np.zeros((H, W), np.float32))
    bad(tmp_path / "in" / "zero.npy", *base, "--overwrite", "--depth", tmp_path / "in" / "zero.npy",
        "--intrinsics", kp, match="zero everywhere")
    # EXR where OpenCV has no codec: a clear message (or it reads, where it has one)
    (tmp_path / "in" / "d.exr").write_bytes(b"v/1\x01not really")
    bad(tmp_path / "in" / "d.exr", *base, "--overwrite", "--depth", tmp_path / "in" / "d.exr", "--intrinsics", kp)
    # an option of another layout is refused, not ignored
    r = gg(*base, "--depth", dp, "--intrinsics", kp, "--view", 3)
    assert r.returncode == 2 and "--view is not read with --from generic" in r.stderr
    r = gg(rgb, "--from", "generic", "--out", tmp_path / "x")
    assert r.returncode == 2 and "--depth" in r.stderr
