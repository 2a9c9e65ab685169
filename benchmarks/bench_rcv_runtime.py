"""Benchmark of RCV's network forward: ONNX Runtime (``rcv/runtime.py``, what RCV runs by default)
against the PyTorch forward of the same loaded network, in the same process on the same inputs.

Run: .venv/bin/python benchmarks/bench_rcv_runtime.py [--threads 1] [--reps 15] [--json out.json]
Inputs: random images of the shapes RCV feeds each view (the front image 320 x 416 letterboxed,
a batch of two 256 px cross-view crops, eight 96 px classifier crops), shipped model. The session
is the one RCV builds (``runtime.session``: no spin-waiting, ``--threads`` intra-op threads).
Reports milliseconds per call, ORT / torch, and the largest output difference.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

SHAPES = {"front": (1, 3, 320, 416), "top": (2, 3, 256, 256), "side": (2, 3, 256, 256), "classify": (8, 3, 96, 96)}


def _ms(fn, reps: int) -> float:
    for _ in range(3):
        fn()
    t0 = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - t0) / reps * 1000


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=None)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--reps", type=int, default=15)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    os.environ["GG_DATA_RCV_BACKEND"] = "torch"          # load the networks on PyTorch; ORT below

    import torch

    torch.set_num_threads(args.threads)
    from goalgrasp_data.rcv import runtime
    from goalgrasp_data.rcv.detect import RCVModel

    model = RCVModel(args.model)
    rows = {}
    rng = np.random.default_rng(0)
    for view, shape in SHAPES.items():
        if view not in model.views:
            continue
        net = model._model(view).model
        sess = runtime.session(runtime.export_onnx(net), args.threads)
        x = torch.from_numpy(rng.random(shape, dtype=np.float32))
        feed = {"images": x.numpy()}
        with torch.inference_mode():
            ref = runtime._first_output(net)(x)
            t_torch = _ms(lambda n=net, xx=x: n(xx), args.reps)
        out = sess.run(None, feed)[0]
        t_ort = _ms(lambda s=sess, f=feed: s.run(None, f), args.reps)
        rows[view] = {"shape": list(shape), "torch_ms": round(t_torch, 1), "ort_ms": round(t_ort, 1),
                      "ort_over_torch": round(t_ort / t_torch, 3),
                      "max_abs_diff": float(np.abs(out - ref.numpy()).max())}
        print(json.dumps({"view": view, **rows[view]}), flush=True)
    res = {"machine": f"{platform.machine()} {os.cpu_count()} cpu, python {platform.python_version()}",
           "threads": args.threads, "reps": args.reps, "views": rows}
    print(json.dumps(res, indent=1))
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
