"""Checkpoints: written atomically, versioned, and checked when loaded.

A checkpoint is a ``torch.save`` of a dict with ``format_version``,
``library_version``, ``config`` (an :class:`ExperimentConfig` as a dict),
``esn_state`` (the ESN's ``state_dict``) and ``data`` (the phase-1 training
sequences), plus ``sha256``, a digest of the rest. It is written to a
temporary file in the same folder, flushed and ``os.replace``d, so a crash
leaves either the old file or the new one, never half of one.
"""
from __future__ import annotations

import hashlib
import io
import os
import tempfile
from pathlib import Path

import torch

import esn_torch

FORMAT_VERSION = 1


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, corrupted, truncated or does not match."""


def _digest(payload: dict) -> str:
    buf = io.BytesIO()
    torch.save(payload, buf)
    return hashlib.sha256(buf.getvalue()).hexdigest()


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_checkpoint(path: Path, *, config: dict, esn_state: dict, data: dict, extra: dict | None = None) -> None:
    payload = {
        "format_version": FORMAT_VERSION,
        "library_version": esn_torch.__version__,
        "config": config,
        "esn_state": {k: v.detach().cpu() for k, v in esn_state.items()},
        "data": data,
        "extra": extra or {},
    }
    payload["sha256"] = _digest({k: v for k, v in payload.items()})
    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic_write_bytes(Path(path), buf.getvalue())


def load_checkpoint(path: Path) -> dict:
    """Load and verify a checkpoint; raises :class:`CheckpointError` on any problem."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # truncated or not a torch file at all
        raise CheckpointError(f"{path} is not a readable checkpoint ({type(err).__name__}: {err})") from err
    if not isinstance(payload, dict) or "format_version" not in payload:
        raise CheckpointError(f"{path} is not an esn-mpc checkpoint (no format_version)")
    if payload["format_version"] != FORMAT_VERSION:
        raise CheckpointError(
            f"{path} has format_version {payload['format_version']}, this library reads {FORMAT_VERSION}"
        )
    want = payload.pop("sha256", None)
    if want != _digest(payload):
        raise CheckpointError(f"{path} is corrupted: its content does not match its sha256")
    return payload
