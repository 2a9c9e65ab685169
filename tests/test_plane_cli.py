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
    magenta = (left[..., 2] - left[..., 1] > 60) & (left[..., 0] - left[..., 1] > 60)
    assert magenta.mean() > 0.2                                 # magenta inliers: visible on a green table too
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


def _gg(args: list[str]):
    """``gg-data ARGS`` in this process (click's runner): ``returncode``, ``stdout``, ``stderr``."""
    from types import SimpleNamespace

    from click.testing import CliRunner

    from goalgrasp_data.cli import main

    r = CliRunner().invoke(main, [str(a) for a in args])
    return SimpleNamespace(returncode=r.exit_code, stdout=r.stdout, stderr=r.stderr)


def with_room(scene, floor_below_m: float = 0.7, wall_behind_m: float = 0.15):
    """``scene`` (a synthetic table of finite size, its ``table_from_cam`` exact) with a room
    where the renderer saw nothing: a floor ``floor_below_m`` under the table top and a wall
    ``wall_behind_m`` beyond the table's far edge (as seen from the camera), both in the depth
    (exact z-depth, metres) and the colour; the table's truth is kept out of the camera."""
    T = scene.camera.table_from_cam                      # table_from_cam, metres
    H, W = scene.depth.shape
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3) @ np.linalg.inv(scene.camera.K).T   # z = 1
    r = rays @ T[:3, :3].T                               # ray directions, table frame
    o = T[:3, 3]                                         # camera centre, table frame
    away = -o[:2] / np.linalg.norm(o[:2])                # horizontal, from the camera over the table
    half = np.array([0.5, 0.4])                          # the table of SynthConfig(table_size_m=(1.0, 0.8))
    far = np.max(np.abs(away) @ half) + wall_behind_m
    with np.errstate(divide="ignore", invalid="ignore"):
        t_floor = (-floor_below_m - o[2]) / r[:, 2]
        t_wall = (far - o[:2] @ away) / (r[:, :2] @ away)
    t_floor = np.where(t_floor > 0, t_floor, np.inf)
    t_wall = np.where((t_wall > 0) & (o[2] + t_wall * r[:, 2] > -floor_below_m), t_wall, np.inf)
    t = np.minimum(t_floor, t_wall).reshape(H, W)
    empty = (scene.depth <= 0) & np.isfinite(t)
    depth = np.where(empty, t, scene.depth).astype(np.float32)
    rgb = scene.rgb.copy()
    wall = (t_wall <= t_floor).reshape(H, W)
    rgb[empty & wall] = (200, 190, 160)
    rgb[empty & ~wall] = (90, 95, 100)
    return replace(scene, depth=depth, rgb=rgb, camera=scene.camera.with_table(None))


@pytest.fixture(scope="module")
def rooms(tmp_path_factory, catalogue):
    """Two captures of a 1.0 x 0.8 m table with objects, a floor 0.7 m under it and a wall behind
    it, without their table_from_cam, and the true ones."""
    base = tmp_path_factory.mktemp("rooms")
    out = []
    for i, (floor, wall) in enumerate(((0.7, 0.15), (0.8, 0.05))):
        scene, _ = make_scene(catalogue, SynthConfig(table_size_m=(1.0, 0.8), mix=(("multi", 1.0),)), 11, i)
        room = with_room(scene, floor, wall)
        write_capture(room, base / f"room_{i}")
        empty = room.depth[scene.depth <= 0]
        assert len(empty) > 0.1 * scene.depth.size and np.all(empty > 0)     # floor and wall are in view
        out.append((base / f"room_{i}", scene.camera.table_from_cam))
    return out


def test_the_table_wins_over_the_floor_under_it_and_the_wall_behind_it(rooms, tmp_path):
    # the old choice took the room's floor or the wall for the table on real captures
    for cap, T_true in rooms:
        res = _gg(["plane", str(cap), "--json", "--out", str(tmp_path / f"{cap.name}.png")])
        assert res.returncode == 0, res.stderr
        T = np.asarray(json.loads(res.stdout)["table_from_cam"])
        assert _angle(T, T_true) <= 2.0, cap.name
        assert abs(T[2, 3] - T_true[2, 3]) <= 0.010, cap.name      # the camera height: the plane's offset


def test_a_refusal_draws_the_candidates_and_names_the_flags(tmp_path):
    # a full tote: its floor is hidden under the items, so no plane is clearly the support
    cap = Path(__file__).parent / "data" / "real" / "arc_suction_tote"
    pic = tmp_path / "cands.png"
    res = _gg(["plane", str(cap), "--out", str(pic)])
    assert res.returncode == 2 and str(pic) in res.stderr, res.stderr
    for flag in ("--pick", "--up", "--crop", "--workspace", "--write"):
        assert flag in res.stderr, flag
    img = cv2.imread(str(pic))
    assert img.shape == (480, 1280, 3) and img[:, 640:].std() > 5       # the candidates listed beside
    res = _gg(["plane", str(cap)])
    assert res.returncode == 2 and "rerun with --out" in res.stderr
    # a pick settles it, and is what is reported
    res = _gg(["plane", str(cap), "--pick", "1", "--json"])
    assert res.returncode == 0, res.stderr
    res = _gg(["plane", str(cap), "--pick", "9"])
    assert res.returncode == 2 and "--pick 9" in res.stderr


def test_up_and_crop_change_the_fit_and_the_count(rolled, tmp_path):
    base, T_true = rolled
    up = T_true[2, :3]                                   # the table's +z in the camera frame
    res = _gg(["plane", str(base / "bare"), "--json", "--up", ",".join(f"{x:.4f}" for x in up)])
    assert res.returncode == 0, res.stderr
    doc = json.loads(res.stdout)
    assert _angle(doc["table_from_cam"], T_true) < 2.0 and doc["up"] is not None
    # an up direction the table is not level with: no candidate within 15 deg of it
    side = np.cross(up, [1, 0, 0])
    res = _gg(["plane", str(base / "bare"), "--up", ",".join(f"{x:.4f}" for x in side / np.linalg.norm(side))])
    assert res.returncode == 2 and "up direction" in res.stderr
    for bad in ("1,2", "0,0,0", "a,b,c"):
        res = _gg(["plane", str(base / "bare"), "--up", bad])
        assert res.returncode == 2 and "--up" in res.stderr and "camera frame" in res.stderr
    # --crop: the count reported is of the points inside it
    full = doc["points"]
    pts_z = 0.5 * doc["camera_height_m"]
    res = _gg(["plane", str(base / "bare"), "--json", "--crop", f"-0.15,-0.15,{pts_z:.3f},0.15,0.15,5"])
    assert res.returncode == 0, res.stderr
    cropped = json.loads(res.stdout)
    assert 0 < cropped["points"] < full and cropped["inlier_fraction"] <= 1.0
