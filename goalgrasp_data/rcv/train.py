"""``gg-data rcv train``: one YOLO detector per view (front RGB, top, side), and a crop classifier
of the front boxes (``classify``, optional), trained with ultralytics from model yamls (no
downloaded weights), offline (STACK.md), on a label set written by ``rcv.labels``; from scratch,
or fine-tuned from another model folder (``from_model``: every tensor whose name and shape fit is
loaded, so the backbone and neck start trained and heads for another class count start fresh).
Writes ``MODEL_DIR/{view}.npz`` (tensors only, ``rcv.weights``: loading a model never unpickles)
and ``MODEL_DIR/manifest.json``. ultralytics' run folders live inside the model's own temporary
folder (an absolute path, so its shared ``runs_dir`` setting is never used) and are deleted.
ultralytics never reads a file of the label set but its images and label files: it trains on a
``data.yaml`` written per run from validated fields and a folder of links to those files, both in
the model's temporary folder (``yolo_env.training_data``), so it writes nothing into the label set.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path

from goalgrasp_data import __version__
from goalgrasp_data.config_io import load_json_file
from goalgrasp_data.errors import ConfigError
from goalgrasp_data.outputs import MARKER, prepare_out, stamp_output

# the views, the model yamls and the offline set-up live in rcv.yolo_env (rcv.weights uses them
# too); re-exported here, where scripts have imported them from
from goalgrasp_data.rcv.yolo_env import (ALL_VIEWS, MODEL_YAMLS, OPTIONAL_VIEWS, VIEWS, cache_dir,  # noqa: F401
                                         setup_ultralytics, training_data)


def _has_view(labels_dir: Path, v: str) -> bool:
    return (labels_dir / v / "train").is_dir() if v == "classify" else (labels_dir / v / "data.yaml").is_file()


def data_hash(labels_dir: Path) -> str:
    """sha256 over the label set's label files and manifest (names and contents, sorted). The
    ``path:`` line of each ``data.yaml`` (the set's absolute location, which ultralytics needs) is
    left out, so the same labels hash the same wherever they were written."""
    h = hashlib.sha256()
    for p in sorted(Path(labels_dir).rglob("*")):
        if p.is_file() and p.suffix in (".txt", ".json", ".yaml") and p.name != MARKER:
            h.update(str(p.relative_to(labels_dir)).encode())
            data = p.read_bytes()
            if p.name == "data.yaml":
                data = b"".join(ln for ln in data.splitlines(keepends=True) if not ln.startswith(b"path:"))
            h.update(data)
    return h.hexdigest()


#: the name ``--from`` takes for the shipped model (goalgrasp_data/models/rcv_default)
SHIPPED = "shipped"


def resolve_from(from_model: str | Path) -> Path:
    """The model folder ``--from`` names: a folder, or ``shipped`` for the shipped model."""
    from goalgrasp_data.rcv.detect import DEFAULT_MODEL

    p = Path(from_model)
    if str(from_model) == SHIPPED and not p.exists():
        return DEFAULT_MODEL
    if not p.is_dir():
        raise ConfigError(f"--from {from_model}: no such model folder (give a folder `gg-data rcv train` wrote, "
                          f"or `{SHIPPED}` for the shipped model)")
    return p


def load_matching(net, arrays: dict) -> dict:
    """Load into ``net`` (a torch module) every array of ``arrays`` (name -> numpy array) whose
    name and shape match one of its tensors; the others keep their fresh initialisation.
    Returns ``{"loaded": n, "fresh": [names not loaded]}``."""
    import numpy as np
    import torch

    state = net.state_dict()
    fit = {k: torch.from_numpy(np.ascontiguousarray(a)).to(state[k].dtype) for k, a in arrays.items()
           if k in state and tuple(a.shape) == tuple(state[k].shape)}
    net.load_state_dict(fit, strict=False)
    return {"loaded": len(fit), "fresh": sorted(set(state) - set(fit))}


def _starting_trainer(model, arrays: dict, report: dict):
    """The task's ultralytics trainer, building its network as usual (from the yaml, for the
    label set's class count) and then loading ``arrays`` into it (``load_matching``); the
    counts go into ``report``."""
    base = model._smart_load("trainer")

    class FromWeights(base):
        def get_model(self, cfg=None, weights=None, verbose=True):
            net = super().get_model(cfg=cfg, weights=None, verbose=verbose)
            report.update(load_matching(net, arrays))
            return net

    return FromWeights


def _from_record(src: Path, man: dict) -> dict:
    """What a model manifest records of the model it was fine-tuned from."""
    from goalgrasp_data.rcv.detect import DEFAULT_MODEL

    shipped = src.resolve() == DEFAULT_MODEL.resolve()
    rec = {"model": "goalgrasp_data/models/rcv_default (shipped)" if shipped else str(src),
           "data_sha256": man.get("data_sha256"),
           "weights_sha256": {v: e.get("sha256") for v, e in (man.get("weights") or {}).items()},
           "classes": man.get("classes")}
    if isinstance(man.get("catalogue"), dict):
        rec["catalogue_sha256"] = man["catalogue"].get("sha256")
    return rec


def train_rcv(labels_dir: str | Path, out: str | Path, epochs: dict | int = 50, imgsz: dict | int | None = None,
              device: str = "cpu", seed: int = 0, batch: dict | int = 16, views=None, catalogue=None,
              catalogue_file: str | Path | None = None, from_model: str | Path | None = None,
              overwrite: bool = False) -> dict:
    """Train the per-view detectors and, where the label set has its crops, the crop classifier;
    returns the manifest written to ``out/manifest.json``. ``epochs``, ``imgsz`` and ``batch`` are
    one number for every view or a {view: number} mapping. ``views`` defaults to the three
    detectors plus ``classify`` when the label set holds it. ``catalogue`` (default: the
    synthetic one, ``pipelines/categories.yaml``; ``catalogue_file`` names it in errors) gives
    the class order; the label set must have been written with the same classes. ``from_model``:
    a model folder (or ``shipped``) to fine-tune from (``load_matching`` per view; a view the
    folder lacks trains from scratch); the manifest records it under ``from``."""
    from goalgrasp_data.synth.catalogue import DEFAULT_CATALOGUE, load_catalogue

    labels_dir, out = Path(labels_dir), Path(out)
    man_path = labels_dir / "labels.json"
    if not man_path.is_file():
        raise ConfigError(f"{labels_dir}: not a label set (no labels.json); write one with `gg-data rcv labels`")
    labels = load_json_file(man_path)
    if catalogue is None:
        catalogue_file = catalogue_file or DEFAULT_CATALOGUE
        catalogue = load_catalogue(catalogue_file)
    where = str(catalogue_file) if catalogue_file is not None else "the catalogue"
    if list(labels["classes"]) != catalogue.names():
        raise ConfigError(f"{labels_dir}: the label set was written for the classes {labels['classes']}, but {where} "
                          f"has {catalogue.names()}; pass the catalogue it was written with (--catalogue FILE) or "
                          "write the label set again with `gg-data rcv labels CAPTURES --catalogue FILE`")
    if views is None:
        views = VIEWS + tuple(v for v in OPTIONAL_VIEWS if _has_view(labels_dir, v))
    missing = [v for v in views if not _has_view(labels_dir, v)]
    if missing:
        raise ConfigError(f"{labels_dir}: the label set has no {missing} view(s); it holds {labels['views']}")
    start, from_rec = {}, None
    if from_model is not None:
        from goalgrasp_data.rcv.detect import RCVModel
        from goalgrasp_data.rcv.weights import read_arrays

        src = resolve_from(from_model)
        base = RCVModel(src)                      # refuses a folder that is not a complete, safe model
        for v in views:
            meta = base.manifest["weights"].get(v) if v in base.views else None
            if meta is None:
                continue
            if meta["arch"] != MODEL_YAMLS[v]:
                raise ConfigError(f"{src}: its {v} view is a {meta['arch']} model; this version trains {MODEL_YAMLS[v]}")
            start[v] = read_arrays(src / meta["file"], meta.get("sha256"))
        from_rec = _from_record(src, base.manifest)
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

    staged = prepare_out(out, command="rcv train", overwrite=overwrite, walks=[labels_dir],
                         inputs=[labels_dir, catalogue_file, resolve_from(from_model) if from_model else None])
    tmp = staged.path.resolve()
    # ultralytics writes its paths into YAML files, which fails on a name that is not UTF-8 (an
    # --out named with other bytes): its data and runs then go to a temporary folder of their own
    work = tmp if _utf8(tmp) else Path(tempfile.mkdtemp(prefix="gg-data-rcv-train-"))
    runs = work / "runs"                            # absolute: ultralytics puts a relative project under its runs_dir
    metrics, entries, loaded = {}, {}, {}
    try:
        if not _utf8(work):
            raise ConfigError(f"{work}: the temporary folder of training is not a UTF-8 path; set TMPDIR to one")
        # ultralytics gets a data.yaml of ours and links to the label set's files, never the set's
        # own data.yaml (it runs a `download:` string) or folders (it writes and unpickles *.cache
        # there); every view's inputs are checked before the first one trains
        datas = {v: training_data(labels_dir, v, labels["classes"], work / "data") for v in views}
        for v in views:
            model = YOLO(str(bundled_yaml(MODEL_YAMLS[v], None, runs)))
            report: dict = {}
            trainer = _starting_trainer(model, start[v], report) if v in start else None
            res = model.train(data=str(datas[v]), epochs=epochs[v], imgsz=sizes[v], trainer=trainer,
                              device=device, seed=seed, deterministic=True, workers=0, batch=batches[v], plots=False,
                              project=str(runs), name=v, exist_ok=True, verbose=False, amp=False)
            if v in start:
                if not report.get("loaded"):
                    raise ConfigError(f"{from_model}: no tensor of its {v} view fits the network being trained")
                loaded[v] = {"tensors_loaded": report["loaded"], "tensors_fresh": len(report["fresh"])}
            # ultralytics has loaded its best (else last) checkpoint of this run back into model.model;
            # only its tensors are kept (the run folder with the pickled .pt is deleted below)
            names = model.model.names
            entries[v] = save_weights(model.model, [names[i] for i in sorted(names)], MODEL_YAMLS[v],
                                      ALLOWED_ARCHS[MODEL_YAMLS[v]], sizes[v], tmp / weights_file(v))
            rd = getattr(res, "results_dict", {}) or {}
            metrics[v] = {k: float(val) for k, val in rd.items() if isinstance(val, (int, float))}
    except BaseException:
        staged.discard()
        if work != tmp:
            shutil.rmtree(work, ignore_errors=True)
        raise
    manifest = {"schema_version": "1.0.0", "generator": f"goalgrasp-data {__version__}", "views": list(views),
                "model_yamls": {v: MODEL_YAMLS[v] for v in views}, "classes": labels["classes"],
                "catalogue": catalogue.record(),
                "imgsz": {v: sizes[v] for v in views}, "epochs": epochs, "seed": seed,
                "labels": {k: labels[k] for k in ("levels", "view_scale_m", "view_size_px", "table_clear_m", "grow_m")},
                "data_sha256": data_hash(labels_dir), "metrics": metrics,
                "weights_format": WEIGHTS_FORMAT, "weights": entries}
    if from_rec is not None:
        manifest["from"] = {**from_rec, "views": loaded, "scratch": [v for v in views if v not in start]}
    if labels.get("size_prior"):
        manifest["size_prior"] = labels["size_prior"]
    (tmp / "manifest.json").write_text(json.dumps(manifest, indent=1))
    shutil.rmtree(runs, ignore_errors=True)
    shutil.rmtree(work / "data", ignore_errors=True)
    if work != tmp:
        shutil.rmtree(work, ignore_errors=True)
    staged.commit()
    return manifest


def _utf8(p: Path) -> bool:
    """Whether path ``p`` is valid UTF-8 (a name read with other bytes holds surrogates)."""
    try:
        os.fsdecode(p).encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def merge_manifests(parts: list[tuple[tuple[str, ...], dict]]) -> dict:
    """One model manifest from per-view-group manifests [(views, manifest)]: per-view entries
    (yamls, sizes, epochs, metrics, label-set hash) are taken from the group that trained them."""
    first = parts[0][1]
    out = {k: first[k] for k in ("schema_version", "generator", "classes", "seed", "labels")}
    out["views"] = [v for v in ALL_VIEWS if any(v in vs for vs, _ in parts)]
    out["weights_format"] = first.get("weights_format")
    if "catalogue" in first:
        out["catalogue"] = first["catalogue"]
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


def train_from_recipe(recipe_path: str | Path, out: str | Path, work: str | Path, device: str = "cpu",
                      overwrite: bool = False) -> dict:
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
        cat = load_catalogue()
        write_label_set(dirs[:n], labels, cat.names(), seed=int(r["seed"]),
                        val_fraction=float(r["val_fraction"]), catalogue=cat)
        dest = out if len(groups) == 1 else work / f"model_{n}"
        m = train_rcv(labels, dest, epochs=r["epochs"], imgsz=r["imgsz"], device=device, seed=int(r["seed"]),
                      batch=r["batch"], views=tuple(views), overwrite=overwrite and dest == out)
        parts.append((tuple(views), m))
    if len(groups) == 1:
        m = parts[0][1]
    else:
        m = merge_manifests(parts)
        with prepare_out(out, command="rcv train", inputs=[recipe_path, work], overwrite=overwrite) as tmp:
            for n, views in groups.items():
                for v in views:
                    shutil.copyfile(work / f"model_{n}" / weights_file(v), tmp / weights_file(v))
            (tmp / "manifest.json").write_text(json.dumps(m, indent=1))
    if "detect_conf" in r:
        m["detect_conf"] = float(r["detect_conf"])
    m["recipe"] = r
    (out / "manifest.json").write_text(json.dumps(m, indent=1))
    stamp_output(out, "rcv train")                  # the recipe's additions: still this command's output
    return m
