"""Checkpoints: written atomically, versioned, and checked when loaded.

A checkpoint file is a short text header and a ``torch.save`` body:

    esn-mpc checkpoint
    format 2
    sha256 <hex digest of the body's bytes>
    <body>

The body is a dict with ``library_version``, ``config`` (an
:class:`~mpc.experiment.ExperimentConfig` as a dict), ``esn_state`` (the ESN's
``state_dict``), ``data`` (the phase-1 training sequences) and ``extra``. The digest
covers the body's bytes as written, so checking it needs no re-serialisation. The file is
written to a temporary file in the same folder, flushed and moved into place (``os.replace``), so a crash
leaves either the old file or the new one, never half of one. Loading checks the header,
the digest, then the format and library versions (a checkpoint of another version may
not rebuild the same network, so it is refused with a message saying which).
"""
from __future__ import annotations

import hashlib
import io
import os
import tempfile
from pathlib import Path

import torch

import esn_torch

from ..errors import EsnMpcError

FORMAT_VERSION = 2
MAGIC = b"esn-mpc checkpoint\n"


class CheckpointError(EsnMpcError, RuntimeError):
    """A checkpoint that is missing, corrupted, truncated or of another version."""


def _umask() -> int:
    """The process's file-mode mask (read by setting it, then put back)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_umask())                                  # as open() would make it, not mkstemp's 0600
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_checkpoint(path: Path, *, config: dict, esn_state: dict, data: dict, extra: dict | None = None,
                    format_version: int = FORMAT_VERSION, library_version: str | None = None) -> None:
    """Write a checkpoint (``format_version`` and ``library_version`` are for tests of a mismatch)."""
    payload = {
        "library_version": esn_torch.__version__ if library_version is None else library_version,
        "config": config,
        "esn_state": {k: v.detach().cpu() if torch.is_tensor(v) else v for k, v in esn_state.items()},
        "data": data,
        "extra": extra or {},
    }
    buf = io.BytesIO()
    torch.save(payload, buf)
    body = buf.getvalue()
    header = MAGIC + f"format {format_version}\nsha256 {hashlib.sha256(body).hexdigest()}\n".encode()
    atomic_write_bytes(Path(path), header + body)


def load_checkpoint(path: Path) -> dict:
    """Load and verify a checkpoint; raises :class:`CheckpointError` on any problem."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    raw = path.read_bytes()
    if not raw.startswith(MAGIC):
        raise CheckpointError(f"{path} is not an esn-mpc checkpoint (no header)")
    lines = raw[len(MAGIC):].split(b"\n", 2)
    if len(lines) < 3 or not lines[0].startswith(b"format ") or not lines[1].startswith(b"sha256 "):
        raise CheckpointError(f"{path} has a damaged header")
    version = lines[0][len(b"format "):].decode(errors="replace")
    if version != str(FORMAT_VERSION):
        raise CheckpointError(f"{path} has checkpoint format {version}, this library reads format {FORMAT_VERSION}")
    body = lines[2]
    if hashlib.sha256(body).hexdigest() != lines[1][len(b"sha256 "):].decode(errors="replace"):
        raise CheckpointError(f"{path} is corrupted or truncated: its content does not match its sha256")
    try:
        payload = torch.load(io.BytesIO(body), map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - any unreadable body is one kind of failure here
        raise CheckpointError(f"{path} is not a readable checkpoint ({type(err).__name__}: {err})") from err
    if not isinstance(payload, dict) or "library_version" not in payload:
        raise CheckpointError(f"{path} holds no esn-mpc payload")
    if payload["library_version"] != esn_torch.__version__:
        raise CheckpointError(f"{path} was written by esn-mpc {payload['library_version']}, this is "
                              f"{esn_torch.__version__}: train again, or evaluate with that version")
    return payload
