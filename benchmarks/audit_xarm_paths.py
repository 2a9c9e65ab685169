"""Audit of the approach paths in a ``check-xarm`` report: what the robot would do between the
pre-grasp and the grasp of every executable grasp, measured from the report alone.

Run: .venv/bin/python benchmarks/audit_xarm_paths.py REPORT.json [--substeps 20] [--threshold 0.35]

Per executable grasp, the joint path that ``replay-xarm`` sends from the pre-grasp to the grasp
(the report's ``trajectory``; a report without one: ``q_pregrasp`` then ``q_grasp``), moved
linearly in joint space between consecutive waypoints as the controller does:
- twin mismatch: the TCP's x axis (base frame) at the pre-grasp points against the grasp's
  (the two ends lie on opposite roll twins, a wrist flip on the way in);
- joint change: the largest change of any joint between consecutive waypoints (radians), and
  how many grasps exceed ``--threshold``;
- TCP deviation: forward kinematics at ``--substeps`` points per segment, the largest distance
  (metres) from the straight segment between the first and last waypoint's TCP.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402


def audit(report: dict, substeps: int = 20, threshold: float = 0.35) -> dict:
    from goalgrasp_data.xarm.model import fk_tcp

    recs = [g for s in report["scenes"] for g in s["grasps"] if g["ok"]]
    twin, jump, dev, step = [], [], [], []
    for g in recs:                                           # per grasp: paths differ in length
        W = np.asarray(g["trajectory"] if g.get("trajectory") else [g["q_pregrasp"], g["q_grasp"]], float)
        T = fk_tcp(W)
        twin.append(float(T[0, :3, 0] @ T[-1, :3, 0]) < 0)
        d = np.abs(np.diff(W, axis=0)).max()
        step.append(d)
        jump.append(d > threshold)
        t = np.linspace(0, 1, substeps + 1)
        Q = (W[:-1, None] + (W[1:] - W[:-1])[:, None] * t[None, :, None]).reshape(-1, 7)
        p = fk_tcp(Q)[:, :3, 3]
        a, b = T[0, :3, 3], T[-1, :3, 3]
        u = np.clip((p - a) @ (b - a) / max(float((b - a) @ (b - a)), 1e-12), 0, 1)
        dev.append(float(np.linalg.norm(p - (a + u[:, None] * (b - a)), axis=1).max()))
    dev = np.asarray(dev)
    return {"schema_version": report.get("schema_version"), "executable": len(recs),
            "twin_mismatch": int(sum(twin)), f"joint_change_over_{threshold}_rad": int(sum(jump)),
            "max_joint_change_rad": round(float(max(step, default=0)), 4),
            "max_tcp_deviation_mm": round(1000 * float(dev.max(initial=0)), 3),
            "tcp_deviation_over_10mm": int((dev > 0.01).sum()),
            "max_tcp_deviation_same_branch_mm": round(1000 * float(dev[~np.asarray(twin, bool)].max(initial=0)), 3)
            if len(dev) else 0.0}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("report")
    ap.add_argument("--substeps", type=int, default=20)
    ap.add_argument("--threshold", type=float, default=0.35)
    args = ap.parse_args()
    print(json.dumps(audit(json.loads(Path(args.report).read_text()), args.substeps, args.threshold), indent=1))


if __name__ == "__main__":
    main()
