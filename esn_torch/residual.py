"""What the rest of the library asks of a residual learner: the :class:`ResidualNet` protocol."""
from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch

from .config import Start
from .ridge import Statistics
from .rls import RLS


@runtime_checkable
class ResidualNet(Protocol):
    """A learner of the residual ``d(z)`` with a linear readout ``W_out (n_out, F)`` on its features,
    fitted in closed form and continued online by RLS: :class:`~esn_torch.ESN` and
    :class:`~esn_torch.MLPFeatures` implement it, and the scripts call every learner through it.

    Capabilities, as class attributes: ``memoryless`` (its features have no state along a
    sequence, so washout and warm starts do not apply), ``start`` (a :class:`~esn_torch.config.Start`: where
    a sequence's state starts) and ``seeded_buffers`` (the buffers its seed draws, which a
    checkpoint must reproduce).
    """

    input_size: int
    output_size: int
    n_features: int
    ridge: float
    w_out: torch.Tensor
    memoryless: bool
    start: Start
    seeded_buffers: tuple

    def set_input_normalisation(self, center: torch.Tensor, scale: torch.Tensor) -> None: ...

    def fit_features(self, inputs, targets, **kw) -> None: ...

    def fit(self, inputs, targets, *, washout: int = 0, ridge: float | None = None, starts=None) -> Statistics: ...

    def fit_cv(self, inputs, targets, *, washout: int = 0, starts=None, **kw) -> tuple[Statistics, dict]: ...

    def statistics(self, inputs, targets, *, washout: int = 0, starts=None) -> Statistics: ...

    def make_rls(self, stats: Statistics | None = None, *, forgetting: float = 1.0,
                 ridge: float | None = None) -> RLS: ...

    def predict_sequence(self, z: torch.Tensor, start: torch.Tensor | None = None) -> torch.Tensor: ...
