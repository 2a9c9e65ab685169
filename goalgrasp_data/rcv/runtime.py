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


def cache_key(view: str, meta: dict) -> str:
    """The cache key of one view's export: its weights (sha256 of the ``.npz``), architecture,
    task, class names and image size, and the versions of what builds the graph."""
    import onnx
    import torch
    import ultralytics

    entry = {"view": view, "weights": meta.get("sha256"), "arch": meta.get("arch"), "task": meta.get("task"),
             "names": list(meta.get("names", [])), "imgsz": meta.get("imgsz"), "torch": torch.__version__,
             "ultralytics": ultralytics.__version__, "onnx": onnx.__version__, "opset": OPSET, "code": CODE_VERSION}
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
    ``torch.get_num_threads()``, so ``OMP_NUM_THREADS`` / ``torch.set_num_threads`` rule both)."""
    import onnxruntime as ort
    import torch

    so = ort.SessionOptions()
    so.intra_op_num_threads = int(threads or torch.get_num_threads())
    so.inter_op_num_threads = 1
    so.log_severity_level = 3
    # no spin-waiting between runs: a spinning pool thread takes the core our own code runs on
    # next (bench_rcv.py, 2 threads, 8 scenes: inside YOLO 0.95 s per scene spinning against
    # 0.79-0.89 s on PyTorch; 0.69-0.77 s without spinning, docs/benchmarks.md)
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(graph, so, providers=["CPUExecutionProvider"])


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
    try:
        sess = onnx_session(net, view, meta)
    except Exception as e:
        STATUS[view] = f"torch (ONNX failed: {type(e).__name__}: {e})"
        log.warning("the %s view stays on PyTorch: its ONNX export failed (%s: %s)", view, type(e).__name__, e)
        return False
    net.forward = OnnxForward(sess)
    return True
