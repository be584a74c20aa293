"""Run directories: one per training run, never overwritten unless asked."""
from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

from ..errors import EsnMpcError
from .checkpoint import atomic_write_bytes

try:
    import fcntl
except ImportError:                                                        # pragma: no cover - not POSIX: no lock
    fcntl = None

LATEST = "LATEST"


class RunDirError(EsnMpcError, RuntimeError):
    """A run directory that exists already, or a 'latest' run that cannot be found."""


#: What train.py and evaluate.py write into a run directory: what ``--overwrite`` replaces.
RUN_FILES = ("checkpoint.pt", "train.json", "metrics.json", "fig4_closed_loop.png", "fig5_residual.png",
             "episodes.png", "test_set.png", "tb")

#: The file that marks a run directory in use by a process (its pid inside).
LOCK = ".lock"


class RunLock:
    """A run directory held by this process while it writes there: an exclusive ``flock`` on its
    ``.lock`` file (the pid inside, for the message), which the kernel lets go when the process
    ends however it ends, so no lock outlives its process. One held by another process is a
    :class:`RunDirError`. A context manager; ``release()`` lets it go and removes the file."""

    def __init__(self, run_dir: Path) -> None:
        self.path, self.fd = Path(run_dir) / LOCK, None

    @property
    def held(self) -> bool:
        return self.fd is not None

    def acquire(self) -> RunLock:
        if fcntl is None:                                                  # pragma: no cover - not POSIX
            return self
        try:
            fd = os.open(self.path, os.O_CREAT | os.O_RDWR, 0o644)
        except OSError as err:
            raise RunDirError(f"cannot write in the run directory {self.path.parent}: {err.strerror or err}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            pid = _pid_in(self.path)
            raise RunDirError(f"run directory {self.path.parent} is in use by "
                              f"{f'process {pid}' if pid else 'another process'}; wait for it to finish, or pass "
                              "another --run-dir") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self.fd = fd
        return self

    def release(self) -> None:
        if self.fd is not None:                                            # removed while still held, so no
            self.path.unlink(missing_ok=True)                             # writer finds it and takes it meanwhile
            fcntl.flock(self.fd, fcntl.LOCK_UN)
            os.close(self.fd)
            self.fd = None

    def __enter__(self) -> RunLock:
        return self if self.held else self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def _pid_in(path: Path) -> int | None:
    try:
        return int(path.read_text().strip())
    except (OSError, ValueError):
        return None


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
