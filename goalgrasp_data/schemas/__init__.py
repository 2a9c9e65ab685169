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


#: problems listed at most (a file with thousands of bad entries says how many more)
MAX_PROBLEMS = 20


def _where(err) -> str:
    return "/".join(str(p) for p in err.absolute_path) or "(root)"


def _leaf(err):
    """The error to report for ``err``: for a ``oneOf``/``anyOf`` whose branches are told apart by
    a ``const`` field (a pipeline's ``source.kind``), the errors of the branches whose field
    matched; otherwise jsonschema's ``best_match`` among the branches' errors."""
    from jsonschema.exceptions import best_match

    while err.context:
        branches: dict[int, list] = {}
        for e in err.context:
            branches.setdefault(e.relative_schema_path[0], []).append(e)
        disc = {b for b, es in branches.items() if any(e.validator == "const" and len(e.path) > 0 for e in es)}
        chosen = [es for b, es in branches.items() if b not in disc]
        if disc and not chosen:
            return err                                  # no branch's discriminator matched: say so (``_message``)
        pool = [e for es in (chosen or list(branches.values())) for e in es]
        err = best_match(pool)
    return err


def _discriminators(err) -> str:
    """'kind must be one of [...]' for a oneOf whose every branch refused its const field."""
    from goalgrasp_data.config_io import short

    fields: dict[str, list] = {}
    for e in err.context:
        if e.validator == "const" and len(e.path) > 0:
            fields.setdefault("/".join(map(str, e.relative_path)), []).append(e.validator_value)
    return "; ".join(f"{k or '(value)'} must be one of {short(v, 120)}" for k, v in fields.items())


def _message(err) -> str:
    """'field: what is wrong (rule)' with the value cut short: a bad value may be huge."""
    from goalgrasp_data.config_io import short

    v, rule, val = short(err.instance), err.validator, err.validator_value
    if err.context:
        return f"{_where(err)}: {v} matches none of the allowed forms: {_discriminators(err)}"
    text = {
        "type": lambda: f"{v} is not of type {short(val)}",
        "minimum": lambda: f"{v} is less than the minimum of {val}",
        "maximum": lambda: f"{v} is more than the maximum of {val}",
        "exclusiveMinimum": lambda: f"{v} must be greater than {val}",
        "exclusiveMaximum": lambda: f"{v} must be less than {val}",
        "enum": lambda: f"{v} is not one of {short(val, 200)}",
        "const": lambda: f"{v} must be {short(val)}",
        "pattern": lambda: f"{v} does not match the pattern {val!r}",
        "minLength": lambda: f"{v} is shorter than {val} characters",
        "maxLength": lambda: f"{v} is longer than {val} characters",
        "minItems": lambda: f"{v} has fewer than {val} items",
        "maxItems": lambda: f"{v} has more than {val} items",
        "uniqueItems": lambda: f"{v} has repeated items",
        "required": lambda: err.message if len(err.message) < 200 else f"a required property is missing: {short(val)}",
        "additionalProperties": lambda: (f"unknown keys {sorted(set(err.instance) - set(err.schema.get('properties', {})))[:10]}"
                                         f"; known: {sorted(err.schema.get('properties', {}))}"
                                         if isinstance(err.instance, dict) else err.message[:200]),
    }.get(rule, lambda: err.message if len(err.message) <= 200 else err.message[:200] + "...")()
    desc = err.schema.get("description") if isinstance(err.schema, dict) else None
    return f"{_where(err)}: {text} (rule {rule}: {short(val, 60)}" + (f"; {desc})" if desc else ")")


def validate_json(data, name: str) -> list[str]:
    """Validate ``data`` against schema ``name``; returns problems as 'field: message (rule)'
    strings, each naming the field (``a/b/0``), the value (cut short) and the rule it breaks, at
    most ``MAX_PROBLEMS`` of them."""
    import jsonschema

    validator = jsonschema.Draft202012Validator(load_schema(name))
    errors = sorted(validator.iter_errors(data), key=lambda e: [str(p) for p in e.absolute_path])
    out = [_message(_leaf(e)) for e in errors[:MAX_PROBLEMS]]
    if len(errors) > MAX_PROBLEMS:
        out.append(f"... and {len(errors) - MAX_PROBLEMS} more")
    return out
