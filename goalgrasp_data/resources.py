"""Where the project's data folders are: ``annotate/``, ``pipelines/``, ``schemas/`` at the top of
a source checkout (editable installs, the README's set-up), or their copies inside the package
(``goalgrasp_data/_shipped/``), which a wheel carries (``setup.py`` copies them at build time)."""

from __future__ import annotations

import os
from pathlib import Path

_PKG = Path(__file__).resolve().parent
SHIPPED = ("annotate", "pipelines", "schemas")


def data_dir(name: str) -> Path:
    """The folder ``name`` (one of ``SHIPPED``): the checkout's own if there is one, else the
    package's copy."""
    if name not in SHIPPED:
        raise ValueError(f"{name!r} is not one of the shipped folders {SHIPPED}")
    checkout = _PKG.parent / name
    if checkout.is_dir() and (_PKG.parent / "pyproject.toml").is_file():
        return checkout
    return _PKG / "_shipped" / name


def cache_root() -> Path:
    """The project's cache folder: ``$GG_DATA_CACHE`` or ``~/.cache/goalgrasp-data`` (never inside
    the package or a model folder). Stages keep their own subfolder (``ultralytics/``, ``templates/``)."""
    return Path(os.environ.get("GG_DATA_CACHE", Path.home() / ".cache" / "goalgrasp-data"))
