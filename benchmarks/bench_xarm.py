"""Benchmark of the xArm7 checks on the path ``gg-data check-xarm`` runs: grasps checked per
second on one core (goal >= 100).

Run: OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_xarm.py DATASET [--scenes 30] [--per-object 20]
     [--repeat 3] [--json out.json]

Measured (the scenes are read first; reading is not timed), ``--repeat`` times each, interleaved;
the fastest run counts, as wall-clock and as this process's CPU time (``time.process_time``, one
thread: the figure that stays meaningful when other jobs share the cores):
- ``command``: ``report.check_scene`` on each scene, as ``check-xarm`` calls it: the
  ``--per-object`` best accepted grasps of every object, default extrinsic, every other object
  of the scene an obstacle; one batch per scene.
- reference ``per_object``, in the same run: the same grasps and obstacles through
  ``checks.check_grasps`` called once per object (the batching ``check_scene`` had before).
- reference ``single_batch``, in the same run: the same grasps (at most 400) in one call with no
  obstacles, the figure this benchmark used to report; it is not the command's path.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402


def _scene_inputs(a, per_object):
    """The grasps ``check_scene`` checks in one scene, in the base frame of the default extrinsic:
    (G (n, 4, 4), width (n,), depth (n,), object index (n,), boxes (c, s, R) base frame, table z)."""
    from goalgrasp_data.xarm.report import _boxes, default_base_from_table

    T_tc = a["camera/table_from_cam"]
    B = default_base_from_table() @ T_tc
    base_from_table = B @ np.linalg.inv(T_tc)
    off, fb, score = a["objects/grasp_offsets"], a["grasps/filter_bits"], a["grasps/score"]
    sel, obj = [], []
    for j in range(len(off) - 1):                      # per object, as check_scene selects
        idx = np.arange(off[j], off[j + 1])
        idx = idx[fb[idx] == 0]
        idx = idx[np.argsort(-score[idx], kind="stable")][:per_object]
        sel.append(idx)
        obj.append(np.full(len(idx), j))
    sel, obj = np.concatenate(sel).astype(int), np.concatenate(obj).astype(int)
    G = np.einsum("ij,njk->nik", B, a["grasps/pose"][sel].astype(np.float64))
    return G, a["grasps/width"][sel], a["grasps/depth"][sel], obj, _boxes(a, "objects", base_from_table), \
        float(base_from_table[2, 3])


def main():
    from goalgrasp_data.dataset.reader import DatasetReader
    from goalgrasp_data.grasp.gripper import GripperSpec
    from goalgrasp_data.xarm.checks import CheckConfig, check_grasps
    from goalgrasp_data.xarm.report import check_scene

    ap = argparse.ArgumentParser()
    ap.add_argument("dataset")
    ap.add_argument("--scenes", type=int, default=30)
    ap.add_argument("--per-object", type=int, default=20)
    ap.add_argument("--repeat", type=int, default=3, help="runs of each, interleaved; the fastest counts")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    r = DatasetReader(args.dataset)
    gripper = GripperSpec.from_dict(json.loads(r.root_attrs.get("gripper", "{}")))
    cats = r.categories()
    scenes = [r.scene(sid) for sid in r.scene_ids[:args.scenes]]
    scenes = [(at, a) for at, a in scenes if (a["grasps/filter_bits"] == 0).any()]
    cfg = CheckConfig()
    inputs = [_scene_inputs(a, args.per_object) for _, a in scenes]
    n = sum(len(x[0]) for x in inputs)

    def command():
        return [rec for at, a in scenes for rec in check_scene(at, a, None, cfg, gripper, cats, args.per_object)]

    def per_object():                                   # the reference: one call per object
        ok = 0
        for G, w, d, obj, (c, s, R), tz in inputs:
            for j in np.unique(obj):
                m = obj == j
                o = np.arange(len(c)) != j
                k = int(m.sum())
                res = check_grasps(G[m], w[m], d[m], (np.repeat(c[j:j + 1], k, 0), np.repeat(s[j:j + 1], k, 0),
                                                      np.repeat(R[j:j + 1], k, 0)), (c[o], s[o], R[o]), tz, gripper, cfg)
                ok += int((res["reasons"] == 0).sum())
        return ok

    G = np.concatenate([x[0] for x in inputs])[:400]
    w = np.concatenate([x[1] for x in inputs])[:400]
    d = np.concatenate([x[2] for x in inputs])[:400]
    tb = tuple(np.concatenate([x[4][k][x[3]] for x in inputs])[:400] for k in range(3))
    none = (np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3, 3)))

    def single():
        return check_grasps(G, w, d, tb, none, 0.0, gripper, cfg)

    times = {"command": [], "per_object": [], "single_batch": []}
    result = {}
    for _ in range(args.repeat):                        # interleaved, so all three share the machine's load
        for name, fn in (("command", command), ("per_object", per_object), ("single_batch", single)):
            w0, c0 = time.perf_counter(), time.process_time()
            result[name] = fn()
            times[name].append((time.perf_counter() - w0, time.process_time() - c0))
    best = {k: (min(t[0] for t in v), min(t[1] for t in v)) for k, v in times.items()}
    recs = result["command"]
    out = {"path": "report.check_scene (the check-xarm path): one batch per scene, obstacles",
           "scenes": len(scenes), "grasps": n, "per_object": args.per_object, "repeat": args.repeat,
           "executable": int(sum(rec["ok"] for rec in recs)), "executable_per_object_reference": result["per_object"],
           "command_grasps_per_s": round(n / best["command"][0], 1),
           "command_grasps_per_cpu_s": round(n / best["command"][1], 1),
           "per_object_grasps_per_s": round(n / best["per_object"][0], 1),
           "per_object_grasps_per_cpu_s": round(n / best["per_object"][1], 1),
           "speedup_vs_per_object_cpu": round(best["per_object"][1] / best["command"][1], 2),
           "single_batch_grasps": len(G),
           "single_batch_no_obstacles_grasps_per_s": round(len(G) / best["single_batch"][0], 1),
           "single_batch_no_obstacles_grasps_per_cpu_s": round(len(G) / best["single_batch"][1], 1),
           "load_1min": round(os.getloadavg()[0], 2), "cpus": os.cpu_count()}
    print(json.dumps(out, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
