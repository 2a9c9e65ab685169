"""Write schemas/dataset/README.md (the HDF5 layout as tables) from schemas/dataset/hdf5.v1.json,
the spec the writer and `gg-data validate` check against, so the two cannot drift apart.

Run: .venv/bin/python docs/figures/dataset_layout.py (imported, it only builds ``TEXT``:
tests/test_layout.py checks the README is what it writes)
"""

import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
spec = json.loads((ROOT / "schemas/dataset/hdf5.v1.json").read_text())
L = [f"# Dataset layout v{spec['schema_version']} (HDF5)", "",
     "Generated from `hdf5.v1.json` by `docs/figures/dataset_layout.py`; the writer and "
     "`gg-data validate` check every scene against that file. The guide is `docs/dataset.md`.", "",
     spec["doc"], "", "Folder: `manifest.json` (schema `manifest.v1.schema.json`), `shards/shard-NNNNN.h5`, "
     "`staging/` (scenes of an unfinished build), `.lock` (held by the one process writing the folder: pid, host, "
     "command), `damaged/` (damaged files a build moved aside).", "", "## Root attributes (every shard)", "",
     "| attribute | meaning |", "|---|---|"]
L += [f"| `{k}` | {v} |" for k, v in spec["root_attrs"].items()]
L += ["", "## `manifest.json`", "",
      "The index of the folder (schema `manifest.v1.schema.json`); readers look scenes up through it.", "",
      "| field | meaning |", "|---|---|"]
man = json.loads((ROOT / "schemas/dataset/manifest.v1.schema.json").read_text())


def _fields(props: dict, prefix: str = ""):
    for k, v in props.items():
        sub = v.get("additionalProperties") if isinstance(v.get("additionalProperties"), dict) else v.get("items")
        t = v.get("type", "")
        kind = " or ".join(t) if isinstance(t, list) else t or ("one of " + ", ".join(map(str, v["enum"])) if "enum" in v else "")
        yield f"| `{prefix}{k}` | {kind}{': ' + v['description'] if 'description' in v else ''} |"
        if isinstance(sub, dict) and "properties" in sub:
            key = ".<scene_id>." if "additionalProperties" in v and isinstance(v["additionalProperties"], dict) else "[]."
            yield from _fields(sub["properties"], f"{prefix}{k}{key}")


L += list(_fields(man["properties"]))
L += ["", "## Root datasets", "", "| dataset | dtype | shape | meaning |", "|---|---|---|---|"]
L += [f"| `/{k}` | {v['dtype']} | ({', '.join(map(str, v['shape']))}) | {v['doc']} |" for k, v in spec["root_datasets"].items()]
L += ["", "## `/scenes/<scene_id>/` attributes", "", "| attribute | meaning |", "|---|---|"]
L += [f"| `{k}` | {v} |" for k, v in spec["scene_attrs"].items()]
L += ["", "## `/scenes/<scene_id>/` datasets", "",
      "Frames: `table` is the gravity-aligned table frame, `cam_from_grasp` / `table_from_box` name the "
      "transform stored (`docs/frames.md`). Units: m metres, px pixels.", "",
      "| dataset | dtype | shape | units | frame | meaning |", "|---|---|---|---|---|---|"]
for k, v in spec["datasets"].items():
    opt = " (optional)" if v.get("optional") else ""
    shape = "(" + ", ".join(str(s) for s in v["shape"]) + ")"
    L.append(f"| `{k}`{opt} | {v['dtype']} | {shape} | {v['units']} | {v['frame']} | {v['doc']} |")
TEXT = "\n".join(L) + "\n"

if __name__ == "__main__":
    (ROOT / "schemas/dataset/README.md").write_text(TEXT)
    print("wrote schemas/dataset/README.md")
