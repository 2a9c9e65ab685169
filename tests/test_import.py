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
                                   _table_depth_mm, _workspace_mask, _write_png, _write_rgb, make_azure, make_graspnet,
                                   make_graspnet_example)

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


def cli(*args):
    """The real command in this process (click's runner): exit code, stdout, stderr."""
    from click.testing import CliRunner

    from goalgrasp_data.cli import main

    r = CliRunner().invoke(main, ["import", *map(str, args)])
    assert r.exception is None or isinstance(r.exception, SystemExit), r.exc_info
    return r.exit_code, r.stdout, r.stderr


def cli_bad(path, *args, match: str = ""):
    code, out, err = cli(*args)
    assert code == 2, (code, out, err)
    assert str(path) in err and match in err, err
    assert "Traceback" not in err
    return err


# ------------------------------------------------------------------------------------------------
# graspnet-baseline's example folder (four files; built from our data: see make_graspnet_example)

def test_graspnet_baseline_example_folder(tmp_path):
    folder = make_graspnet_example(tmp_path)
    s = ok(folder, "--from", "graspnet", "--out", tmp_path / "ex")
    assert s["width"] == W and s["depth_scale"] == 1000.0 and not s["instance_mask"]
    assert s["workspace_mask"] == str(folder / "workspace_mask.png")
    cap = read_capture(tmp_path / "ex")
    np.testing.assert_allclose(cap.camera.K, K_TRUE)
    np.testing.assert_allclose(cap.depth, _table_depth_mm(TABLE_FROM_CAM0, 1000.0) / 1000.0, atol=1e-6)
    np.testing.assert_array_equal(cap.workspace.mask, _workspace_mask())       # the capture's own workspace now
    assert (tmp_path / "ex" / "workspace_mask.png").is_file()
    # it is one view: the view options of a GraspNet-1Billion scene are refused, not ignored
    cli_bad(folder, folder, "--from", "graspnet", "--view", 3, "--out", tmp_path / "v3", match="drop them")
    (folder / "meta.mat").unlink()
    err = cli_bad(folder / "meta.mat", folder, "--from", "graspnet", "--out", tmp_path / "nometa", match="is missing")
    assert "files: color.png, depth.png, workspace_mask.png" in err
    # a folder of neither layout says what it holds and which layouts --from graspnet reads
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("x")
    err = cli_bad(other / "kinect", other, "--from", "graspnet", "--out", tmp_path / "o", match="files: notes.txt")
    assert "example folder (color.png, depth.png, meta.mat" in err
    assert not any((tmp_path / n).exists() for n in ("v3", "nometa", "o"))


# ------------------------------------------------------------------------------------------------
# --mask and --workspace-mask, on every --from

def _ids() -> np.ndarray:
    m = np.zeros((H, W), np.uint16)
    m[10:30, 5:25] = 2
    m[12:44, 30:60] = 7
    return m


def test_masks_given_on_every_kind(tmp_path, catalogue):
    from goalgrasp_data.synth.compose import SynthConfig, make_scene

    _write_png(tmp_path / "ids.png", _ids())
    np.save(tmp_path / "ids.npy", _ids().astype(np.int32))
    ws = np.zeros((H, W), np.uint8)
    ws[4:44, 4:60] = 255
    _write_png(tmp_path / "ws.png", ws)
    rgb, dp, kp = _generic(tmp_path, _plane_mm(0), ".png")
    srcs = {"generic": (rgb, "--depth", dp, "--intrinsics", kp), "azure-kinect": (make_azure(tmp_path, 1),),
            "graspnet": (make_graspnet(tmp_path, n_views=1),), "graspnet-example": (make_graspnet_example(tmp_path),)}
    for kind, src in srcs.items():
        for mask in ("ids.png", "ids.npy"):
            out = tmp_path / f"{kind}-{mask}"
            code, stdout, err = cli(*src, "--from", kind.removesuffix("-example"), "--mask", tmp_path / mask,
                                    "--workspace-mask", tmp_path / "ws.png", "--out", out, "--json")
            assert code == 0, err
            assert json.loads(stdout)["workspace_mask"] == str(tmp_path / "ws.png")
            cap = read_capture(out)
            np.testing.assert_array_equal(cap.instance_mask, _ids())       # replaces GraspNet's label image
            np.testing.assert_array_equal(cap.workspace.mask, ws > 0)      # replaces the example's own mask
    # ours: the copy gets them; a workspace.json that named another mask now names this one, box kept
    scene, meshes = make_scene(catalogue, SynthConfig(), seed=8, index=0, mix="multi")
    src = tmp_path / "ours"
    write_capture(scene, src, meshes=meshes)
    assert len(np.unique(scene.instance_mask)) > 2
    size = (scene.camera.width, scene.camera.height)
    big_ws = np.zeros(size[::-1], np.uint8)
    big_ws[50:-50, 60:-60] = 255
    _write_png(tmp_path / "big_ws.png", big_ws)
    _write_png(src / "old_mask.png", np.full(size[::-1], 255, np.uint8))
    (src / "workspace.json").write_text(json.dumps({"schema_version": "1.0.0", "mask": "old_mask.png",
                                                    "box_table": {"min": [-0.3, -0.3, None], "max": [0.3, 0.3, None]}}))
    ids = np.asarray(scene.instance_mask, np.uint16)
    ids[ids == ids.max()] = 0                                              # a mask of our own: one object less
    _write_png(tmp_path / "big_ids.png", ids)
    code, _, err = cli(src, "--from", "ours", "--mask", tmp_path / "big_ids.png", "--workspace-mask",
                       tmp_path / "big_ws.png", "--out", tmp_path / "ours-copy")
    assert code == 0, err
    cap = read_capture(tmp_path / "ours-copy")
    np.testing.assert_array_equal(cap.instance_mask, ids)
    np.testing.assert_array_equal(cap.workspace.mask, big_ws > 0)
    assert cap.workspace.has_box and json.loads((tmp_path / "ours-copy" / "workspace.json").read_text())["mask"] \
        == "workspace_mask.png"
    assert (src / "old_mask.png").read_bytes() == (tmp_path / "ours-copy" / "old_mask.png").read_bytes()
    # an id the capture's gt.json has no object for is refused
    ids[0, 0] = 999
    _write_png(tmp_path / "big_ids.png", ids)
    cli_bad(tmp_path / "big_ids.png", src, "--from", "ours", "--mask", tmp_path / "big_ids.png",
            "--out", tmp_path / "ours-bad", match="999")
    assert not (tmp_path / "ours-bad").exists()


def test_bad_masks_name_the_file_and_write_nothing(tmp_path):
    rgb, dp, kp = _generic(tmp_path, _plane_mm(0), ".png")
    base = (rgb, "--from", "generic", "--depth", dp, "--intrinsics", kp, "--out", tmp_path / "cap")
    _write_png(tmp_path / "small.png", _ids()[:, :-8])
    _write_png(tmp_path / "colour.png", np.dstack([_ids().astype(np.uint8)] * 3))
    _write_png(tmp_path / "zero.png", np.zeros((H, W), np.uint8))
    _write_png(tmp_path / "ws_small.png", np.full((H - 2, W), 255, np.uint8))
    cli_bad(tmp_path / "small.png", *base, "--mask", tmp_path / "small.png", match=f"is {W - 8}x{H} but the colour")
    cli_bad(tmp_path / "colour.png", *base, "--mask", tmp_path / "colour.png", match="colour image")
    cli_bad(tmp_path / "zero.png", *base, "--mask", tmp_path / "zero.png", match="zero everywhere")
    cli_bad(tmp_path / "nope.png", *base, "--mask", tmp_path / "nope.png", match="missing")
    cli_bad(tmp_path / "ws_small.png", *base, "--workspace-mask", tmp_path / "ws_small.png", match=f"{W}x{H - 2}")
    cli_bad(tmp_path / "zero.png", *base, "--workspace-mask", tmp_path / "zero.png", match="zero everywhere")
    assert not (tmp_path / "cap").exists() and not list(tmp_path.glob(".cap*"))
    # a mask is an input: --out over it is refused, --overwrite or not
    cli_bad(tmp_path / "in", *base[:-2], "--mask", tmp_path / "in" / "m.png", "--out", tmp_path / "in", "--overwrite",
            match="holds the input")


# ------------------------------------------------------------------------------------------------
# depth units: the intrinsics file's depth_scale, --depth-scale, uint16 kept as it is

def _depth_in(scale: float, saturated: bool = True) -> np.ndarray:
    """uint16 depth of a plane 0.60-0.69 m in 1/scale m, every unit used (not multiples of 10),
    one pixel at 65535 (a sensor's 'too far' value)."""
    m = 0.60 + 0.002 * np.arange(H)[:, None] + 0.0001 * (np.arange(W)[None] % 7)
    d = np.rint(np.broadcast_to(m, (H, W)) * scale).astype(np.uint16)
    if saturated:
        d[0, 0] = 65535
    return d


@pytest.mark.parametrize("scale", [10000.0, 5000.0, 4000.0, 1000.0, 999.5])
def test_uint16_depth_in_any_scale_is_kept_as_it_is(tmp_path, scale):
    raw = _depth_in(scale)
    rgb, dp, kp = _generic(tmp_path, raw, ".png")
    code, out, err = cli(rgb, "--from", "generic", "--depth", dp, "--intrinsics", kp, "--depth-scale", scale,
                         "--out", tmp_path / "cap", "--json")
    assert code == 0, err
    assert json.loads(out)["depth_scale"] == scale
    stored = cv2.imread(str(tmp_path / "cap" / "depth.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(stored, raw)                          # bit for bit, 65535 included
    np.testing.assert_allclose(read_capture(tmp_path / "cap").depth, raw / scale, rtol=1e-6)


def test_intrinsics_depth_scale_is_honoured_and_conflicts_refused(tmp_path):
    raw = _depth_in(10000.0)
    rgb, dp, kp = _generic(tmp_path, raw, ".png", kfmt={"K": K_TRUE.tolist(), "depth_scale": 10000})
    code, out, err = cli(rgb, "--from", "generic", "--depth", dp, "--intrinsics", kp, "--out", tmp_path / "cap",
                         "--json")
    assert code == 0, err
    s = json.loads(out)
    assert s["depth_scale"] == 10000.0 and abs(s["depth_median_m"] - 0.647) < 0.01      # not 6.47 m
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "cap" / "depth.png"), cv2.IMREAD_UNCHANGED), raw)
    code, out, err = cli(rgb, "--from", "generic", "--depth", dp, "--intrinsics", kp, "--depth-scale", 10000,
                         "--out", tmp_path / "cap2")
    assert code == 0, err                                               # the same in both: fine
    cli_bad(kp, rgb, "--from", "generic", "--depth", dp, "--intrinsics", kp, "--depth-scale", 1000,
            "--out", tmp_path / "cap3", match="depth_scale is 10000 but --depth-scale is 1000")
    cli_bad(dp, rgb, "--from", "generic", "--depth", dp, "--intrinsics", kp, "--depth-scale", 0.0001,
            "--out", tmp_path / "cap3", match="pass --depth-scale 10000")
    # a depth-unit key under another name is refused with the file, the key, its value and the fix
    kp.write_text(json.dumps({"K": K_TRUE.tolist(), "depthScale": 10000}))
    err = cli_bad(kp, rgb, "--from", "generic", "--depth", dp, "--intrinsics", kp, "--out", tmp_path / "cap3",
                  match="key 'depthScale' (value 10000) is not read")
    assert "\"depth_scale\": 10000" in err and "Accepted keys: K, intrinsic_matrix" in err
    assert not (tmp_path / "cap3").exists()


def test_write_failures_are_messages(tmp_path):
    """--out under a file (NotADirectoryError): named, not a traceback (also for --from ours)."""
    rgb, dp, kp = _generic(tmp_path, _plane_mm(0), ".png")
    (tmp_path / "afile").write_text("x")
    err = cli_bad(tmp_path / "afile" / "cap", rgb, "--from", "generic", "--depth", dp, "--intrinsics", kp,
                  "--out", tmp_path / "afile" / "cap", match="cannot write there")
    assert "nothing was replaced" in err
    ok(rgb, "--from", "generic", "--depth", dp, "--intrinsics", kp, "--out", tmp_path / "cap")
    cli_bad(tmp_path / "afile" / "copy", tmp_path / "cap", "--from", "ours", "--out", tmp_path / "afile" / "copy",
            match="cannot write there")


# ------------------------------------------------------------------------------------------------
# a real capture in its source's own encoding: arc-robot-vision's SR300 tote (tests/data/real,
# Apache-2.0), whose repository stores uint16 depth in 0.1 mm and K as a tab-separated .txt

REAL = Path(__file__).parent / "data" / "real" / "arc_suction_tote"


def _as_arc_source(tmp_path) -> tuple[Path, Path, Path]:
    """The committed fixture written back in the source's encoding: depth x 10 (0.1 mm, exact
    from whole mm) and K in arc-robot-vision's ``test-camera-intrinsics.txt`` format."""
    cap = read_capture(REAL)
    d = tmp_path / "arc"
    d.mkdir()
    _write_png(d / "test-image.depth.png", np.rint(cap.depth * 10000).astype(np.uint16))
    _write_rgb(d / "test-image.color.png", cap.rgb)
    (d / "test-camera-intrinsics.txt").write_text(
        "".join("".join(f"  {v:.8e}\t" for v in row) + "\n" for row in cap.camera.K) + "\n")
    return d / "test-image.color.png", d / "test-image.depth.png", d / "test-camera-intrinsics.txt"


def test_real_capture_in_its_source_encoding(tmp_path):
    cap = read_capture(REAL)
    rgb, dp, kp = _as_arc_source(tmp_path)
    r = gg(rgb, "--from", "generic", "--depth", dp, "--intrinsics", kp, "--depth-scale", 10000,
           "--out", tmp_path / "cap", "--json")
    assert r.returncode == 0, r.stderr
    assert "warning" not in r.stderr
    s = json.loads(r.stdout)
    assert s["depth_scale"] == 10000.0 and 0.5 < s["depth_median_m"] < 0.8
    got = read_capture(tmp_path / "cap")
    np.testing.assert_allclose(got.camera.K, cap.camera.K, rtol=1e-8)
    np.testing.assert_allclose(got.depth, cap.depth, atol=1e-6)
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "cap" / "depth.png"), cv2.IMREAD_UNCHANGED),
                                  cv2.imread(str(dp), cv2.IMREAD_UNCHANGED))        # the source's values, kept
    # forgetting --depth-scale reads 0.65 m as 6.5 m: inside the unit bounds, so it is written, but
    # it is not silent
    r = gg(rgb, "--from", "generic", "--depth", dp, "--intrinsics", kp, "--out", tmp_path / "mm")
    assert r.returncode == 0 and "warning: median depth 6.5" in r.stderr and "--depth-scale 10000" in r.stderr
    # a .txt that is not 9 numbers is named
    kp.write_text("616.5 0 311.3\n0 616.5 231.0\n")
    bad(kp, rgb, "--from", "generic", "--depth", dp, "--intrinsics", kp, "--out", tmp_path / "k6", match="holds 6")
    kp.write_text("616.5 0 311.3\n0 fy 231.0\n0 0 1\n")
    bad(kp, rgb, "--from", "generic", "--depth", dp, "--intrinsics", kp, "--out", tmp_path / "kfy", match="'fy'")
