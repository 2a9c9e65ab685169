"""Write docs/eval_grasps.md from the `gg-data eval-grasps --json` results with gt, visible and
RCV boxes.

Run (a few minutes):
  .venv/bin/gg-data synth --out ev --scenes 40 --seed 101 --quiet
  .venv/bin/gg-data eval-grasps ev --boxes gt --out ev_gt.json
  .venv/bin/gg-data eval-grasps ev --boxes visible --out ev_vis.json
  .venv/bin/gg-data eval-grasps ev --boxes rcv --out ev_rcv.json
  .venv/bin/python docs/figures/eval_tables.py ev_gt.json ev_vis.json ev_rcv.json
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PAPER = {"overall": 0.856, "single": 0.857, "multi": 0.866, "occluded": 0.846}
SPLITS = ("overall", "single", "multi", "occluded", "occluded_targets", "graspable_objects")


def f(x):
    return f"{x:.3f}" if x is not None else "-"


def main(gt_path, vis_path, rcv_path, out=ROOT / "docs" / "eval_grasps.md"):
    gt_all = json.loads(Path(gt_path).read_text())
    rc_all = json.loads(Path(rcv_path).read_text())
    rc = rc_all["summary"]
    gt, vi, objs = gt_all["summary"], json.loads(Path(vis_path).read_text())["summary"], gt_all["objects"]
    rcv_rows = [f"| {k} | {rc[k]['objects']} | {f(rc[k]['top5_m_beta'])} | {f(rc[k]['top5_success'])} | "
                f"{f(gt[k]['top5_m_beta'])} |" for k in SPLITS[:5]]
    rcv_found = sum(o["successful"] > 0 for o in rc_all["objects"])
    mixes = {}
    for o in objs:
        mixes.setdefault(o["mix"], set()).add(o["scene"])
    mix_text = ", ".join(f"{len(v)} {k}" for k, v in sorted(mixes.items()))
    rows = [f"| {k} | {gt[k]['objects']} | {f(gt[k]['top5_m_beta'])} | {f(gt[k]['top5_success'])} | "
            f"{f(vi[k]['top5_m_beta'])} | {f(vi[k]['top5_success'])} | {PAPER.get(k, '')} |" for k in SPLITS]
    cls = [f"| {k} | {v['objects']} | {v['success_share']:.2f} | {f(v['top5_m_beta'])} | "
           f"{vi['per_shape_class'].get(k, {}).get('success_share', 0):.2f} |" for k, v in gt["per_shape_class"].items()]
    cats = []
    for k, v in gt["per_category"].items():
        os_ = [o for o in objs if o["category"] == k]
        cats.append(f"| {k} | {v['objects']} | {sum(o['surviving'] == 0 for o in os_)} | {v['objects_with_success']} | "
                    f"{v['success_share']:.2f} | {sum(o['top5_success'] for o in os_) / len(os_):.2f} | {f(v['top5_m_beta'])} |")
    text = (Path(__file__).with_name("eval_grasps.md.in").read_text()
            .replace("{SCENES}", str(gt["scenes"])).replace("{MIX}", mix_text).replace("{OBJECTS}", str(len(objs)))
            .replace("{SPLIT_ROWS}", "\n".join(rows)).replace("{CLASS_ROWS}", "\n".join(cls))
            .replace("{CATEGORY_ROWS}", "\n".join(cats)).replace("{GT_OVERALL}", f(gt["overall"]["top5_m_beta"]))
            .replace("{GT_GRASPABLE}", f(gt["graspable_objects"]["top5_m_beta"]))
            .replace("{GT_GRASPABLE_SUCCESS}", f(gt["graspable_objects"]["top5_success"]))
            .replace("{RCV_ROWS}", "\n".join(rcv_rows)).replace("{RCV_WITH_SUCCESS}", str(rcv_found))
            .replace("{GRASPABLE_N}", str(gt["graspable_objects"]["objects"])))
    out.write_text(text)
    print(f"wrote {out}")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3])
