"""``gg-data rcv train``: one YOLO detector per view (front RGB, top, side), and a crop classifier
of the front boxes (``classify``, optional), trained with ultralytics from model yamls (no
downloaded weights), offline (STACK.md), on a label set written by ``rcv.labels``. Writes
``MODEL_DIR/{view}.npz`` (tensors only, ``rcv.weights``: loading a model never unpickles) and
``MODEL_DIR/manifest.json``.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

from goalgrasp_data import __version__
from goalgrasp_data.config_io import load_json_file
from goalgrasp_data.errors import ConfigError

# the views, the model yamls and the offline set-up live in rcv.yolo_env (rcv.weights uses them
# too); re-exported here, where scripts have imported them from
from goalgrasp_data.rcv.yolo_env import (ALL_VIEWS, MODEL_YAMLS, OPTIONAL_VIEWS, VIEWS, cache_dir,  # noqa: F401
                                         setup_ultralytics)


def _has_view(labels_dir: Path, v: str) -> bool:
    return (labels_dir / v / "train").is_dir() if v == "classify" else (labels_dir / v / "data.yaml").is_file()


def data_hash(labels_dir: Path) -> str:
    """sha256 over the label set's label files and manifest (names and contents, sorted). The
    ``path:`` line of each ``data.yaml`` (the set's absolute location, which ultralytics needs) is
    left out, so the same labels hash the same wherever they were written."""
    h = hashlib.sha256()
    for p in sorted(Path(labels_dir).rglob("*")):
        if p.is_file() and p.suffix in (".txt", ".json", ".yaml"):
            h.update(str(p.relative_to(labels_dir)).encode())
            data = p.read_bytes()
            if p.name == "data.yaml":
                data = b"".join(ln for ln in data.splitlines(keepends=True) if not ln.startswith(b"path:"))
            h.update(data)
    return h.hexdigest()


def train_rcv(labels_dir: str | Path, out: str | Path, epochs: dict | int = 50, imgsz: dict | int | None = None,
              device: str = "cpu", seed: int = 0, batch: dict | int = 16, views=None) -> dict:
    """Train the per-view detectors and, where the label set has its crops, the crop classifier;
    returns the manifest written to ``out/manifest.json``. ``epochs``, ``imgsz`` and ``batch`` are
    one number for every view or a {view: number} mapping. ``views`` defaults to the three
    detectors plus ``classify`` when the label set holds it."""
    labels_dir, out = Path(labels_dir), Path(out)
    man_path = labels_dir / "labels.json"
    if not man_path.is_file():
        raise ConfigError(f"{labels_dir}: not a label set (no labels.json); write one with `gg-data rcv labels`")
    labels = load_json_file(man_path)
    if views is None:
        views = VIEWS + tuple(v for v in OPTIONAL_VIEWS if _has_view(labels_dir, v))
    missing = [v for v in views if not _has_view(labels_dir, v)]
    if missing:
        raise ConfigError(f"{labels_dir}: the label set has no {missing} view(s); it holds {labels['views']}")
    from goalgrasp_data.rcv.labels import CROP_PX

    sizes = {"front": 320, "top": labels["view_size_px"], "side": labels["view_size_px"], "classify": CROP_PX}
    if isinstance(imgsz, int):                      # one size for the detectors; crops stay CROP_PX
        sizes.update({v: imgsz for v in VIEWS})
    elif isinstance(imgsz, dict):
        sizes.update(imgsz)
    if "classify" in views and sizes["classify"] != CROP_PX:
        raise ConfigError(f"imgsz for classify is {sizes['classify']}, but the label set's crops are {CROP_PX} px")
    epochs = {v: int(epochs) for v in views} if isinstance(epochs, int) else {v: int(epochs[v]) for v in views}
    batches = {v: int(batch) for v in views} if isinstance(batch, int) else {v: int(batch.get(v, 16)) for v in views}
    setup_ultralytics()
    from ultralytics import YOLO

    from goalgrasp_data.rcv.weights import ALLOWED_ARCHS, WEIGHTS_FORMAT, bundled_yaml, save_weights, weights_file

    tmp = out.with_name(f".{out.name}.partial-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    metrics, entries = {}, {}
    for v in views:
        model = YOLO(str(bundled_yaml(MODEL_YAMLS[v], None, tmp / "runs")))
        data = labels_dir / v if v == "classify" else labels_dir / v / "data.yaml"
        res = model.train(data=str(data.resolve()), epochs=epochs[v], imgsz=sizes[v],
                          device=device, seed=seed, deterministic=True, workers=0, batch=batches[v], plots=False,
                          project=str(tmp / "runs"), name=v, exist_ok=True, verbose=False, amp=False)
        # ultralytics has loaded its best (else last) checkpoint of this run back into model.model;
        # only its tensors are kept (the run folder with the pickled .pt is deleted below)
        names = model.model.names
        entries[v] = save_weights(model.model, [names[i] for i in sorted(names)], MODEL_YAMLS[v],
                                  ALLOWED_ARCHS[MODEL_YAMLS[v]], sizes[v], tmp / weights_file(v))
        rd = getattr(res, "results_dict", {}) or {}
        metrics[v] = {k: float(val) for k, val in rd.items() if isinstance(val, (int, float))}
    manifest = {"schema_version": "1.0.0", "generator": f"goalgrasp-data {__version__}", "views": list(views),
                "model_yamls": {v: MODEL_YAMLS[v] for v in views}, "classes": labels["classes"],
                "imgsz": {v: sizes[v] for v in views}, "epochs": epochs, "seed": seed,
                "labels": {k: labels[k] for k in ("levels", "view_scale_m", "view_size_px", "table_clear_m", "grow_m")},
                "data_sha256": data_hash(labels_dir), "metrics": metrics,
                "weights_format": WEIGHTS_FORMAT, "weights": entries}
    if labels.get("size_prior"):
        manifest["size_prior"] = labels["size_prior"]
    (tmp / "manifest.json").write_text(json.dumps(manifest, indent=1))
    shutil.rmtree(tmp / "runs", ignore_errors=True)
    if out.exists():
        shutil.rmtree(out)
    os.replace(tmp, out)
    return manifest


def merge_manifests(parts: list[tuple[tuple[str, ...], dict]]) -> dict:
    """One model manifest from per-view-group manifests [(views, manifest)]: per-view entries
    (yamls, sizes, epochs, metrics, label-set hash) are taken from the group that trained them."""
    first = parts[0][1]
    out = {k: first[k] for k in ("schema_version", "generator", "classes", "seed", "labels")}
    out["views"] = [v for v in ALL_VIEWS if any(v in vs for vs, _ in parts)]
    out["weights_format"] = first.get("weights_format")
    for key in ("model_yamls", "imgsz", "epochs", "metrics", "weights"):
        out[key] = {v: m[key][v] for vs, m in parts for v in vs}
    out["data_sha256"] = {v: m["data_sha256"] if isinstance(m["data_sha256"], str) else m["data_sha256"][v]
                          for vs, m in parts for v in vs}
    priors = [m["size_prior"] for _, m in parts if m.get("size_prior")]
    if priors:                                        # from the largest label set
        out["size_prior"] = max(priors, key=lambda p: sum(c["n"] for c in p.values()))
    if any(m["classes"] != first["classes"] for _, m in parts):
        raise ConfigError("the view groups were trained on different class lists; retrain from one catalogue")
    return out


def train_from_recipe(recipe_path: str | Path, out: str | Path, work: str | Path, device: str = "cpu") -> dict:
    """Make a model from a recipe YAML (``pipelines/rcv_default.yaml``): synthetic scenes with a
    seed of its own, their label sets, then training. ``scenes`` is one count for every view or a
    {view: count} mapping (a view trains on the first ``count`` scenes; views with the same count
    share a label set). ``work`` holds the scenes, labels and per-group models."""
    from goalgrasp_data.config_io import load_yaml_file
    from goalgrasp_data.rcv.labels import write_label_set
    from goalgrasp_data.rcv.weights import weights_file
    from goalgrasp_data.synth.catalogue import load_catalogue
    from goalgrasp_data.synth.runner import parse_mix, run_synth

    r = load_yaml_file(recipe_path)
    if not isinstance(r, dict):
        raise ConfigError(f"{recipe_path}: a recipe must be a YAML mapping, got {type(r).__name__}")
    work, out = Path(work), Path(out)
    sc = r["scenes"]
    views_in = [v for v in ALL_VIEWS if not isinstance(sc, dict) or v in sc]
    per = {v: int(sc[v]) if isinstance(sc, dict) else int(sc) for v in views_in}
    run_synth(work / "scenes", max(per.values()), seed=int(r["seed"]), mix=parse_mix(r["mix"]), progress=True)
    dirs = sorted((work / "scenes").glob("scene_*"))
    groups: dict[int, list[str]] = {}
    for v, n in per.items():
        groups.setdefault(n, []).append(v)
    parts = []
    for n, views in sorted(groups.items()):
        labels = work / ("labels" if len(groups) == 1 else f"labels_{n}")
        write_label_set(dirs[:n], labels, load_catalogue().names(), seed=int(r["seed"]),
                        val_fraction=float(r["val_fraction"]))
        dest = out if len(groups) == 1 else work / f"model_{n}"
        m = train_rcv(labels, dest, epochs=r["epochs"], imgsz=r["imgsz"], device=device, seed=int(r["seed"]),
                      batch=r["batch"], views=tuple(views))
        parts.append((tuple(views), m))
    if len(groups) == 1:
        m = parts[0][1]
    else:
        m = merge_manifests(parts)
        tmp = out.with_name(f".{out.name}.partial-{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        for n, views in groups.items():
            for v in views:
                shutil.copyfile(work / f"model_{n}" / weights_file(v), tmp / weights_file(v))
        (tmp / "manifest.json").write_text(json.dumps(m, indent=1))
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    if "detect_conf" in r:
        m["detect_conf"] = float(r["detect_conf"])
    m["recipe"] = r
    (out / "manifest.json").write_text(json.dumps(m, indent=1))
    return m
