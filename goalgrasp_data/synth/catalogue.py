"""The category catalogue (``pipelines/categories.yaml``, or a user's own file such as
``pipelines/examples/my_objects.yaml``) as typed, validated objects.

A category needs only its ``shape_class``; ``mesh`` and ``size`` (the procedural stand-in of the
synthetic renderer) are needed only to make synthetic scenes of it (``Catalogue.require_meshes``).
An optional ``box_size_m`` range (the object's 3D box sides, metres, sorted large to small) takes
the place of the labelled boxes' sizes in RCV's class vote (``Catalogue.size_prior``).

Config I/O lives here; the generator takes a ``Catalogue`` and never reads files itself.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from goalgrasp_data.errors import ConfigError
from goalgrasp_data.resources import data_dir
from goalgrasp_data.scene.model import ShapeClass

#: the procedural meshes a category may name (``synth.meshes.MESH_BUILDERS``' keys) with the size
#: parameters each builder reads, in the order it reads them: listed here so reading a catalogue
#: does not import trimesh (tests/test_import_light.py checks them against the builders)
MESH_PARAMS = {
    "box": ("x", "y", "z"), "cylinder": ("diameter", "height"), "ellipsoid": ("x", "y", "z"),
    "bowl": ("diameter", "height", "wall"), "mug": ("diameter", "height", "wall", "handle"),
    "jar": ("diameter", "height", "lid"), "tube": ("length", "diameter", "bend_deg", "taper"),
    "ring": ("inner_diameter", "outer_diameter", "width"),
    "screw": ("diameter", "length", "head_diameter", "head_length"), "pen": ("diameter", "length"),
}
MESH_KINDS = tuple(sorted(MESH_PARAMS))
DEFAULT_CATALOGUE = data_dir("pipelines") / "categories.yaml"
_KEYS = {"shape_class", "mesh", "size", "rest", "colours", "grasp", "mass", "box_size_m"}
#: density (kg/m^3) of a category whose catalogue entry gives no mass: a light household object
DEFAULT_DENSITY_KG_M3 = 500.0
_REST = ("upright", "any")


@dataclass(frozen=True)
class Category:
    """One catalogue entry. ``size`` maps a mesh parameter to its [low, high] range (metres);
    ``mesh`` is None (and ``size`` empty) for a category with no synthetic stand-in.
    ``box_size_m`` is None or ((3,), (3,)): the low and high 3D box sides in metres, each sorted
    large to small."""

    name: str
    shape_class: ShapeClass
    mesh: str | None
    size: dict[str, tuple[float, float]]
    rest: str
    colours: tuple[tuple[float, float, float], ...]
    grasp: dict = None          # grasp-generator parameters of this category (open_top, handle, ...)
    mass: dict = None           # {"kg": at the mid-range size} or {"density_kg_m3": ...}, and "source"
    box_size_m: tuple = None    # (low (3,), high (3,)) metres, sorted large to small, or None

    def mid_params(self) -> dict[str, float]:
        """The mesh parameters at the middle of every range."""
        return {k: 0.5 * (lo + hi) for k, (lo, hi) in self.size.items()}

    def density_kg_m3(self) -> tuple[float, str]:
        """(density in kg/m^3 of the solid the mesh bounds, where the figure comes from). A mass
        ``kg`` is spread over the mid-range mesh's volume (so a mid-sized object weighs exactly
        that, and a larger one more in proportion); without a mass, ``DEFAULT_DENSITY_KG_M3``."""
        m = self.mass or {}
        if "density_kg_m3" in m:
            return float(m["density_kg_m3"]), str(m.get("source", "catalogue density"))
        if "kg" in m and self.mesh is None and self.box_size_m is None:
            return DEFAULT_DENSITY_KG_M3, "default density (the category has neither mesh nor box_size_m)"
        if "kg" in m:
            if self.mesh is None:       # no stand-in mesh: spread the mass over the mid-range box
                vol = float(np.prod(0.5 * (np.array(self.box_size_m[0]) + self.box_size_m[1])))
            else:
                from goalgrasp_data.synth.meshes import build_mesh

                vol = abs(float(build_mesh(self.mesh, self.mid_params()).volume))
            return float(m["kg"]) / vol, str(m.get("source", "catalogue mass"))
        return DEFAULT_DENSITY_KG_M3, "default density (the catalogue gives no mass)"

    def draw_params(self, rng: np.random.Generator) -> dict[str, float]:
        """Draw one set of mesh parameters uniformly from the ranges."""
        return {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in sorted(self.size.items())}

    def nominal_height(self) -> float:
        """A rough height scale (metres) used to pick occluders: the largest mean extent (of the
        mesh's size ranges, else of ``box_size_m``)."""
        if not self.size and self.box_size_m is not None:
            return float(0.5 * (self.box_size_m[0][0] + self.box_size_m[1][0]))
        return max(0.5 * (lo + hi) for k, (lo, hi) in self.size.items() if not k.endswith("_deg")
                   and k not in ("taper", "wall", "lid", "head_length"))


def unknown_category(name: str) -> Category | None:
    """The generic category of ``unknown:<shape_class>`` (a box RCV fitted to points that no
    class explains, ``rcv.passes.unknown``): that shape class, no mesh, no grasp parameters, so
    the grasp stage takes the shape class's heuristic with its defaults; None for another name.
    Not in ``Catalogue.names()``."""
    if not isinstance(name, str) or not name.startswith("unknown:"):
        return None
    try:
        sc = ShapeClass(name[len("unknown:"):])
    except ValueError:
        return None
    return Category(name, sc, None, {}, "any", (), {}, None, None)


@dataclass(frozen=True)
class Catalogue:
    categories: dict[str, Category]
    #: the file it was read from (for messages), or None for one built in code
    path: Path | None = None

    def names(self) -> list[str]:
        return sorted(self.categories)

    def __getitem__(self, name: str) -> Category:
        if name not in self.categories:
            unknown = unknown_category(name)
            if unknown is not None:             # a box RCV fitted to points no class explains
                return unknown
            where = f" ({self.path})" if self.path else ""
            raise ConfigError(f"unknown category {name!r}; the catalogue{where} has {self.names()}")
        return self.categories[name]

    def require_meshes(self, what: str = "synthetic scenes") -> None:
        """Refuse (``ConfigError``) a catalogue with categories that give no ``mesh``: ``what``
        (synthetic scenes) needs a procedural stand-in of every class."""
        lack = [n for n in self.names() if self.categories[n].mesh is None]
        if lack:
            raise ConfigError(f"{self.path or 'catalogue'}: categories {lack} have no mesh, and {what} need one "
                              f"for every category; give each a mesh and its size ranges (the header of "
                              f"pipelines/categories.yaml lists them), or use a catalogue that has them")

    def size_prior(self) -> dict:
        """RCV's per-class size prior (the format of ``rcv.labels.size_prior``) of the categories
        that give ``box_size_m``: the range [low, high] of each side (metres, sorted large to small)
        is read as a uniform distribution of the log side, so ``log_mean = (log low + log high) / 2``
        and ``log_std = (log high - log low) / sqrt(12)`` (the standard deviation of that uniform);
        ``n`` is 0 and ``source`` is ``"catalogue"``. A class without a range is left out (it keeps
        the labelled boxes' prior, ``rcv.detect.RCVModel.use_catalogue``)."""
        out = {}
        for n in self.names():
            b = self.categories[n].box_size_m
            if b is None:
                continue
            lo, hi = np.log(np.asarray(b[0], float)), np.log(np.asarray(b[1], float))
            out[n] = {"log_mean": np.round(0.5 * (lo + hi), 5).tolist(),
                      "log_std": np.round((hi - lo) / np.sqrt(12.0), 5).tolist(), "n": 0, "source": "catalogue"}
        return out

    def record(self) -> dict:
        """What a model folder or a dataset records of the catalogue it was made with: the class
        names (sorted, the class index order), each class's shape class, and a sha256 over those
        two (so a renamed class, an added one or a changed shape class gives another hash; sizes,
        colours and grasp parameters do not change what a detector predicts)."""
        import hashlib
        import json

        shapes = {n: str(self.categories[n].shape_class) for n in self.names()}
        h = hashlib.sha256(json.dumps({"classes": self.names(), "shape_classes": shapes},
                                      sort_keys=True).encode()).hexdigest()
        return {"classes": self.names(), "shape_classes": shapes, "sha256": h}


def _num(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and bool(np.isfinite(x))


def _parse_box_size(v, field: str):
    """``{low: [l, m, s], high: [l, m, s]}`` (metres, sorted large to small, 0 < low <= high)."""
    form = f"{field} must be {{low: [l, m, s], high: [l, m, s]}}: three box sides in metres > 0, sorted large to small"
    if not isinstance(v, dict) or set(v) != {"low", "high"}:
        raise ConfigError(f"{form}, got {v!r}")
    out = []
    for k in ("low", "high"):
        x = v[k]
        if not (isinstance(x, (list, tuple)) and len(x) == 3 and all(_num(a) and a > 0 for a in x)):
            raise ConfigError(f"{field}.{k}: {form}, got {x!r}")
        if list(x) != sorted(x, reverse=True):
            raise ConfigError(f"{field}.{k} {list(x)} is not sorted large to small; write the longest side first, "
                              f"e.g. {sorted(x, reverse=True)}")
        out.append(tuple(float(a) for a in x))
    if any(a > b for a, b in zip(out[0], out[1], strict=True)):
        raise ConfigError(f"{field}: low {list(out[0])} must be <= high {list(out[1])} side by side")
    return tuple(out)


def _parse_category(name: str, d, where: str) -> Category:
    at = f"{where}: categories.{name}"
    if not isinstance(d, dict):
        raise ConfigError(f"{at} must be a mapping with at least shape_class")
    unknown = set(d) - _KEYS
    if unknown:
        raise ConfigError(f"{at}: unknown keys {sorted(unknown)}; allowed: {sorted(_KEYS)}")
    if "shape_class" not in d:
        raise ConfigError(f"{at}: missing shape_class (one of {[s.value for s in ShapeClass]})")
    try:
        sc = ShapeClass(d["shape_class"])
    except (ValueError, TypeError):
        raise ConfigError(f"{at}.shape_class {d['shape_class']!r} is not one of "
                          f"{[s.value for s in ShapeClass]}") from None
    if ("mesh" in d) != ("size" in d):
        have, lack = ("mesh", "size") if "mesh" in d else ("size", "mesh")
        raise ConfigError(f"{at}: gives {have} but no {lack}; a synthetic stand-in needs both (or leave both out)")
    mesh = d.get("mesh")
    if mesh is not None and (not isinstance(mesh, str) or mesh not in MESH_KINDS):
        raise ConfigError(f"{at}.mesh {mesh!r} is not one of {sorted(MESH_KINDS)}")
    size = {}
    if mesh is not None and not isinstance(d["size"], dict):
        raise ConfigError(f"{at}.size must map each of the mesh's parameters to [low, high], got {d['size']!r}")
    for k, v in (d.get("size") or {}).items():
        if not (isinstance(v, (list, tuple)) and len(v) == 2 and all(_num(x) for x in v)
                and 0 <= v[0] <= v[1]):
            raise ConfigError(f"{at}.size.{k} must be [low, high] with 0 <= low <= high, got {v!r}")
        size[k] = (float(v[0]), float(v[1]))
    rest = d.get("rest", "any")
    if rest not in _REST:
        raise ConfigError(f"{at}.rest {rest!r} must be one of {_REST}")
    raw_c = d.get("colours", [[0.6, 0.6, 0.6]])
    if not (isinstance(raw_c, (list, tuple)) and raw_c and all(
            isinstance(c, (list, tuple)) and len(c) == 3 and all(_num(x) and 0 <= x <= 1 for x in c) for c in raw_c)):
        raise ConfigError(f"{at}.colours must be a list of RGB triples in [0, 1], got {raw_c!r}")
    colours = tuple(tuple(float(x) for x in c) for c in raw_c)
    grasp = d.get("grasp") or {}
    if not isinstance(grasp, dict):
        raise ConfigError(f"{at}.grasp must be a mapping of generator parameters, got {grasp!r}")
    mass = d.get("mass")
    if mass is not None:
        ok = isinstance(mass, dict) and len({"kg", "density_kg_m3"} & set(mass)) == 1 and not (
            set(mass) - {"kg", "density_kg_m3", "source"})
        val = next((mass[k] for k in ("kg", "density_kg_m3") if ok and k in mass), None)
        if not ok or isinstance(val, bool) or not isinstance(val, (int, float)) or not val > 0:
            raise ConfigError(f"{at}.mass must be {{kg: <mass in kg > 0>}} or "
                              f"{{density_kg_m3: <kg/m^3 > 0>}}, with an optional source, got {mass!r}")
        mass = dict(mass)
    box = _parse_box_size(d["box_size_m"], f"{at}.box_size_m") if d.get("box_size_m") is not None else None
    return Category(name, sc, mesh, size, rest, colours, dict(grasp), mass, box)


def load_catalogue(path: str | Path | None = None) -> Catalogue:
    """Load (``config_io.load_yaml_file``) and check a catalogue YAML (default:
    ``pipelines/categories.yaml``). Every bad entry is a ``ConfigError`` naming the file, the
    category and the field."""
    from goalgrasp_data.config_io import load_yaml_file

    path = Path(path) if path is not None else DEFAULT_CATALOGUE
    if not path.is_file():
        raise ConfigError(f"{path}: catalogue file is missing")
    data = load_yaml_file(path)
    if not isinstance(data, dict) or not isinstance(data.get("categories"), dict) or not data["categories"]:
        raise ConfigError(f"{path}: needs a non-empty 'categories' mapping of class name to entry")
    for n in data["categories"]:
        # at most 32 characters: datasets store class names as S32 (dataset.store)
        if not isinstance(n, str) or len(n) > 32 or not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.\-]*", n):
            raise ConfigError(f"{path}: category name {n!r} must be a word of at most 32 letters, digits, "
                              "'_', '-' or '.'")
    cats = {n: _parse_category(n, d, str(path)) for n, d in data["categories"].items()}
    # a mesh builder must find the sizes it reads (MESH_PARAMS; checked without building meshes,
    # so reading a catalogue does not import trimesh)
    for c in cats.values():
        if c.mesh is None:
            continue
        lack = [k for k in MESH_PARAMS[c.mesh] if k not in c.size]
        if lack:
            raise ConfigError(f"{path}: categories.{c.name}.size lacks {lack[0]!r} needed by mesh {c.mesh!r}")
    return Catalogue(cats, path)
