"""Boxes from anywhere: `gg-data grasps --boxes FILE.json` and the pipeline's `boxes: labels | file`
read the boxes.json of `gg-data rcv detect` (fixed by hand) and a labeller's labels.json."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from goalgrasp_data.errors import CaptureError
from goalgrasp_data.geometry.box3d import points_in_boxes
from goalgrasp_data.geometry.transforms import invert_rigid
from goalgrasp_data.grasp.sources import objects_from_boxes_file, objects_from_scene, read_boxes_file
from goalgrasp_data.rcv.detect import Detection, detections_to_json
from goalgrasp_data.rcv.labels import TABLE_CLEAR_M, labels_json_from_gt
from goalgrasp_data.scene.capture_io import read_capture, write_capture

BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def cap(tmp_path_factory, catalogue):
    from goalgrasp_data.synth.compose import SynthConfig, make_scene

    scene, meshes = make_scene(catalogue, SynthConfig(), seed=8, index=0, mix="multi")
    folder = tmp_path_factory.mktemp("boxes") / "cap"
    write_capture(scene, folder, meshes=meshes)
    return folder


def _detect_json(scene, drop_last=True):
    """boxes.json as `gg-data rcv detect` writes it (rcv.detect.detections_to_json), from the GT
    boxes, the last object not lifted (as RCV reports a detection it could not lift)."""
    objs = scene.gt.objects
    dets = [Detection(o.category, 0.9, np.array([0.0, 0, 10, 10]), o.box_table, None, 2, "converged")
            for o in objs]
    if drop_last:
        dets[-1] = Detection(objs[-1].category, 0.4, np.array([0.0, 0, 10, 10]), None, None, 1, "too few points")
    return detections_to_json(dets, scene.camera.table_from_cam)


def test_detect_json_boxes_land_where_gt_does(cap, tmp_path, catalogue):
    scene = read_capture(cap)
    doc = _detect_json(scene)
    f = tmp_path / "boxes.json"
    f.write_text(json.dumps(doc))
    objs, T, skipped = objects_from_boxes_file(scene, f, catalogue.names())
    gt, _, _ = objects_from_scene(scene, "gt")
    assert [o.object_id for o in objs] == list(range(1, len(gt)))      # detections_to_json numbers 1..n
    assert set(skipped) == {len(gt)} and "too few points" in skipped[len(gt)]
    for o, g in zip(objs, gt[:-1], strict=False):
        assert np.allclose(o.box_table.center, g.box_table.center, atol=1e-9)
        assert o.confidence == pytest.approx(0.9)
        # the box's points are the capture's points inside it, most of them the object's own,
        # none of the table's (as RCV takes them: at least TABLE_CLEAR_M above it)
        assert len(o.points_table) >= 0.9 * len(g.points_table)
        assert o.points_table[:, 2].min() >= TABLE_CLEAR_M


def test_hand_fixed_box_and_cli(cap, tmp_path, catalogue):
    """A user moves one box by hand (box_cam only, box_table deleted) and generates from the file."""
    scene = read_capture(cap)
    doc = _detect_json(scene)
    o = doc["objects"][0]
    del o["box_table"]
    o["box_cam"]["center"][0] += 0.01                      # 1 cm to the right, camera frame
    f = tmp_path / "fixed.json"
    f.write_text(json.dumps(doc))
    out = tmp_path / "g.npz"
    res = subprocess.run([str(BIN / "gg-data"), "grasps", str(cap), "--boxes", str(f), "--out", str(out)],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert f"boxes from {f}" in res.stdout
    assert "no file box: " in res.stdout and "too few points" in res.stdout     # the object RCV did not lift
    d = np.load(out)
    assert str(d["box_source"]) == "file"
    assert d["objects_id"].tolist() == [x["id"] for x in doc["objects"] if "box_cam" in x]
    assert np.allclose(d["objects_box_center_cam"][0], o["box_cam"]["center"], atol=1e-9)
    assert (d["filter_bits"] == 0).sum() > 0


def test_both_frames_disagreeing_is_refused_naming_the_file(cap, tmp_path):
    scene = read_capture(cap)
    doc = _detect_json(scene)
    doc["objects"][0]["box_table"]["center"][2] += 0.05    # edited one frame, not the other
    f = tmp_path / "both.json"
    f.write_text(json.dumps(doc))
    with pytest.raises(CaptureError, match=r"both\.json.*objects\[0\].*disagree"):
        read_boxes_file(f, scene.camera.table_from_cam)
    res = subprocess.run([str(BIN / "gg-data"), "grasps", str(cap), "--boxes", str(f), "--out", str(tmp_path / "x.npz")],
                         capture_output=True, text=True)
    assert res.returncode == 2 and "both.json" in res.stderr and "disagree" in res.stderr
    assert not (tmp_path / "x.npz").exists()


@pytest.mark.parametrize("edit, match", [
    (lambda d: d["objects"][0].update(category="drill"), r"category 'drill' is not in the catalogue"),
    (lambda d: d["objects"][0]["box_cam"].update(size=[0.1, -0.1, 0.1]), r"objects\[0\].*box_cam.*size"),
    (lambda d: d["objects"][0]["box_cam"].update(R=[[1, 0, 0], [0, 1, 0], [0, 0, 2]]), r"objects\[0\].*rotation"),
    (lambda d: d["objects"][0].update(confidence=1.5), r"confidence must be a number in \[0, 1\]"),
    (lambda d: d.update(objects="none"), r"not a boxes file"),
    (lambda d: d["objects"][1].update(id=1), r"id 1 is used twice"),
])
def test_bad_boxes_files_name_file_and_object(cap, tmp_path, catalogue, edit, match):
    scene = read_capture(cap)
    doc = _detect_json(scene)
    edit(doc)
    f = tmp_path / "bad.json"
    f.write_text(json.dumps(doc))
    with pytest.raises(CaptureError, match=match) as e:
        read_boxes_file(f, scene.camera.table_from_cam, catalogue.names())
    assert "bad.json" in str(e.value)


def test_missing_or_broken_boxes_file(cap, tmp_path):
    res = subprocess.run([str(BIN / "gg-data"), "grasps", str(cap), "--boxes", str(tmp_path / "nope.json"),
                          "--out", str(tmp_path / "x.npz")], capture_output=True, text=True)
    assert res.returncode == 2 and "nope.json" in res.stderr and "not a file" in res.stderr
    (tmp_path / "broken.json").write_text("{\"objects\": [")
    with pytest.raises(CaptureError, match="broken.json"):
        read_boxes_file(tmp_path / "broken.json", np.eye(4))


def test_labels_json_lifted_boxes(cap, tmp_path, catalogue):
    """The labeller's labels.json: objects with a lifted box_table give grasps, the others are
    listed as skipped; `--boxes labels` reads the capture's own labels.json."""
    scene = read_capture(cap)
    doc = labels_json_from_gt(scene, np.random.default_rng(0))
    gt = {o.object_id: o for o in scene.gt.objects}
    for o in doc["objects"][:-1]:
        o["box_table"] = gt[o["id"]].box_table.to_dict()
    (cap / "labels.json").write_text(json.dumps(doc))
    try:
        objs, T, skipped = objects_from_scene(scene, "labels", boxes_file=cap / "labels.json",
                                              categories=catalogue.names())
        assert [o.object_id for o in objs] == [o["id"] for o in doc["objects"][:-1]]
        assert list(skipped) == [doc["objects"][-1]["id"]] and "no lifted 3D box" in next(iter(skipped.values()))
        cam_pts = scene.instance_mask == objs[0].object_id
        assert cam_pts.any()
        # each box's points are inside the box
        b = objs[0].box_table
        assert points_in_boxes(objs[0].points_table, [b.center], [b.size], [b.R], margin=0.006).all()
        out = tmp_path / "l.npz"
        res = subprocess.run([str(BIN / "gg-data"), "grasps", str(cap), "--boxes", "labels", "--out", str(out)],
                             capture_output=True, text=True)
        assert res.returncode == 0, res.stderr
        d = np.load(out)
        assert str(d["box_source"]) == "labels"
        cam_from_table = invert_rigid(scene.camera.table_from_cam)
        want = gt[doc["objects"][0]["id"]].box_table.transformed(cam_from_table).center
        assert np.allclose(d["objects_box_center_cam"][0], want, atol=1e-9)
    finally:
        (cap / "labels.json").unlink()


def test_pipeline_boxes_file_and_labels(tmp_path, catalogue):
    """`boxes: file` reads boxes_file in each capture folder, `boxes: labels` each labels.json; a
    capture whose file is missing fails alone, naming the file."""
    import yaml

    from goalgrasp_data.dataset.pipeline import load_pipeline, pipeline_from_dict
    from goalgrasp_data.dataset.reader import DatasetReader, validate_dataset
    from goalgrasp_data.dataset.runner import build_dataset
    from goalgrasp_data.errors import ConfigError
    from goalgrasp_data.synth.compose import SynthConfig, make_scene

    caps = tmp_path / "captures"
    for i in range(2):
        scene, meshes = make_scene(catalogue, SynthConfig(), seed=21, index=i, mix="multi")
        write_capture(scene, caps / f"cap_{i}", meshes=meshes)
    scene0 = read_capture(caps / "cap_0")
    (caps / "cap_0" / "mine.json").write_text(json.dumps(_detect_json(scene0, drop_last=False)))
    lab = labels_json_from_gt(scene0, np.random.default_rng(0))
    for o in lab["objects"]:
        o["box_table"] = next(g for g in scene0.gt.objects if g.object_id == o["id"]).box_table.to_dict()
    (caps / "cap_0" / "labels.json").write_text(json.dumps(lab))
    base = {"schema_version": "1.0", "name": "boxes-file", "seed": 3,
            "source": {"kind": "captures", "path": "captures"},
            "store": {"quality": False, "images": False}}
    for boxes, extra in (("file", {"boxes_file": "mine.json"}), ("labels", {})):
        pf = tmp_path / f"{boxes}.yaml"
        pf.write_text(yaml.safe_dump(dict(base, boxes=boxes, **extra)))
        out = tmp_path / f"ds_{boxes}"
        rep = build_dataset(load_pipeline(pf), out, progress=False)
        assert sorted(rep.built) == ["cap_0"], rep.failed
        want = "mine.json" if boxes == "file" else "labels.json"
        assert list(rep.failed) == ["cap_1"] and want in rep.failed["cap_1"]
        attrs, a = DatasetReader(out).scene("cap_0")
        assert attrs["box_source"] == boxes
        assert np.allclose(np.sort(a["objects/box_center"][:, 0]),
                           np.sort([o.box_table.center[0] for o in scene0.gt.objects]), atol=1e-6)
        assert validate_dataset(out) == []
    with pytest.raises(ConfigError, match="needs source.kind captures"):
        pipeline_from_dict(dict(base, source={"kind": "synth", "scenes": 2}, boxes="file"), tmp_path)
    with pytest.raises(ConfigError, match="boxes_file is read only with boxes: file"):
        pipeline_from_dict(dict(base, boxes="gt", boxes_file="x.json"), tmp_path)
    with pytest.raises(ConfigError, match="boxes_file"):
        pipeline_from_dict(dict(base, boxes="file", boxes_file="../x.json"), tmp_path)
