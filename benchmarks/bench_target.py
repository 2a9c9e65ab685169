"""Benchmark of mode 2 (one target): seconds per target on one CPU thread, RCV's mode 2
(``objects_from_scene(..., "rcv", target=...)`` + ``scene_grasps(target=...)``, what ``gg-data
grasps --target`` runs) against mode 1 (the whole scene lifted, then the target's grasps), in
the same run on the same scenes, and what mode 2 changes in the target's boxes and grasps.

Run: OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_target.py [--scenes 10] [--json out.json]
     [--reference-backend torch]
With ``--reference-backend torch``, mode 2 also runs on a second copy of the model whose networks
stay on PyTorch (``GG_DATA_RCV_BACKEND=torch`` while it loads), per scene right after the first:
the ONNX Runtime forward against PyTorch in the same run, and their boxes' largest difference.
Scenes: synthetic, seed 997, the generator's mix; the target is each scene's ground-truth target's
category (occluded scenes) or its first object's. Goal: <= 0.3 s per target (the paper's mode 2:
0.203 s on an RTX 3090).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=None)
    ap.add_argument("--scenes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=997)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--reference-backend", choices=("torch",), default=None,
                    help="also time mode 2 on a copy of the model whose networks stay on this backend")
    args = ap.parse_args()

    import torch

    torch.set_num_threads(1)
    from goalgrasp_data.geometry.box3d import box_iou_3d
    from goalgrasp_data.grasp.io import load_grasp_config
    from goalgrasp_data.grasp.scene import BOX_COLLISION, EQ5_CLEARANCE, scene_grasps
    from goalgrasp_data.grasp.sources import objects_from_scene
    from goalgrasp_data.rcv.detect import RCVModel
    from goalgrasp_data.synth.catalogue import load_catalogue
    from goalgrasp_data.synth.compose import SynthConfig, make_scene

    cat = load_catalogue()
    gripper, cfg = load_grasp_config(None)
    model = RCVModel(args.model)
    scenes = [make_scene(cat, SynthConfig(), args.seed, i)[0] for i in range(args.scenes)]
    objects_from_scene(scenes[0], "rcv", model)                        # load the models once
    from goalgrasp_data.rcv.runtime import STATUS

    backends = {"model": dict(STATUS)}
    ref = None
    if args.reference_backend:
        from goalgrasp_data.rcv.runtime import BACKEND_ENV

        old = os.environ.get(BACKEND_ENV)
        os.environ[BACKEND_ENV] = args.reference_backend
        ref = RCVModel(args.model)
        objects_from_scene(scenes[0], "rcv", ref)                      # its views load on that backend
        backends["reference"] = dict(STATUS)
        if old is None:
            os.environ.pop(BACKEND_ENV)
        else:
            os.environ[BACKEND_ENV] = old
    t_ref, ref_diff = [], 0.0
    t1, t2, rows = [], [], []
    c1, c2 = [], []                                  # CPU seconds (this process), beside the wall
    for sc in scenes:
        gt = sc.gt
        tgt = gt.by_id(gt.target_id).category if gt.target_id is not None else gt.objects[0].category
        t0, p0 = time.perf_counter(), time.process_time()
        o1, T, _ = objects_from_scene(sc, "rcv", model)
        try:
            r1 = scene_grasps(o1, T, cat, gripper, cfg, seed=1, target=tgt)
        except Exception:                                              # mode 1 did not find it
            r1 = None
        t1.append(time.perf_counter() - t0)
        c1.append(time.process_time() - p0)
        t0, p0 = time.perf_counter(), time.process_time()
        o2, T, _ = objects_from_scene(sc, "rcv", model, target=tgt)
        try:
            r2 = scene_grasps(o2, T, cat, gripper, cfg, seed=1, target=tgt)
        except Exception:
            r2 = None
        t2.append(time.perf_counter() - t0)
        c2.append(time.process_time() - p0)
        if ref is not None:
            t0 = time.perf_counter()
            o3, T3, _ = objects_from_scene(sc, "rcv", ref, target=tgt)
            try:
                scene_grasps(o3, T3, cat, gripper, cfg, seed=1, target=tgt)
            except Exception:
                pass
            t_ref.append(time.perf_counter() - t0)
            if len(o3) == len(o2):
                for a, b in zip(o2, o3, strict=True):
                    ref_diff = max(ref_diff, float(np.abs(a.box_table.center - b.box_table.center).max()),
                                   float(np.abs(a.box_table.size - b.box_table.size).max()))
            else:
                ref_diff = float("inf")                                 # a different set of objects
        row = {"scene": sc.name, "target": tgt, "mode1_objects": len(o1),
               "mode2_lifted": sum(not o.neighbour for o in o2), "mode2_neighbours": sum(o.neighbour for o in o2),
               "mode1_targets": 0 if r1 is None else len(r1.objects),
               "mode2_targets": 0 if r2 is None else len(r2.objects)}
        if r1 is not None and r2 is not None:
            by2 = {o.object_id: j for j, o in enumerate(r2.objects)}
            same, box_err, pose_err, flips, n_g = 0, 0.0, 0.0, 0, 0
            for j, o in enumerate(r1.objects):
                if o.object_id not in by2:
                    continue
                k = by2[o.object_id]
                b1, b2 = o.box_table, r2.objects[k].box_table
                iou = box_iou_3d(([b1.center], [b1.size], [b1.R]), ([b2.center], [b2.size], [b2.R]))[0, 0]
                if iou < 0.99:
                    continue
                same += 1
                box_err = max(box_err, float(np.abs(b1.center - b2.center).max()), float(np.abs(b1.size - b2.size).max()))
                g1, g2 = r1.of(j), r2.of(k)
                if len(g1) == len(g2) and len(g1):
                    pose_err = max(pose_err, float(np.abs(g1.T - g2.T).max()))
                    a, b = g1.extra["filter_bits"], g2.extra["filter_bits"]
                    flips += int(((a == 0) != (b == 0)).sum())
                    n_g += len(g1)
                    other = ~np.uint8(EQ5_CLEARANCE | BOX_COLLISION)
                    row.setdefault("bits_differ_outside_eq5_collision", 0)
                    row["bits_differ_outside_eq5_collision"] += int(((a & other) != (b & other)).sum())
            row.update(same_box=same, box_max_diff_m=box_err, grasp_T_max_diff_m=pose_err,
                       grasps=n_g, survival_flips=flips,
                       survivors_mode1=int(r1.survivors.sum()), survivors_mode2=int(r2.survivors.sum()))
        rows.append(row)
        ts = {"mode1_s": round(t1[-1], 3), "mode2_s": round(t2[-1], 3), "mode1_cpu_s": round(c1[-1], 3),
              "mode2_cpu_s": round(c2[-1], 3)}
        if ref is not None:
            ts[f"mode2_{args.reference_backend}_s"] = round(t_ref[-1], 3)
        print(json.dumps({**row, **ts}), flush=True)
    t1, t2 = np.array(t1), np.array(t2)
    n1 = sum(r["mode1_targets"] for r in rows)
    res = {"machine": f"{platform.machine()} {os.cpu_count()} cpu, python {platform.python_version()}",
           "threads": torch.get_num_threads(), "scenes": args.scenes, "seed": args.seed,
           "mode1_s_per_target_median": round(float(np.median(t1)), 3), "mode1_s_per_target_mean": round(float(t1.mean()), 3),
           "mode2_s_per_target_median": round(float(np.median(t2)), 3), "mode2_s_per_target_mean": round(float(t2.mean()), 3),
           "mode2_over_mode1_median": round(float(np.median(t2 / t1)), 3),
           "mode1_cpu_s_median": round(float(np.median(c1)), 3), "mode2_cpu_s_median": round(float(np.median(c2)), 3),
           "mode1_cpu_s_max": round(float(np.max(c1)), 3), "mode2_cpu_s_max": round(float(np.max(c2)), 3),
           "mode1_target_objects": n1, "same_in_mode2": sum(r.get("same_box", 0) for r in rows),
           "mode2_target_objects": sum(r["mode2_targets"] for r in rows),
           "grasps_compared": sum(r.get("grasps", 0) for r in rows),
           "survival_flips": sum(r.get("survival_flips", 0) for r in rows),
           "bits_differ_outside_eq5_collision": sum(r.get("bits_differ_outside_eq5_collision", 0) for r in rows),
           "box_max_diff_m": max([r.get("box_max_diff_m", 0.0) for r in rows]),
           "grasp_T_max_diff_m": max([r.get("grasp_T_max_diff_m", 0.0) for r in rows]),
           "survivors_mode1": sum(r.get("survivors_mode1", 0) for r in rows),
           "survivors_mode2": sum(r.get("survivors_mode2", 0) for r in rows)}
    res["backends"] = backends
    if ref is not None:
        tr = np.array(t_ref)
        b = args.reference_backend
        res.update({f"mode2_{b}_s_per_target_median": round(float(np.median(tr)), 3),
                    f"mode2_over_mode2_{b}_median": round(float(np.median(t2 / tr)), 3),
                    f"mode2_vs_{b}_box_max_diff_m": ref_diff})
    print(json.dumps(res, indent=1))
    if args.json:
        args.json.write_text(json.dumps({"summary": res, "scenes": rows}, indent=1))


if __name__ == "__main__":
    main()
