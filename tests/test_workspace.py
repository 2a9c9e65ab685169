"""Workspace: a crop box (table frame) and/or mask per capture, per pipeline or on the command
line, respected by RCV, the grasps and the dataset; clutter outside it (an arm-like cylinder,
objects beyond the workspace's edge) stays an obstacle for the collision checks."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from goalgrasp_data.errors import CaptureError, ConfigError
from goalgrasp_data.geometry.transforms import transform_points
from goalgrasp_data.scene.capture_io import read_capture, write_capture
from goalgrasp_data.scene.workspace import Workspace, read_workspace, restrict_scene

BIN = Path(sys.executable).parent
SEED = 5


def _gg(*args, check=True):
    res = subprocess.run([str(BIN / "gg-data"), *map(str, args)], capture_output=True, text=True)
    if check:
        assert res.returncode == 0, res.stdout + res.stderr
    return res


@pytest.fixture(scope="module")
def cluttered(tmp_path_factory, catalogue):
    """Three synthetic scenes with clutter (an arm, objects outside), written as captures with
    their workspace.json."""
    from goalgrasp_data.synth.compose import SynthConfig, make_scene

    root = tmp_path_factory.mktemp("ws")
    for i in range(3):
        scene, meshes = make_scene(catalogue, SynthConfig(clutter=True, mix=(("multi", 1.0),)), SEED, i)
        write_capture(scene, root / f"cap_{i}", meshes=meshes)
    return root


def _grasps(npz):
    d = np.load(npz)
    return d, d["poses"][:, :3, 3]


def _outside_ids(scene):
    return set(scene.gt.extra["clutter"]["outside_ids"])


def test_clutter_scene_has_its_workspace(cluttered):
    scene = read_capture(cluttered / "cap_0")
    ws = scene.workspace
    assert ws is not None and ws.has_box and (cluttered / "cap_0" / "workspace.json").is_file()
    c = scene.gt.extra["clutter"]
    assert c["arm"] is not None and c["outside_ids"]
    T = scene.camera.table_from_cam
    inside = ws.points_inside(np.array([o.box_table.center for o in scene.gt.objects]), T, scene.camera.K)
    assert {o.object_id for o, i in zip(scene.gt.objects, inside, strict=True) if not i} == _outside_ids(scene)
    arm = np.r_[c["arm"]["xy_m"], 0.2]
    assert not ws.points_inside(arm[None], T, scene.camera.K)[0]
    # the arm is seen: depth points near its axis, above the table, with no object id
    from goalgrasp_data.geometry.pointcloud import backproject

    pts, px = backproject(scene.depth, scene.camera.K)
    P = transform_points(T, pts)
    near = (np.linalg.norm(P[:, :2] - arm[:2], axis=1) < c["arm"]["radius_m"] + 0.01) & (P[:, 2] > 0.05)
    assert near.sum() > 200 and not scene.instance_mask[px[near, 1], px[near, 0]].any()


@pytest.mark.parametrize("boxes", ["gt", "visible"])
def test_grasps_respect_the_workspace(cluttered, tmp_path, boxes):
    """With the capture's workspace no grasp lies outside it and the objects outside get none
    (listed as outside); the objects inside keep theirs. With --workspace none the objects
    outside get grasps (so the test can fail)."""
    cap = cluttered / "cap_0"
    scene = read_capture(cap)
    T, K, ws = scene.camera.table_from_cam, scene.camera.K, scene.workspace
    out_ids = _outside_ids(scene)
    res = _gg("grasps", cap, "--boxes", boxes, "--out", tmp_path / "ws.npz")
    assert "outside the workspace" in res.stdout
    d, pts = _grasps(tmp_path / "ws.npz")
    assert len(pts) and ws.points_inside(transform_points(T, pts), T, K).all()
    assert not set(d["object_id"].tolist()) & out_ids
    inside_ids = {o.object_id for o in scene.gt.objects} - out_ids
    survivors = set(d["object_id"][d["filter_bits"] == 0].tolist())
    assert inside_ids <= survivors
    _gg("grasps", cap, "--boxes", boxes, "--workspace", "none", "--out", tmp_path / "all.npz")
    d0, pts0 = _grasps(tmp_path / "all.npz")
    assert out_ids <= set(d0["object_id"].tolist())
    assert not ws.points_inside(transform_points(T, pts0), T, K).all()
    for oid in inside_ids:                       # the same candidates inside, up to those moved out
        assert (d["object_id"] == oid).sum() <= (d0["object_id"] == oid).sum()
        assert (d["object_id"] == oid).sum() >= 0.8 * (d0["object_id"] == oid).sum()


def test_outside_obstacles_still_reject_grasps(cluttered, tmp_path):
    """The arm and the objects outside still count for the observed-geometry filter: `gg-data
    grasps` on a capture with a workspace gives the filter bits of a run that sees every point
    the camera saw, and those outside the workspace alone put some candidates' gripper into matter."""
    from goalgrasp_data.grasp.io import load_grasp_config
    from goalgrasp_data.grasp.observed import collision_hits, observation_from_scene
    from goalgrasp_data.grasp.scene import scene_grasps
    from goalgrasp_data.grasp.workspace import objects_in_workspace
    from goalgrasp_data.synth.catalogue import load_catalogue

    cap = cluttered / "cap_1"
    scene = read_capture(cap)
    ws = scene.workspace
    objs, T, _ = objects_in_workspace(scene, ws, "gt")
    gripper, cfg = load_grasp_config(None)
    seen, blind = observation_from_scene(scene, T), observation_from_scene(restrict_scene(scene, ws, T), T)
    full = scene_grasps(objs, T, load_catalogue(), gripper, cfg, observation=seen)
    _gg("grasps", cap, "--boxes", "gt", "--out", tmp_path / "g.npz")
    d, pts = _grasps(tmp_path / "g.npz")
    keep = ws.points_inside(transform_points(T, full.grasps.T), T, scene.camera.K)
    assert keep.sum() == len(d["filter_bits"]) > 0
    np.testing.assert_allclose(full.grasps.T[keep], pts, atol=1e-9)
    np.testing.assert_array_equal(full.grasps.extra["filter_bits"][keep], d["filter_bits"])
    # every candidate of the three captures (the filter sets observed bits only on box survivors)
    only_outside = 0
    for c in sorted(cluttered.glob("cap_*")):
        sc = read_capture(c)
        objs, T, _ = objects_in_workspace(sc, sc.workspace, "gt")
        seen, blind = observation_from_scene(sc, T), observation_from_scene(restrict_scene(sc, sc.workspace, T), T)
        g = scene_grasps(objs, T, load_catalogue(), gripper, cfg, observation=seen).grasps
        args = (g.R, g.T, g.width, g.depth, gripper)
        rest = (cfg.observed_margin_m, cfg.approach_sweep_m, cfg.observed_min_points)
        hit_seen, hit_blind = collision_hits(*args, seen, *rest), collision_hits(*args, blind, *rest)
        assert not (hit_blind & ~hit_seen).any()
        only_outside += int((hit_seen & ~hit_blind).sum())
    assert only_outside >= 5, "the clutter outside should put some grippers into matter"


def test_rcv_respects_the_workspace(cluttered, tmp_path):
    """rcv detect with the capture's workspace: every box centre inside, the outside detections
    reported with the reason, every object inside boxed; without it boxes lie outside."""
    cap = cluttered / "cap_0"
    scene = read_capture(cap)
    T, K, ws = scene.camera.table_from_cam, scene.camera.K, scene.workspace
    _gg("rcv", "detect", cap, "--out", tmp_path / "ws.json")
    doc = json.loads((tmp_path / "ws.json").read_text())
    centres = np.array([o["box_table"]["center"] for o in doc["objects"] if "box_table" in o])
    assert len(centres) and ws.points_inside(centres, T, K).all()
    assert any(o["stop"].startswith("outside the workspace") for o in doc["objects"])
    assert doc["workspace"]["box_table"]["min"][:2] == pytest.approx(ws.box_min[:2].tolist())
    for o in scene.gt.objects:
        if o.object_id not in _outside_ids(scene):
            assert np.linalg.norm(centres[:, :2] - o.box_table.center[:2], axis=1).min() < 0.05, o.category
    _gg("rcv", "detect", cap, "--workspace", "none", "--out", tmp_path / "all.json")
    doc0 = json.loads((tmp_path / "all.json").read_text())
    c0 = np.array([o["box_table"]["center"] for o in doc0["objects"] if "box_table" in o])
    assert not ws.points_inside(c0, T, K).all()
    assert doc0["workspace"] is None


def test_mask_workspace_on_the_command_line(cluttered, tmp_path):
    """A mask PNG as --workspace: only objects whose centre projects into it get grasps; the
    table plane (gg-data plane --workspace) fits within it."""
    import cv2

    cap = cluttered / "cap_0"
    scene = read_capture(cap)
    T, K = scene.camera.table_from_cam, scene.camera.K
    mask = np.zeros((scene.camera.height, scene.camera.width), np.uint8)
    mask[:, : scene.camera.width // 2] = 255
    cv2.imwrite(str(tmp_path / "left.png"), mask)
    ws = read_workspace(tmp_path / "left.png")
    centres = np.array([o.box_table.center for o in scene.gt.objects])
    want = {o.object_id for o, i in zip(scene.gt.objects, ws.points_inside(centres, T, K), strict=True) if i}
    assert 0 < len(want) < len(scene.gt.objects)
    _gg("grasps", cap, "--boxes", "gt", "--workspace", tmp_path / "left.png", "--out", tmp_path / "m.npz")
    d, pts = _grasps(tmp_path / "m.npz")
    assert set(d["object_id"].tolist()) <= want and ws.points_inside(transform_points(T, pts), T, K).all()
    res = _gg("plane", cap, "--workspace", tmp_path / "left.png", "--json")
    fit = json.loads(res.stdout)
    assert fit["workspace_mask"] is True
    assert np.rad2deg(np.arccos(abs(np.asarray(fit["table_from_cam"])[2, :3] @ T[2, :3]))) < 2.0


def test_workspace_file_errors(tmp_path):
    """A bad workspace is refused naming the file and the field."""
    import cv2

    def write(d, name="w.json"):
        (tmp_path / name).write_text(json.dumps(d) if not isinstance(d, str) else d)
        return tmp_path / name

    with pytest.raises(CaptureError, match=r"w.json.*box_table: each min must be below its max \(y: min 0.3"):
        read_workspace(write({"box_table": {"min": [0, 0.3, 0], "max": [1, 0.2, 1]}}))
    with pytest.raises(CaptureError, match=r"w.json.*box_table.max\[2\] \(z\) must be a finite number"):
        read_workspace(write('{"box_table": {"min": [0, 0, 0], "max": [1, 1, NaN]}}'))
    with pytest.raises(CaptureError, match=r"w.json.*box_table.min must be \[x, y, z\]"):
        read_workspace(write({"box_table": {"min": [0, 0], "max": [1, 1, 1]}}))
    with pytest.raises(CaptureError, match="w.json.*needs box_table"):
        read_workspace(write({"schema_version": "1.0.0"}))
    with pytest.raises(CaptureError, match="w.json.*schema capture/workspace.v1.*colour"):
        read_workspace(write({"box_table": {"min": [0, 0, 0], "max": [1, 1, 1]}, "colour": 1}))
    cv2.imwrite(str(tmp_path / "m.png"), np.full((10, 20), 255, np.uint8))
    with pytest.raises(CaptureError, match=r"m.png: workspace mask is 20x10 but the capture's image is 640x576"):
        read_workspace(write({"mask": "m.png"}), size=(640, 576))
    cv2.imwrite(str(tmp_path / "zero.png"), np.zeros((10, 20), np.uint8))
    with pytest.raises(CaptureError, match="zero.png.*zero everywhere"):
        read_workspace(tmp_path / "zero.png")
    with pytest.raises(CaptureError, match="missing.png.*missing"):
        read_workspace(write({"mask": "missing.png"}))
    ok = read_workspace(write({"box_table": {"min": [-0.2, None, None], "max": [0.2, None, 0.3]}}))
    assert ok.box_min[1] == -np.inf and ok.box_max[2] == 0.3


def test_bad_workspace_in_a_capture_and_on_the_command_line(cluttered, tmp_path):
    import shutil

    cap = tmp_path / "cap"
    shutil.copytree(cluttered / "cap_0", cap)
    (cap / "workspace.json").write_text(json.dumps({"box_table": {"min": [0, 0, 0], "max": [0, 1, 1]}}))
    res = _gg("grasps", cap, "--boxes", "gt", "--out", tmp_path / "x.npz", check=False)
    assert res.returncode == 2 and "workspace.json" in res.stderr and "x: min 0 >= max 0" in res.stderr
    res = _gg("grasps", cluttered / "cap_0", "--boxes", "gt", "--workspace", tmp_path / "nope.json",
              "--out", tmp_path / "x.npz", check=False)
    assert res.returncode == 2 and "nope.json" in res.stderr and "no such file" in res.stderr


def test_dataset_records_the_workspace(tmp_path, cluttered):
    """The build respects the scene's own workspace (synthetic clutter) and a pipeline's, records
    the one used, and --workspace none (or the pipeline's none) brings the outside objects back."""
    import yaml

    from goalgrasp_data.dataset.pipeline import load_pipeline, pipeline_from_dict, with_workspace
    from goalgrasp_data.dataset.reader import DatasetReader, validate_dataset
    from goalgrasp_data.dataset.runner import build_dataset
    from goalgrasp_data.synth.compose import SynthConfig, make_scene
    from goalgrasp_data.synth.catalogue import load_catalogue

    base = {"schema_version": "1.0", "name": "ws", "seed": SEED, "boxes": "gt",
            "source": {"kind": "synth", "scenes": 1, "mix": {"multi": 1.0}, "clutter": True},
            "store": {"quality": False, "images": False}}
    scene, _ = make_scene(load_catalogue(), SynthConfig(clutter=True, mix=(("multi", 1.0),)), SEED, 0)
    out_ids = _outside_ids(scene)
    pf = tmp_path / "ws.yaml"
    pf.write_text(yaml.safe_dump(base))
    rep = build_dataset(load_pipeline(pf), tmp_path / "ds", progress=False)
    assert not rep.failed, rep.failed
    attrs, a = DatasetReader(tmp_path / "ds").scene("scene_000000")
    rec = json.loads(attrs["workspace"])
    assert rec["box_table"]["max"][:2] == pytest.approx(scene.workspace.box_max[:2].tolist())
    assert not set(a["objects/object_id"].tolist()) & out_ids
    assert "outside the workspace" in attrs["skipped_detections"]
    T = a["camera/table_from_cam"]
    pts = transform_points(T, a["grasps/pose"][:, :3, 3])
    assert len(pts) and scene.workspace.points_inside(pts, T, scene.camera.K).all()
    assert validate_dataset(tmp_path / "ds") == []

    rep = build_dataset(with_workspace(load_pipeline(pf), "none"), tmp_path / "ds0", progress=False)
    attrs0, a0 = DatasetReader(tmp_path / "ds0").scene("scene_000000")
    assert attrs0["workspace"] == "" and out_ids <= set(a0["objects/object_id"].tolist())

    # a pipeline's workspace (inline) wins over the scene's own: a narrow box in x
    lo, hi = scene.workspace.box_min, scene.workspace.box_max
    mid = float(0.5 * (lo[0] + hi[0]))
    narrow = {"box_table": {"min": [float(lo[0]), None, None], "max": [mid, None, None]}}
    pf2 = tmp_path / "narrow.yaml"
    pf2.write_text(yaml.safe_dump(dict(base, workspace=narrow)))
    build_dataset(load_pipeline(pf2), tmp_path / "ds2", progress=False)
    attrs2, a2 = DatasetReader(tmp_path / "ds2").scene("scene_000000")
    assert json.loads(attrs2["workspace"])["box_table"]["max"][0] == pytest.approx(mid)
    assert (transform_points(T, a2["grasps/pose"][:, :3, 3])[:, 0] <= mid + 1e-9).all()
    with pytest.raises(ConfigError, match="workspace: .*min must be below its max"):
        pipeline_from_dict(dict(base, workspace={"box_table": {"min": [1, 0, 0], "max": [0, 1, 1]}}), tmp_path)


def test_workspace_box_and_mask_together():
    ws = Workspace(np.array([-1.0, -1, -1]), np.array([1.0, 1, 1]), np.zeros((4, 4), bool), "x")
    ws.mask[1:3, 1:3] = True
    K = np.array([[2.0, 0, 1.5], [0, 2.0, 1.5], [0, 0, 1]])
    T = np.eye(4)                                  # table frame = camera frame here
    P = np.array([[0.0, 0, 1], [0.0, 0, 2], [0.9, 0.9, 1], [0.0, 0, -1]])
    assert ws.points_inside(P, T, K).tolist() == [True, False, False, False]


def test_a_workspace_mask_that_is_a_fifo_is_named_not_waited_on(tmp_path):
    """A FIFO named as the mask is refused at once as not a regular file (read_mask never opens
    it); a mask that is not there is called missing."""
    import os

    from goalgrasp_data.errors import CaptureError
    from goalgrasp_data.scene.workspace import read_mask

    fifo = tmp_path / "mask.png"
    os.mkfifo(fifo)
    with pytest.raises(CaptureError, match="not a regular file"):
        read_mask(fifo)
    with pytest.raises(CaptureError, match="is missing"):
        read_mask(tmp_path / "none.png")
