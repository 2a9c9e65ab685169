"""Pipeline files (``pipelines/*.yaml``): what ``gg-data build-dataset`` builds, as validated data.

A pipeline names its scene source (synthetic indices or a folder of captures), the box source,
the RCV model and grasp config, what to store and how to split. Paths inside are relative to
the pipeline file. ``Pipeline.identity()`` is what a resumed build must match.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

from goalgrasp_data.errors import ConfigError, GGDataError
from goalgrasp_data.resources import data_dir
from goalgrasp_data.schemas import validate_json

SCHEMA = "pipeline/pipeline.v1"
PIPELINES_DIR = data_dir("pipelines")
SPLITS = ("train", "val", "test")

_STORE_DEFAULTS = {"rejected": True, "gt_boxes": True, "quality": True, "images": True,
                   "compression": "lzf", "image_compression": "gzip", "shard_mb": 512}
_SPLIT_DEFAULTS = {"fractions": {"train": 0.8, "val": 0.1, "test": 0.1}, "novel_categories": []}


@dataclass(frozen=True)
class Pipeline:
    """A validated pipeline. ``raw`` is the file's content with defaults filled in; ``base`` the
    folder relative paths resolve against (never stored in a dataset)."""

    raw: dict
    base: Path
    path: Path | None = None
    store: dict = field(default_factory=dict)
    splits: dict = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.raw["name"]

    @property
    def seed(self) -> int:
        return int(self.raw["seed"])

    @property
    def source(self) -> dict:
        return self.raw["source"]

    def workspace(self):
        """The pipeline's ``workspace:`` (``scene.workspace``): None (absent: each scene's own),
        ``"none"``, or a ``Workspace`` read from its file or inline mapping (paths relative to the
        pipeline file)."""
        w = self.raw.get("workspace")
        if w is None or w == "none":
            return w
        from goalgrasp_data.scene.workspace import read_workspace, workspace_from_dict

        if isinstance(w, dict):
            return workspace_from_dict(w, self.base / ((self.path.name if self.path else "pipeline") + ":workspace"))
        return read_workspace(self.resolve(w))

    @property
    def boxes(self) -> str:
        return self.raw.get("boxes", "rcv")

    def boxes_file_of(self, capture: Path) -> Path | None:
        """The boxes file of one capture folder for ``boxes: labels`` (its ``labels.json``) or
        ``boxes: file`` (``boxes_file``, default ``boxes.json``); None for the other sources."""
        if self.boxes == "labels":
            return Path(capture) / "labels.json"
        if self.boxes == "file":
            return Path(capture) / self.raw.get("boxes_file", "boxes.json")
        return None

    def resolve(self, rel: str | None) -> Path | None:
        """A path from the pipeline, resolved against the pipeline file's folder."""
        if rel is None:
            return None
        p = Path(rel)
        return p if p.is_absolute() else (self.base / p)

    def identity(self) -> dict:
        """What defines the dataset's content: the normalised config and the hashes of the files it
        names (grasp config, catalogue, RCV model manifest, the workspace's box and mask). A resume must match it exactly."""
        files = {}
        for key, p in (("grasp_config", self.resolve(self.raw.get("grasp_config"))),
                       ("catalogue", self.resolve(self.source.get("catalogue")))):
            if p is not None and p.is_file():
                files[key] = hashlib.sha256(p.read_bytes()).hexdigest()
        ws = self.workspace()
        if ws is not None and ws != "none":                  # its content (box, mask), not its file name
            files["workspace"] = hashlib.sha256(json.dumps(ws.to_record(), sort_keys=True).encode()).hexdigest()
        cfg = {k: v for k, v in self.raw.items() if k != "description"}
        return {"config": cfg, "files": files}


def _fill(raw: dict) -> tuple[dict, dict]:
    store = dict(_STORE_DEFAULTS, **(raw.get("store") or {}))
    splits = dict(_SPLIT_DEFAULTS, **(raw.get("splits") or {}))
    return store, splits


def pipeline_from_dict(raw: dict, base: str | Path, where: str = "pipeline") -> Pipeline:
    """Validate a pipeline given as a dict. Raises ``ConfigError`` naming every bad field."""
    from goalgrasp_data.config_io import check_numbers

    if not isinstance(raw, dict):
        raise ConfigError(f"{where}: a pipeline must be a YAML mapping, got {type(raw).__name__}")
    check_numbers(raw, where)                  # NaN, inf, integers past int64: before the schema's ranges
    problems = validate_json(raw, SCHEMA)
    if problems:
        raise ConfigError(f"{where}: invalid pipeline (schema {SCHEMA}):\n  " + "\n  ".join(problems))
    store, splits = _fill(raw)
    fr = splits["fractions"]
    if sum(fr.values()) <= 0:
        raise ConfigError(f"{where}: splits.fractions must not all be 0, got {fr}")
    src = raw["source"]
    if src["kind"] == "synth":
        mix = src.get("mix")
        if mix is not None and sum(mix.values()) <= 0:
            raise ConfigError(f"{where}: source.mix weights must not all be 0, got {mix}")
        mo = src.get("multi_objects")
        if mo is not None and mo[0] > mo[1]:
            raise ConfigError(f"{where}: source.multi_objects must be [low, high] with low <= high, got {mo}")
    if raw.get("boxes") in ("labels", "file") and src["kind"] != "captures":
        raise ConfigError(f"{where}: boxes: {raw['boxes']} reads a file in each capture folder: it needs "
                          f"source.kind captures, got {src['kind']!r}")
    if "boxes_file" in raw and raw.get("boxes") != "file":
        raise ConfigError(f"{where}: boxes_file is read only with boxes: file (boxes is {raw.get('boxes', 'rcv')!r})")
    if raw.get("sim_verify") is not None and src["kind"] != "synth":
        raise ConfigError(f"{where}: sim_verify replays grasps on known meshes: it needs source.kind synth, "
                          f"got {src['kind']!r}; remove sim_verify")
    p = Pipeline(dict(raw), Path(base), None, store, splits)
    for key in ("grasp_config",):
        q = p.resolve(raw.get(key))
        if q is not None and not q.is_file():
            raise ConfigError(f"{where}: {key}: file {raw[key]!r} not found (relative to {Path(base).name or '.'}/)")
    for key, q in (("source.catalogue", p.resolve(src.get("catalogue"))), ("model", p.resolve(raw.get("model")))):
        if q is not None and not q.exists():
            raise ConfigError(f"{where}: {key}: {q.name!r} not found; paths are relative to the pipeline file")
    if raw.get("workspace") is not None:
        try:
            p.workspace()
        except GGDataError as e:
            raise ConfigError(f"{where}: workspace: {e}") from None
    if src["kind"] == "captures":
        q = p.resolve(src["path"])
        if not q.is_dir():
            raise ConfigError(f"{where}: source.path: folder {src['path']!r} not found "
                              "(relative to the pipeline file)")
    return p


def with_catalogue(p: Pipeline, catalogue: str | Path) -> Pipeline:
    """``p`` with ``source.catalogue`` replaced by the file ``catalogue`` (``build-dataset
    --catalogue``: the command line wins over the pipeline file). The path is stored relative to
    the pipeline's folder (a dataset records no absolute paths); the catalogue's sha256 joins the
    identity, so a resume with another catalogue is refused."""
    import os

    q = Path(catalogue)
    if not q.is_file():
        raise ConfigError(f"--catalogue {catalogue}: file not found")
    raw = dict(p.raw, source=dict(p.source, catalogue=os.path.relpath(q.resolve(), Path(p.base).resolve())))
    q = pipeline_from_dict(raw, p.base, str(p.path or "pipeline"))
    return Pipeline(q.raw, q.base, p.path, q.store, q.splits)


def load_pipeline(path: str | Path) -> Pipeline:
    """Read (``config_io.load_yaml_file``: bounded, aliases capped) and validate ``path`` (YAML).
    A bare name like ``smoke`` means ``pipelines/smoke.yaml``."""
    from goalgrasp_data.config_io import load_yaml_file

    path = Path(path)
    if not path.exists() and not path.suffix and (PIPELINES_DIR / f"{path}.yaml").is_file():
        path = PIPELINES_DIR / f"{path}.yaml"
    if not path.is_file():
        raise ConfigError(f"{path}: pipeline file not found; shipped ones are "
                          f"{sorted(p.stem for p in PIPELINES_DIR.glob('*.yaml') if _is_pipeline(p))}")
    raw = load_yaml_file(path)
    p = pipeline_from_dict(raw, path.resolve().parent, where=str(path))
    return Pipeline(p.raw, p.base, path, p.store, p.splits)


def with_workspace(p: Pipeline, workspace: str) -> Pipeline:
    """``p`` with its ``workspace:`` replaced by ``workspace`` (``--workspace FILE|none``), the file
    stored relative to the pipeline's folder (a dataset holds no absolute paths)."""
    import os

    value = workspace if workspace == "none" else os.path.relpath(Path(workspace).resolve(), p.base)
    q = pipeline_from_dict(dict(p.raw, workspace=value), p.base, where=f"--workspace {workspace}")
    return Pipeline(q.raw, q.base, p.path, q.store, q.splits)


def _is_pipeline(p: Path) -> bool:
    try:
        return "schema_version" in p.read_text()[:2000] and "source:" in p.read_text()
    except OSError:
        return False


def config_json(p: Pipeline) -> str:
    """The normalised config as JSON (stored in every shard, no absolute paths)."""
    return json.dumps(p.identity()["config"], sort_keys=True)
