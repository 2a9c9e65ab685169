"""Benchmark of `gg-data synth`: scenes per second, and our own time against Open3D's ray casting.

Run: .venv/bin/python benchmarks/bench_synth.py [--scenes 30] [--json out.json]

Both figures are measured in the same run on the same scenes: ``raycast_s`` is the time spent
inside Open3D (BVH builds, cast_rays, test_occlusions, list_intersections), ``own_s`` everything
else in scene generation (placement, stable poses, shading, noise, ground truth). The goal is
own / raycast <= 1. Writing PNGs is timed separately (``write_s``).

Templates (meshes and stable poses), all in the same run, in a fresh cache folder
(``GG_DATA_CACHE``, a temporary one unless ``--cache``):
- ``reference_all_templates_s``: every template of every category built in memory with the disk
  cache off, which is what each process paid before templates were cached and built on first use
  (``--no-reference`` skips it);
- ``cold``: the templates the scenes draw, built and written to the empty cache;
- ``warm_second_process``: a new process generating the first scene from the filled cache
  (imports apart): its template seconds and the templates it loaded / built;
- ``identical_with_cache``: the scenes regenerated from the disk cache equal the cold ones
  (rgb, depth, mask, gt).
The scene-rate figures come from the warm pass (templates in memory).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


SECOND_PROCESS = """
import json, sys, time
sys.path.insert(0, sys.argv[1])
import open3d  # noqa: F401
from goalgrasp_data.synth import templates
from goalgrasp_data.synth.catalogue import load_catalogue
from goalgrasp_data.synth.compose import SynthConfig, make_scene
cat = load_catalogue()
t0 = time.perf_counter()
make_scene(cat, SynthConfig(), int(sys.argv[2]), 0)
print(json.dumps({"first_scene_s": time.perf_counter() - t0, "template_s": templates.template_seconds(),
                  "loaded": templates.STATS["loaded"], "built": templates.STATS["built"]}))
"""


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--cache", type=Path, default=None, help="cache folder (default: a fresh temporary one)")
    ap.add_argument("--no-reference", action="store_true", help="skip building all templates the old way")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as cache_tmp:
        os.environ["GG_DATA_CACHE"] = str(args.cache or cache_tmp)
        os.environ.pop("GG_DATA_TEMPLATE_CACHE", None)
        run(args)


def _scene_arrays(scene):
    from goalgrasp_data.scene.capture_io import gt_to_json

    return scene.rgb, scene.depth, scene.instance_mask, json.dumps(gt_to_json(scene.gt), sort_keys=True)


def run(args):
    import numpy as np
    import open3d  # noqa: F401  (import cost is not scene cost)

    from goalgrasp_data.scene.capture_io import write_capture
    from goalgrasp_data.synth import templates
    from goalgrasp_data.synth.catalogue import load_catalogue
    from goalgrasp_data.synth.compose import SynthConfig, make_scene
    from goalgrasp_data.synth.exact import openblas_state
    from goalgrasp_data.synth.render import N_TEXTURES, table_texture_lookup

    cat = load_catalogue()
    cfg = SynthConfig()
    for k in range(N_TEXTURES):                        # table textures: per process, not per template
        table_texture_lookup(np.zeros((1, 2)), np.ones(3), k)
    ref_s = None
    if not args.no_reference:
        os.environ["GG_DATA_TEMPLATE_CACHE"] = "off"
        t0 = time.perf_counter()
        templates.warm_up(cat)
        ref_s = time.perf_counter() - t0
        os.environ.pop("GG_DATA_TEMPLATE_CACHE")
        templates.clear_memory_cache()
    s0 = dict(templates.STATS)
    tpl0 = templates.template_seconds()
    t0 = time.perf_counter()
    cold = [_scene_arrays(make_scene(cat, cfg, args.seed, i)[0]) for i in range(args.scenes)]
    cold_wall = time.perf_counter() - t0
    cold_res = {"templates_built": templates.STATS["built"] - s0["built"],
                "template_s": round(templates.template_seconds() - tpl0, 3),
                "scenes_wall_s": round(cold_wall, 3)}
    out = subprocess.run([sys.executable, "-c", SECOND_PROCESS, str(Path(__file__).resolve().parents[1]),
                          str(args.seed)], capture_output=True, text=True, check=True, env=dict(os.environ))
    second = {k: (round(v, 3) if isinstance(v, float) else v) for k, v in json.loads(out.stdout.strip().splitlines()[-1]).items()}
    templates.clear_memory_cache()                     # the warm pass: every template from disk

    timings: dict = {}
    per_mix: dict = {}
    gen_s = write_s = 0.0
    identical = True
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.scenes):
            before = timings.get("raycast_s", 0.0)
            t0 = time.perf_counter()
            scene, meshes = make_scene(cat, cfg, args.seed, i, timings)
            dt = time.perf_counter() - t0
            gen_s += dt
            a, b = _scene_arrays(scene), cold[i]
            identical &= all(np.array_equal(x, y) for x, y in zip(a[:3], b[:3], strict=True)) and a[3] == b[3]
            m = per_mix.setdefault(scene.gt.mix, {"scenes": 0, "total_s": 0.0, "raycast_s": 0.0})
            m["scenes"] += 1
            m["total_s"] += dt
            m["raycast_s"] += timings["raycast_s"] - before
            t0 = time.perf_counter()
            write_capture(scene, Path(tmp) / f"s{i}", meshes=meshes)
            write_s += time.perf_counter() - t0
    warm_loaded = templates.STATS["loaded"] - s0["loaded"]
    ray = timings["raycast_s"]
    own = gen_s - ray
    res = {
        "machine": f"{platform.machine()} {os.cpu_count()} cpu, python {platform.python_version()}",
        "openblas": openblas_state(),                 # the kernel this run's numpy used (scenes do not depend on it)
        "scenes": args.scenes,
        "reference_all_templates_s": None if ref_s is None else round(ref_s, 3),
        "reference_templates": len(cat.names()) * templates.N_VARIANTS,
        "cold": cold_res,
        "warm_second_process": second,
        "warm_pass_templates_loaded": warm_loaded,
        "identical_with_cache": bool(identical),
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
