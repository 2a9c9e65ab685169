"""Write the held-out evaluation of an RCV model into its manifest (``evaluation``), from the
JSON files of `gg-data rcv eval SCENES --json FILE`.

Run: .venv/bin/python docs/figures/rcv_manifest_eval.py MODEL_DIR NAME:SEED:MIX:FILE.json [...]
e.g. goalgrasp_data/models/rcv_default heldout_seed999:999:default:rcv_eval_999.json
The manifest is rewritten atomically; the other entries are kept as they are.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

KEYS = ("objects", "rcv_mean_iou", "baseline_mean_iou", "AP25", "AP50", "found_share",
        "rcv_mean_iou_found", "baseline_mean_iou_found")


def entry(seed: int, mix: str, e: dict) -> dict:
    r = lambda x: round(x, 4) if isinstance(x, float) else x  # noqa: E731
    return {"seed": seed, "mix": mix, "scenes": e["scenes"], "objects": e["objects"],
            "mAP25": r(e["mAP25"]), "mAP50": r(e["mAP50"]),
            "bins": {b: {k: r(v.get(k)) for k in KEYS} for b, v in e["bins"].items()}}


def main(model_dir: str, specs: list[str]) -> None:
    path = Path(model_dir) / "manifest.json"
    man = json.loads(path.read_text())
    ev = {}
    for s in specs:
        name, seed, mix, f = s.split(":", 3)
        ev[name] = entry(int(seed), mix, json.loads(Path(f).read_text()))
    ev["command"] = ("gg-data rcv eval SCENES --json FILE (scenes from gg-data synth --seed SEED "
                     "[--mix occluded=1 where mix is occluded])")
    man["evaluation"] = ev
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(man, indent=1))
    os.replace(tmp, path)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2:])
