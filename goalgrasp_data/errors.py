"""Typed errors. Every message names the file, field or value and says what to do."""

from __future__ import annotations

from pathlib import Path


class GGDataError(Exception):
    """Base class of all errors raised on purpose by goalgrasp-data."""


class CaptureError(GGDataError, ValueError):
    """A capture (image, depth, camera file, ground truth) is missing or malformed.

    ``path`` is the offending file (or folder); the message says what is wrong and the fix.
    """

    def __init__(self, path: str | Path, problem: str):
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class ConfigError(GGDataError, ValueError):
    """A configuration value or command-line argument is invalid; names the field."""


class GeometryError(GGDataError, ValueError):
    """A geometric computation has no answer for this input (e.g. no table plane found)."""
