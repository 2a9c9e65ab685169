"""Benchmark of `gg-data synth`: scenes per second, and our own time against Open3D's ray casting.

Run: .venv/bin/python benchmarks/bench_synth.py [--scenes 30] [--json out.json]

Both figures are measured in the same run on the same scenes: ``raycast_s`` is the time spent
inside Open3D (BVH builds, cast_rays, test_occlusions, list_intersections), ``own_s`` everything
else in scene generation (placement, stable poses, shading, noise, ground truth). The goal is
own / raycast <= 1. Writing PNGs is timed separately (``write_s``). Template meshes, their
stable poses and the table textures are built once per process; that warm-up is reported on its own.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()

    import open3d  # noqa: F401  (import cost is not scene cost)

    from goalgrasp_data.scene.capture_io import write_capture
    from goalgrasp_data.synth.catalogue import load_catalogue
    from goalgrasp_data.synth.compose import SynthConfig, make_scene
    from goalgrasp_data.synth.templates import warm_up

    cat = load_catalogue()
    cfg = SynthConfig()
    t0 = time.perf_counter()
    warm_up(cat)
    warmup_s = time.perf_counter() - t0

    timings: dict = {}
    per_mix: dict = {}
    gen_s = write_s = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.scenes):
            before = timings.get("raycast_s", 0.0)
            t0 = time.perf_counter()
            scene, meshes = make_scene(cat, cfg, args.seed, i, timings)
            dt = time.perf_counter() - t0
            gen_s += dt
            m = per_mix.setdefault(scene.gt.mix, {"scenes": 0, "total_s": 0.0, "raycast_s": 0.0})
            m["scenes"] += 1
            m["total_s"] += dt
            m["raycast_s"] += timings["raycast_s"] - before
            t0 = time.perf_counter()
            write_capture(scene, Path(tmp) / f"s{i}", meshes=meshes)
            write_s += time.perf_counter() - t0
    ray = timings["raycast_s"]
    own = gen_s - ray
    res = {
        "machine": f"{platform.machine()} {os.cpu_count()} cpu, python {platform.python_version()}",
        "scenes": args.scenes,
        "template_warmup_s": round(warmup_s, 3),
        "generate_scenes_per_s": round(args.scenes / gen_s, 3),
        "generate_and_write_scenes_per_s": round(args.scenes / (gen_s + write_s), 3),
        "raycast_s_per_scene": round(ray / args.scenes, 4),
        "own_s_per_scene": round(own / args.scenes, 4),
        "write_s_per_scene": round(write_s / args.scenes, 4),
        "own_over_raycast": round(own / ray, 3),
        "per_mix": {k: {"scenes": v["scenes"], "s_per_scene": round(v["total_s"] / v["scenes"], 4),
                        "own_over_raycast": round((v["total_s"] - v["raycast_s"]) / v["raycast_s"], 3)}
                    for k, v in sorted(per_mix.items())},
    }
    print(json.dumps(res, indent=1))
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
