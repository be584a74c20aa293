"""Reservoir activations and their slopes, in one table.

Each entry gives ``f`` (out of place), ``f_`` (in place, for the buffered loops)
and ``slope(t)``, the derivative ``f'(pre)`` written in terms of the value
``t = f(pre)`` that a forward pass keeps anyway (``1 - t^2`` for tanh), so the
closed-form Jacobians need no second evaluation.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Activation:
    name: str
    f: Callable[[torch.Tensor], torch.Tensor]
    f_: Callable[[torch.Tensor], torch.Tensor]
    slope: Callable[[torch.Tensor], torch.Tensor]
    slope_: Callable[[torch.Tensor], torch.Tensor]

    def __reduce__(self):
        """Pickled by name (its functions are lambdas): a network saved whole (``torch.save(esn)``,
        ``pickle``) loads with this module's entry."""
        return activation, (self.name,)


def activation(name: str) -> Activation:
    """The table's entry ``name``."""
    return ACTIVATIONS[name]


def _identity_(t: torch.Tensor) -> torch.Tensor:
    return t


ACTIVATIONS: dict[str, Activation] = {
    "tanh": Activation("tanh", torch.tanh, torch.Tensor.tanh_, lambda t: 1 - t * t,
                       lambda t: t.mul_(t).neg_().add_(1)),
    "sigmoid": Activation("sigmoid", torch.sigmoid, torch.Tensor.sigmoid_, lambda t: t - t * t,
                          lambda t: t.sub_(t * t)),
    "identity": Activation("identity", lambda x: x, _identity_, torch.ones_like, lambda t: t.fill_(1.0)),
}
