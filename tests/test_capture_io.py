"""Capture folder round trip, and a clear error for every bad input."""

import json

import cv2
import numpy as np
import pytest

from goalgrasp_data.errors import CaptureError
from goalgrasp_data.geometry import Box3D, look_at_cam
from goalgrasp_data.scene import Camera, ObjectGT, Scene, SceneGT, ShapeClass
from goalgrasp_data.scene.capture_io import read_capture, write_capture

W, H = 64, 48


def make_scene(rng):
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    cam = Camera(K, W, H, 1000.0, look_at_cam([0.4, 0, 0.5], [0, 0, 0]))
    depth = (np.round(rng.uniform(0.4, 0.9, (H, W)) * 1000) / 1000).astype(np.float32)
    depth[0, :5] = 0
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    mask = np.zeros((H, W), np.int32)
    mask[10:20, 10:30] = 1
    obj = ObjectGT(1, "mug", ShapeClass.CONTAINER, Box3D.from_yaw([0.1, 0, 0.04], [0.1, 0.08, 0.08], 0.3),
                   np.eye(4), None, 0.75, 200, 267)
    return Scene(rgb, depth, cam, mask, SceneGT((obj,), "single", 3, 4, None, {}), "s")


def test_round_trip(tmp_path, rng):
    sc = make_scene(rng)
    write_capture(sc, tmp_path / "cap")
    back = read_capture(tmp_path / "cap")
    np.testing.assert_array_equal(back.rgb, sc.rgb)
    np.testing.assert_array_equal(back.depth, sc.depth)          # mm-exact depth survives exactly
    np.testing.assert_array_equal(back.instance_mask, sc.instance_mask)
    np.testing.assert_allclose(back.camera.K, sc.camera.K)
    np.testing.assert_allclose(back.camera.table_from_cam, sc.camera.table_from_cam)
    o, o2 = sc.gt.objects[0], back.gt.objects[0]
    assert (o2.category, o2.shape_class, o2.visible_fraction) == (o.category, o.shape_class, o.visible_fraction)
    np.testing.assert_allclose(o2.box_table.corners(), o.box_table.corners())
    assert back.gt.mix == "single" and back.gt.seed == 3 and back.gt.index == 4
    assert not list(tmp_path.glob(".*partial*"))
    with pytest.raises(CaptureError, match="already exists"):
        write_capture(sc, tmp_path / "cap")
    write_capture(sc, tmp_path / "cap", overwrite=True, jpeg_quality=95)
    assert read_capture(tmp_path / "cap").rgb.shape == (H, W, 3)


@pytest.fixture
def cap(tmp_path, rng):
    return write_capture(make_scene(rng), tmp_path / "cap")


def expect(cap, name, match):
    with pytest.raises(CaptureError) as e:
        read_capture(cap)
    assert name in str(e.value.path) or name == str(e.value.path.name), e.value
    assert match in str(e.value), str(e.value)


def test_missing_files(cap):
    (cap / "depth.png").unlink()
    expect(cap, "depth.png", "missing")


def test_missing_rgb(cap):
    (cap / "rgb.png").unlink()
    expect(cap, "cap", "no colour image")


def test_missing_folder(tmp_path):
    with pytest.raises(CaptureError, match="does not exist"):
        read_capture(tmp_path / "nope")


def test_depth_wrong_size(cap):
    cv2.imwrite(str(cap / "depth.png"), np.full((H + 2, W), 700, np.uint16))
    expect(cap, "depth.png", "register depth")


@pytest.mark.parametrize("img", [np.full((H, W), 7, np.uint8), np.full((H, W, 3), 700, np.uint16)])
def test_depth_wrong_dtype(cap, img):
    cv2.imwrite(str(cap / "depth.png"), img)
    expect(cap, "depth.png", "single-channel uint16")


def test_depth_all_zero(cap):
    cv2.imwrite(str(cap / "depth.png"), np.zeros((H, W), np.uint16))
    expect(cap, "depth.png", "zero everywhere")


def test_corrupt_image(cap):
    (cap / "rgb.png").write_bytes(b"\x89PNG not really")
    expect(cap, "rgb.png", "cannot be decoded")


def edit_camera(cap, edit):
    """Apply ``edit(dict)`` to the capture's camera.json in place."""
    d = json.loads((cap / "camera.json").read_text())
    edit(d)
    (cap / "camera.json").write_text(json.dumps(d))


def test_intrinsics_do_not_fit_image(cap):
    edit_camera(cap, lambda d: d["K"][0].__setitem__(2, 400.0))
    expect(cap, "camera.json", "intrinsics do not fit the image")


def test_rgb_size_differs_from_camera(cap):
    cv2.imwrite(str(cap / "rgb.png"), np.zeros((H, W + 4, 3), np.uint8))
    expect(cap, "rgb.png", "intrinsics do not fit the image")


def test_bad_json_and_schema(cap):
    (cap / "camera.json").write_text("{not json")
    expect(cap, "camera.json", "not valid JSON")
    (cap / "camera.json").write_text(json.dumps({"schema_version": "1.0.0", "width": W, "height": H,
                                                 "K": [[1, 0], [0, 1]]}))
    expect(cap, "camera.json", "K")


def test_schema_version_mismatch(cap):
    edit_camera(cap, lambda d: d.__setitem__("schema_version", "2.0.0"))
    expect(cap, "camera.json", "upgrade goalgrasp-data")


def test_not_rigid_extrinsic(cap):
    edit_camera(cap, lambda d: d["table_from_cam"][0].__setitem__(0, 3.0))
    expect(cap, "camera.json", "not a rigid transform")


def test_bad_mask(cap):
    cv2.imwrite(str(cap / "mask.png"), np.zeros((H, W - 1), np.uint16))
    expect(cap, "mask.png", "instance mask")
