"""Inference with the shipped RCV model on fixed synthetic scenes of a seed never used in
training (the recipe trains on seed 7001)."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from goalgrasp_data.cli import main
from goalgrasp_data.geometry import box_iou_3d
from goalgrasp_data.rcv.detect import DEFAULT_MODEL, RCVModel, detect_scene
from goalgrasp_data.scene.capture_io import write_capture
from goalgrasp_data.synth.compose import SynthConfig, make_scene

IOU_FLOOR = 0.5


@pytest.fixture(scope="module")
def model():
    return RCVModel()


def best_iou(det, objects):
    ious = [box_iou_3d(([det.box_table.center], [det.box_table.size], [det.box_table.R]),
                       ([o.box_table.center], [o.box_table.size], [o.box_table.R]))[0, 0] for o in objects]
    return max(ious), objects[int(np.argmax(ious))]


def test_shipped_model_recovers_a_single_object(model, catalogue):
    m = json.loads((DEFAULT_MODEL / "manifest.json").read_text())
    assert m["recipe"]["seed"] != 4242
    scene, _ = make_scene(catalogue, SynthConfig(), seed=4242, index=0, mix="single")
    dets = [d for d in detect_scene(scene, model, scene.camera.table_from_cam) if d.box_table is not None]
    assert dets, "no detection"
    iou, obj = best_iou(max(dets, key=lambda d: d.confidence), scene.gt.objects)
    assert iou >= IOU_FLOOR
    assert np.all(np.abs(dets[0].box_table.R[:, 2] - [0, 0, 1]) < 1e-9)      # yaw-only, table frame


def test_cli_detect_writes_boxes_in_both_frames(tmp_path, catalogue):
    scene, meshes = make_scene(catalogue, SynthConfig(), seed=4242, index=1, mix="multi")
    write_capture(scene, tmp_path / "cap", meshes=meshes)
    res = CliRunner().invoke(main, ["rcv", "detect", str(tmp_path / "cap"), "--out", str(tmp_path / "b.json")])
    assert res.exit_code == 0, res.output
    data = json.loads((tmp_path / "b.json").read_text())
    T = np.array(data["table_from_cam"])
    lifted = [o for o in data["objects"] if "box_table" in o]
    assert lifted
    for o in lifted:                                   # the camera-frame box is the same box
        c_t, c_c = np.array(o["box_table"]["center"]), np.array(o["box_cam"]["center"])
        np.testing.assert_allclose(T[:3, :3] @ c_c + T[:3, 3], c_t, atol=1e-9)
