"""``gg-data plane`` shows and writes the table plane of a capture; a given plane (the capture's
own ``table_from_cam`` or ``--table-from-cam FILE``) always wins where a command needs one."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from goalgrasp_data.scene.capture_io import read_camera, write_capture
from goalgrasp_data.synth.compose import SynthConfig, make_scene

GG = [str(Path(sys.executable).with_name("gg-data"))]


def _angle(a, b) -> float:
    return float(np.rad2deg(np.arccos(np.clip(np.asarray(a)[2, :3] @ np.asarray(b)[2, :3], -1, 1))))


@pytest.fixture(scope="module")
def rolled(tmp_path_factory, catalogue):
    """A capture seen by a camera rolled 180 deg, without its table_from_cam, and the true one."""
    scene, meshes = make_scene(catalogue, SynthConfig(camera_pose="rolled", mix=(("multi", 1.0),)), 2, 0)
    base = tmp_path_factory.mktemp("plane")
    write_capture(scene, base / "with_table", meshes=meshes)
    write_capture(replace(scene, camera=scene.camera.with_table(None)), base / "bare", meshes=meshes)
    return base, scene.camera.table_from_cam


def test_plane_shows_the_fit_and_writes_it_atomically(rolled, tmp_path):
    base, T_true = rolled
    cap = tmp_path / "cap"
    subprocess.run(["cp", "-r", str(base / "bare"), str(cap)], check=True)
    png = tmp_path / "fit.png"
    res = subprocess.run(GG + ["plane", str(cap), "--out", str(png), "--json"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    doc = json.loads(res.stdout)
    assert _angle(doc["table_from_cam"], T_true) < 2.0 and doc["camera_height_m"] == pytest.approx(T_true[2, 3], abs=0.01)
    assert doc["written"] is None and read_camera(cap / "camera.json").table_from_cam is None
    img = cv2.imread(str(png))
    H, W = 576, 640
    assert img.shape == (H, 2 * W, 3)
    left = img[40:, :W].astype(int)
    assert ((left[..., 1] - left[..., 2] > 60) & (left[..., 1] - left[..., 0] > 60)).mean() > 0.2   # green inliers
    assert img[40:, W:].std() > 5                              # the height map is not blank
    res = subprocess.run(GG + ["plane", str(cap), "--write"], capture_output=True, text=True)
    assert res.returncode == 0 and "wrote table_from_cam" in res.stdout, res.stderr
    T = read_camera(cap / "camera.json").table_from_cam
    assert _angle(T, T_true) < 2.0 and not list(cap.glob(".camera.json*"))
    before = (cap / "camera.json").read_bytes()
    res = subprocess.run(GG + ["plane", str(cap), "--write"], capture_output=True, text=True)
    assert res.returncode == 2 and "--overwrite" in res.stderr and (cap / "camera.json").read_bytes() == before
    res = subprocess.run(GG + ["plane", str(cap), "--write", "--overwrite", "--json"], capture_output=True, text=True)
    assert res.returncode == 0 and json.loads(res.stdout)["angle_to_capture_table_deg"] < 0.5


def test_plane_errors_name_what_to_do(rolled, tmp_path):
    base, _ = rolled
    res = subprocess.run(GG + ["plane", str(base / "bare"), "--crop", "1,2,3"], capture_output=True, text=True)
    assert res.returncode == 2 and "XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX" in res.stderr
    # a crop holding no table: refused, saying how to give the plane
    res = subprocess.run(GG + ["plane", str(base / "bare"), "--crop", "5,5,5,6,6,6"], capture_output=True, text=True)
    assert res.returncode == 2 and "--table-from-cam" in res.stderr and "camera.json" in res.stderr


def test_given_plane_wins_and_an_upside_down_one_is_refused(rolled, tmp_path):
    base, T_true = rolled
    good = tmp_path / "table.json"
    good.write_text(json.dumps({"table_from_cam": T_true.tolist()}))
    ref, given = tmp_path / "ref.npz", tmp_path / "given.npz"
    for cap, out, extra in ((base / "with_table", ref, []), (base / "bare", given, ["--table-from-cam", str(good)])):
        res = subprocess.run(GG + ["grasps", str(cap), "--boxes", "gt", "--out", str(out)] + extra,
                             capture_output=True, text=True)
        assert res.returncode == 0, res.stderr
    a, b = np.load(ref), np.load(given)
    assert len(a["poses"]) and np.array_equal(a["poses"], b["poses"])
    # over the capture's own plane, the file still wins: a table 3 cm higher moves the grasps
    up = T_true.copy()
    up[2, 3] -= 0.03
    moved = tmp_path / "up.json"
    moved.write_text(json.dumps(up.tolist()))
    res = subprocess.run(GG + ["grasps", str(base / "with_table"), "--boxes", "gt", "--out", str(tmp_path / "m.npz"),
                               "--table-from-cam", str(moved)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert not np.array_equal(np.load(tmp_path / "m.npz")["poses"], a["poses"])
    # an upside-down plane (the camera under its table) is refused, naming the file, before any work
    flip = np.diag([1.0, -1.0, -1.0, 1.0]) @ T_true
    bad = tmp_path / "flipped.json"
    bad.write_text(json.dumps(flip.tolist()))
    for cmd in (["grasps", str(base / "bare"), "--boxes", "gt", "--out", str(tmp_path / "x.npz")],
                ["rcv", "detect", str(base / "bare"), "--out", str(tmp_path / "x.json")]):
        res = subprocess.run(GG + cmd + ["--table-from-cam", str(bad)], capture_output=True, text=True)
        assert res.returncode == 2 and str(bad) in res.stderr and "below its table" in res.stderr
        assert not list(tmp_path.glob("x.*"))
    bad.write_text("[[1, 0], [0, 1]]")
    res = subprocess.run(GG + ["rcv", "detect", str(base / "bare"), "--out", str(tmp_path / "x.json"),
                               "--table-from-cam", str(bad)], capture_output=True, text=True)
    assert res.returncode == 2 and str(bad) in res.stderr and "4x4" in res.stderr
