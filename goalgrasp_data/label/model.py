"""Model pre-labels for the labelling tool: the RCV model loaded once, run on one thread.

Where a suggestion's time went (the 2-core machine under load, load average about 10):
not in RCV itself (about 0.5 s per scene on one idle core) but in the threads around it. The
server ran each suggest request on whichever worker thread of its pool was free, and each such
thread drove its own set of torch (OpenMP) threads, whose idle workers spin while waiting for
work; the model's four YOLO files were also read on the first request. The code before this
module took 38 s for the first suggestion and 12-16 s for each one after (same captures, same
load, FastAPI's test client); with the model loaded at start on **one dedicated thread** with
one torch thread, 1.5-1.7 s each. Measured beside it: one ``detect_scene`` took 2-9 s on the
process's main thread with torch's two threads, 0.5 s with one, and 0.5-0.9 s on a fresh thread
with either; on the model's own thread one or two torch threads give about the same. ``benchmarks/bench_label.py`` times the path ``gg-data label``
runs, against ``benchmarks/bench_rcv.py`` in the same run (docs/benchmarks.md).

So the model lives on one thread with a fixed torch thread count (``threads``, default 1,
``gg-data label --model-threads``), is loaded when the server starts (``load``), and requests
queue for it. Not changed here (``rcv/detect.py`` is shared with ``gg-data rcv detect``): a
public ``RCVModel.load()`` reading every view's weights (``_load`` calls the per-view loader
itself), and one place in ``rcv.detect`` that sets torch's thread count for inference rather
than leaving it to the process default.

Since then the shipped model runs on onnxruntime: torch is set only where a model brought it
into the process (importing it to set its thread count cost 4.6 s of the start), each network
is called once on a blank image at load (the first suggestion does not pay the runtime's
setup), and each capture's suggestions are kept (``CACHE_SIZE``) and can be made ahead
(``prefetch``, when an image opens).

``status()`` is what the page polls to show progress: the phase (``loading`` from the moment
``load`` is called, ``ready``, ``running``, ``error``), what the running request is doing, and
for how long.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor


class ModelRunner:
    """The RCV model of ``model_dir`` (None: the shipped model) on one thread with ``threads``
    torch threads (0: leave torch's default). A model whose classes are not all label
    ``classes`` (the shipped model under a user's catalogue) still suggests: its detections of
    other classes carry the shape class of their points, ``unknown:<shape_class>``
    (``views.label_category``), and the detector's boxes fitted to points no class explains
    show at any threshold (``views.suggestions``; ``shapes`` True)."""

    def __init__(self, model_dir, classes: list[str], threads: int = 1):
        self.model_dir, self.classes, self.threads = model_dir, list(classes), int(threads)
        self._ex = ThreadPoolExecutor(1, thread_name_prefix="gg-label-model", initializer=self._init_thread)
        self._model = None
        self._cache: dict = {}
        self._lock = threading.Lock()
        self._detect_conf = 0.25
        #: the model's classes outside the label classes (their boxes carry shape classes)
        self.outside: list[str] = []
        try:                                           # the manifest only; the weights load in ``load``
            from goalgrasp_data.rcv.detect import RCVModel

            m = RCVModel(model_dir)
            self.model_classes = list(m.classes)
            self.outside = [c for c in m.classes if c not in self.classes]
            self._detect_conf = m.detect_conf
        except Exception:                              # noqa: BLE001 - reported by ``load`` / ``suggest``
            self.model_classes = []
        self._status = {"phase": "not loaded", "step": "", "since": time.time(), "queued": 0, "load_s": None,
                        "shapes": bool(self.outside)}

    def _init_thread(self):
        """The model thread's torch thread count, where torch is in the process at all: the
        shipped model runs on onnxruntime, and importing torch only to set it cost 4.6 s of the
        server's start (measured on the busy 2-core machine). ``_run`` sets it later if torch
        came in with a model."""
        import sys

        if self.threads > 0 and "torch" in sys.modules and not getattr(self, "_torch_set", False):
            sys.modules["torch"].set_num_threads(self.threads)
            self._torch_set = True

    def _set(self, **kw):
        with self._lock:
            self._status.update(kw)

    def status(self) -> dict:
        with self._lock:
            s = dict(self._status)
        s["elapsed_s"] = round(time.time() - s.pop("since"), 2)
        return s

    def _load(self):
        if self._model is not None:
            return self._model
        from goalgrasp_data.rcv.detect import RCVModel

        if self._status["phase"] != "loading":
            self._set(phase="loading", step="loading the model", since=time.time())
        t0 = time.perf_counter()
        try:
            m = RCVModel(self.model_dir)
            for v in ("front", "top", "side") + (("classify",) if m.has_classifier else ()):
                m._model(v)                            # every YOLO file read now, not on the first request
            self._set(step="warming up")
            self._warm_up(m)
        except Exception as e:
            self._set(phase="error", step=str(e), since=time.time())
            raise
        self._model = m
        self._set(phase="ready", step="", since=time.time(), load_s=round(time.perf_counter() - t0, 2))
        return m

    @staticmethod
    def _warm_up(m):
        """One call of each view's network on a blank image, so that the first suggestion does not
        pay the runtime's first-call setup (measured: seconds on a busy 2-core machine)."""
        import numpy as np

        for v, size in (("front", (480, 640)), ("top", (256, 256)), ("side", (256, 256))):
            m.predict(v, [np.zeros(size + (3,), np.uint8)], 0.99)
        if m.has_classifier:
            m.classify(np.zeros((480, 640, 3), np.uint8), np.array([[100.0, 100, 200, 200]]))

    def load(self):
        """Start loading the model on its thread (returns at once; a Future). The status says
        ``loading`` from this call on, so a page asking at once never reads "not loaded"."""
        if self._model is None:
            self._set(phase="loading", step="loading the model", since=time.time())
        return self._ex.submit(self._load)

    @property
    def detect_conf(self) -> float:
        """The model's validated front-view threshold (manifest ``detect_conf``): the default score threshold."""
        return self._detect_conf

    #: suggestions kept per (capture key, threshold): a capture opened is detected once
    CACHE_SIZE = 16

    def _run(self, scene, table_from_cam, min_score, key):
        if key is not None and key in self._cache:
            return self._cache[key]
        m = self._load()
        self._init_thread()
        from goalgrasp_data.label.views import suggestions

        self._set(phase="running", step="detecting", since=time.time())
        try:
            out = suggestions(scene, table_from_cam, m, self.detect_conf if min_score is None else min_score,
                              progress=lambda step: self._set(step=step), classes=self.classes)
        finally:
            self._set(phase="ready", step="", since=time.time())
        if key is not None:
            self._cache[key] = out
            while len(self._cache) > self.CACHE_SIZE:
                self._cache.pop(next(iter(self._cache)))
        return out

    def suggest(self, scene, table_from_cam, min_score: float | None = None, key=None) -> list[dict]:
        """Pre-labels of one capture (``views.suggestions``), run on the model thread; blocks the
        calling request thread until they are ready. Scores below ``min_score`` (default: the
        model's ``detect_conf``) are not lifted at all. ``key`` (the capture's files and their
        times): the answer is kept, and one already made for it (``prefetch``) is given at once."""
        import copy

        with self._lock:
            self._status["queued"] += 1

        def job():
            with self._lock:
                self._status["queued"] -= 1
            t = self.detect_conf if min_score is None else float(min_score)
            return self._run(scene, table_from_cam, t, None if key is None else (key, t))

        return copy.deepcopy(self._ex.submit(job).result())

    def prefetch(self, scene, table_from_cam, key) -> bool:
        """Detect a capture just opened in the background, at the default threshold, when nothing
        waits for the model (after its load, if it is loading): its suggestions are then ready
        when asked for.
        Returns whether a job was queued."""
        with self._lock:
            busy = self._status["queued"] > 0 or self._status["phase"] not in ("ready", "loading")
        t = self.detect_conf
        if busy or (key, t) in self._cache:
            return False
        self._ex.submit(lambda: self._run(scene, table_from_cam, t, (key, t)))
        return True

    def close(self):
        self._ex.shutdown(wait=False, cancel_futures=True)
