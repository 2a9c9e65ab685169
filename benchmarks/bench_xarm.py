"""Benchmark of the xArm7 checks: grasps checked per second on one core (goal >= 100).

Run: OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_xarm.py DATASET [--grasps 400] [--json out.json]

The grasps are a dataset's accepted grasps (base frame from the default extrinsic). Reference in
the same run: the same checks called one grasp at a time (what a per-grasp loop over an IK
library costs), on the first 40 of them; the ratio is what batching over grasps buys.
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


def main():
    from goalgrasp_data.dataset.reader import DatasetReader
    from goalgrasp_data.xarm.checks import check_grasps
    from goalgrasp_data.xarm.report import default_base_from_table

    ap = argparse.ArgumentParser()
    ap.add_argument("dataset")
    ap.add_argument("--grasps", type=int, default=400)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    r = DatasetReader(args.dataset)
    G, W, D, TB = [], [], [], []
    for sid in r.scene_ids:
        _, a = r.scene(sid)
        B = default_base_from_table() @ a["camera/table_from_cam"]
        base_from_table = default_base_from_table()
        off, fb = a["objects/grasp_offsets"], a["grasps/filter_bits"]
        for j in range(len(off) - 1):                  # gather inputs, per object
            idx = np.arange(off[j], off[j + 1])
            idx = idx[fb[idx] == 0]
            if not len(idx):
                continue
            G.append(np.einsum("ij,njk->nik", B, a["grasps/pose"][idx].astype(float)))
            W.append(a["grasps/width"][idx])
            D.append(a["grasps/depth"][idx])
            c = base_from_table[:3, :3] @ a["objects/box_center"][j] + base_from_table[:3, 3]
            TB.append((np.repeat(c[None], len(idx), 0), np.repeat(a["objects/box_size"][j:j + 1], len(idx), 0),
                       np.repeat(a["objects/box_R"][j:j + 1], len(idx), 0)))
        if sum(len(g) for g in G) >= args.grasps:
            break
    G, W, D = np.concatenate(G)[:args.grasps], np.concatenate(W)[:args.grasps], np.concatenate(D)[:args.grasps]
    TB = tuple(np.concatenate([t[k] for t in TB])[:args.grasps] for k in range(3))
    none = (np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3, 3)))
    n = len(G)
    t0 = time.perf_counter()
    res = check_grasps(G, W, D, TB, none)
    batched = time.perf_counter() - t0
    m = min(40, n)
    t0 = time.perf_counter()
    for i in range(m):                                  # the reference: one grasp per call
        check_grasps(G[i:i + 1], W[i:i + 1], D[i:i + 1], tuple(x[i:i + 1] for x in TB), none)
    loop = (time.perf_counter() - t0) / m
    out = {"grasps": n, "batched_s": batched, "grasps_per_s": n / batched, "per_grasp_loop_s": loop,
           "loop_grasps_per_s": 1 / loop, "speedup": loop * n / batched,
           "executable_share": float((res["reasons"] == 0).mean())}
    print(json.dumps(out, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
