"""Input checks and setting types shared by the ESN modules and the experiment harness.

Every public entry point calls these before touching its state, so that a bad
argument fails with a message naming what was expected and what came. A setting that
takes one of a few names is a :class:`Mode`, parsed once where the setting comes in.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import field
from enum import Enum

import torch

from .errors import ConfigError, DataWarning, NonFiniteError, ShapeError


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

#: The smallest input scale a normalisation takes, relative to ``max(1, |center|)``: an input that did
#: not move in the data has a standard deviation of rounding size, and ``(z - center) / scale`` would
#: then blow up its first move (and the model's input gain with it) by ``1 / scale``.
MIN_INPUT_SCALE = 1e-6


def scale_floor(center: torch.Tensor) -> torch.Tensor:
    """``MIN_INPUT_SCALE * max(1, |center|)``, per input."""
    return MIN_INPUT_SCALE * center.abs().clamp_min(1.0)


@torch.no_grad()
def set_input_normalisation(module, center, scale) -> None:
    """Check ``center, scale (n_in,)`` (each ``scale`` at least ``MIN_INPUT_SCALE * max(1, |center|)``)
    and copy them into ``module.z_center``, ``module.z_scale`` (a module with an ``input_size``
    and a readout ``w_out``). A readout already fitted (non-zero) under another normalisation no
    longer fits its inputs: that is warned (:class:`DataWarning`), to fit again."""
    center = check_tensor("center", center, last=module.input_size, ndims=(1,))
    scale = check_tensor("scale", scale, last=module.input_size, ndims=(1,))
    if not bool((scale > 0).all()):
        raise ConfigError(f"scale must be > 0, got {scale.tolist()}", field="scale")
    tiny = torch.nonzero(scale < scale_floor(center)).flatten().tolist()
    if tiny:
        i = tiny[0]
        raise ConfigError(f"scale[{i}] is {float(scale[i]):.3g}, below {MIN_INPUT_SCALE:g} x max(1, |center|): an input "
                          f"that barely moved in the data, whose first move (z - center) / scale would be blown up; "
                          f"set_input_normalisation_from(Z) holds such an input's scale, or give it its range",
                          field="scale")
    changed = not (torch.equal(module.z_center, center.to(module.z_center)) and torch.equal(module.z_scale, scale.to(module.z_scale)))
    if changed and bool(module.w_out.any()):
        warnings.warn("the readout was fitted under the previous input normalisation and no longer fits the inputs: "
                      "fit it again", DataWarning, stacklevel=3)
    module.z_center.copy_(center)
    module.z_scale.copy_(scale)


@torch.no_grad()
def set_input_normalisation_from(module, Z, names=None) -> list[int]:
    """Normalise by the data ``Z (..., n_in)``: ``center`` its mean, ``scale`` its standard deviation
    over every row; an input whose deviation is below :func:`scale_floor` (it did not move in the
    data) gets ``max(1, |center|)`` instead, with a :class:`DataWarning` (naming it by ``names``, one
    per input, where given): the readout learns nothing of it from ``Z``, and online learning only
    once it moves. Returns those inputs' indices."""
    Z = check_tensor("Z", Z, last=module.input_size)
    if names is not None and len(names) != module.input_size:
        raise ShapeError(f"names must name the {module.input_size} inputs, got {len(names)}")
    flat = Z.reshape(-1, module.input_size)
    if flat.shape[0] < 2:
        raise ShapeError(f"Z must have at least 2 rows to take a standard deviation from, got shape {tuple(Z.shape)}")
    center, std = flat.mean(0), flat.std(0)
    still = std < scale_floor(center)
    held = torch.nonzero(still).flatten().tolist()
    if held:
        which = ", ".join(str(i) if names is None else f"{i} ({names[i]})" for i in held)
        warnings.warn(f"input{'s' if len(held) > 1 else ''} {which} did not move in the data "
                      f"(std {', '.join(f'{float(std[i]):.2g}' for i in held)}): scale held at max(1, |center|); "
                      f"the readout learns nothing of {'them' if len(held) > 1 else 'it'} from these data",
                      DataWarning, stacklevel=3)
    set_input_normalisation(module, center, torch.where(still, center.abs().clamp_min(1.0), std))
    return held
