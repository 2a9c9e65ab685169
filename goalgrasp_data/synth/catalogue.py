"""The category catalogue (``pipelines/categories.yaml``) as typed, validated objects.

Config I/O lives here; the generator takes a ``Catalogue`` and never reads files itself.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from goalgrasp_data.errors import ConfigError
from goalgrasp_data.resources import data_dir
from goalgrasp_data.scene.model import ShapeClass
from goalgrasp_data.synth.meshes import MESH_BUILDERS

DEFAULT_CATALOGUE = data_dir("pipelines") / "categories.yaml"
_KEYS = {"shape_class", "mesh", "size", "rest", "colours", "grasp", "mass"}
#: density (kg/m^3) of a category whose catalogue entry gives no mass: a light household object
DEFAULT_DENSITY_KG_M3 = 500.0
_REST = ("upright", "any")


@dataclass(frozen=True)
class Category:
    """One catalogue entry. ``size`` maps a mesh parameter to its [low, high] range (metres)."""

    name: str
    shape_class: ShapeClass
    mesh: str
    size: dict[str, tuple[float, float]]
    rest: str
    colours: tuple[tuple[float, float, float], ...]
    grasp: dict = None          # grasp-generator parameters of this category (open_top, handle, ...)
    mass: dict = None           # {"kg": at the mid-range size} or {"density_kg_m3": ...}, and "source"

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
        if "kg" in m:
            from goalgrasp_data.synth.meshes import build_mesh

            vol = abs(float(build_mesh(self.mesh, self.mid_params()).volume))
            return float(m["kg"]) / vol, str(m.get("source", "catalogue mass"))
        return DEFAULT_DENSITY_KG_M3, "default density (the catalogue gives no mass)"

    def draw_params(self, rng: np.random.Generator) -> dict[str, float]:
        """Draw one set of mesh parameters uniformly from the ranges."""
        return {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in sorted(self.size.items())}

    def nominal_height(self) -> float:
        """A rough height scale (metres) used to pick occluders: the largest mean extent."""
        return max(0.5 * (lo + hi) for k, (lo, hi) in self.size.items() if not k.endswith("_deg")
                   and k not in ("taper", "wall", "lid", "head_length"))


@dataclass(frozen=True)
class Catalogue:
    categories: dict[str, Category]

    def names(self) -> list[str]:
        return sorted(self.categories)

    def __getitem__(self, name: str) -> Category:
        if name not in self.categories:
            raise ConfigError(f"unknown category {name!r}; the catalogue has {self.names()}")
        return self.categories[name]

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


def _parse_category(name: str, d, where: str) -> Category:
    if not isinstance(d, dict):
        raise ConfigError(f"{where}: categories.{name} must be a mapping")
    unknown = set(d) - _KEYS
    missing = {"shape_class", "mesh", "size"} - set(d)
    if unknown or missing:
        raise ConfigError(f"{where}: categories.{name}: unknown keys {sorted(unknown)}, missing {sorted(missing)}")
    try:
        sc = ShapeClass(d["shape_class"])
    except ValueError:
        raise ConfigError(f"{where}: categories.{name}.shape_class {d['shape_class']!r} is not one of "
                          f"{[s.value for s in ShapeClass]}") from None
    if d["mesh"] not in MESH_BUILDERS:
        raise ConfigError(f"{where}: categories.{name}.mesh {d['mesh']!r} is not one of {sorted(MESH_BUILDERS)}")
    size = {}
    for k, v in (d["size"] or {}).items():
        if not (isinstance(v, (list, tuple)) and len(v) == 2 and all(isinstance(x, (int, float)) for x in v)
                and 0 <= v[0] <= v[1]):
            raise ConfigError(f"{where}: categories.{name}.size.{k} must be [low, high] with 0 <= low <= high, got {v!r}")
        size[k] = (float(v[0]), float(v[1]))
    rest = d.get("rest", "any")
    if rest not in _REST:
        raise ConfigError(f"{where}: categories.{name}.rest {rest!r} must be one of {_REST}")
    colours = tuple(tuple(float(x) for x in c) for c in d.get("colours", [[0.6, 0.6, 0.6]]))
    if not colours or any(len(c) != 3 or min(c) < 0 or max(c) > 1 for c in colours):
        raise ConfigError(f"{where}: categories.{name}.colours must be a list of RGB triples in [0, 1]")
    grasp = d.get("grasp") or {}
    if not isinstance(grasp, dict):
        raise ConfigError(f"{where}: categories.{name}.grasp must be a mapping of generator parameters")
    mass = d.get("mass")
    if mass is not None:
        ok = isinstance(mass, dict) and len({"kg", "density_kg_m3"} & set(mass)) == 1 and not (
            set(mass) - {"kg", "density_kg_m3", "source"})
        val = next((mass[k] for k in ("kg", "density_kg_m3") if ok and k in mass), None)
        if not ok or isinstance(val, bool) or not isinstance(val, (int, float)) or not val > 0:
            raise ConfigError(f"{where}: categories.{name}.mass must be {{kg: <mass in kg > 0>}} or "
                              f"{{density_kg_m3: <kg/m^3 > 0>}}, with an optional source, got {mass!r}")
        mass = dict(mass)
    return Category(name, sc, d["mesh"], size, rest, colours, dict(grasp), mass)


def load_catalogue(path: str | Path | None = None) -> Catalogue:
    """Load (``config_io.load_yaml_file``) and check a catalogue YAML (default:
    ``pipelines/categories.yaml``)."""
    from goalgrasp_data.config_io import load_yaml_file

    path = Path(path) if path is not None else DEFAULT_CATALOGUE
    if not path.is_file():
        raise ConfigError(f"{path}: catalogue file is missing")
    data = load_yaml_file(path)
    if not isinstance(data, dict) or not isinstance(data.get("categories"), dict) or not data["categories"]:
        raise ConfigError(f"{path}: needs a non-empty 'categories' mapping")
    cats = {n: _parse_category(n, d, str(path)) for n, d in data["categories"].items()}
    # a mesh builder must accept the sizes given: build each once at its mid-range to check
    from goalgrasp_data.synth.meshes import build_mesh
    for c in cats.values():
        mid = {k: 0.5 * (lo + hi) for k, (lo, hi) in c.size.items()}
        try:
            build_mesh(c.mesh, mid)
        except KeyError as e:
            raise ConfigError(f"{path}: categories.{c.name}.size lacks {e} needed by mesh {c.mesh!r}") from None
    return Catalogue(cats)
