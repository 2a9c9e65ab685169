"""gg-data review: real rerun recordings written headless and read back."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import yaml

from goalgrasp_data.dataset.pipeline import load_pipeline
from goalgrasp_data.dataset.reader import DatasetReader
from goalgrasp_data.dataset.runner import build_dataset
from goalgrasp_data.errors import ConfigError
from goalgrasp_data.grasp.gripper import GripperSpec
from goalgrasp_data.review.drawing import first_bit, gripper_wireframes
from goalgrasp_data.review.recording import review_dataset

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    base = tmp_path_factory.mktemp("review")
    raw = {"schema_version": "1.0", "name": "review", "seed": 5,
           "source": {"kind": "synth", "scenes": 3, "mix": {"multi": 1}, "multi_objects": [2, 3]},
           "boxes": "gt", "store": {"shard_mb": 50}}
    (base / "p.yaml").write_text(yaml.safe_dump(raw))
    build_dataset(load_pipeline(base / "p.yaml"), base / "ds", progress=False)
    return base / "ds"


def read_rrd(path: Path) -> dict:
    """{entity: {scene step: {column: list value}}} from a recording file."""
    from rerun.chunk import RrdReader

    out = defaultdict(dict)
    for ch in RrdReader(path).stream():
        rb = ch.to_record_batch()
        cols = {n: rb.column(n).to_pylist() for n in rb.schema.names
                if n not in ("log_time", "rerun.controls.RowId")}          # nanosecond times need pandas
        steps = cols.get("scene", [None] * ch.num_rows)
        for i, st in enumerate(steps):
            out[ch.entity_path].setdefault(st, {}).update({k: v[i] for k, v in cols.items()})
    return out


def test_recording_holds_every_entity_with_the_right_counts(ds, tmp_path):
    rrd = tmp_path / "r.rrd"
    n = review_dataset(ds, save=rrd, top_k=3, progress=False)
    r = DatasetReader(ds)
    assert n["scenes"] == len(r.scene_ids) == 3
    got = read_rrd(rrd)
    for ent in ("/world/camera", "/world/camera/image", "/world/camera/image/rgb", "/world/camera/depth/image",
                "/world/points", "/world/boxes/detected", "/world/boxes/gt", "/world/grasps/top",
                "/world/grasps/rejected", "/summary"):
        assert ent in got, ent
    for sid in r.scene_ids:
        attrs, a = r.scene(sid)
        step = int(attrs["index"])
        off, fb = a["objects/grasp_offsets"], a["grasps/filter_bits"]
        acc = [int((fb[off[j]:off[j + 1]] == 0).sum()) for j in range(len(off) - 1)]
        top = got["/world/grasps/top"][step]["LineStrips3D:strips"]
        assert len(top) == 4 * sum(min(3, x) for x in acc)            # fingers, palm, stem per grasp
        assert all(len(s) == 16 for s in top)
        rej = got["/world/grasps/rejected"][step]
        assert set(rej["LineStrips3D:class_ids"]) <= {1, 2, 4, 8, 16, 32, 64, 128}        # grasp.scene.FILTER_NAMES
        assert set(rej["LineStrips3D:class_ids"]) <= set(first_bit(fb[fb != 0]).tolist())
        assert len(got["/world/boxes/detected"][step]["Boxes3D:centers"]) == len(a["objects/object_id"])
        labels = got["/world/boxes/gt"][step]["Boxes3D:labels"]
        assert len(labels) == len(a["gt_objects/object_id"]) and all(x.startswith("gt ") for x in labels)
        assert sid in got["/summary"][step]["TextDocument:text"][0]
    # the annotation context names the filters in the legend
    ctx = got["/world/grasps/rejected"][None]["AnnotationContext:context"]
    labels = {c["class_description"]["info"]["label"] for batch in ctx for c in batch}
    assert {"eq2_approach", "eq4_width", "box_collision"} <= labels
    from rerun.chunk import RrdReader

    assert [b.application_id for b in RrdReader(rrd).blueprints()] == ["goalgrasp-data review"]   # blueprint
    res = subprocess.run([str(BIN / "rerun"), "rrd", "verify", str(rrd)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    r.close()


def test_cli_scene_selection_all_grasps_and_size(ds, tmp_path):
    r = DatasetReader(ds)
    sid = r.scene_ids[1]
    _, a = r.scene(sid)
    r.close()
    rrd = tmp_path / "one.rrd"
    res = subprocess.run([str(BIN / "gg-data"), "review", str(ds), "--scene", sid, "--all", "--out", str(rrd)],
                         capture_output=True, text=True, cwd=REPO)
    assert res.returncode == 0, res.stderr
    assert "KiB per scene" in res.stdout
    got = read_rrd(rrd)
    step = int(next(iter(got["/summary"])))
    n_acc = int((a["grasps/filter_bits"] == 0).sum())
    assert len(got["/world/grasps/all"][step]["LineStrips3D:strips"]) == 4 * n_acc
    assert len(got["/world/grasps/rejected"][step]["LineStrips3D:strips"]) == 4 * (len(a["grasps/width"]) - n_acc)
    assert len(got["/summary"]) == 1


def test_bad_inputs(ds, tmp_path):
    with pytest.raises(ConfigError, match="scene_999999"):
        review_dataset(ds, ["scene_999999"], save=tmp_path / "x.rrd", progress=False)
    other = tmp_path / "v2"
    shutil.copytree(ds, other)
    m = json.loads((other / "manifest.json").read_text())
    m["schema_version"] = "2.0.0"
    (other / "manifest.json").write_text(json.dumps(m))
    res = subprocess.run([str(BIN / "gg-data"), "review", str(other), "--out", str(tmp_path / "y.rrd")],
                         capture_output=True, text=True)
    assert res.returncode == 2 and "newer" in res.stderr
    res = subprocess.run([str(BIN / "gg-data"), "review", str(ds)], capture_output=True, text=True)
    assert res.returncode == 2 and "--out" in res.stderr


def test_capture_and_grasps_npz(tmp_path, catalogue):
    from goalgrasp_data.scene.capture_io import write_capture
    from goalgrasp_data.synth.compose import SynthConfig, make_scene

    scene, meshes = make_scene(catalogue, SynthConfig(), seed=8, index=0, mix="multi")
    cap = tmp_path / "cap"
    write_capture(scene, cap, meshes=meshes)
    npz = tmp_path / "g.npz"
    res = subprocess.run([str(BIN / "gg-data"), "grasps", str(cap), "--boxes", "gt", "--out", str(npz)],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    rrd = tmp_path / "c.rrd"
    res = subprocess.run([str(BIN / "gg-data"), "review", str(cap), "--grasps", str(npz), "--out", str(rrd)],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    got = read_rrd(rrd)
    d = np.load(npz)
    assert len(got["/world/boxes/detected"][0]["Boxes3D:centers"]) == len(d["objects_category"])
    assert len(got["/world/grasps/top"][0]["LineStrips3D:strips"]) > 0


def test_gripper_wireframe_geometry():
    g = GripperSpec()
    P = np.eye(4)[None].repeat(2, 0)
    P[1, :3, 3] = [0.1, -0.2, 0.3]
    w = np.array([0.04, 0.07])
    d = np.array([0.02, 0.03])
    W = gripper_wireframes(P, w, d, g)
    assert W.shape == (2, 4, 16, 3)
    for i in range(2):
        left, right, palm = W[i, 0] - P[i, :3, 3], W[i, 1] - P[i, :3, 3], W[i, 2] - P[i, :3, 3]
        assert np.isclose(left[:, 0].max(), d[i]) and np.isclose(right[:, 0].max(), d[i])    # fingertips
        assert np.isclose(left[:, 1].min(), w[i] / 2) and np.isclose(right[:, 1].max(), -w[i] / 2)
        assert np.isclose(left[:, 1].max() - left[:, 1].min(), g.finger_thickness_m)
        assert np.isclose(palm[:, 0].max(), d[i] - g.finger_length_m)
        assert np.isclose(palm[:, 2].max() - palm[:, 2].min(), g.palm_height_m)
    # every one of a box's 12 edges is traced by the strip
    strip = W[0, 0]
    edges = {tuple(sorted((tuple(np.round(a, 6)), tuple(np.round(b, 6))))) for a, b in zip(strip[:-1], strip[1:], strict=True)}
    assert len(edges) == 12


def test_xarm_report_is_drawn(ds, tmp_path):
    from goalgrasp_data.xarm.report import check_dataset

    rep = check_dataset(ds, 2, max_per_object=3, progress=False)
    path = tmp_path / "x.json"
    path.write_text(json.dumps(rep))
    rrd = tmp_path / "x.rrd"
    review_dataset(ds, save=rrd, progress=False, xarm_report=path)
    got = read_rrd(rrd)
    r = DatasetReader(ds)
    checked = {s["scene_id"]: s["grasps"] for s in rep["scenes"]}
    for sid in r.scene_ids:
        step = int(r.scene(sid)[0]["index"])
        row = got["/world/xarm"][step]
        if checked.get(sid):
            gs = checked[sid]
            assert len(row["LineStrips3D:strips"]) == 4 * len(gs)
            labels = row["LineStrips3D:labels"][::4]
            assert labels == ["ok" if g["ok"] else ", ".join(g["reasons"]) for g in gs]
            assert "xArm7 check" in got["/summary"][step]["TextDocument:text"][0]
        else:
            assert row.get("Clear:is_recursive") is not None
    r.close()
    bad = dict(rep, dataset="other")
    path.write_text(json.dumps(bad))
    with pytest.raises(ConfigError, match="not 'ds'"):
        review_dataset(ds, save=tmp_path / "y.rrd", progress=False, xarm_report=path)


def test_capture_without_table_from_cam_boxes_stay_on_their_objects(tmp_path, catalogue):
    """A capture with no table_from_cam (the plane is estimated): grasps.npz holds its boxes in the
    camera frame, and review maps them back onto the object's points (they used to be stored in the
    table frame under the camera-frame names and drawn ~0.8 m away)."""
    import dataclasses

    from goalgrasp_data.geometry.box3d import points_in_boxes
    from goalgrasp_data.geometry.transforms import transform_points
    from goalgrasp_data.review.recording import arrays_from_capture
    from goalgrasp_data.scene.capture_io import read_capture, write_capture
    from goalgrasp_data.geometry.pointcloud import backproject
    from goalgrasp_data.synth.compose import SynthConfig, make_scene

    scene, _ = make_scene(catalogue, SynthConfig(), seed=8, index=0, mix="multi")
    scene = dataclasses.replace(scene, camera=dataclasses.replace(scene.camera, table_from_cam=None))
    cap = tmp_path / "cap"
    write_capture(scene, cap)
    assert read_capture(cap).camera.table_from_cam is None
    npz = tmp_path / "g.npz"
    res = subprocess.run([str(BIN / "gg-data"), "grasps", str(cap), "--boxes", "visible", "--out", str(npz)],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    d = np.load(npz)
    assert len(d["objects_id"]) >= 2
    a, _, _ = arrays_from_capture(cap, npz)
    T = a["camera/table_from_cam"]
    for j, oid in enumerate(d["objects_id"]):
        pts_cam, _ = backproject(scene.depth, scene.camera.K, mask=scene.instance_mask == oid)
        # the npz's camera-frame box holds the object's camera-frame points
        inside = points_in_boxes(pts_cam, d["objects_box_center_cam"][j:j + 1], d["objects_box_size"][j:j + 1],
                                 d["objects_box_R_cam"][j:j + 1], margin=0.005)[:, 0]
        assert inside.mean() > 0.95, (oid, inside.mean())
        # and review's table-frame box, with review's table_from_cam, holds them too
        inside = points_in_boxes(transform_points(T, pts_cam), a["objects/box_center"][j:j + 1],
                                 a["objects/box_size"][j:j + 1], a["objects/box_R"][j:j + 1], margin=0.005)[:, 0]
        assert inside.mean() > 0.95, (oid, inside.mean())
