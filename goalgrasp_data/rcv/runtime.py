"""The network forward of RCV's YOLO views on ONNX Runtime (CPU).

Measured on the project's 2-core machine, one thread (benchmarks/bench_target.py, docs/benchmarks.md):
the fused, channels-last PyTorch forward of a 256 px cross-view crop takes ~30 ms, ONNX Runtime's
~20 ms; the 416 px front image 53 -> 39 ms, eight 96 px classifier crops 15 -> 9 ms. YOLO is
85-90 % of a mode-2 target's time, so RCV runs the forward here and keeps everything else as
ultralytics does it (letterbox, NMS, ``Results``): only ``DetectionModel.forward`` of the loaded
network is replaced (``use_onnx``), so outputs differ from the PyTorch path by float32 noise only
(a test checks the detections against it).

The ONNX graph is exported from the network as loaded (``torch.onnx.export``, TorchScript
exporter, dynamic batch and image size) and checked against the PyTorch forward on a random
batch before it is used; a graph whose outputs disagree, or an export that fails, leaves that
view on PyTorch with a warning. Exports are cached under ``cache_root()/onnx`` as ``.npz``
(the graph's bytes, its key and sha256; no pickle), keyed by the weights' sha256 and the
torch / ultralytics / onnx versions, written atomically; an entry that does not check out is
rebuilt, never trusted.

``GG_DATA_RCV_BACKEND=torch`` keeps every view on PyTorch. RCV's inference runs on the CPU (its
predictors are called with ``device="cpu"``); training (``rcv train --device``) stays PyTorch's.
"""

from __future__ import annotations

import copy
import hashlib
import io
import json
import logging
import os
import time
import warnings
from pathlib import Path

import numpy as np

from goalgrasp_data.errors import ConfigError

log = logging.getLogger(__name__)

BACKEND_ENV = "GG_DATA_RCV_BACKEND"
BACKENDS = ("onnx", "torch")
#: ONNX opset of the export (the TorchScript exporter's well-trodden range)
OPSET = 17
#: bump when the export or the check changes (cache entries of older code are not used)
CODE_VERSION = 1
#: the check of an export: max |ORT - torch| over the first output <= ATOL + RTOL * max |torch|
#: (measured: 1.2e-4 on the top view's box coordinates of up to 256 px, 5e-7 on the classifier's
#: probabilities)
ATOL, RTOL = 1e-3, 1e-4
#: what the last ``use_onnx`` calls did, per view: "onnx (cache)", "onnx (exported)", "torch: why"
STATUS: dict[str, str] = {}


def backend() -> str:
    """The backend ``GG_DATA_RCV_BACKEND`` asks for ("onnx", the default, or "torch"); raises
    ``ConfigError`` for anything else."""
    b = os.environ.get(BACKEND_ENV, "onnx").strip().lower() or "onnx"
    if b not in BACKENDS:
        raise ConfigError(f"{BACKEND_ENV}={b!r}: use one of {list(BACKENDS)}")
    return b


def cache_dir() -> Path:
    from goalgrasp_data.resources import cache_root

    return cache_root() / "onnx"


def _installed_version(package: str, attr: str = "__version__", module: str = "__init__") -> str:
    """The version string a package states (``package.attr`` as written in ``package/module.py``),
    read from its source without importing it (importing torch costs seconds); imports it only
    where the file does not state it literally."""
    import importlib
    import importlib.util
    import re

    spec = importlib.util.find_spec(package)
    if spec is not None and spec.submodule_search_locations:
        f = Path(next(iter(spec.submodule_search_locations))) / f"{module}.py"
        try:
            m = re.search(rf"^{attr}\s*=\s*['\"]([^'\"]+)['\"]", f.read_text(), re.M)
        except OSError:
            m = None
        if m:
            return m.group(1)
    mod = importlib.import_module(package if module == "__init__" else f"{package}.{module}")
    return str(getattr(mod, attr))


def cache_key(view: str, meta: dict) -> str:
    """The cache key of one view's export: its weights (sha256 of the ``.npz``), architecture,
    task, class names and image size, and the versions of what builds the graph (torch,
    ultralytics, onnx: read from their sources, not imported, so a cached graph loads without
    them)."""
    entry = {"view": view, "weights": meta.get("sha256"), "arch": meta.get("arch"), "task": meta.get("task"),
             "names": list(meta.get("names", [])), "imgsz": meta.get("imgsz"),
             "torch": _installed_version("torch", module="version"),
             "ultralytics": _installed_version("ultralytics"),
             "onnx": _installed_version("onnx", "version", module="version"), "opset": OPSET, "code": CODE_VERSION}
    return hashlib.sha256(json.dumps(entry, sort_keys=True).encode()).hexdigest()


def _first_output(net):
    """``net`` wrapped to return what ultralytics' predictors read of its eval output: the first
    tensor (decoded boxes (b, 4 + nc [+ angle], anchors) of a detector, probabilities (b, nc) of
    a classifier)."""
    import torch

    class FirstOutput(torch.nn.Module):
        def __init__(self, net):
            super().__init__()
            self.net = net

        def forward(self, x):
            y = self.net(x)
            return y[0] if isinstance(y, (list, tuple)) else y

    return FirstOutput(net)


def export_onnx(net) -> bytes:
    """The ONNX graph (bytes) of a fused eval-mode ultralytics network: input ``images`` (b, 3,
    h, w) float32 in [0, 1], output ``pred`` (the first output, see ``_first_output``), batch and
    image size dynamic (the heads' anchors are computed in the graph)."""
    import torch

    n2 = copy.deepcopy(net)
    for m in n2.modules():
        if hasattr(m, "dynamic"):
            m.dynamic = True                  # anchors from the input's shape, not cached at trace time
    buf = io.BytesIO()
    x = torch.zeros(1, 3, 64, 64)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)     # the TorchScript exporter (torch pinned)
        torch.onnx.export(_first_output(n2), x, buf, dynamo=False, opset_version=OPSET, input_names=["images"],
                          output_names=["pred"], dynamic_axes={"images": {0: "b", 2: "h", 3: "w"}})
    return buf.getvalue()


def session(graph: bytes, threads: int | None = None):
    """An ONNX Runtime CPU session of ``graph`` with ``threads`` intra-op threads (default:
    ``default_threads()``)."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = int(threads or default_threads())
    so.inter_op_num_threads = 1
    so.log_severity_level = 3
    # no spin-waiting between runs: a spinning pool thread takes the core our own code runs on
    # next (bench_rcv.py, 2 threads, 8 scenes: inside YOLO 0.95 s per scene spinning against
    # 0.79-0.89 s on PyTorch; 0.69-0.77 s without spinning, docs/benchmarks.md)
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(graph, so, providers=["CPUExecutionProvider"])


def default_threads() -> int:
    """Intra-op threads of a session: ``torch.get_num_threads()`` where torch is already loaded
    (so ``torch.set_num_threads`` rules both), else ``OMP_NUM_THREADS``, else the CPUs this
    process may use (torch is not imported for this)."""
    import sys

    if "torch" in sys.modules:
        return int(sys.modules["torch"].get_num_threads())
    try:
        n = int(os.environ.get("OMP_NUM_THREADS", "0"))
    except ValueError:
        n = 0
    if n > 0:
        return n
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except (AttributeError, OSError):
        return max(os.cpu_count() or 1, 1)


def check_export(net, sess, imgsz: int) -> float:
    """Run the PyTorch network and the session on the same random batch (2, 3, imgsz, imgsz);
    returns max |difference| of the first output, raises ``ValueError`` past ``ATOL + RTOL * max|torch|``."""
    import torch

    x = torch.rand(2, 3, imgsz, imgsz, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        ref = _first_output(net)(x).numpy()
    out = sess.run(None, {"images": x.numpy()})[0]
    if out.shape != ref.shape:
        raise ValueError(f"output shape {out.shape} is not PyTorch's {ref.shape}")
    err = float(np.abs(out - ref).max())
    if not np.isfinite(err) or err > ATOL + RTOL * float(np.abs(ref).max()):
        raise ValueError(f"outputs differ from PyTorch's by up to {err:.3g}")
    return err


def _entry(folder: Path, view: str, key: str) -> Path:
    return folder / f"{view}-{key[:24]}.npz"


def _read_entry(path: Path, key: str) -> bytes:
    """The graph of a cache entry; raises ``ValueError`` saying what is wrong with it."""
    with np.load(path, allow_pickle=False) as z:
        if not {"graph", "key", "sha256"} <= set(z.files):
            raise ValueError("lacks graph/key/sha256")
        if str(z["key"]) != key:
            raise ValueError("holds another export (key mismatch)")
        graph = z["graph"].tobytes()
        if hashlib.sha256(graph).hexdigest() != str(z["sha256"]):
            raise ValueError("checksum mismatch")
    return graph


def _write_entry(path: Path, key: str, graph: bytes) -> None:
    """Write the entry atomically (``atomic_io.write_npz_atomic``)."""
    from goalgrasp_data.atomic_io import write_npz_atomic

    write_npz_atomic(path, {"graph": np.frombuffer(graph, np.uint8), "key": np.array(key),
                            "sha256": np.array(hashlib.sha256(graph).hexdigest())})


class OnnxForward:
    """Stands in for ``DetectionModel.forward`` / ``ClassificationModel.forward`` at prediction:
    the batch (b, 3, h, w) float32 through the session, the first output back as a tensor."""

    def __init__(self, sess):
        self.sess = sess

    def __deepcopy__(self, memo):          # ultralytics' predictor copies the network; the session is shared
        return self

    def __call__(self, x, *args, **kwargs):
        import torch

        out = self.sess.run(None, {"images": np.ascontiguousarray(x.detach().cpu().numpy(), np.float32)})[0]
        return torch.from_numpy(out)


def onnx_session(net, view: str, meta: dict):
    """The checked ONNX Runtime session of one view's loaded network (from the cache, or exported,
    checked and cached); raises on any failure (the caller keeps PyTorch)."""
    key = cache_key(view, meta)
    path = _entry(cache_dir(), view, key)
    imgsz = int(meta.get("imgsz", 256))
    if path.is_file():
        try:
            sess = session(_read_entry(path, key))
            STATUS[view] = "onnx (cache)"
            return sess
        except Exception as e:                      # truncated, not a zip, wrong content: never trusted
            log.warning("ONNX cache entry %s is unusable (%s: %s); exporting again", path, type(e).__name__, e)
    t0 = time.perf_counter()
    graph = export_onnx(net)
    sess = session(graph)
    err = check_export(net, sess, imgsz)
    log.info("exported the %s view to ONNX in %.2f s (max |diff| %.2g against PyTorch)", view,
             time.perf_counter() - t0, err)
    try:
        _write_entry(path, key, graph)
    except OSError as e:                            # a read-only cache costs only the export
        log.warning("cannot write the ONNX cache entry %s (%s); set GG_DATA_CACHE to a writable folder", path, e)
    STATUS[view] = "onnx (exported)"
    return sess


def use_onnx(net, view: str, meta: dict) -> bool:
    """Run ``net``'s forward on ONNX Runtime from now on (``net.forward`` replaced by an
    ``OnnxForward``) unless ``GG_DATA_RCV_BACKEND`` says torch or the export fails its check
    (then a warning, and the network stays on PyTorch). Returns whether it now runs on ONNX."""
    if backend() == "torch":
        STATUS[view] = f"torch ({BACKEND_ENV}=torch)"
        return False
    if isinstance(getattr(net, "forward", None), OnnxForward):     # a LightPredictor's network: on ONNX already
        return True
    try:
        sess = onnx_session(net, view, meta)
    except Exception as e:
        STATUS[view] = f"torch (ONNX failed: {type(e).__name__}: {e})"
        log.warning("the %s view stays on PyTorch: its ONNX export failed (%s: %s)", view, type(e).__name__, e)
        return False
    net.forward = OnnxForward(sess)
    return True


# ------------------------------------------------------------------------------------------------
# Prediction without torch: a cached graph, ultralytics' pre- and post-processing in numpy
# ------------------------------------------------------------------------------------------------
#: ultralytics' predict defaults RCV uses (``Model.predict``: rect letterbox; NMS IoU 0.7, 300
#: boxes at most, class-aware with a 7680 px offset per class, 30000 candidates at most)
NMS_IOU, MAX_DET, MAX_WH, MAX_NMS, STRIDE, PAD_VALUE = 0.7, 300, 7680, 30000, 32, 114


class _Array(np.ndarray):
    """A numpy array that answers ``.cpu()`` and ``.numpy()`` as a CPU tensor does, so RCV reads
    a ``LightPredictor``'s results as it reads ultralytics' ``Results``."""

    def cpu(self):
        return self

    def numpy(self):
        return np.asarray(self)


def _arr(a) -> _Array:
    return np.asarray(a).view(_Array)


class _Boxes:
    """What RCV reads of ultralytics' ``Boxes`` / ``OBB``: ``xyxy`` (detect) or ``xywhr`` (obb),
    ``conf``, ``cls`` (float32, like theirs)."""

    def __init__(self, data: np.ndarray, rotated: bool):
        self.data = data
        if rotated:                                          # rows [x, y, w, h, conf, cls, angle]
            self.xywhr = _arr(np.concatenate([data[:, :4], data[:, 6:7]], 1))
        else:                                                # rows [x1, y1, x2, y2, conf, cls]
            self.xyxy = _arr(data[:, :4])
        self.conf = _arr(data[:, 4])
        self.cls = _arr(data[:, 5])

    def __len__(self):
        return len(self.data)


class _Probs:
    def __init__(self, p: np.ndarray):
        self.data = _arr(p)


class _Result:
    def __init__(self, names: dict, boxes=None, obb=None, probs=None):
        self.names, self.boxes, self.obb, self.probs = names, boxes, obb, probs


class _Net:
    """Stands in for the network of an ``ultralytics.YOLO``: ``forward`` is the session's
    ``OnnxForward``, ``names`` / ``task`` as the manifest gives them."""

    def __init__(self, sess, names: dict, task: str):
        self.forward = OnnxForward(sess)
        self.names, self.task = names, task


def letterbox(img: np.ndarray, size: int, auto: bool) -> np.ndarray:
    """ultralytics' ``LetterBox(size, auto=auto, stride=32)`` of one image: resized (bilinear) to
    fit ``size`` x ``size`` with its aspect kept, padded grey (114) to the square, or with
    ``auto`` to the next multiple of 32 only."""
    import cv2

    h0, w0 = img.shape[:2]
    r = min(size / h0, size / w0)
    new_unpad = max(round(w0 * r), 1), max(round(h0 * r), 1)
    dw, dh = size - new_unpad[0], size - new_unpad[1]
    if auto:
        dw, dh = np.mod(dw, STRIDE), np.mod(dh, STRIDE)
    dw, dh = dw / 2, dh / 2
    top, bottom = round(dh - 0.1), round(dh + 0.1)
    left, right = round(dw - 0.1), round(dw + 0.1)
    if (w0, h0) != new_unpad:
        img = cv2.resize(img, new_unpad, interpolation=cv2.INTER_LINEAR)
    return cv2.copyMakeBorder(img, top, bottom, left, right, cv2.BORDER_CONSTANT, value=(PAD_VALUE,) * 3)


def _scale_boxes(img1_shape, boxes: np.ndarray, img0_shape, xywh: bool) -> np.ndarray:
    """ultralytics' ``ops.scale_boxes``: boxes (n, 4) float32 from the letterboxed image back to
    the original's pixels (xyxy clipped to the image; xywh not)."""
    gain = min(img1_shape[0] / img0_shape[0], img1_shape[1] / img0_shape[1])
    new_h, new_w = (max(round(x * gain), 1) for x in img0_shape[:2])
    gain_y, gain_x = new_h / img0_shape[0], new_w / img0_shape[1]
    pad_x, pad_y = round((img1_shape[1] - new_w) / 2 - 0.1), round((img1_shape[0] - new_h) / 2 - 0.1)
    b = boxes.copy()
    b[:, 0] -= np.float32(pad_x)
    b[:, 1] -= np.float32(pad_y)
    if not xywh:
        b[:, 2] -= np.float32(pad_x)
        b[:, 3] -= np.float32(pad_y)
    b[:, 0] /= np.float32(gain_x)
    b[:, 1] /= np.float32(gain_y)
    b[:, 2] /= np.float32(gain_x)
    b[:, 3] /= np.float32(gain_y)
    if not xywh:
        h, w = img0_shape[:2]
        b[:, [0, 2]] = b[:, [0, 2]].clip(0, w)
        b[:, [1, 3]] = b[:, [1, 3]].clip(0, h)
    return b


def _order(scores: np.ndarray) -> np.ndarray:
    return np.argsort(-scores, kind="stable")


def nms_xyxy(boxes: np.ndarray, scores: np.ndarray, iou_thr: float) -> np.ndarray:
    """Greedy NMS (torchvision's ``nms``): indices kept, by descending score; boxes (n, 4) xyxy."""
    x1, y1, x2, y2 = boxes.T
    areas = (x2 - x1) * (y2 - y1)
    order = _order(scores)
    keep = []
    while order.size:
        i = order[0]
        keep.append(i)
        rest = order[1:]
        w = np.clip(np.minimum(x2[i], x2[rest]) - np.maximum(x1[i], x1[rest]), 0, None)
        h = np.clip(np.minimum(y2[i], y2[rest]) - np.maximum(y1[i], y1[rest]), 0, None)
        inter = w * h
        with np.errstate(divide="ignore", invalid="ignore"):
            iou = inter / (areas[i] + areas[rest] - inter)
        order = rest[~(iou > iou_thr)]                      # torchvision drops only IoU > thr (NaN kept)
    return np.asarray(keep, np.int64)


def _covariance(b: np.ndarray):
    a, bb, c = b[:, 2] ** 2 / np.float32(12), b[:, 3] ** 2 / np.float32(12), b[:, 4]
    cos, sin = np.cos(c), np.sin(c)
    cos2, sin2 = cos ** 2, sin ** 2
    return a * cos2 + bb * sin2, a * sin2 + bb * cos2, (a - bb) * cos * sin


def batch_probiou(b1: np.ndarray, b2: np.ndarray, eps: float = 1e-7) -> np.ndarray:
    """ultralytics' ``metrics.batch_probiou`` (n, m) of rotated boxes (n, 5), (m, 5) xywhr."""
    eps = np.float32(eps)
    x1, y1 = b1[:, 0:1], b1[:, 1:2]
    x2, y2 = b2[None, :, 0], b2[None, :, 1]
    a1, bb1, c1 = (v[:, None] for v in _covariance(b1))
    a2, bb2, c2 = (v[None] for v in _covariance(b2))
    den = (a1 + a2) * (bb1 + bb2) - (c1 + c2) ** 2 + eps
    t1 = (((a1 + a2) * (y1 - y2) ** 2 + (bb1 + bb2) * (x1 - x2) ** 2) / den) * np.float32(0.25)
    t2 = (((c1 + c2) * (x2 - x1) * (y1 - y2)) / den) * np.float32(0.5)
    t3 = np.log(((a1 + a2) * (bb1 + bb2) - (c1 + c2) ** 2)
                / (4 * np.sqrt(np.clip(a1 * bb1 - c1 ** 2, 0, None) * np.clip(a2 * bb2 - c2 ** 2, 0, None)) + eps)
                + eps) * np.float32(0.5)
    bd = np.clip(t1 + t2 + t3, eps, np.float32(100.0))
    hd = np.sqrt(np.float32(1.0) - np.exp(-bd) + eps)
    return np.float32(1) - hd


def nms_rotated(boxes: np.ndarray, scores: np.ndarray, iou_thr: float) -> np.ndarray:
    """ultralytics' fast NMS of rotated boxes (``TorchNMS.fast_nms`` with ``batch_probiou``):
    a box is dropped when any higher-scoring box overlaps it past ``iou_thr``."""
    if not len(boxes):
        return np.zeros(0, np.int64)
    order = _order(scores)
    ious = np.triu(batch_probiou(boxes[order], boxes[order]), k=1)
    return order[~(ious > iou_thr).any(0)]


def non_max_suppression(pred: np.ndarray, conf: float, rotated: bool, nc: int) -> list[np.ndarray]:
    """ultralytics' ``nms.non_max_suppression`` (best class per box, class-aware) of a batch of
    raw outputs (b, 4 + nc [+ angle], anchors) float32: per image (k, 6) [x1, y1, x2, y2, conf,
    cls], or with ``rotated`` (k, 7) [x, y, w, h, conf, cls, angle]."""
    extra = pred.shape[1] - nc - 4
    out = []
    for x in pred.transpose(0, 2, 1):
        x = x[x[:, 4:4 + nc].max(1) > conf]
        if not rotated:
            xy, wh = x[:, :2], x[:, 2:4] / np.float32(2)
            x = np.concatenate([xy - wh, xy + wh, x[:, 4:]], 1)
        if not len(x):
            out.append(np.zeros((0, 6 + extra), np.float32))
            continue
        cls = x[:, 4:4 + nc]
        j = cls.argmax(1)
        c = cls[np.arange(len(x)), j]
        x = np.concatenate([x[:, :4], c[:, None], j[:, None].astype(np.float32), x[:, 4 + nc:]], 1)[c > conf]
        if len(x) > MAX_NMS:
            x = x[_order(x[:, 4])[:MAX_NMS]]
        off = x[:, 5:6] * np.float32(MAX_WH)
        if rotated:
            i = nms_rotated(np.concatenate([x[:, :2] + off, x[:, 2:4], x[:, -1:]], 1), x[:, 4], NMS_IOU)
        else:
            i = nms_xyxy(x[:, :4] + off, x[:, 4], NMS_IOU)
        out.append(x[i[:MAX_DET]])
    return out


class LightPredictor:
    """One RCV view's network on ONNX Runtime with ultralytics' prediction around it
    (letterbox, NMS, scaling back; for the classifier its crop transform) done in numpy and
    OpenCV, so inference imports neither torch, torchvision, ultralytics nor onnx.
    ``predict`` takes and returns what ``ultralytics.YOLO.predict`` does for what RCV reads of
    it: BGR uint8 images in, per image a result with ``boxes`` (detect: ``xyxy``, ``cls``,
    ``conf``), ``obb`` (``xywhr``, ...) or ``probs.data`` (classify), pixels of the image given.
    Built by ``light_predictor`` from a cached, checked graph only."""

    def __init__(self, sess, view: str, meta: dict):
        self.sess, self.view = sess, view
        self.task = meta["task"]
        self.names = dict(enumerate(meta["names"]))
        self.model = _Net(sess, self.names, self.task)

    def _run(self, x: np.ndarray) -> np.ndarray:
        return self.sess.run(None, {"images": np.ascontiguousarray(x, np.float32)})[0]

    def predict(self, images_bgr, imgsz: int, conf: float = 0.25, verbose: bool = False, device: str = "cpu"):
        images = [np.asarray(im) for im in images_bgr]
        if not images:
            return []
        size = max(-(-int(imgsz) // STRIDE) * STRIDE, STRIDE)
        if self.task == "classify":
            return self._classify(images, int(imgsz))
        auto = len({im.shape for im in images}) == 1
        lb = np.stack([letterbox(im, size, auto) for im in images])
        x = lb[..., ::-1].transpose(0, 3, 1, 2).astype(np.float32) / np.float32(255)
        rotated = self.task == "obb"
        preds = non_max_suppression(self._run(x), conf, rotated, len(self.names))
        out = []
        for p, im in zip(preds, images, strict=True):
            p = p.copy()
            p[:, :4] = _scale_boxes(x.shape[2:], p[:, :4], im.shape, xywh=rotated)
            b = _Boxes(p, rotated)
            out.append(_Result(self.names, obb=b) if rotated else _Result(self.names, boxes=b))
        return out

    def _classify(self, images: list[np.ndarray], size: int):
        """torchvision's ``Resize(size)`` (shorter side, bilinear, on PIL), ``CenterCrop(size)``,
        ``ToTensor`` of the RGB crops, as ultralytics' ``classify_transforms`` (mean 0, std 1)."""
        batch = []
        for im in images:
            rgb = np.ascontiguousarray(im[..., ::-1])
            h, w = rgb.shape[:2]
            if (h, w) != (size, size):
                from PIL import Image

                short, long_ = (w, h) if w <= h else (h, w)
                nl = int(size * long_ / short)
                nw, nh = (size, nl) if w <= h else (nl, size)
                rgb = np.asarray(Image.fromarray(rgb).resize((nw, nh), Image.BILINEAR))
                top, left = int(round((nh - size) / 2.0)), int(round((nw - size) / 2.0))
                rgb = rgb[top:top + size, left:left + size]
            batch.append(rgb.transpose(2, 0, 1))
        x = np.stack(batch).astype(np.float32) / np.float32(255)
        probs = self._run(x)
        return [_Result(self.names, probs=_Probs(p)) for p in probs]


def light_predictor(view: str, meta: dict) -> LightPredictor | None:
    """A ``LightPredictor`` of one view from its cached, checked export (``onnx_session``'s
    entry for these weights and versions), or None where there is none yet or it does not check
    out (the caller then loads the network with torch, which exports and caches it) or where
    ``GG_DATA_RCV_BACKEND`` asks for torch."""
    if backend() == "torch":
        return None
    key = cache_key(view, meta)
    path = _entry(cache_dir(), view, key)
    if not path.is_file():
        return None
    try:
        sess = session(_read_entry(path, key))
    except Exception as e:                          # truncated, not a zip, wrong content: never trusted
        log.warning("ONNX cache entry %s is unusable (%s: %s); exporting again", path, type(e).__name__, e)
        return None
    STATUS[view] = "onnx (cache)"
    return LightPredictor(sess, view, meta)
