"""Model weights that load without running code.

A model folder travels between labs, so loading one must never execute anything from it. An
ultralytics ``.pt`` checkpoint is a pickle (the whole ``nn.Module``): ``torch.load`` of one runs
whatever its ``__reduce__`` says. So a model folder (format ``WEIGHTS_FORMAT``) holds instead:

- ``{view}.npz``: the view's state dict, tensors only, read with ``np.load(allow_pickle=False)``
  (no pickle anywhere in the file or its reader; float tensors in float16 where that is exact,
  as ultralytics itself stores them);
- ``manifest.json`` ``weights.{view}``: the architecture as the *name* of one of ultralytics' own
  model yamls from ``ALLOWED_ARCHS`` (read from the installed ultralytics package, never from the
  model folder or the working directory: a model yaml can name an ``activation`` that ultralytics
  passes to ``eval``), the task, the class names, the training image size and the file's sha256.

Loading rebuilds the network from that yaml, loads the tensors (``strict``: every key and shape
must match) and wraps it in ``ultralytics.YOLO`` for prediction, exactly as a ``.pt`` load would
(the same weights, fused at predict time the same way: identical detections, docs/rcv.md).

A legacy folder of pickled ``.pt`` files is refused with the command that converts it
(``gg-data rcv convert-model``, which unpickles them and says so: run it only on files from a
source you trust).
"""

from __future__ import annotations

import hashlib
import io
import logging
import re
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from goalgrasp_data.atomic_io import write_npz_atomic
from goalgrasp_data.errors import ConfigError

#: the manifest's ``weights_format`` of a folder this module wrote
WEIGHTS_FORMAT = "npz-state-dict.v1"
#: architectures a model folder may name: the ones ``rcv train`` trains (rcv.train.MODEL_YAMLS),
#: each with its ultralytics task
ALLOWED_ARCHS = {"yolov8n.yaml": "detect", "yolov8n-obb.yaml": "obb", "yolov8n-cls.yaml": "classify"}
#: largest weights file read (a nano model is 3-6 MB; a zip member cannot balloon past this either)
MAX_WEIGHTS_BYTES = 512 * 2**20
#: keys of ``weights.{view}`` in the manifest
META_KEYS = ("file", "arch", "task", "names", "imgsz", "sha256")

CONVERT_HINT = ("if the folder comes from a source you trust, convert it once with "
                "`gg-data rcv convert-model {dir} --out NEW_DIR` (that command unpickles the .pt files, "
                "which can run code inside them) and use NEW_DIR")


def weights_file(view: str) -> str:
    """File name of a view's weights in a model folder."""
    return f"{view}.npz"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def is_legacy_folder(manifest: dict) -> bool:
    """Whether a model manifest describes pickled ``.pt`` checkpoints (no ``weights_format``)."""
    return manifest.get("weights_format") != WEIGHTS_FORMAT


def check_folder(model_dir: Path, manifest: dict, views: list[str]) -> None:
    """Refuse a model folder whose weights are not in ``WEIGHTS_FORMAT`` (a legacy folder of pickled
    ``.pt`` files, or an unknown format), or whose manifest lacks a view's weights entry; reads no
    weights file."""
    fmt = manifest.get("weights_format")
    if fmt is None:
        pts = sorted(p.name for p in model_dir.glob("*.pt"))
        raise ConfigError(f"{model_dir}: the model's weights are pickled ultralytics checkpoints ({', '.join(pts) or '.pt files'}); "
                          "they are not loaded, because unpickling can run code hidden in them. "
                          + CONVERT_HINT.format(dir=model_dir))
    if fmt != WEIGHTS_FORMAT:
        raise ConfigError(f"{model_dir / 'manifest.json'}: weights_format {str(fmt)[:60]!r} is not one this version reads "
                          f"({WEIGHTS_FORMAT!r}); update goalgrasp-data or re-save the model with it")
    entries = manifest.get("weights")
    for v in views:
        meta = entries.get(v) if isinstance(entries, dict) else None
        if not isinstance(meta, dict) or any(k not in meta for k in META_KEYS):
            raise ConfigError(f"{model_dir / 'manifest.json'}: weights.{v} must be a mapping with {list(META_KEYS)}")
        if meta["file"] != weights_file(v):
            raise ConfigError(f"{model_dir / 'manifest.json'}: weights.{v}.file is {str(meta['file'])[:60]!r}; "
                              f"it must be {weights_file(v)!r}")
        if meta["arch"] not in ALLOWED_ARCHS or ALLOWED_ARCHS[meta["arch"]] != meta["task"]:
            raise ConfigError(f"{model_dir / 'manifest.json'}: weights.{v} names architecture {str(meta['arch'])[:60]!r} "
                              f"with task {str(meta['task'])[:20]!r}; this version builds only {ALLOWED_ARCHS}")


def arch_dict(arch: str, nc: int | None = None) -> dict:
    """The model dict of ``arch`` (a name in ``ALLOWED_ARCHS``) read from the installed ultralytics
    package's own yaml (e.g. ``yolov8n.yaml`` is ``cfg/models/v8/yolov8.yaml`` at scale ``n``),
    with ``nc`` classes (None: the yaml's). Never reads a file from the working directory or a
    model folder."""
    import yaml

    import ultralytics

    if arch not in ALLOWED_ARCHS:
        raise ConfigError(f"architecture {arch[:60]!r} is not one this version builds: {sorted(ALLOWED_ARCHS)}")
    m = re.fullmatch(r"(yolov8)([nslmx])(-obb|-cls)?\.yaml", arch)
    unified = f"{m.group(1)}{m.group(3) or ''}.yaml"
    path = Path(ultralytics.__file__).resolve().parent / "cfg" / "models" / "v8" / unified
    d = yaml.safe_load(path.read_text())
    d["scale"], d["yaml_file"] = m.group(2), arch
    if nc is not None:
        d["nc"] = int(nc)
    return d


def bundled_yaml(arch: str, nc: int | None, folder: Path) -> Path:
    """Write ``arch_dict(arch, nc)`` to ``folder/arch`` and return that path, for ``ultralytics.YOLO``
    (which builds from a yaml file and takes the scale from its name). An absolute path: given a
    bare name, ultralytics would take a file of that name from the working directory first."""
    import yaml

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = (folder / arch).resolve()
    path.write_text(yaml.safe_dump(arch_dict(arch, nc), sort_keys=False))
    return path


def _state_arrays(state: dict) -> dict[str, np.ndarray]:
    """A state dict as numpy arrays; float tensors in float16 where that loses nothing (weights
    trained by ultralytics are stored in float16 by ultralytics itself), else as they are."""
    import torch

    out = {}
    for k, t in state.items():
        t = t.detach().cpu()
        if t.is_floating_point() and t.dtype != torch.float16 and torch.equal(t.half().to(t.dtype), t):
            t = t.half()
        out[k] = t.numpy()
    return out


def save_weights(net, names, arch: str, task: str, imgsz: int, path: Path) -> dict:
    """Write an ultralytics network's tensors to ``path`` (``.npz``, atomically) and return its
    manifest entry (``META_KEYS``). ``names``: class names in index order."""
    arch_dict(arch, len(names))                      # refuse an architecture we could not rebuild
    if ALLOWED_ARCHS[arch] != task:
        raise ConfigError(f"{path}: architecture {arch} is a {ALLOWED_ARCHS[arch]} model, not {task}")
    arrays = _state_arrays(net.state_dict())
    path = Path(path)
    write_npz_atomic(path, arrays)
    return {"file": path.name, "arch": arch, "task": task, "names": [str(n) for n in names],
            "imgsz": int(imgsz), "sha256": _sha256(path)}


def read_arrays(path: Path, sha256: str | None = None) -> dict[str, np.ndarray]:
    """The tensors of a weights file: a zip of ``.npy`` arrays, read with ``allow_pickle=False``
    (an object array, a pickle or anything else is refused, never run). ``sha256``: refuse a file
    whose hash differs (damaged, or swapped after the manifest was written)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: missing; the manifest lists it. Copy the model folder again")
    size = path.stat().st_size
    if size > MAX_WEIGHTS_BYTES:
        raise ConfigError(f"{path}: {size} bytes, more than a weights file may be ({MAX_WEIGHTS_BYTES})")
    data = path.read_bytes()
    if sha256 is not None and hashlib.sha256(data).hexdigest() != sha256:
        raise ConfigError(f"{path}: its sha256 is not the one manifest.json records; the file is damaged or was "
                          "replaced. Copy the model folder again")
    if not zipfile.is_zipfile(io.BytesIO(data)):
        raise ConfigError(f"{path}: not a tensors-only weights file (.npz); if it is a pickled checkpoint, "
                          + CONVERT_HINT.format(dir=path.parent))
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as z:
            members = z.infolist()
        total = sum(i.file_size for i in members)
        if total > MAX_WEIGHTS_BYTES:
            raise ConfigError(f"{path}: unpacks to {total} bytes, more than a weights file may be ({MAX_WEIGHTS_BYTES})")
        other = [i.filename for i in members if not i.filename.endswith(".npy")]
        if other:
            raise ConfigError(f"{path}: holds {other[:3]}, which are not arrays (.npy); a tensors-only weights file "
                              "holds nothing else. If it is a pickled checkpoint, " + CONVERT_HINT.format(dir=path.parent))
        from goalgrasp_data.safe_read import load_npz

        arrays = load_npz(data, path, "tensor")      # each .npy header checked before allocating
    except ConfigError:
        raise
    except (ValueError, OSError, zipfile.BadZipFile, EOFError) as e:
        raise ConfigError(f"{path}: not a readable tensors-only weights file ({type(e).__name__}: {str(e)[:200]})") from e
    odd = [k for k, a in arrays.items() if a.dtype.kind not in "fiub"]
    if odd:
        raise ConfigError(f"{path}: arrays {odd[:3]} are not numbers; a weights file holds numeric tensors only")
    return arrays


#: (resolved path, sha256) of the weights files ``verify_weights`` read whole in this process
_VERIFIED: set[tuple[str, str]] = set()


def _verified_marker(sha256: str) -> Path:
    """The cache's record that a weights file of this content (sha256) was read whole and held
    numeric arrays only (``cache_root()/verified_weights/<sha256>``, empty)."""
    from goalgrasp_data.resources import cache_root

    return cache_root() / "verified_weights" / sha256


def verify_weights(model_dir: Path, manifest: dict, views: list[str]) -> None:
    """Read every listed view's weights file (``read_arrays``: hash, zip of numeric ``.npy`` only)
    without building a network, so a bad file is refused when the folder is opened. A file whose
    sha256 is the manifest's and whose content (that sha256) was read whole before on this machine
    (a marker in the cache, written after such a read) is only hashed: the same bytes were
    checked already. Any other file is read whole."""
    for v in views:
        meta = manifest["weights"][v]
        path = Path(model_dir) / meta["file"]
        sha = meta.get("sha256")
        if sha and re.fullmatch(r"[0-9a-f]{64}", str(sha)) and _verified_marker(sha).is_file() \
                and path.is_file() and path.stat().st_size <= MAX_WEIGHTS_BYTES and _sha256(path) == sha:
            _VERIFIED.add((str(path.resolve()), sha))
            continue
        read_arrays(path, sha)
        if sha:
            _VERIFIED.add((str(path.resolve()), sha))
            if re.fullmatch(r"[0-9a-f]{64}", str(sha)):
                try:
                    marker = _verified_marker(sha)
                    marker.parent.mkdir(parents=True, exist_ok=True)
                    marker.touch()
                except OSError:                      # a read-only cache: the file is read whole each time
                    pass


def _verified_before(path: Path, sha256: str | None) -> bool:
    """Whether ``path`` was read whole by ``verify_weights`` in this process under ``sha256`` and
    still hashes to it (a file swapped since is not: ``read_arrays`` then refuses it)."""
    if not sha256 or (str(path.resolve()), sha256) not in _VERIFIED:
        return False
    try:
        return _sha256(path) == sha256
    except OSError:
        return False


def load_yolo(model_dir: Path, view: str, meta: dict):
    """An ``ultralytics.YOLO`` for one view of a model folder in ``WEIGHTS_FORMAT``: the network
    rebuilt from ``meta["arch"]`` (``arch_dict``), its tensors loaded strictly from ``meta["file"]``
    (``read_arrays``), class names and training image size from ``meta``, set up as a ``.pt``
    load would leave it (float32, eval mode), with Conv+BN fused and the weights channels-last.

    Where the view's ONNX export is cached already (``rcv.runtime``, default backend) this returns
    a ``runtime.LightPredictor`` instead: the same forward and ultralytics' pre- and
    post-processing in numpy, without importing torch, torchvision, ultralytics or onnx (the
    detections are the same, ``tests/test_rcv_runtime.py``). Either way the weights file is
    checked against ``meta["sha256"]`` first (a file swapped since the folder was opened is
    refused), and the cache entry is keyed by that hash."""
    from goalgrasp_data.rcv.runtime import light_predictor

    path = Path(model_dir) / meta["file"]
    if not _verified_before(path, meta.get("sha256")):
        read_arrays(path, meta.get("sha256"))
    light = light_predictor(view, meta)
    if light is not None:
        return light
    arrays = read_arrays(path, meta.get("sha256"))
    import torch

    from goalgrasp_data.rcv.yolo_env import setup_ultralytics

    setup_ultralytics()
    from ultralytics import YOLO

    names = list(meta["names"])
    from ultralytics.utils import LOGGER

    level = LOGGER.level
    LOGGER.setLevel(logging.WARNING)                 # the classifier prints its summary when built
    try:
        with tempfile.TemporaryDirectory() as tmp, torch.no_grad():   # its stride pass needs no graph
            y = YOLO(str(bundled_yaml(meta["arch"], len(names), Path(tmp))), task=meta["task"])
    finally:
        LOGGER.setLevel(level)
    net = y.model
    state = net.state_dict()
    missing = sorted(set(state) - set(arrays))
    extra = sorted(set(arrays) - set(state))
    bad = [k for k in state if k in arrays and tuple(arrays[k].shape) != tuple(state[k].shape)]
    if missing or extra or bad:
        raise ConfigError(f"{path}: its tensors do not fit architecture {meta['arch']} with {len(names)} classes "
                          f"(missing {missing[:3]}, unexpected {extra[:3]}, wrong shape {bad[:3]}); "
                          "the manifest and the weights are from different models")
    net.load_state_dict({k: torch.from_numpy(np.ascontiguousarray(a)) for k, a in arrays.items()}, strict=True)
    net.float().eval()
    # fused now (ultralytics would at the first predict, the same way) and channels-last: the CPU
    # convolutions run about a quarter faster (benchmarks/bench_rcv.py), outputs within float32 noise
    net = net.fuse(verbose=False)
    net.to(memory_format=torch.channels_last)
    net.names = dict(enumerate(names))
    net.task = meta["task"]
    net.args = {"imgsz": int(meta["imgsz"]), "task": meta["task"], "single_cls": False}
    net.pt_path = str(path)
    if meta["task"] == "classify":                   # what ultralytics' classification trainer attaches
        from ultralytics.data.augment import classify_transforms

        net.transforms = classify_transforms(int(meta["imgsz"]))
    y.overrides = {**net.args, "model": str(path)}
    y.ckpt_path = str(path)
    y.model_name = str(path)
    y.cfg = None
    return y


def checkpoint_weights(ckpt: dict, source: Path, view: str, out_dir: Path) -> dict:
    """Save the network of an unpickled ultralytics checkpoint ``ckpt`` (from ``source``) as
    ``out_dir/{view}.npz``; returns its manifest entry. Refuses a checkpoint whose architecture is
    not the allowed yaml it claims (compared layer by layer), so the rebuilt model is the same."""
    net = ckpt.get("ema") or ckpt.get("model")
    yaml_d = getattr(net, "yaml", None)
    if not isinstance(yaml_d, dict):
        raise ConfigError(f"{source}: not an ultralytics checkpoint (no model with a yaml)")
    arch = Path(str(yaml_d.get("yaml_file", ""))).name
    names = getattr(net, "names", None)
    names = [names[i] for i in sorted(names)] if isinstance(names, dict) else list(names or [])
    if arch not in ALLOWED_ARCHS:
        raise ConfigError(f"{source}: architecture {arch[:60]!r} is not one this version builds ({sorted(ALLOWED_ARCHS)})")
    ref = arch_dict(arch, int(yaml_d.get("nc", len(names))))
    for k in ("backbone", "head", "scales", "scale", "activation", "nc"):
        if yaml_d.get(k) != ref.get(k):
            raise ConfigError(f"{source}: its model yaml differs from ultralytics' {arch} in {k!r}; "
                              "it cannot be rebuilt from the name alone")
    if len(names) != ref["nc"]:
        raise ConfigError(f"{source}: {len(names)} class names for {ref['nc']} classes")
    imgsz = (ckpt.get("train_args") or {}).get("imgsz")
    if not isinstance(imgsz, int):
        raise ConfigError(f"{source}: the checkpoint records no training image size (train_args.imgsz)")
    return save_weights(net, names, arch, ALLOWED_ARCHS[arch], imgsz, Path(out_dir) / weights_file(view))


def convert_model_folder(src: str | Path, out: str | Path, overwrite: bool = False) -> dict:
    """Convert a legacy model folder (pickled ``{view}.pt``) into ``WEIGHTS_FORMAT`` in ``out``
    (written to a temporary folder, then renamed; ``src`` is left as it is). THIS UNPICKLES the
    ``.pt`` files (``torch.load(weights_only=False)``), which runs any code inside them: call it
    only on a folder from a source you trust. Returns the new manifest."""
    import json

    import torch

    from goalgrasp_data.config_io import load_json_file
    from goalgrasp_data.outputs import check_out, prepare_out
    from goalgrasp_data.rcv.yolo_env import ALL_VIEWS, setup_ultralytics

    src, out = Path(src), Path(out)
    check_out(out, command="rcv convert-model", inputs=[src], overwrite=overwrite)
    manifest = load_json_file(src / "manifest.json")
    if not is_legacy_folder(manifest):
        raise ConfigError(f"{src}: already in {WEIGHTS_FORMAT}; nothing to convert")
    views = [v for v in manifest.get("views", []) if v in ALL_VIEWS]
    lacking = [v for v in views if not (src / f"{v}.pt").is_file()]
    if lacking:
        raise ConfigError(f"{src}: the manifest lists {lacking} but {[f'{v}.pt' for v in lacking]} are missing")
    setup_ultralytics()
    with prepare_out(out, command="rcv convert-model", inputs=[src], overwrite=overwrite) as tmp:
        entries = {}
        for v in views:
            ckpt = torch.load(src / f"{v}.pt", map_location="cpu", weights_only=False)   # trusted by the caller, see above
            entries[v] = checkpoint_weights(ckpt, src / f"{v}.pt", v, tmp)
        manifest = {**manifest, "weights_format": WEIGHTS_FORMAT, "weights": entries}
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return manifest
