"""What every user of ultralytics in RCV shares, below ``rcv.train``, ``rcv.weights`` and
``rcv.detect``: the views, the model yaml of each, and the offline set-up (STACK.md)."""

from __future__ import annotations

import os
import shutil
import stat
from pathlib import Path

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

    # ultralytics keeps absolute folders in its settings file, written once by the first process
    # that imports it (a checkout's own runs/, weights/, datasets/ beside it): point them into the
    # cache, so that no run or download of a later process lands in another checkout (rcv.train
    # also gives every run an absolute project folder inside the model's temporary folder)
    want = {"sync": False, "runs_dir": str((config_dir / "runs").resolve()),
            "weights_dir": str((config_dir / "weights").resolve()),
            "datasets_dir": str((config_dir / "datasets").resolve())}
    if any(settings.get(k) != v for k, v in want.items()):
        settings.update(want)
    # ultralytics resets torch to NUM_THREADS whenever it picks the CPU device: keep the count
    # the process chose (all cores for training; 1 in a build worker, where two processes with
    # two threads each on 2 cores made YOLO 10x slower)
    import torch

    torch_utils.NUM_THREADS = torch.get_num_threads()


# ----------------------------------------------------------------------------------------------
# what ultralytics is handed to train on

#: the keys a label set's ``data.yaml`` may hold (what ``rcv.labels`` writes). Any other key is
#: refused: ultralytics runs a ``download:`` string as Python (or a shell command) whenever the
#: ``val`` folder is missing, and other keys switch its dataset type (``masks_dir``, ``channels``)
DATA_YAML_KEYS = ("path", "train", "val", "names")
#: image files linked into the training folder (what ``rcv.labels`` writes; headers checked)
TRAIN_IMAGE_EXTS = (".png", ".jpg", ".jpeg")
#: a YOLO label file is one short line per box; a larger file is not one
LABEL_MAX_BYTES = 16 << 20


def training_data(labels_dir: str | Path, view: str, classes: list[str], dest: str | Path) -> Path:
    """What ultralytics is handed to train ``view`` on the label set ``labels_dir``, built in
    ``dest`` (the model's temporary folder): a folder ``dest/<view>`` of links to the label
    set's images and label files, with a ``data.yaml`` written here from validated fields only
    (``path`` this folder, ``train``/``val`` its own subfolders, ``names`` = ``classes``; no
    other key). Returns what ``YOLO.train(data=...)`` takes: that ``data.yaml``, or for
    ``classify`` the folder itself.

    The label set is only read: ultralytics writes its label index (``*.cache``, a pickle it
    loads again) beside the labels it is given, so here, never into the label set, and a
    ``*.cache`` planted in the label set is never read. ``train``/``val`` of the label set's
    ``data.yaml`` are resolved against the view's own folder (its ``path:``, the folder where
    the set was first written, is ignored: a copied set trains on the copy); each must be a
    folder inside the label set. Links, FIFOs and other non-regular files in the set, images
    that are not PNG/JPEG or exceed the size limit (``safe_read``), and label files over
    ``LABEL_MAX_BYTES`` are refused, named (``ConfigError``)."""
    labels_dir, dest = Path(labels_dir), Path(dest)
    root = Path(os.path.realpath(labels_dir))
    out = dest / view
    out.mkdir(parents=True)
    if view == "classify":
        for split in ("train", "val", "test"):
            src = labels_dir / "classify" / split
            if os.path.lexists(src):
                _link_crops(_inside(root, src, f"classify/{split}"), out / split, classes, labels_dir)
        return out
    spec = _read_data_yaml(labels_dir / view / "data.yaml", classes)
    for split in ("train", "val"):
        where = f"{labels_dir / view / 'data.yaml'}: {split}: {spec[split]}"
        imgs = _inside(root, labels_dir / view / spec[split], where)
        parts = imgs.relative_to(root).parts
        if "images" not in parts:
            raise ConfigError(f"{where}: not an images/ folder (a label set keeps images/<split> beside labels/<split>)")
        k = len(parts) - 1 - parts[::-1].index("images")
        labs = root.joinpath(*parts[:k], "labels", *parts[k + 1:])
        _link_images(imgs, labs, out / "images" / split, out / "labels" / split, labels_dir)
    data = {"path": str(out.resolve()), "train": "images/train", "val": "images/val",
            "names": dict(enumerate(classes))}
    import yaml

    (out / "data.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    return out / "data.yaml"


def _read_data_yaml(path: Path, classes: list[str]) -> dict:
    from goalgrasp_data.config_io import load_yaml_file

    if not path.is_file() or path.is_symlink():
        raise ConfigError(f"{path}: missing (or a link); write the label set again with `gg-data rcv labels`")
    d = load_yaml_file(path)
    if not isinstance(d, dict):
        raise ConfigError(f"{path}: must be a YAML mapping with {', '.join(DATA_YAML_KEYS)}")
    extra = [str(k) for k in d if k not in DATA_YAML_KEYS]
    if extra:
        why = " (ultralytics would run `download` as code when val is missing)" if "download" in extra else ""
        raise ConfigError(f"{path}: key(s) {', '.join(extra)} are not read by gg-data{why}; a label set's data.yaml "
                          f"holds only {', '.join(DATA_YAML_KEYS)}: remove them, or write the label set again "
                          "with `gg-data rcv labels`")
    for k in ("train", "val"):
        if not isinstance(d.get(k), str) or not d[k]:
            raise ConfigError(f"{path}: {k} must be one folder (a relative path such as images/{k}), got {d.get(k)!r}")
    names = d.get("names")
    if isinstance(names, dict) and sorted(names) == list(range(len(names))):
        names = [names[i] for i in range(len(names))]
    if names != list(classes):
        raise ConfigError(f"{path}: names {names!r} are not the label set's classes {list(classes)} (labels.json); "
                          "write the label set again with `gg-data rcv labels`")
    return d


def _inside(root: Path, p: Path, where: str) -> Path:
    """``p`` resolved, required to be a folder inside the label set ``root`` (resolved)."""
    real = Path(os.path.realpath(p))
    if not real.is_relative_to(root):
        raise ConfigError(f"{where}: resolves to {real}, outside the label set {root}; a label set trains only on "
                          "its own files (write it again with `gg-data rcv labels`)")
    if not real.is_dir():
        raise ConfigError(f"{where}: no such folder in the label set ({real})")
    return real


def _regular(entry, labels_dir: Path) -> bool:
    """Whether a directory entry is a plain file; links and special files are refused, named."""
    if entry.is_symlink() or not (entry.is_file(follow_symlinks=False) or entry.is_dir(follow_symlinks=False)):
        raise ConfigError(f"{entry.path}: a link or special file in the label set {labels_dir}; a label set holds "
                          "plain files only (write it again with `gg-data rcv labels`)")
    return entry.is_file(follow_symlinks=False)


def _link(src: str, dst: Path) -> None:
    try:
        os.symlink(src, dst)
    except OSError:                                  # no links on this file system: copy
        shutil.copyfile(src, dst)


def _checked_image(entry, labels_dir: Path) -> bool:
    from goalgrasp_data.errors import CaptureError
    from goalgrasp_data.safe_read import check_image_file

    if os.path.splitext(entry.name)[1].lower() not in TRAIN_IMAGE_EXTS or not _regular(entry, labels_dir):
        return False
    try:
        check_image_file(entry.path)
    except CaptureError as e:
        raise ConfigError(str(e)) from None
    return True


def _link_images(imgs: Path, labs: Path, out_imgs: Path, out_labs: Path, labels_dir: Path) -> None:
    out_imgs.mkdir(parents=True)
    out_labs.mkdir(parents=True)
    with os.scandir(imgs) as it:
        entries = sorted(it, key=lambda e: e.name)
    for e in entries:
        if not _checked_image(e, labels_dir):
            continue
        _link(e.path, out_imgs / e.name)
        lab = labs / (os.path.splitext(e.name)[0] + ".txt")
        if not os.path.lexists(lab):
            continue                                  # an image without boxes: a true negative
        st = os.lstat(lab)
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(f"{lab}: a link or special file in the label set {labels_dir}; a label set holds plain "
                              "files only (write it again with `gg-data rcv labels`)")
        if st.st_size > LABEL_MAX_BYTES:
            raise ConfigError(f"{lab}: {st.st_size:,} bytes, more than a YOLO label file may be ({LABEL_MAX_BYTES:,})")
        _link(str(lab), out_labs / lab.name)


def _link_crops(src: Path, out: Path, classes: list[str], labels_dir: Path) -> None:
    out.mkdir(parents=True)
    with os.scandir(src) as it:
        dirs = sorted(it, key=lambda e: e.name)
    for d in dirs:
        if _regular(d, labels_dir):
            continue                                  # a file beside the class folders
        if d.name not in classes:
            raise ConfigError(f"{d.path}: {d.name!r} is not a class of the label set ({', '.join(classes)})")
        (out / d.name).mkdir()
        with os.scandir(d.path) as it:
            for e in sorted(it, key=lambda e: e.name):
                if _checked_image(e, labels_dir):
                    _link(e.path, out / d.name / e.name)
