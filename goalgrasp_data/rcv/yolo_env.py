"""What every user of ultralytics in RCV shares, below ``rcv.train``, ``rcv.weights`` and
``rcv.detect``: the views, the model yaml of each, and the offline set-up (STACK.md)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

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
