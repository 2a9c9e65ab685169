"""``gg-data rcv train``: one YOLO detector per view (front RGB, top, side), and a crop classifier
of the front boxes (``classify``, optional), trained with ultralytics from model yamls (no
downloaded weights), offline (STACK.md), on a label set written by ``rcv.labels``. Writes
``MODEL_DIR/{view}.pt`` and ``MODEL_DIR/manifest.json``.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

from goalgrasp_data import __version__
from goalgrasp_data.errors import ConfigError

#: model yaml per view: the top view predicts oriented boxes (its yaw), the others axis-aligned ones
#: and the crop classifier a classification model
MODEL_YAMLS = {"front": "yolov8n.yaml", "top": "yolov8n-obb.yaml", "side": "yolov8n.yaml",
               "classify": "yolov8n-cls.yaml"}
#: the views every model has
VIEWS = ("front", "top", "side")
#: the crop classifier: models without it vote on the class with the detectors alone
OPTIONAL_VIEWS = ("classify",)
ALL_VIEWS = VIEWS + OPTIONAL_VIEWS


def _has_view(labels_dir: Path, v: str) -> bool:
    return (labels_dir / v / "train").is_dir() if v == "classify" else (labels_dir / v / "data.yaml").is_file()


def cache_dir() -> Path:
    """Where ultralytics keeps its settings for us: ``$GG_DATA_CACHE`` or ``~/.cache/goalgrasp-data``
    (never inside the package or a model folder)."""
    from goalgrasp_data.resources import cache_root

    return cache_root() / "ultralytics"


def setup_ultralytics(config_dir: str | Path | None = None) -> None:
    """Make ultralytics work offline before it is imported: no network, no auto-install, settings
    in ``config_dir``, and a local font where it would download Arial.ttf (STACK.md)."""
    config_dir = Path(config_dir) if config_dir is not None else cache_dir()
    (config_dir / "Ultralytics").mkdir(parents=True, exist_ok=True)
    os.environ["YOLO_OFFLINE"] = "1"
    os.environ["YOLO_AUTOINSTALL"] = "0"
    os.environ["YOLO_CONFIG_DIR"] = str(config_dir)
    os.environ.setdefault("OMP_NUM_THREADS", str(os.cpu_count() or 1))
    import matplotlib

    font = Path(matplotlib.get_data_path()) / "fonts" / "ttf" / "DejaVuSans.ttf"
    for name in ("Arial.ttf", "Arial.Unicode.ttf"):
        dst = config_dir / "Ultralytics" / name
        if not dst.exists():
            shutil.copyfile(font, dst)
    from ultralytics import settings
    from ultralytics.utils import torch_utils

    settings.update({"sync": False})
    # ultralytics resets torch to NUM_THREADS whenever it picks the CPU device: keep the count
    # the process chose (all cores for training; 1 in a build worker, where two processes with
    # two threads each on 2 cores made YOLO 10x slower)
    import torch

    torch_utils.NUM_THREADS = torch.get_num_threads()


def strip_machine_paths(weights: Path) -> None:
    """Remove this machine's paths from an ultralytics checkpoint (its training arguments and git
    record name the label set, run folder and checkout); the weights are untouched."""
    import torch

    def clean(v):
        return v.rsplit("/", 1)[-1] if isinstance(v, str) and v.startswith("/") else v

    ck = torch.load(weights, map_location="cpu", weights_only=False)   # our own fresh checkpoint
    ck["git"] = {}
    for holder in (ck.get("train_args"), getattr(ck.get("model"), "args", None), getattr(ck.get("ema"), "args", None)):
        if isinstance(holder, dict):
            for k in list(holder):
                holder[k] = clean(holder[k])
        elif holder is not None:
            for k in list(vars(holder)):
                setattr(holder, k, clean(getattr(holder, k)))
    torch.save(ck, weights)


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
    labels = json.loads(man_path.read_text())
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

    tmp = out.with_name(f".{out.name}.partial-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    metrics = {}
    for v in views:
        model = YOLO(MODEL_YAMLS[v])
        data = labels_dir / v if v == "classify" else labels_dir / v / "data.yaml"
        res = model.train(data=str(data.resolve()), epochs=epochs[v], imgsz=sizes[v],
                          device=device, seed=seed, deterministic=True, workers=0, batch=batches[v], plots=False,
                          project=str(tmp / "runs"), name=v, exist_ok=True, verbose=False, amp=False)
        best = Path(res.save_dir) / "weights" / "best.pt"
        if not best.is_file():
            best = Path(res.save_dir) / "weights" / "last.pt"
        shutil.copyfile(best, tmp / f"{v}.pt")
        strip_machine_paths(tmp / f"{v}.pt")
        rd = getattr(res, "results_dict", {}) or {}
        metrics[v] = {k: float(val) for k, val in rd.items() if isinstance(val, (int, float))}
    manifest = {"schema_version": "1.0.0", "generator": f"goalgrasp-data {__version__}", "views": list(views),
                "model_yamls": {v: MODEL_YAMLS[v] for v in views}, "classes": labels["classes"],
                "imgsz": {v: sizes[v] for v in views}, "epochs": epochs, "seed": seed,
                "labels": {k: labels[k] for k in ("levels", "view_scale_m", "view_size_px", "table_clear_m", "grow_m")},
                "data_sha256": data_hash(labels_dir), "metrics": metrics}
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
    for key in ("model_yamls", "imgsz", "epochs", "metrics"):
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
    import yaml

    from goalgrasp_data.rcv.labels import write_label_set
    from goalgrasp_data.synth.catalogue import load_catalogue
    from goalgrasp_data.synth.runner import parse_mix, run_synth

    r = yaml.safe_load(Path(recipe_path).read_text())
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
                shutil.copyfile(work / f"model_{n}" / f"{v}.pt", tmp / f"{v}.pt")
        (tmp / "manifest.json").write_text(json.dumps(m, indent=1))
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    if "detect_conf" in r:
        m["detect_conf"] = float(r["detect_conf"])
    m["recipe"] = r
    (out / "manifest.json").write_text(json.dumps(m, indent=1))
    return m
