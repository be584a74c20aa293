"""Input checks shared by the ESN modules.

Every public entry point calls these before touching its state, so that a bad
argument fails with a message naming what was expected and what came.
"""
from __future__ import annotations

import math

import torch


class ESNConfigError(ValueError):
    """A constructor or fit setting is out of its documented range."""


class ESNShapeError(ValueError):
    """A tensor has the wrong number of dimensions or the wrong size."""


class ESNValueError(ValueError):
    """A tensor holds non-finite values where finite ones are required."""


def check_positive(name: str, value: float, *, allow_zero: bool = False) -> None:
    ok = value >= 0 if allow_zero else value > 0
    if not (isinstance(value, (int, float)) and math.isfinite(value) and ok):
        bound = ">= 0" if allow_zero else "> 0"
        raise ESNConfigError(f"{name} must be a finite number {bound}, got {value!r}")


def check_int(name: str, value: int, low: int, high: int | None = None) -> None:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ESNConfigError(f"{name} must be an int, got {type(value).__name__} {value!r}")
    if value < low or (high is not None and value > high):
        rng = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ESNConfigError(f"{name} must be {rng}, got {value}")


def check_tensor(name: str, x: object, *, last: int | None = None, ndims: tuple[int, ...] | None = None) -> torch.Tensor:
    """Check that ``x`` is a finite floating tensor with ``x.shape[-1] == last``."""
    if not isinstance(x, torch.Tensor):
        raise ESNShapeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise ESNShapeError(f"{name} must be a floating tensor, got dtype {x.dtype}")
    if ndims is not None and x.dim() not in ndims:
        raise ESNShapeError(f"{name} must have {' or '.join(map(str, ndims))} dims, got shape {tuple(x.shape)}")
    if last is not None and (x.dim() == 0 or x.shape[-1] != last):
        raise ESNShapeError(f"{name} must have last dimension {last}, got shape {tuple(x.shape)}")
    if not bool(torch.isfinite(x).all()):
        raise ESNValueError(f"{name} holds non-finite values (NaN or inf)")
    return x
