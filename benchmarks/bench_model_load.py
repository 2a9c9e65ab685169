"""Opening a model view: the tensors-only path ``rcv.weights.load_yolo`` (what every command
runs: read the ``.npz``, rebuild the network from ultralytics' yaml, load the tensors) against
ultralytics' own load of the same network saved as a pickled ``.pt`` (the reference, measured in
the same run on a checkpoint written here from the shipped model). Best of ``--repeat``.

    python benchmarks/bench_model_load.py --repeat 3
"""

from __future__ import annotations

import argparse
import copy
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    import torch

    from goalgrasp_data.rcv.detect import RCVModel
    from goalgrasp_data.rcv.train import setup_ultralytics
    from goalgrasp_data.rcv.weights import load_yolo

    setup_ultralytics()
    from ultralytics import YOLO

    model = RCVModel()
    with tempfile.TemporaryDirectory() as tmp:
        for v in model.views:
            meta = model.manifest["weights"][v]
            net = load_yolo(model.dir, v, meta).model
            pt = Path(tmp) / f"{v}.pt"                     # the reference: ultralytics' pickled checkpoint
            torch.save({"model": copy.deepcopy(net).half(), "ema": None, "train_args": {"imgsz": meta["imgsz"]}}, pt)
            ours, ref = [], []
            for _ in range(a.repeat):
                t = time.perf_counter()
                load_yolo(model.dir, v, meta)
                ours.append(time.perf_counter() - t)
                t = time.perf_counter()
                YOLO(str(pt))
                ref.append(time.perf_counter() - t)
            print(f"{v:<9} npz {min(ours):.3f} s   pickled .pt {min(ref):.3f} s   ratio {min(ours) / min(ref):.1f}")


if __name__ == "__main__":
    main()
