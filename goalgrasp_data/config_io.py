"""One bounded reader for every YAML and JSON file a user hands us (pipelines, grasp.yaml, the
catalogue, label files, model manifests, recipes, shortcut files).

A config may come from anyone, so reading one is bounded before anything looks at its values:
- the document is at most ``MAX_YAML_BYTES`` (YAML) / ``MAX_JSON_BYTES`` (JSON) long;
- YAML is read with the safe loader (plain data only: no tags that build Python objects);
- YAML aliases (``&anchor`` / ``*anchor``) stay allowed, but the document as it expands through
  them may hold at most ``MAX_YAML_NODES`` values and ``MAX_YAML_CHARS`` characters of scalars,
  nested at most ``MAX_DEPTH`` deep; a recursive alias is refused. The expanded size is counted
  on the composed node graph (each shared node once, memoised), before any Python object is
  built, so a "billion laughs" document (9 levels of 9 aliases: 387 million strings from a few
  hundred bytes) is refused in milliseconds instead of filling memory in a schema check.
Every refusal is a ``ConfigError`` naming the file and what to change.
"""

from __future__ import annotations

import json
from pathlib import Path

from goalgrasp_data.errors import ConfigError

#: largest YAML config read (the shipped ones are under 10 kB)
MAX_YAML_BYTES = 1 << 20
#: largest JSON file read (label documents, manifests and reports; a large label file is ~1 MB)
MAX_JSON_BYTES = 64 << 20
#: largest report read back (``check-xarm`` writes one entry per checked grasp; our own output)
REPORT_MAX_BYTES = 1 << 30
#: values (scalars, lists, mappings) a YAML document may expand to through its aliases
MAX_YAML_NODES = 200_000
#: characters of scalar text a YAML document may expand to through its aliases
MAX_YAML_CHARS = 4 << 20
#: deepest nesting of lists and mappings (YAML and JSON)
MAX_DEPTH = 64


def _loader_class():
    import yaml

    base = getattr(yaml, "CSafeLoader", yaml.SafeLoader)

    class BoundedSafeLoader(base):
        """PyYAML's safe loader that measures the composed document before constructing it."""

        where = "YAML"

        def construct_document(self, node):
            _check_expansion(node, self.where)
            return super().construct_document(node)

    return BoundedSafeLoader


_LOADER = None


def _check_expansion(root, where: str) -> None:
    """Refuse a composed YAML node graph that expands (aliases followed) past the limits, or that
    contains itself. Iterative post-order walk; each node is measured once."""
    import yaml

    memo: dict[int, tuple[int, int, int]] = {}      # id(node) -> (values, chars, depth)
    on_path: set[int] = set()
    stack = [(root, False)]

    def kids(n):
        if isinstance(n, yaml.MappingNode):
            return [x for kv in n.value for x in kv]
        if isinstance(n, yaml.SequenceNode):
            return n.value
        return ()

    while stack:
        node, done = stack.pop()
        nid = id(node)
        if done:
            on_path.discard(nid)
            ch = kids(node)
            values = 1 + sum(memo[id(c)][0] for c in ch)
            chars = (len(node.value) if isinstance(node, yaml.ScalarNode) else 0) + sum(memo[id(c)][1] for c in ch)
            depth = 1 + max((memo[id(c)][2] for c in ch), default=0)
            if values > MAX_YAML_NODES or chars > MAX_YAML_CHARS:
                mark = node.start_mark
                raise ConfigError(
                    f"{where}: the document expands through its YAML aliases (&anchor / *anchor) to more than "
                    f"{MAX_YAML_NODES} values or {MAX_YAML_CHARS} characters (at line {mark.line + 1}); "
                    "write the values out or use fewer aliases")
            if depth > MAX_DEPTH:
                raise ConfigError(f"{where}: nested more than {MAX_DEPTH} levels deep "
                                  f"(at line {node.start_mark.line + 1})")
            memo[nid] = (values, chars, depth)
            continue
        if nid in memo:
            continue
        if nid in on_path:
            raise ConfigError(f"{where}: a YAML alias refers to a list or mapping that contains it "
                              f"(line {node.start_mark.line + 1}); a config cannot be recursive")
        on_path.add(nid)
        stack.append((node, True))
        stack.extend((c, False) for c in kids(node) if id(c) not in memo)


def load_yaml_text(text: str, where: str = "YAML"):
    """Parse one YAML document ``text`` (``where`` names it in errors) with the bounds of this
    module; returns plain data (dict, list, str, numbers, bool, None)."""
    import yaml

    global _LOADER
    if len(text) > MAX_YAML_BYTES:
        raise ConfigError(f"{where}: {len(text)} characters, more than a YAML config may be ({MAX_YAML_BYTES})")
    if _LOADER is None:
        _LOADER = _loader_class()
    loader = _LOADER(text)
    loader.where = where
    try:
        return loader.get_single_data()
    except yaml.YAMLError as e:
        raise ConfigError(f"{where}: not valid YAML: {str(e)[:500]}") from None
    except RecursionError:
        raise ConfigError(f"{where}: nested too deeply to read") from None
    finally:
        loader.dispose()


def _read(path: Path, limit: int, kind: str) -> str:
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > limit:
            raise ConfigError(f"{path}: {size} bytes, more than a {kind} file may be ({limit}); "
                              "is this the right file?")
        with open(path, "rb") as f:
            data = f.read(limit + 1)
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a folder, expected a {kind} file") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot read ({e.strerror or e})") from None
    if len(data) > limit:
        raise ConfigError(f"{path}: more than a {kind} file may be ({limit} bytes)")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not UTF-8 text (byte {e.start}); a {kind} file must be UTF-8") from None


def load_yaml_file(path: str | Path, limit: int = MAX_YAML_BYTES):
    """Read the YAML file ``path`` with the bounds of this module (``load_yaml_text``)."""
    return load_yaml_text(_read(Path(path), limit, "YAML"), where=str(path))


def load_json_text(text: str, where: str = "JSON", limit: int = MAX_JSON_BYTES):
    """Parse JSON ``text``: at most ``limit`` characters and ``MAX_DEPTH`` levels deep."""
    if len(text) > limit:
        raise ConfigError(f"{where}: {len(text)} characters, more than a JSON file may be ({limit})")
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise ConfigError(f"{where}: not valid JSON: {e}") from None
    except RecursionError:
        raise ConfigError(f"{where}: nested too deeply to read") from None
    _check_json_depth(data, where)
    return data


def _check_json_depth(data, where: str) -> None:
    level = [data]
    for _ in range(MAX_DEPTH + 1):
        nxt = []
        for x in level:
            if isinstance(x, dict):
                nxt.extend(v for v in x.values() if isinstance(v, (dict, list)))
            elif isinstance(x, list):
                nxt.extend(v for v in x if isinstance(v, (dict, list)))
        if not nxt:
            return
        level = nxt
    raise ConfigError(f"{where}: nested more than {MAX_DEPTH} levels deep")


def load_json_file(path: str | Path, limit: int = MAX_JSON_BYTES):
    """Read the JSON file ``path`` with the bounds of this module (``load_json_text``)."""
    return load_json_text(_read(Path(path), limit, "JSON"), where=str(path), limit=limit)


#: the widest whole number a config may hold: what an HDF5 / numpy int64 attribute takes
MAX_INT = 2**63 - 1


def check_numbers(data, where: str) -> None:
    """Refuse (``ConfigError`` naming the field as ``a.b[0]``) a config value that no stage can
    store or compute with: a float that is NaN or infinite (YAML ``.nan``, ``.inf``), a whole
    number outside the signed 64-bit range. Walks mappings and lists (``MAX_DEPTH`` deep)."""
    import math

    stack = [(data, "")]
    while stack:
        x, path = stack.pop()
        if isinstance(x, dict):
            stack.extend((v, f"{path}.{k}" if path else str(k)) for k, v in x.items())
        elif isinstance(x, (list, tuple)):
            stack.extend((v, f"{path}[{i}]") for i, v in enumerate(x))
        elif isinstance(x, float) and not math.isfinite(x):
            raise ConfigError(f"{where}: {path or '(value)'}: {x} is not a finite number")
        elif isinstance(x, int) and not isinstance(x, bool) and not -MAX_INT - 1 <= x <= MAX_INT:
            raise ConfigError(f"{where}: {path or '(value)'}: {short(x, 30)} is outside the range a whole number "
                              f"may take here ({-MAX_INT - 1} .. {MAX_INT})")


def short(value, limit: int = 80) -> str:
    """``repr`` of a value cut to about ``limit`` characters (for error messages): containers
    are summarised before they are printed, so a huge value costs nothing to show."""
    import reprlib

    r = reprlib.Repr()
    r.maxlevel, r.maxdict, r.maxlist, r.maxtuple, r.maxset = 2, 4, 6, 6, 6
    r.maxstring, r.maxother, r.maxlong = limit, limit, 40
    text = r.repr(value)
    return text if len(text) <= limit + 10 else text[:limit] + "..."


def _typed(value, annotation: str, where: str):
    """``value`` checked against a dataclass field annotation (``int``, ``float``, ``bool``,
    ``str``, ``tuple[float, float]``); numbers must be finite. Other annotations pass through."""
    import math

    def number(x):
        return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)

    if annotation == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: {short(value)} is not a whole number")
        return value
    if annotation == "float":
        if not number(value):
            raise ConfigError(f"{where}: {short(value)} is not a number")
        return float(value)
    if annotation == "bool":
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: {short(value)} is not true or false")
        return value
    if annotation == "str":
        if not isinstance(value, str):
            raise ConfigError(f"{where}: {short(value)} is not text")
        return value
    if annotation == "tuple[float, float]":
        if not isinstance(value, (list, tuple)) or len(value) != 2 or not all(number(x) for x in value):
            raise ConfigError(f"{where}: {short(value)} is not a pair of numbers [a, b]")
        return (float(value[0]), float(value[1]))
    return value


def dataclass_kwargs(cls, data, where: str) -> dict:
    """Keyword arguments for dataclass ``cls`` from a config mapping ``data``: unknown keys and
    values of the wrong type are ``ConfigError`` naming ``where`` (the file and section) and the
    field, e.g. ``grasp.yaml: gripper.w_max_m: 'wide' is not a number``."""
    from dataclasses import fields

    if not isinstance(data, dict):
        raise ConfigError(f"{where}: must be a mapping of {cls.__name__} fields, got {short(data)}")
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(str(k) for k in set(data) - set(known))
    if unknown:
        raise ConfigError(f"{where}: unknown keys {unknown[:10]}; known: {sorted(known)}")
    section = where.rsplit(": ", 1)[-1]
    prefix = where[: -len(section)] if section != where else ""
    return {k: _typed(v, str(known[k].type), f"{prefix}{section}.{k}") for k, v in data.items()}
