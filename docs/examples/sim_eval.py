"""Physics replay of a dataset's checked grasps under a chosen model (docs/xarm.md, figures):

    python docs/examples/sim_eval.py DATASET new out.json                  # the stated model
    python docs/examples/sim_eval.py DATASET legacy out.json               # the model before it
    python docs/examples/sim_eval.py DATASET new out.json pad_friction=0.4 # one parameter changed
    python docs/examples/sim_eval.py DATASET new out.json scenes=100       # sample 100 scenes

Samples 16 scenes (seed 0; ``scenes=N`` for another count), checks and replays the 5 best accepted grasps per object and prints
the label view, the paper protocol and the confusion matrix of the report's ``summary.sim``.
"""

import json
import sys
import time

from goalgrasp_data.xarm.report import check_dataset
from goalgrasp_data.physics.sim import SimConfig

ds, which, out = sys.argv[1], sys.argv[2], sys.argv[3]
cfg = {"new": SimConfig(), "legacy": SimConfig.legacy()}[which]
scenes = 16
for kv in sys.argv[4:]:
    k, v = kv.split("=")
    if k == "scenes":                                   # how many scenes to sample (default 16)
        scenes = int(v)
        continue
    cfg = cfg.with_(**{k: type(getattr(cfg, k))(v)})
t = time.time()
rep = check_dataset(ds, scenes, seed=0, sim=True, max_per_object=5, progress=False, sim_config=cfg)
rep["wall_s"] = round(time.time() - t, 1)
with open(out, "w") as fh:
    json.dump(rep, fh, indent=1)
s = rep["summary"]["sim"]
print(which, sys.argv[4:], "wall", rep["wall_s"])
print(json.dumps({k: s[k] for k in ("grasps", "held", "success_rate", "executable", "executable_held", "per_outcome",
                                    "paper_protocol", "confusion")}))
print({k: s.get(k) for k in ("settle", "untouched_objects")})
