"""A memoryless baseline for the ESN: a small MLP's hidden layers as features, a linear readout on them.

The readout is what the ESN has (``W_out`` on ``[1; phi(z~)]``, a buffer fitted in closed
form and updated online by :class:`~esn_torch.RLS`), so the MLP compares with the ESN
under the same fitting and online learning: only the features differ (a trained nonlinear
map of the current input, against a fixed reservoir with memory).
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from .config import Start
from .errors import ConfigError, ShapeError
from .fitting import DEFAULT_RIDGES, fold_layout
from .ridge import Statistics, fit_selected, regularised, ridge_solve
from .rls import RLS
from .validate import check_int, check_positive, check_tensor, set_input_normalisation, set_input_normalisation_from


class MLPFeatures(nn.Module):
    r"""``y = W_out [1; h(z~)]`` with ``h`` a tanh MLP of the normalised input ``z~ = (z - c) / s``.

    :meth:`fit` trains the hidden layers with a linear head by Adam (``torch.optim``) on the
    mean squared error, then solves the readout on the trained features in closed form
    (ridge), which :meth:`make_rls` continues online. The hidden layers are parameters (an
    optimizer owns them); the readout and the normalisation are buffers.

    Args:
        input_size, output_size: ``n_in``, ``n_out``.
        hidden: widths of the hidden layers.
        ridge: ridge penalty of the readout.
        seed: seed of the initial weights and the minibatches.

    Shape:
        ``features(z (..., n_in))`` -> ``(..., F)``, ``F = 1 + hidden[-1]``; ``forward(z)`` -> ``(..., n_out)``.
    """

    memoryless = True
    #: Nothing to settle: its features have no state (see :class:`~esn_torch.ResidualNet`).
    start = Start.ZERO
    #: Its seed draws no buffer (the hidden layers are trained, and stored as parameters).
    seeded_buffers = ()

    def __init__(self, input_size: int, output_size: int, hidden: Sequence[int] = (64, 64), *, ridge: float = 1e-4,
                 seed: int = 0, dtype: torch.dtype | None = None) -> None:
        super().__init__()
        check_int("input_size", input_size, 1)
        check_int("output_size", output_size, 1)
        if not hidden:
            raise ConfigError("hidden must name at least one layer width", field="mlp_hidden")
        for w in hidden:
            check_int("mlp_hidden", w, 1)
        self.input_size, self.output_size, self.hidden = input_size, output_size, tuple(hidden)
        self.ridge, self.seed = check_positive("ridge", ridge), seed
        dtype = dtype or torch.get_default_dtype()
        gen = torch.Generator().manual_seed(seed)
        layers, width = [], input_size
        for w in self.hidden:
            lin = nn.Linear(width, w, dtype=dtype)
            with torch.no_grad():
                bound = 1.0 / width ** 0.5
                lin.weight.uniform_(-bound, bound, generator=gen)
                lin.bias.uniform_(-bound, bound, generator=gen)
            layers += [lin, nn.Tanh()]
            width = w
        self.body = nn.Sequential(*layers)
        self.register_buffer("z_center", torch.zeros(input_size, dtype=dtype))
        self.register_buffer("z_scale", torch.ones(input_size, dtype=dtype))
        self.register_buffer("w_out", torch.zeros(output_size, 1 + width, dtype=dtype))

    @property
    def n_features(self) -> int:
        return 1 + self.hidden[-1]

    @property
    def dtype(self) -> torch.dtype:
        return self.w_out.dtype

    def extra_repr(self) -> str:
        return f"input_size={self.input_size}, output_size={self.output_size}, hidden={self.hidden}, ridge={self.ridge}"

    def set_input_normalisation(self, center: torch.Tensor, scale: torch.Tensor) -> None:
        """Inputs are fed as ``(z - center) / scale``, ``center, scale (n_in,)``; each ``scale`` at
        least ``1e-6 max(1, |center|)`` (:func:`~esn_torch.validate.set_input_normalisation`)."""
        set_input_normalisation(self, center, scale)

    def set_input_normalisation_from(self, Z: torch.Tensor, names=None) -> list[int]:
        """Normalise by the data ``Z (..., n_in)``: its mean and standard deviation, an input that did
        not move in them held at scale ``max(1, |center|)`` with a warning (naming it by ``names``,
        one per input, where given); returns those inputs."""
        return set_input_normalisation_from(self, Z, names)

    def features(self, z: torch.Tensor) -> torch.Tensor:
        """``[1; h(z~)]``: ``(..., n_in) -> (..., F)``."""
        h = self.body((z - self.z_center) / self.z_scale)
        return torch.cat([h.new_ones(*h.shape[:-1], 1), h], dim=-1)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.features(z) @ self.w_out.T

    def _data(self, inputs, targets, washout: int = 0) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """The sequences as lists of ``z (T_i, n_in)``, ``y (T_i, n_out)``, less ``washout`` steps each."""
        check_int("washout", washout, 0)
        if isinstance(inputs, torch.Tensor):
            inputs, targets = [inputs], [targets]
        if len(inputs) != len(targets) or not inputs:
            raise ShapeError("inputs and targets must be tensors or equally long, non-empty sequences of tensors")
        zs = [check_tensor(f"inputs[{i}]", z, last=self.input_size, ndims=(2,)) for i, z in enumerate(inputs)]
        ys = [check_tensor(f"targets[{i}]", y, last=self.output_size, ndims=(2,)) for i, y in enumerate(targets)]
        for i, (z, y) in enumerate(zip(zs, ys)):
            if z.shape[0] != y.shape[0]:
                raise ShapeError(f"inputs[{i}] has {z.shape[0]} samples, targets[{i}] {y.shape[0]}")
            if z.shape[0] <= washout:
                raise ShapeError(f"sequence {i} of length {z.shape[0]} leaves no sample after washout {washout}")
        return [z[washout:] for z in zs], [y[washout:] for y in ys]

    def fit_features(self, inputs, targets, *, epochs: int = 2000, lr: float = 1e-2, **kw) -> None:
        """Train the hidden layers (:meth:`train_features`); the readout is fitted after (:meth:`fit`)."""
        self.train_features(inputs, targets, epochs=epochs, lr=lr)

    @torch.no_grad()
    def predict_sequence(self, z: torch.Tensor, start: torch.Tensor | None = None) -> torch.Tensor:
        """One-step predictions ``(T, n_out)`` along ``z (T, n_in)`` (memoryless: ``start`` changes nothing)."""
        return self(z)

    def train_features(self, inputs, targets, *, epochs: int = 2000, lr: float = 1e-2, batch_size: int = 64,
                       weight_decay: float = 1e-4) -> list[float]:
        """Adam on the hidden layers and a linear head (mean squared error); returns the loss per epoch."""
        check_int("epochs", epochs, 1)
        check_positive("lr", lr)
        zs, ys = self._data(inputs, targets)
        z, y = torch.cat(zs), torch.cat(ys)
        head = nn.Linear(self.hidden[-1], self.output_size, dtype=self.dtype)
        params = list(self.body.parameters()) + list(head.parameters())
        opt = torch.optim.Adam(params, lr=lr, weight_decay=weight_decay)
        gen = torch.Generator().manual_seed(self.seed)
        y_scale = y.std(0).clamp_min(1e-12)
        losses = []
        for _ in range(epochs):
            perm = torch.randperm(z.shape[0], generator=gen)
            total = 0.0
            for i in range(0, z.shape[0], batch_size):
                idx = perm[i:i + batch_size]
                loss = (((head(self.body((z[idx] - self.z_center) / self.z_scale)) - y[idx]) / y_scale) ** 2).mean()
                opt.zero_grad()
                loss.backward()
                opt.step()
                total += float(loss.detach()) * idx.numel()
            losses.append(total / z.shape[0])
        return losses

    @torch.no_grad()
    def statistics(self, inputs, targets, *, washout: int = 0, starts=None) -> Statistics:
        """The readout's statistics on the current features (``starts``: nothing to start, ignored)."""
        zs, ys = self._data(inputs, targets, washout)
        stats = Statistics.zeros(self.n_features, self.output_size, dtype=self.dtype, device=self.w_out.device)
        for z, y in zip(zs, ys):
            stats.add(self.features(z), y)
        return stats

    @torch.no_grad()
    def fit(self, inputs, targets, *, washout: int = 0, ridge: float | None = None, starts=None) -> Statistics:
        """The readout on the current features in closed form; returns the statistics (for RLS)."""
        ridge = self.ridge if ridge is None else check_positive("ridge", ridge)
        stats = self.statistics(inputs, targets, washout=washout)
        self.w_out.copy_(ridge_solve(stats, ridge))
        return stats

    @torch.no_grad()
    def fit_cv(self, inputs, targets, *, washout: int = 0, ridges=DEFAULT_RIDGES, folds: int | str = "auto",
               starts=None) -> tuple[Statistics, dict]:
        """The readout with its penalty chosen by the held-out error of folds (as :meth:`ESN.fit_cv`)."""
        zs, ys = self._data(inputs, targets, washout)
        by_sequence, k = fold_layout(len(zs), folds)
        parts = [Statistics.zeros(self.n_features, self.output_size, dtype=self.dtype, device=self.w_out.device)
                 for _ in range(k)]
        for i, (z, y) in enumerate(zip(zs, ys)):
            phi = self.features(z)
            if by_sequence:
                parts[i].add(phi, y)
            else:
                for j, (pj, yj) in enumerate(zip(torch.tensor_split(phi, k), torch.tensor_split(y, k))):
                    parts[j].add(pj, yj)
        return fit_selected(self, parts, ridges)

    def make_rls(self, stats: Statistics | None = None, *, forgetting: float = 1.0, ridge: float | None = None) -> RLS:
        """An :class:`RLS` updater for ``w_out`` that continues the ridge fit of ``stats``."""
        ridge = self.ridge if ridge is None else ridge
        rls = RLS(self.n_features, forgetting=forgetting, ridge=ridge, dtype=self.dtype, device=self.w_out.device)
        if stats is not None:
            rls.reset(torch.cholesky_inverse(torch.linalg.cholesky(regularised(stats.gram, ridge))))
        return rls
