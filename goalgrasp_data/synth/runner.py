"""``gg-data synth``: write N synthetic scenes into a folder, resumably and atomically.

Layout: ``OUT/synth.json`` (what was asked: seed, mix, camera pose unless the default, generator
version, catalogue hash) and
``OUT/scene_000000/`` ... (capture folders, ``schemas/capture/README.md``). A scene folder is
renamed into place only when complete, so after an interruption rerunning the same command
writes only the missing scenes; scene i depends only on (seed, i), so the result equals an
uninterrupted run. A scene that cannot be generated is recorded in ``synth.json`` under
``failed`` with its reason, and the run goes on.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from goalgrasp_data import __version__
from goalgrasp_data.errors import ConfigError, GGDataError
from goalgrasp_data.outputs import check_out, write_error
from goalgrasp_data.synth.catalogue import DEFAULT_CATALOGUE, load_catalogue

MANIFEST = "synth.json"


def scene_dir_name(index: int) -> str:
    return f"scene_{index:06d}"


@dataclass
class SynthReport:
    out: Path
    requested: int
    written: list[int] = field(default_factory=list)
    skipped: list[int] = field(default_factory=list)
    failed: dict[int, str] = field(default_factory=dict)
    timings: dict = field(default_factory=dict)


def parse_mix(text: str) -> tuple[tuple[str, float], ...]:
    """Parse ``single=0.3,multi=0.4,occluded=0.3`` (weights are normalised)."""
    from goalgrasp_data.synth.compose import MIXES

    out = []
    for part in [p for p in text.split(",") if p.strip()]:
        if "=" not in part:
            raise ConfigError(f"--mix: {part!r} must be NAME=WEIGHT, e.g. single=0.3,multi=0.4,occluded=0.3")
        k, v = part.split("=", 1)
        k = k.strip()
        if k not in MIXES:
            raise ConfigError(f"--mix: unknown scene type {k!r}; use {', '.join(MIXES)}")
        try:
            w = float(v)
        except ValueError:
            raise ConfigError(f"--mix: weight of {k!r} must be a number, got {v!r}") from None
        if w < 0:
            raise ConfigError(f"--mix: weight of {k!r} must be >= 0, got {w}")
        out.append((k, w))
    if not out or sum(w for _, w in out) <= 0:
        raise ConfigError("--mix: give at least one positive weight, e.g. single=1")
    return tuple(out)


def parse_kinds(text: str) -> dict[str, float]:
    """Parse ``--room room=2,tote=1`` into ``{kind: weight}`` (``synth.rooms.KINDS``)."""
    from goalgrasp_data.synth.rooms import KINDS

    out = {}
    for part in [p for p in text.split(",") if p.strip()]:
        k, sep, v = part.partition("=")
        k = k.strip()
        if k not in KINDS:
            raise ConfigError(f"--room: unknown scene kind {k!r}; use {', '.join(KINDS)} as KIND=WEIGHT, e.g. room=2,tote=1")
        try:
            out[k] = float(v) if sep else 1.0
        except ValueError:
            raise ConfigError(f"--room: weight of {k!r} must be a number, got {v!r}") from None
        if not math.isfinite(out[k]) or out[k] < 0:
            raise ConfigError(f"--room: weight of {k!r} must be a finite number >= 0, got {v!r}")
    if not out or sum(out.values()) <= 0:
        raise ConfigError("--room: give at least one positive weight, e.g. room=1")
    return out


def _atomic_write_json(path: Path, data: dict):
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=1, sort_keys=True))
    os.replace(tmp, path)


def _identity(seed: int, mix, catalogue_path: Path, camera: str = "stand", clutter: bool = False,
              room=None) -> dict:
    ident = {"seed": int(seed), "mix": dict(mix),
             "catalogue_sha256": hashlib.sha256(Path(catalogue_path).read_bytes()).hexdigest()}
    if camera != "stand":                              # folders of the default pose read as before
        ident["camera"] = camera
    if clutter:
        ident["clutter"] = True
    if room is not None:                               # synth.rooms.RoomConfig
        ident["room"] = room.record()
    return ident


def digest_versions(catalogue_path) -> dict:
    """What a synthetic scene's bytes depend on besides the seed and the settings (docs/synth.md,
    "What is promised"): this package's version, numpy's, Open3D's (its ray casts are the depth
    and the mask), trimesh's (the meshes and their stable poses) and the sha256 of the
    catalogue's bytes. Two builds that agree on these and on the pipeline have the same arrays."""
    from importlib.metadata import PackageNotFoundError, version

    import numpy
    import trimesh

    def dist(*names):
        for n in names:
            try:
                return version(n)
            except PackageNotFoundError:
                continue
        return None

    return {"goalgrasp-data": __version__, "numpy": numpy.__version__, "open3d": dist("open3d-cpu", "open3d"),
            "trimesh": trimesh.__version__,
            "catalogue_sha256": hashlib.sha256(Path(catalogue_path).read_bytes()).hexdigest()}


def is_synth_folder(folder: Path) -> bool:
    """A folder ``run_synth`` writes into: it holds ``synth.json``."""
    return (Path(folder) / MANIFEST).is_file()


def check_synth_out(out: str | Path, catalogue_path: str | Path | None = None) -> None:
    """``outputs.check_out`` for ``synth``: ``out`` new, empty or a synth folder (resumed in place,
    nothing replaced), and not the catalogue or a folder holding it (``OutputError``)."""
    check_out(out, command="synth", inputs=[catalogue_path], own=is_synth_folder)


def run_synth(out: str | Path, scenes: int, seed: int = 0, mix=None, catalogue_path=None,
              progress: bool = True, limit: int | None = None, camera: str = "stand",
              clutter: bool = False, room=None) -> SynthReport:
    """Generate scenes ``0 .. scenes-1`` into ``out``; existing complete scenes are kept.

    Raises ``ConfigError`` if ``out`` already holds scenes made with another seed, mix or
    catalogue (they would not belong together). ``limit`` stops after writing that many scenes
    (for tests of resumption). ``room``: a ``synth.rooms.RoomConfig``, or its plain form (a
    pipeline's ``source.room``), or None for the tabletop scenes.
    """
    from tqdm import tqdm

    from goalgrasp_data.scene.capture_io import write_capture
    from goalgrasp_data.synth.compose import SynthConfig, make_scene

    if scenes < 0:
        raise ConfigError(f"--scenes must be >= 0, got {scenes}")
    out = Path(out)
    catalogue_path = Path(catalogue_path) if catalogue_path else DEFAULT_CATALOGUE
    catalogue = load_catalogue(catalogue_path)
    catalogue.require_meshes("gg-data synth's scenes")
    if isinstance(room, dict):
        from goalgrasp_data.synth.rooms import room_config_of

        room = room_config_of(room)
    try:
        kw = {"mix": tuple(mix)} if mix else {}
        cfg = SynthConfig(camera_pose=camera, clutter=bool(clutter), room=room, **kw)
    except ValueError as e:
        raise ConfigError(f"--camera / --mix / --room: {e}") from None
    ident = _identity(seed, cfg.mix, catalogue_path, cfg.camera_pose, cfg.clutter, cfg.room)
    check_synth_out(out, catalogue_path)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise write_error(out, e) from None
    man_path = out / MANIFEST
    manifest = {}
    if man_path.exists():
        from goalgrasp_data.config_io import load_json_file

        try:
            manifest = load_json_file(man_path)
        except ConfigError as e:
            raise ConfigError(f"corrupt manifest: {e}; move the folder aside or delete {MANIFEST}") from None
        old = {k: manifest.get(k) for k in set(ident) | ({"camera", "clutter", "room"} & set(manifest))}
        if old != ident:
            diff = [k for k in old if old.get(k) != ident.get(k)]
            raise ConfigError(f"{out} holds scenes made with other settings ({', '.join(diff)}: "
                              f"{[old[k] for k in diff]}); use another --out or the same settings")
    for stale in out.glob(".scene_*.partial-*"):           # leftovers of an interrupted write
        shutil.rmtree(stale, ignore_errors=True)
    manifest.update(ident)
    versions = digest_versions(catalogue_path)                  # what the bytes depend on (docs/synth.md)
    if manifest.get("versions") not in (None, versions):        # scenes of a resumed folder came from other versions
        manifest.setdefault("earlier_versions", []).append(manifest["versions"])
    manifest["versions"] = versions
    manifest.update({"generator": f"goalgrasp-data {__version__}", "schema_version": "1.0.0",
                     "scenes": max(int(scenes), int(manifest.get("scenes", 0)))})
    failed = {int(k): v for k, v in manifest.get("failed", {}).items()}
    _atomic_write_json(man_path, manifest)
    report = SynthReport(out, scenes)
    todo = []
    for i in range(scenes):
        (report.skipped if (out / scene_dir_name(i)).is_dir() else todo).append(i)
    if limit is not None:
        todo = todo[:limit]
    bar = tqdm(todo, desc="synth", unit="scene", disable=not progress or not todo)
    for i in bar:
        try:
            scene, meshes = make_scene(catalogue, cfg, seed, i, report.timings)
            write_capture(scene, out / scene_dir_name(i), meshes=meshes)
            report.written.append(i)
            failed.pop(i, None)
        except GGDataError as e:
            report.failed[i] = str(e)
            failed[i] = str(e)
    manifest["failed"] = {str(k): v for k, v in sorted(failed.items())}
    _atomic_write_json(man_path, manifest)
    return report


def summarise_scenes(folder: str | Path) -> dict:
    """Counts over a synth folder: scenes per mix, objects per category, visible fractions."""
    from goalgrasp_data.scene.capture_io import read_gt

    folder = Path(folder)
    dirs = sorted(p for p in folder.glob("scene_*") if p.is_dir())
    if not dirs:
        raise GGDataError(f"{folder}: no scene_* folders; run `gg-data synth --out {folder}` first")
    mixes, cats, vis = {}, {}, {"single": [], "multi": [], "occluded_target": []}
    n_obj = 0
    for d in dirs:
        gt = read_gt(d / "gt.json")
        mixes[gt.mix] = mixes.get(gt.mix, 0) + 1
        for o in gt.objects:
            n_obj += 1
            cats[o.category] = cats.get(o.category, 0) + 1
            if gt.mix == "occluded" and o.object_id == gt.target_id:
                vis["occluded_target"].append(o.visible_fraction)
            elif gt.mix in ("single", "multi"):
                vis[gt.mix].append(o.visible_fraction)
    mean = {k: (sum(v) / len(v) if v else None) for k, v in vis.items()}
    from goalgrasp_data.config_io import load_json_file

    manifest = load_json_file(folder / MANIFEST) if (folder / MANIFEST).exists() else {}
    return {"folder": str(folder), "scenes": len(dirs), "objects": n_obj, "per_mix": mixes,
            "per_category": dict(sorted(cats.items())), "mean_visible_fraction": mean,
            "failed": manifest.get("failed", {})}
