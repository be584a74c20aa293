"""Input checks and setting types shared by the ESN modules and the experiment harness.

Every public entry point calls these before touching its state, so that a bad
argument fails with a message naming what was expected and what came. A setting that
takes one of a few names is a :class:`Mode`, parsed once where the setting comes in.
"""
from __future__ import annotations

import math
from dataclasses import field
from enum import Enum

import torch

from .errors import ConfigError, NonFiniteError, ShapeError


def check_number(name: str, value, *, low: float | None = None, high: float | None = None,
                 low_open: bool = False, high_open: bool = False) -> float:
    """A finite real number within the given bounds; returns it as a float."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{name} must be a number, got {type(value).__name__} {value!r}", field=name)
    ok = math.isfinite(value)
    ok = ok and (low is None or (value > low if low_open else value >= low))
    ok = ok and (high is None or (value < high if high_open else value <= high))
    if not ok:
        if low is not None and high is not None:
            rng = f"in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
        elif low is not None:
            rng = f"{'>' if low_open else '>='} {low:g}"
        elif high is not None:
            rng = f"{'<' if high_open else '<='} {high:g}"
        else:
            rng = "finite"
        raise ConfigError(f"{name} must be a finite number {rng}, got {value!r}", field=name)
    return float(value)


def check_positive(name: str, value, *, allow_zero: bool = False) -> float:
    return check_number(name, value, low=0.0, low_open=not allow_zero)


def check_int(name: str, value, low: int, high: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{name} must be an int, got {type(value).__name__} {value!r}", field=name)
    if value < low or (high is not None and value > high):
        rng = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ConfigError(f"{name} must be an int {rng}, got {value}", field=name)
    return value


class Mode(str, Enum):
    """A setting that takes one of a few names.

    Its members are the strings themselves (``Start.WARM == "warm"``, ``str(Start.WARM) ==
    "warm"``), so a config read from JSON compares, hashes and serialises the same; code
    compares members, never string literals. :meth:`parse` turns a name into its member.
    """

    def __str__(self) -> str:
        return str(self.value)

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(m.value for m in cls)

    @classmethod
    def parse(cls, name: str, value) -> Mode:
        """The member named ``value`` (a member or its string); :class:`ConfigError` naming the
        setting ``name`` and the choices otherwise."""
        try:
            return cls(value)
        except ValueError:
            raise ConfigError(f"{name} must be one of {', '.join(map(repr, cls.names()))}; got {value!r}",
                              field=name) from None


def plain(items) -> dict:
    """``dataclasses.asdict``'s ``dict_factory`` that writes each :class:`Mode` as its name (plain
    data for JSON files and checkpoints)."""
    return {k: v.value if isinstance(v, Mode) else v for k, v in items}


def mode_of(f) -> type[Mode] | None:
    """The :class:`Mode` a dataclass field's ``choices`` metadata names, or ``None``."""
    choices = f.metadata.get("choices")
    return choices if isinstance(choices, type) and issubclass(choices, Mode) else None


def setting(default, help: str, **meta):
    """A dataclass field with its one-line help (and command-line metadata: ``type``,
    ``choices``) attached."""
    return field(default=default, metadata={"help": help, **meta})


def check_choice(name: str, value, choices) -> str:
    if value not in choices:
        raise ConfigError(f"{name} must be one of {', '.join(map(repr, choices))}; got {value!r}", field=name)
    return value


def check_tensor(name: str, x: object, *, last: int | None = None, ndims: tuple[int, ...] | None = None) -> torch.Tensor:
    """Check that ``x`` is a finite floating tensor with ``x.shape[-1] == last``."""
    if not isinstance(x, torch.Tensor):
        raise ShapeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise ShapeError(f"{name} must be a floating tensor, got dtype {x.dtype}")
    if ndims is not None and x.dim() not in ndims:
        raise ShapeError(f"{name} must have {' or '.join(map(str, ndims))} dims, got shape {tuple(x.shape)}")
    if last is not None and (x.dim() == 0 or x.shape[-1] != last):
        raise ShapeError(f"{name} must have last dimension {last}, got shape {tuple(x.shape)}")
    if not bool(torch.isfinite(x).all()):
        raise NonFiniteError(f"{name} holds non-finite values (NaN or inf)")
    return x

@torch.no_grad()
def set_input_normalisation(module, center, scale) -> None:
    """Check ``center, scale (n_in,)`` (``scale > 0``) and copy them into ``module.z_center``,
    ``module.z_scale`` (a module with an ``input_size``)."""
    center = check_tensor("center", center, last=module.input_size, ndims=(1,))
    scale = check_tensor("scale", scale, last=module.input_size, ndims=(1,))
    if not bool((scale > 0).all()):
        raise ConfigError(f"scale must be > 0, got {scale.tolist()}", field="scale")
    module.z_center.copy_(center)
    module.z_scale.copy_(scale)
