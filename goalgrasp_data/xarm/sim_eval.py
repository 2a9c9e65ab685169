"""Summaries of the physics replay (``check-xarm --sim``): two protocols and a confusion matrix.

- **Paper protocol** (GoalGrasp Sec. VI: 94 % of 500 real tasks, 92 % of 100 occluded ones): a
  task is one target object; the robot makes one trial with the best-scored grasp that passed every
  kinematic check. Targets: every object of single and multi scenes that matches a ground-truth
  object, and the designated (about half hidden) target of occluded scenes, reported apart. A task
  with no executable grasp is a failed task (``no_executable_grasp``); ``success_rate`` counts
  it, ``success_rate_attempted`` does not. A target none of whose ``--per-object`` best grasps is
  executable has its next accepted grasps checked, in score order, until one is
  (``report.check_scene(until_executable=True)``; those records carry ``search``), as a robot
  taking the best executable grasp would.
- **Label view**: every replayed grasp of the ``--per-object`` best accepted grasps of each
  object, as the dataset's labels stand, and the executable ones among them (the search's
  records are not in it).
- **Confusion matrix**: the replay's outcome (held or not) against the dataset's analytic label
  (``grasps/quality/success``: force closure at mu 0.4 on the true mesh, ``grasp.quality``), over
  the replayed grasps that carry one.
"""

from __future__ import annotations

from collections import Counter, defaultdict


def _rate(k: int, n: int):
    return round(k / n, 3) if n else None


def _sims(records: list[dict], search: bool = False) -> list[dict]:
    """The replayed records; with ``search`` those of the search for an executable grasp too."""
    return [r for r in records if r.get("sim") is not None and "skipped" not in r["sim"]
            and (search or not r.get("search"))]


def label_view(records: list[dict]) -> dict:
    sims = _sims(records)
    held = sum(r["sim"]["held"] for r in sims)
    ex = [r for r in sims if r["ok"]]
    by_mix = defaultdict(list)
    for r in sims:
        by_mix[r.get("mix") or "-"].append(r)
    return {"grasps": len(sims), "held": held, "success_rate": _rate(held, len(sims)),
            "executable": len(ex), "executable_held": sum(r["sim"]["held"] for r in ex),
            "executable_success_rate": _rate(sum(r["sim"]["held"] for r in ex), len(ex)),
            "per_mix": {k: _rate(sum(r["sim"]["held"] for r in v), len(v)) for k, v in sorted(by_mix.items())},
            "per_outcome": dict(sorted(Counter(r["sim"].get("outcome", "-") for r in sims).items()))}


def paper_protocol(records: list[dict]) -> dict:
    """One trial per target with its best-scored executable grasp (module docstring)."""
    tasks = defaultdict(list)
    for r in _sims(records, search=True):
        s = r["sim"]
        if s.get("task") is None:
            continue
        tasks[(r["id"].rsplit("/", 1)[0], s["task"], s["target"])].append(r)
    out = {}
    for group in ("visible", "occluded"):
        rows = [v for (_, kind, _), v in tasks.items() if kind == group]
        n = len(rows)
        tried, held = 0, 0
        outcomes = Counter()
        for recs in rows:                               # per task: its checked grasps
            ex = [r for r in recs if r["ok"]]
            if not ex:
                outcomes["no_executable_grasp"] += 1
                continue
            best = max(ex, key=lambda r: r["score"])
            tried += 1
            held += best["sim"]["held"]
            outcomes[best["sim"].get("outcome", "-")] += 1
        out[group] = {"tasks": n, "attempted": tried, "held": held, "success_rate": _rate(held, n),
                      "success_rate_attempted": _rate(held, tried), "per_outcome": dict(sorted(outcomes.items()))}
    n = sum(v["tasks"] for v in out.values())
    h = sum(v["held"] for v in out.values())
    t = sum(v["attempted"] for v in out.values())
    out["all"] = {"tasks": n, "attempted": t, "held": h, "success_rate": _rate(h, n), "success_rate_attempted": _rate(h, t)}
    return out


def confusion(records: list[dict]) -> dict:
    """Counts of (analytic label, sim outcome) and the share of analytic successes held."""
    c = Counter()
    for r in _sims(records):
        a = r["sim"].get("analytic_success")
        if a is None:
            continue
        c[(bool(a), bool(r["sim"]["held"]))] += 1
    pos = c[(True, True)] + c[(True, False)]
    neg = c[(False, True)] + c[(False, False)]
    return {"analytic_success": {"held": c[(True, True)], "dropped": c[(True, False)]},
            "analytic_failure": {"held": c[(False, True)], "dropped": c[(False, False)]},
            "analytic_success_held_rate": _rate(c[(True, True)], pos),
            "analytic_failure_held_rate": _rate(c[(False, True)], neg)}


def sim_summary(records: list[dict], settle: list[dict] | None = None, config: dict | None = None) -> dict:
    """The report's ``summary.sim``: label view (its top-level keys, as before), paper protocol,
    confusion matrix, settle movements (metres) and the physics configuration."""
    out = label_view(records)
    out["paper_protocol"] = paper_protocol(records)
    out["confusion"] = confusion(records)
    if settle:
        mv = sorted(s["move_m"] for s in settle)
        out["settle"] = {"objects": len(mv), "max_move_m": mv[-1], "median_move_m": mv[len(mv) // 2],
                         "moved_over_10mm": sum(m > 0.01 for m in mv)}
    um = [r["sim"]["untouched_move_m"] for r in _sims(records) if r["sim"].get("untouched_move_m") is not None]
    if um:
        out["untouched_objects"] = {"episodes": len(um), "max_move_m": max(um),
                                    "episodes_over_10mm": sum(m > 0.01 for m in um)}
    if config is not None:
        out["physics"] = config
    return out
