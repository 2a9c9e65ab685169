"""Append the evaluation of an RCV model to docs/rcv.md (between markers), from the JSON of
`gg-data rcv eval HELDOUT --json FILE` and of `benchmarks/bench_rcv.py --json FILE`.

Run: .venv/bin/python docs/figures/rcv_tables.py rcv_eval.json bench_rcv.json
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
BEGIN, END = "<!-- rcv-eval:begin -->", "<!-- rcv-eval:end -->"


def f(x):
    return f"{x:.3f}" if isinstance(x, (int, float)) else "-"


def main(eval_path, bench_path, doc=ROOT / "docs" / "rcv.md"):
    e = json.loads(Path(eval_path).read_text())
    b = json.loads(Path(bench_path).read_text())
    rows = [f"| {k} | {v['objects']} | {f(v['rcv_mean_iou'])} | {f(v['baseline_mean_iou'])} | {f(v['AP25'])} | {f(v['AP50'])} |"
            for k, v in e["bins"].items()]
    found = [f"| {k} | {v['objects']} | {f(v.get('found_share'))} | {f(v.get('rcv_mean_iou_found'))} | {f(v.get('baseline_mean_iou_found'))} |"
             for k, v in e["bins"].items()]
    cls = [f"| {k} | {v['objects']} | {f(v['rcv_mean_iou'])} | {f(v['baseline_mean_iou'])} | {f(v['AP25'])} | {f(v['AP50'])} |"
           for k, v in e["per_class"].items()]
    text = f"""{BEGIN}
## Evaluation of the shipped model

Held-out synthetic scenes (seed 999, never used in training): {e['scenes']} scenes, {e['objects']}
objects. `gg-data rcv eval` with the shipped model; the baseline is the non-learned box around
each object's visible points (from the true instance mask, so it is generous: it knows which
pixels are the object).

| ground truth | objects | RCV mean oriented IoU | visible-points box mean IoU | AP@0.25 | AP@0.5 |
|---|---|---|---|---|---|
{chr(10).join(rows)}

mAP@0.25 {f(e['mAP25'])}, mAP@0.5 {f(e['mAP50'])} over classes.

Detection and box quality apart: the share of objects found with the right class (a box of
their class overlapping them), and for those the mean IoU of RCV's box beside the
visible-points box of the same objects. An object missed or given the wrong class counts 0 in
the table above.

| ground truth | objects | found, right class | RCV IoU of those | visible-points box IoU of those |
|---|---|---|---|---|
{chr(10).join(found)}

| class | objects | RCV IoU | visible-box IoU | AP@0.25 | AP@0.5 |
|---|---|---|---|---|---|
{chr(10).join(cls)}

Speed (`benchmarks/bench_rcv.py`, {b['scenes']} four-object scenes, CPU, 2 cores):
{b['s_per_scene']:.3f} s per scene, of which {b['yolo_s_per_scene']:.3f} s inside YOLO and
{b['own_s_per_scene']:.3f} s our own code (own / YOLO = {b['own_over_yolo']}).
{END}"""
    s = doc.read_text()
    if BEGIN in s:
        s = s[:s.index(BEGIN)] + text + s[s.index(END) + len(END):]
    else:
        s = s.rstrip() + "\n\n" + text + "\n"
    doc.write_text(s)
    print(f"updated {doc}")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
