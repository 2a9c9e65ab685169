"""Benchmark of training on a user's own objects: `rcv train --from shipped` (fine-tuning the
shipped model) against training from scratch, on the same labels, epochs and seed, judged by
held-out 3D AP@0.25 (`rcv eval`), with scratch as the reference measured in the same run.

Run: .venv/bin/python benchmarks/bench_finetune.py [--catalogue FILE] [--train 20] [--heldout 10]
     [--epochs 5] [--work DIR] [--json out.json]
The path measured is the CLI's: `gg-data synth --catalogue` (20 labelled captures of the
catalogue's objects, seed 1501, multi-object scenes; their gt.json gives the labels) and a
held-out set (seed 1599), `gg-data rcv labels --catalogue`, `gg-data rcv train [--from shipped]
--catalogue`, `gg-data rcv eval`. The catalogue defaults to pipelines/examples/my_objects.yaml
where it exists, else tests/data/my_objects.yaml (five classes the synthetic catalogue lacks).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _gg(*args: str) -> str:
    """Run one gg-data command (this checkout's code) and return its stdout; stop on failure."""
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    cmd = [sys.executable, "-c", "import sys; from goalgrasp_data.cli import main; sys.argv[0] = 'gg-data'; main()", *args]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(args)} failed ({r.returncode}):\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}")
    return r.stdout


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default_cat = ROOT / "pipelines" / "examples" / "my_objects.yaml"
    if not default_cat.is_file():
        default_cat = ROOT / "tests" / "data" / "my_objects.yaml"
    ap.add_argument("--catalogue", type=Path, default=default_cat)
    ap.add_argument("--train", type=int, default=20, help="labelled training captures")
    ap.add_argument("--heldout", type=int, default=10, help="held-out captures")
    ap.add_argument("--epochs", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0, help="training seed (both runs)")
    ap.add_argument("--work", type=Path, default=None, help="folder for scenes, labels and models (default: a temp dir)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()

    work = args.work or Path(tempfile.mkdtemp(prefix="bench_finetune_"))
    work.mkdir(parents=True, exist_ok=True)
    cat = str(args.catalogue)
    t = {}
    t0 = time.perf_counter()
    _gg("synth", "--out", str(work / "train"), "--scenes", str(args.train), "--seed", "1501", "--mix", "multi=1",
        "--catalogue", cat, "--quiet")
    _gg("synth", "--out", str(work / "heldout"), "--scenes", str(args.heldout), "--seed", "1599", "--mix", "multi=1",
        "--catalogue", cat, "--quiet")
    _gg("rcv", "labels", str(work / "train"), "--out", str(work / "labels"), "--catalogue", cat)
    t["data_s"] = time.perf_counter() - t0
    eval_help = _gg("rcv", "eval", "--help")
    res = {"catalogue": str(args.catalogue.relative_to(ROOT) if args.catalogue.is_relative_to(ROOT) else args.catalogue),
           "train_captures": args.train, "heldout_captures": args.heldout, "epochs": args.epochs, "seed": args.seed,
           "labels": json.loads((work / "labels" / "labels.json").read_text())["images"], "runs": {}}
    for name, extra in (("scratch", []), ("from_shipped", ["--from", "shipped"])):
        t0 = time.perf_counter()
        _gg("rcv", "train", str(work / "labels"), "--out", str(work / name), "--catalogue", cat,
            "--epochs", str(args.epochs), "--seed", str(args.seed), *extra)
        train_s = time.perf_counter() - t0
        ev = ["rcv", "eval", str(work / "heldout"), "--model", str(work / name), "--out", str(work / f"{name}_eval.json")]
        if "--catalogue" in eval_help:
            ev += ["--catalogue", cat]
        _gg(*ev)
        e = json.loads((work / f"{name}_eval.json").read_text())
        m = json.loads((work / name / "manifest.json").read_text())
        res["runs"][name] = {"mAP25": e["mAP25"], "mAP50": e["mAP50"], "train_s": round(train_s, 1),
                             "per_class_AP25": {c: v["AP25"] for c, v in e["per_class"].items()},
                             "val_metrics": {v: {k: round(x, 4) for k, x in d.items()
                                                 if k in ("metrics/mAP50(B)", "metrics/accuracy_top1")}
                                             for v, d in m["metrics"].items()}}
    s, f = res["runs"]["scratch"]["mAP25"] or 0.0, res["runs"]["from_shipped"]["mAP25"] or 0.0
    res["from_shipped_over_scratch_mAP25"] = round(f / s, 3) if s else None
    res["fine_tuning_wins"] = f > s
    res["work"] = str(work)
    print(json.dumps(res, indent=1))
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
