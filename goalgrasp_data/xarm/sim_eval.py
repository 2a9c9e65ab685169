"""Summaries of the physics replay (``check-xarm --sim``): two protocols and a confusion matrix.

- **Paper protocol** (GoalGrasp Sec. VI: 94 % of 500 real tasks, 92 % of 100 occluded ones): a
  task is one target object; the robot makes one trial with the best-scored grasp that passed every
  kinematic check. Targets: every object of single and multi scenes that matches a ground-truth
  object, and the designated (about half hidden) target of occluded scenes, reported apart. A task
  with no executable grasp is a failed task (``no_executable_grasp``), and so is one with no
  accepted grasp at all (``no_accepted_grasp``) or, with detected boxes, no detection
  (``not_detected``): every target of the sampled scenes is a task (``scene_tasks``).
  ``success_rate`` counts every task, ``success_rate_accepted`` the targets that have an accepted
  grasp, ``success_rate_attempted`` only those tried. A target none of whose ``--per-object`` best grasps is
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


def scene_tasks(scene_id: str, attrs: dict, a: dict) -> list[dict]:
    """The paper protocol's tasks of one dataset scene: every ground-truth object of a single or
    multi scene (``visible``), the designated target of an occluded one (``occluded``), each with
    whether a detection matches it (``objects/gt_index``)."""
    import numpy as np

    n = len(a.get("gt_objects/object_id", ()))
    is_t = np.asarray(a.get("gt_objects/is_target", np.zeros(n, bool)), bool)
    gi = set(np.asarray(a.get("objects/gt_index", ()), int).tolist())
    occluded = attrs.get("mix") == "occluded"
    return [{"scene_id": scene_id, "target": j, "task": "occluded" if occluded else "visible", "detected": j in gi}
            for j in range(n) if not occluded or is_t[j]]


def paper_protocol(records: list[dict], tasks: list[dict] | None = None) -> dict:
    """One trial per target with its best-scored executable grasp (module docstring). ``tasks``
    (``scene_tasks`` of every sampled scene): the targets that have no record count as failed
    tasks too; without it only targets with a checked grasp are tasks."""
    by = defaultdict(list)
    for r in _sims(records, search=True):
        s = r["sim"]
        if s.get("task") is None:
            continue
        by[(r["id"].rsplit("/", 1)[0], s["task"], s["target"])].append(r)
    none = {}
    for t in tasks or ():
        key = (t["scene_id"], t["task"], t["target"])
        if key not in by:
            none[key] = "no_accepted_grasp" if t["detected"] else "not_detected"
    out = {}
    for group in ("visible", "occluded"):
        rows = [v for (_, kind, _), v in by.items() if kind == group]
        lost = Counter(why for (_, kind, _), why in none.items() if kind == group)
        n = len(rows) + sum(lost.values())
        tried, held = 0, 0
        outcomes = Counter(lost)
        for recs in rows:                               # per task: its checked grasps
            ex = [r for r in recs if r["ok"]]
            if not ex:
                outcomes["no_executable_grasp"] += 1
                continue
            best = max(ex, key=lambda r: r["score"])
            tried += 1
            held += best["sim"]["held"]
            outcomes[best["sim"].get("outcome", "-")] += 1
        out[group] = {"tasks": n, "with_accepted_grasp": len(rows), "attempted": tried, "held": held,
                      "success_rate": _rate(held, n), "success_rate_accepted": _rate(held, len(rows)),
                      "success_rate_attempted": _rate(held, tried), "per_outcome": dict(sorted(outcomes.items()))}
    n = sum(v["tasks"] for v in out.values())
    h = sum(v["held"] for v in out.values())
    t = sum(v["attempted"] for v in out.values())
    w = sum(v["with_accepted_grasp"] for v in out.values())
    out["all"] = {"tasks": n, "with_accepted_grasp": w, "attempted": t, "held": h, "success_rate": _rate(h, n),
                  "success_rate_accepted": _rate(h, w), "success_rate_attempted": _rate(h, t)}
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


def sim_summary(records: list[dict], settle: list[dict] | None = None, config: dict | None = None,
                tasks: list[dict] | None = None) -> dict:
    """The report's ``summary.sim``: label view (its top-level keys, as before), paper protocol
    (over ``tasks``, see ``paper_protocol``), confusion matrix, settle movements (metres) and the
    physics configuration."""
    out = label_view(records)
    out["paper_protocol"] = paper_protocol(records, tasks)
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
