"""Run directories: one per training run, never overwritten unless asked."""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

from ..errors import EsnMpcError
from .checkpoint import atomic_write_bytes

LATEST = "LATEST"


class RunDirError(EsnMpcError, RuntimeError):
    """A run directory that exists already, or a 'latest' run that cannot be found."""


def new_run_dir(root: Path, name: str, explicit: str | None, overwrite: bool) -> Path:
    """``explicit`` or ``root/<name>-<timestamp>``; refuses an existing non-empty one unless ``overwrite``."""
    path = Path(explicit) if explicit else Path(root) / f"{name}-{time.strftime('%Y%m%d-%H%M%S')}"
    if path.exists() and path.is_dir() and any(path.iterdir()) and not overwrite:
        raise RunDirError(f"run directory {path} exists and is not empty; pass --overwrite or another --run-dir")
    make_dir(path, "run directory")
    return path


def make_dir(path: Path, what: str) -> None:
    """``path`` made with its parents; one that cannot be (no permission, a file in the way) is a
    :class:`RunDirError` of one line."""
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise RunDirError(f"cannot make the {what} {path}: {err.strerror or err}") from None


def mark_latest(root: Path, run_dir: Path) -> None:
    make_dir(Path(root), "runs folder")
    atomic_write_bytes(Path(root) / LATEST, (os.path.abspath(run_dir) + "\n").encode())


def latest_run(root: Path) -> Path:
    marker = Path(root) / LATEST
    if not marker.is_file():
        raise RunDirError(f"no {marker}: run train.py first or pass --run-dir")
    path = Path(marker.read_text().strip())
    if not path.is_dir():
        raise RunDirError(f"{marker} points to {path}, which does not exist")
    return path


def write_json(path: Path, obj) -> None:
    """``obj`` as strict JSON (no NaN or Infinity: they are written as null), atomically."""
    atomic_write_bytes(Path(path), (json.dumps(_finite(obj), indent=2, sort_keys=True, allow_nan=False) + "\n").encode())


def _finite(obj):
    if isinstance(obj, float):
        return obj if obj == obj and obj not in (float("inf"), float("-inf")) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj
