"""Run directories: one per training run, never overwritten unless asked."""
from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

from ..errors import EsnMpcError
from .checkpoint import atomic_write_bytes

LATEST = "LATEST"


class RunDirError(EsnMpcError, RuntimeError):
    """A run directory that exists already, or a 'latest' run that cannot be found."""


#: What train.py and evaluate.py write into a run directory: what ``--overwrite`` replaces.
RUN_FILES = ("checkpoint.pt", "train.json", "metrics.json", "fig4_closed_loop.png", "fig5_residual.png",
             "episodes.png", "test_set.png", "tb")

#: The file that marks a run directory in use by a process (its pid inside).
LOCK = ".lock"


class RunLock:
    """A run directory held by this process while it writes there: ``.lock`` made exclusively, with
    the pid in it. One held by a live process is a :class:`RunDirError`; one a dead process left
    (killed) is taken over. A context manager; ``release()`` removes it."""

    def __init__(self, run_dir: Path) -> None:
        self.path, self.held = Path(run_dir) / LOCK, False

    def acquire(self) -> RunLock:
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                pid = _pid_in(self.path)
                if pid is not None and pid != os.getpid() and _alive(pid):
                    raise RunDirError(f"run directory {self.path.parent} is in use by process {pid}; wait for it to "
                                      "finish, or pass another --run-dir") from None
                self.path.unlink(missing_ok=True)                          # left by a process that is gone
                continue
            except OSError as err:
                raise RunDirError(f"cannot write in the run directory {self.path.parent}: {err.strerror or err}") from None
            with os.fdopen(fd, "w") as fh:
                fh.write(f"{os.getpid()}\n")
            self.held = True
            return self
        raise RunDirError(f"cannot take the run directory {self.path.parent}: its {LOCK} keeps coming back")

    def release(self) -> None:
        if self.held and _pid_in(self.path) == os.getpid():
            self.path.unlink(missing_ok=True)
        self.held = False

    def __enter__(self) -> RunLock:
        return self if self.held else self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def _pid_in(path: Path) -> int | None:
    try:
        return int(path.read_text().strip())
    except (OSError, ValueError):
        return None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:                                                # alive, another user's
        return True
    return True


def new_run_dir(root: Path, name: str, explicit: str | None, overwrite: bool) -> tuple[Path, RunLock]:
    """``explicit`` or ``root/<name>-<timestamp>``, made and held (:class:`RunLock`); refuses an
    existing non-empty one unless ``overwrite``, which removes what an earlier run wrote there
    (:data:`RUN_FILES`; other files stay), so that no result of another model is left beside the new one."""
    path = Path(explicit) if explicit else Path(root) / f"{name}-{time.strftime('%Y%m%d-%H%M%S')}"
    if path.exists() and not path.is_dir():
        raise RunDirError(f"run directory {path} is a file, not a directory")
    if path.exists() and any(p.name != LOCK for p in path.iterdir()) and not overwrite:
        raise RunDirError(f"run directory {path} exists and is not empty; pass --overwrite or another --run-dir")
    make_dir(path, "run directory")
    lock = RunLock(path).acquire()
    if overwrite:
        for name in RUN_FILES:
            p = path / name
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
    return path, lock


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
