"""JSON Schemas of our file formats, loaded from ``schemas/`` (shipped in the package too).

``validate_json(data, "capture/camera.v1")`` returns a list of problems, each naming the field.
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

from goalgrasp_data.resources import data_dir

_HERE = Path(__file__).resolve().parent
_CANDIDATES = (data_dir("schemas"),)


@lru_cache(maxsize=None)
def load_schema(name: str) -> dict:
    """Load ``schemas/<name>.schema.json`` (e.g. ``capture/camera.v1``)."""
    for root in _CANDIDATES:
        p = root / f"{name}.schema.json"
        if p.is_file():
            return json.loads(p.read_text())
    raise FileNotFoundError(f"schema {name!r} not found under {[str(c) for c in _CANDIDATES]}")


def validate_json(data, name: str) -> list[str]:
    """Validate ``data`` against schema ``name``; returns problems as 'field: message' strings."""
    import jsonschema

    validator = jsonschema.Draft202012Validator(load_schema(name))
    out = []
    for err in sorted(validator.iter_errors(data), key=lambda e: list(e.absolute_path)):
        where = "/".join(str(p) for p in err.absolute_path) or "(root)"
        out.append(f"{where}: {err.message}")
    return out
