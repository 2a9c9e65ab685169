"""Benchmark of RCV inference: seconds per scene on CPU, and our own time against the time
inside YOLO (ultralytics predict, batched per view and level), measured in the same run.

Run: .venv/bin/python benchmarks/bench_rcv.py [--model DIR] [--scenes 10] [--json out.json]
Scenes are synthetic multi-object scenes with 4 objects (seed 4242). Goal: under 0.5 s per
4-object scene on the 2-core CPU machine, our overhead under 30 % of the YOLO time.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=None)
    ap.add_argument("--scenes", type=int, default=10)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()

    from goalgrasp_data.rcv.detect import RCVModel, detect_scene
    from goalgrasp_data.synth.catalogue import load_catalogue
    from goalgrasp_data.synth.compose import SynthConfig, make_scene

    cat = load_catalogue()
    cfg = SynthConfig(multi_objects=(4, 4))
    scenes = [make_scene(cat, cfg, 4242, i, mix="multi")[0] for i in range(args.scenes)]
    model = RCVModel(args.model)
    detect_scene(scenes[0], model, scenes[0].camera.table_from_cam)          # load the models once
    timings: dict = {}
    t0 = time.perf_counter()
    n_det = 0
    for sc in scenes:
        n_det += len(detect_scene(sc, model, sc.camera.table_from_cam, timings=timings))
    total = time.perf_counter() - t0
    yolo = timings.get("yolo_s", 0.0)
    res = {"scenes": args.scenes, "objects_per_scene": 4, "detections": n_det,
           "s_per_scene": round(total / args.scenes, 4), "yolo_s_per_scene": round(yolo / args.scenes, 4),
           "own_s_per_scene": round((total - yolo) / args.scenes, 4),
           "own_over_yolo": round((total - yolo) / yolo, 3) if yolo else None, "model": str(model.dir)}
    print(json.dumps(res, indent=1))
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
