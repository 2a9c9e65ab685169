"""RCV's YOLO forward on ONNX Runtime (``rcv.runtime``): the same detections as the PyTorch
forward, a cache entry that does not check out is exported again, an export that disagrees
with PyTorch is not used, and ``GG_DATA_RCV_BACKEND=torch`` keeps PyTorch."""

import numpy as np
import pytest

from goalgrasp_data.errors import ConfigError
from goalgrasp_data.grasp.sources import objects_from_scene
from goalgrasp_data.rcv import runtime
from goalgrasp_data.rcv.detect import RCVModel
from goalgrasp_data.synth.compose import SynthConfig, make_scene


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("GG_DATA_CACHE", str(tmp_path))
    monkeypatch.delenv(runtime.BACKEND_ENV, raising=False)
    return tmp_path / "onnx"


def _model(backend, monkeypatch, views=("front", "top", "side", "classify")):
    monkeypatch.setenv(runtime.BACKEND_ENV, backend)
    m = RCVModel()
    for v in views:
        if v in m.views:
            m._model(v)
    return m


def test_onnx_detections_are_the_pytorch_ones(cache, catalogue, monkeypatch):
    m_t = _model("torch", monkeypatch)
    assert not isinstance(m_t._model("top").model.forward, runtime.OnnxForward)
    m_o = _model("onnx", monkeypatch)
    for v in m_o.views:                               # every view runs on ONNX Runtime, from a cache entry
        assert isinstance(m_o._model(v).model.forward, runtime.OnnxForward), runtime.STATUS[v]
        assert len(list(cache.glob(f"{v}-*.npz"))) == 1
        # no spin-waiting pool threads: they took the core our own code needed (docs/benchmarks.md)
        opts = m_o._model(v).model.forward.sess.get_session_options()
        assert opts.get_session_config_entry("session.intra_op.allow_spinning") == "0"
    m_l = _model("onnx", monkeypatch)                # the cache is filled: torch-free predictors
    for v in m_l.views:
        assert isinstance(m_l._model(v), runtime.LightPredictor), v
    n = 0
    for i in (0, 2, 5):                               # seed 997: 10, 6 and 7 objects
        scene, _ = make_scene(catalogue, SynthConfig(), 997, i)
        o_t, _, _ = objects_from_scene(scene, "rcv", m_t)
        o_o, _, _ = objects_from_scene(scene, "rcv", m_o)
        o_l, _, _ = objects_from_scene(scene, "rcv", m_l)
        assert [o.category for o in o_o] == [o.category for o in o_t] == [o.category for o in o_l]
        for a, b, c in zip(o_t, o_o, o_l, strict=True):
            np.testing.assert_allclose(b.box_table.center, a.box_table.center, atol=1e-4)
            np.testing.assert_allclose(b.box_table.size, a.box_table.size, atol=1e-4)
            # ultralytics' pre- and post-processing in numpy: the same boxes to the bit
            np.testing.assert_array_equal(c.box_table.center, b.box_table.center)
            np.testing.assert_array_equal(c.box_table.size, b.box_table.size)
        n += len(o_t)
    assert n >= 15


def test_light_predictor_is_ultralytics_predict(cache, monkeypatch):
    """``runtime.LightPredictor`` (numpy letterbox, NMS, scaling; the classifier's transform)
    returns bit for bit what ``ultralytics.YOLO.predict`` does around the same ONNX forward: one
    image, a batch of one shape (rect letterbox) and of mixed shapes (square), two thresholds."""
    from goalgrasp_data.rcv.weights import load_yolo

    m = _model("onnx", monkeypatch)                  # exports and caches every view
    rng = np.random.default_rng(0)
    for v in m.views:
        meta, size = m.manifest["weights"][v], m.manifest["imgsz"][v]
        light = load_yolo(m.dir, v, meta)
        assert isinstance(light, runtime.LightPredictor)
        monkeypatch.setattr(runtime, "light_predictor", lambda *a: None)
        y = load_yolo(m.dir, v, meta)                   # ultralytics' YOLO on the same session's graph
        monkeypatch.undo()
        monkeypatch.setenv("GG_DATA_CACHE", str(cache.parent))
        assert runtime.use_onnx(y.model, v, meta)
        if v == "classify":
            ims = [rng.integers(0, 255, (size, size, 3), dtype=np.uint8) for _ in range(5)]
            for a, b in zip(y.predict(ims, imgsz=size, verbose=False, device="cpu"),
                            light.predict(ims, imgsz=size, verbose=False, device="cpu"), strict=True):
                np.testing.assert_array_equal(b.probs.data.cpu().numpy(), a.probs.data.cpu().numpy())
            continue
        n = 0
        for shapes in ([(480, 640)], [(200, 300)] * 3, [(150, 256), (256, 100), (90, 90)]):
            ims = []
            for h, w in shapes:                         # coloured blocks on grey: something to detect
                im = np.full((h, w, 3), 30, np.uint8)
                for _ in range(6):
                    x0, y0 = rng.integers(0, w - 20), rng.integers(0, h - 20)
                    im[y0:y0 + rng.integers(10, 60), x0:x0 + rng.integers(10, 60)] = rng.integers(0, 255, 3)
                ims.append(im)
            for conf in (0.01, 0.25):
                for a, b in zip(y.predict(ims, imgsz=size, conf=conf, verbose=False, device="cpu"),
                                light.predict(ims, imgsz=size, conf=conf, verbose=False, device="cpu"), strict=True):
                    if v == "top":
                        np.testing.assert_array_equal(b.obb.xywhr.numpy(), a.obb.xywhr.cpu().numpy())
                        ba, bb = a.obb, b.obb
                    else:
                        np.testing.assert_array_equal(b.boxes.xyxy.numpy(), a.boxes.xyxy.cpu().numpy())
                        ba, bb = a.boxes, b.boxes
                    np.testing.assert_array_equal(bb.conf.numpy(), ba.conf.cpu().numpy())
                    np.testing.assert_array_equal(bb.cls.numpy(), ba.cls.cpu().numpy())
                    n += len(bb)
        assert n >= 20, v


@pytest.mark.parametrize("damage", ["truncate", "garbage", "other_key"])
def test_a_bad_cache_entry_is_exported_again(cache, monkeypatch, damage):
    _model("onnx", monkeypatch, views=("side",))
    (entry,) = cache.glob("side-*.npz")
    good = entry.read_bytes()
    if damage == "truncate":
        entry.write_bytes(good[: len(good) // 2])
    elif damage == "garbage":
        entry.write_bytes(b"\x00" * 1000)
    else:                                             # a valid entry of another key under this name
        with np.load(entry) as z:
            graph = z["graph"].tobytes()
        runtime._write_entry(entry, "0" * 64, graph)
    m = _model("onnx", monkeypatch, views=("side",))
    assert runtime.STATUS["side"] == "onnx (exported)"
    assert isinstance(m._model("side").model.forward, runtime.OnnxForward)
    assert entry.read_bytes() != (good[: len(good) // 2] if damage == "truncate" else b"\x00" * 1000)
    m = _model("onnx", monkeypatch, views=("side",))
    assert runtime.STATUS["side"] == "onnx (cache)"    # the rewritten entry checks out


def test_an_export_that_disagrees_with_pytorch_is_not_used(cache, monkeypatch):
    monkeypatch.setattr(runtime, "ATOL", -1.0)         # no export can pass this check
    m = _model("onnx", monkeypatch, views=("top",))
    assert not isinstance(m._model("top").model.forward, runtime.OnnxForward)
    assert runtime.STATUS["top"].startswith("torch (ONNX failed: ValueError")
    assert not list(cache.glob("top-*.npz"))           # nothing unchecked is cached
    scene_img = np.zeros((256, 256, 3), np.uint8)
    assert len(m.predict("top", [scene_img], 0.25)) == 1   # and PyTorch still predicts


def test_backend_setting(cache, monkeypatch):
    monkeypatch.setenv(runtime.BACKEND_ENV, "torch")
    assert runtime.backend() == "torch"
    m = _model("torch", monkeypatch, views=("front",))
    assert runtime.STATUS["front"].startswith("torch (")
    assert not cache.exists()
    monkeypatch.setenv(runtime.BACKEND_ENV, "tensorrt")
    with pytest.raises(ConfigError, match="GG_DATA_RCV_BACKEND='tensorrt'"):
        runtime.backend()
    del m


def test_cache_key_follows_the_weights():
    meta = {"sha256": "a" * 64, "arch": "yolov8n.yaml", "task": "detect", "names": ["x"], "imgsz": 256}
    k = runtime.cache_key("front", meta)
    assert k == runtime.cache_key("front", dict(meta))
    assert k != runtime.cache_key("front", {**meta, "sha256": "b" * 64})
    assert k != runtime.cache_key("side", meta)
