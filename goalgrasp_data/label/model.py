"""Model pre-labels for the labelling tool: the RCV model loaded once, run on one thread.

Where a suggestion's time went (measured on the 2-core machine, `benchmarks/bench_label.py`): not
in RCV itself (about 0.5 s per scene, `benchmarks/bench_rcv.py`) but in the threads around it.
The server answers each request on a worker thread of its pool, and torch's intra-op threads
(two on this machine) spin-wait for each other on cores that the other request threads and
processes also want; under load one `detect_scene` took 2-10 s instead of 0.5 s, and the first
request also paid for loading the four YOLO models. So the model lives on **one dedicated
thread** with a fixed torch thread count (``threads``, default 1, `gg-data label
--model-threads`), is loaded when the server starts (``load``), and requests queue for it.

``status()`` is what the page polls to show progress: the phase (``loading``, ``ready``,
``running``, ``error``), what the running request is doing, and for how long.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

from goalgrasp_data.errors import CaptureError


class ModelRunner:
    """The RCV model of ``model_dir`` (None: the shipped model) on one thread with ``threads``
    torch threads (0: leave torch's default). Its classes must be label ``classes``."""

    def __init__(self, model_dir, classes: list[str], threads: int = 1):
        self.model_dir, self.classes, self.threads = model_dir, list(classes), int(threads)
        self._ex = ThreadPoolExecutor(1, thread_name_prefix="gg-label-model", initializer=self._init_thread)
        self._model = None
        self._lock = threading.Lock()
        self._status = {"phase": "not loaded", "step": "", "since": time.time(), "queued": 0, "load_s": None}

    def _init_thread(self):
        if self.threads > 0:
            import torch

            torch.set_num_threads(self.threads)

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

        self._set(phase="loading", step="loading the model", since=time.time())
        t0 = time.perf_counter()
        try:
            m = RCVModel(self.model_dir)
            missing = sorted(set(m.classes) - set(self.classes))
            if missing:
                raise CaptureError(self.model_dir or "the shipped model", f"model classes {missing} are not label classes")
            for v in ("front", "top", "side") + (("classify",) if m.has_classifier else ()):
                m._model(v)                            # every YOLO file read now, not on the first request
        except Exception as e:
            self._set(phase="error", step=str(e), since=time.time())
            raise
        self._model = m
        self._set(phase="ready", step="", since=time.time(), load_s=round(time.perf_counter() - t0, 2))
        return m

    def load(self):
        """Start loading the model on its thread (returns at once; a Future)."""
        return self._ex.submit(self._load)

    @property
    def detect_conf(self) -> float:
        return self._model.detect_conf if self._model is not None else 0.25

    def suggest(self, scene, table_from_cam, min_score: float | None = None) -> list[dict]:
        """Pre-labels of one capture (``views.suggestions``), run on the model thread; blocks the
        calling request thread until they are ready. Scores below ``min_score`` (default: the
        model's ``detect_conf``) are not lifted at all."""
        with self._lock:
            self._status["queued"] += 1

        def job():
            with self._lock:
                self._status["queued"] -= 1
            m = self._load()
            from goalgrasp_data.label.views import suggestions

            self._set(phase="running", step="detecting", since=time.time())
            try:
                return suggestions(scene, table_from_cam, m, min_score,
                                   progress=lambda step: self._set(step=step))
            finally:
                self._set(phase="ready", step="", since=time.time())

        return self._ex.submit(job).result()

    def close(self):
        self._ex.shutdown(wait=False, cancel_futures=True)
