"""The Echo State Network module."""
from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import nn

from ._validate import ESNConfigError, ESNShapeError, check_int, check_positive, check_tensor
from .reservoir import make_reservoir, spectral_radius
from .ridge import Statistics, cross_validate, regularised, ridge_solve
from .rls import RLS

#: Ridge penalties :meth:`ESN.fit_cv` chooses from by default: 1e-6 to 1e3, two per decade.
DEFAULT_RIDGES = tuple(10.0 ** (e / 2) for e in range(-12, 7))

ACTIVATIONS: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {
    "tanh": torch.tanh,
    "sigmoid": torch.sigmoid,
    "identity": lambda x: x,
}


class ESN(nn.Module):
    r"""Leaky echo state network with a fixed sparse reservoir and a linear readout.

    Reservoir update (leak rate ``a``, activation ``f``, normalised input
    ``z~ = (z - z_center) / z_scale``):

        s(t+1) = (1 - a) s(t) + a f(W s(t) + W_in z~(t) + b)

    Readout on the features ``phi = [1; s(t+1); z~(t)]`` (the input part only
    when ``input_to_readout``):

        y(t) = W_out phi(t)

    ``W`` has exactly ``degree`` incoming connections per unit (the paper's
    "sparsity = 3" read as three connections per unit, i.e. a connectivity of
    ``degree / reservoir_size``), uniform(-1, 1) weights rescaled so that its
    computed spectral radius equals ``spectral_radius``. ``W_in`` is
    uniform(-input_scaling, input_scaling), ``b`` uniform(-bias_scaling,
    bias_scaling). All of them, the input normalisation and ``W_out`` are
    buffers: ``W_out`` is set by :meth:`fit` (ridge, closed form),
    :meth:`fit_sgd` or an :class:`~esn_torch.RLS` updater, never by an optimizer
    that owns it.

    Args:
        input_size: ``n_in``, the size of ``z``.
        output_size: ``n_out``, the size of ``y``.
        reservoir_size: number of units ``N_r``.
        degree: incoming connections per unit, ``1 <= degree <= reservoir_size``.
        spectral_radius: target spectral radius of ``W`` (> 0).
        leak_rate: ``a`` in (0, 1].
        input_scaling: scale of ``W_in`` (> 0).
        bias_scaling: scale of ``b`` (>= 0).
        ridge: default ridge penalty ``beta`` for :meth:`fit` (> 0).
        input_to_readout: feed ``z~`` straight to the readout too.
        activation: one of ``ACTIVATIONS``.
        seed: seed of the random weights; the same seed gives the same network.

    Shape:
        - ``forward(z (T, B, n_in), state (B, N_r) | None)`` ->
          ``(y (T, B, n_out), last_state (B, N_r))``; unbatched ``(T, n_in)``
          gives ``(T, n_out)`` and ``(N_r,)``.
        - ``step(z (..., n_in), state (..., N_r))`` -> ``state (..., N_r)``.
        - ``features(state (..., N_r), z (..., n_in))`` -> ``phi (..., F)``.
    """

    def __init__(
        self,
        input_size: int,
        output_size: int,
        reservoir_size: int = 300,
        *,
        degree: int = 3,
        spectral_radius: float = 1.0,
        leak_rate: float = 0.4,
        input_scaling: float = 1.0,
        bias_scaling: float = 0.2,
        ridge: float = 1e-4,
        input_to_readout: bool = True,
        activation: str = "tanh",
        seed: int = 0,
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        check_int("input_size", input_size, 1)
        check_int("output_size", output_size, 1)
        check_int("reservoir_size", reservoir_size, 1)
        check_int("degree", degree, 1, reservoir_size)
        check_positive("spectral_radius", spectral_radius)
        check_positive("leak_rate", leak_rate)
        if leak_rate > 1:
            raise ESNConfigError(f"leak_rate must be in (0, 1], got {leak_rate}")
        check_positive("input_scaling", input_scaling)
        check_positive("bias_scaling", bias_scaling, allow_zero=True)
        check_positive("ridge", ridge)
        if activation not in ACTIVATIONS:
            raise ESNConfigError(f"activation must be one of {sorted(ACTIVATIONS)}, got {activation!r}")
        check_int("seed", seed, 0)
        self.input_size = input_size
        self.output_size = output_size
        self.reservoir_size = reservoir_size
        self.degree = degree
        self.spectral_radius = float(spectral_radius)
        self.leak_rate = float(leak_rate)
        self.input_scaling = float(input_scaling)
        self.bias_scaling = float(bias_scaling)
        self.ridge = float(ridge)
        self.input_to_readout = bool(input_to_readout)
        self.activation = activation
        self.seed = seed
        dtype = dtype or torch.get_default_dtype()
        n, m = reservoir_size, input_size
        self.register_buffer("cols", torch.zeros(degree, n, dtype=torch.long, device=device))
        self.register_buffer("vals", torch.zeros(degree, n, dtype=dtype, device=device))
        self.register_buffer("w_in", torch.zeros(n, m, dtype=dtype, device=device))
        self.register_buffer("bias", torch.zeros(n, dtype=dtype, device=device))
        self.register_buffer("z_center", torch.zeros(m, dtype=dtype, device=device))
        self.register_buffer("z_scale", torch.ones(m, dtype=dtype, device=device))
        self.register_buffer("w_out", torch.zeros(output_size, self.n_features, dtype=dtype, device=device))
        self.reset_parameters()

    # ------------------------------------------------------------------ setup
    @property
    def n_features(self) -> int:
        """``F = 1 + N_r (+ n_in)``: bias, reservoir state and optionally the input."""
        return 1 + self.reservoir_size + (self.input_size if self.input_to_readout else 0)

    @torch.no_grad()
    def reset_parameters(self) -> None:
        """Draw ``W``, ``W_in`` and ``b`` from ``seed``; zero the readout."""
        gen = torch.Generator().manual_seed(self.seed)
        cols, vals = make_reservoir(self.reservoir_size, self.degree, self.spectral_radius, gen, self.vals.dtype)
        self.cols.copy_(cols)
        self.vals.copy_(vals)
        shape = self.w_in.shape
        self.w_in.copy_((torch.rand(shape, generator=gen, dtype=torch.float64) * 2 - 1) * self.input_scaling)
        self.bias.copy_((torch.rand(self.reservoir_size, generator=gen, dtype=torch.float64) * 2 - 1) * self.bias_scaling)
        self.w_out.zero_()

    def extra_repr(self) -> str:
        return (
            f"input_size={self.input_size}, output_size={self.output_size}, "
            f"reservoir_size={self.reservoir_size}, degree={self.degree}, "
            f"spectral_radius={self.spectral_radius}, leak_rate={self.leak_rate}, "
            f"input_scaling={self.input_scaling}, bias_scaling={self.bias_scaling}, ridge={self.ridge}, "
            f"input_to_readout={self.input_to_readout}, activation={self.activation!r}, seed={self.seed}"
        )

    def config(self) -> dict:
        """Constructor arguments that rebuild this network (with the same seed)."""
        keys = ("input_size", "output_size", "reservoir_size", "degree", "spectral_radius", "leak_rate",
                "input_scaling", "bias_scaling", "ridge", "input_to_readout", "activation", "seed")
        return {k: getattr(self, k) for k in keys}

    def measured_spectral_radius(self) -> float:
        """Spectral radius of the stored ``W``, recomputed from the buffers."""
        return spectral_radius(self.cols, self.vals, self.reservoir_size)

    @torch.no_grad()
    def set_input_normalisation(self, center: torch.Tensor, scale: torch.Tensor) -> None:
        """Inputs are fed as ``(z - center) / scale``; ``scale`` must be > 0."""
        center = check_tensor("center", center, last=self.input_size, ndims=(1,))
        scale = check_tensor("scale", scale, last=self.input_size, ndims=(1,))
        if bool((scale <= 0).any()):
            raise ESNConfigError(f"scale must be > 0 everywhere, got {scale.tolist()}")
        self.z_center.copy_(center)
        self.z_scale.copy_(scale)

    def initial_state(self, *batch: int) -> torch.Tensor:
        """Zero reservoir state of shape ``(*batch, N_r)``."""
        return self.vals.new_zeros(*batch, self.reservoir_size)

    # --------------------------------------------------------------- dynamics
    def normalise(self, z: torch.Tensor) -> torch.Tensor:
        return (z - self.z_center) / self.z_scale

    def recurrent(self, state: torch.Tensor) -> torch.Tensor:
        """``W s``: ``(..., N_r) -> (..., N_r)``; ``cols``/``vals`` are ``(degree, N_r)``."""
        src = state.index_select(-1, self.cols.flatten())                   # (..., d N_r)
        src = src.unflatten(-1, self.cols.shape)                            # (..., d, N_r)
        return (src * self.vals).sum(-2)                                     # (..., N_r)

    def recurrent_kernel(self, like: torch.Tensor) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
        """``kernel(state, out)``: ``W state`` into ``out``, for states shaped like ``like (..., N_r)``.

        The same arithmetic as :meth:`recurrent`, for the buffered loops: the
        index views and the scratch are made once here, so a call allocates
        nothing and costs three torch operations (the per-call overhead, not the
        flops, is what those loops pay for).
        """
        cols, vals = self.cols.flatten(), self.vals
        work = like.new_empty(*like.shape[:-1], cols.numel())
        w3 = work.view(*like.shape[:-1], *self.cols.shape)                   # (..., d, N_r)
        dim = like.dim() - 1

        def kernel(state: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
            torch.index_select(state, dim, cols, out=work)
            w3.mul_(vals)
            return torch.sum(w3, dim, out=out)

        return kernel

    def step(self, z: torch.Tensor, state: torch.Tensor, recur: torch.Tensor | None = None) -> torch.Tensor:
        """One leaky update: ``(..., n_in), (..., N_r) -> (..., N_r)``. Pure; no checks (hot path).

        ``recur``, if given, is ``self.recurrent(state)`` computed already.
        """
        recur = self.recurrent(state) if recur is None else recur
        pre = recur + self.bias + self.normalise(z) @ self.w_in.T            # (..., N_r)
        return torch.lerp(state, ACTIVATIONS[self.activation](pre), self.leak_rate)

    def features(self, state: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """``phi = [1; s; z~]``: ``(..., N_r), (..., n_in) -> (..., F)``."""
        parts = [state.new_ones(*state.shape[:-1], 1), state]
        if self.input_to_readout:
            parts.append(self.normalise(z).expand(*state.shape[:-1], self.input_size))
        return torch.cat(parts, dim=-1)

    def readout(self, phi: torch.Tensor) -> torch.Tensor:
        """``y = W_out phi``: ``(..., F) -> (..., n_out)``."""
        return phi @ self.w_out.T

    def _as_batched(self, z: torch.Tensor, name: str = "z") -> tuple[torch.Tensor, bool]:
        check_tensor(name, z, last=self.input_size, ndims=(2, 3))
        if z.dtype != self.vals.dtype or z.device != self.vals.device:
            raise ESNShapeError(
                f"{name} has dtype {z.dtype} on {z.device}, the network {self.vals.dtype} on {self.vals.device}"
            )
        return (z.unsqueeze(1), True) if z.dim() == 2 else (z, False)

    def run_reservoir(self, z: torch.Tensor, state: torch.Tensor | None = None) -> torch.Tensor:
        """States after each input: ``(T, B, n_in) -> (T, B, N_r)`` (or unbatched ``(T, n_in) -> (T, N_r)``)."""
        zb, unbatched = self._as_batched(z)
        T, B, _ = zb.shape
        s = self._start_state(state, B, unbatched)
        out = zb.new_empty(T, B, self.reservoir_size)
        inp = torch.addmm(self.bias, self.normalise(zb).reshape(T * B, -1), self.w_in.T).view(T, B, -1)
        act, a = ACTIVATIONS[self.activation], self.leak_rate
        if torch.is_grad_enabled() and (inp.requires_grad or s.requires_grad):
            for t in range(T):                  # the same update as step(), input part computed above
                s = torch.lerp(s, act(self.recurrent(s) + inp[t]), a)       # (B, N_r)
                out[t] = s
        else:
            self._run_in_place(inp, s, out)
        return out.squeeze(1) if unbatched else out

    def _run_in_place(self, inp: torch.Tensor, s: torch.Tensor, out: torch.Tensor) -> None:
        """The loop of :meth:`run_reservoir` without autograd, into preallocated buffers.

        Bit for bit the same arithmetic, with each operation writing into a
        buffer (``out=`` / in place): half the time a step at 1500 units here,
        where the per-call overhead of small operations, not the flops, bounds it.
        """
        B, N = s.shape
        if B == 1:                                   # 1-D operations: cheaper reductions than over (1, d, N_r)
            s, inp, out = s[0], inp[:, 0], out[:, 0]
        recurrent = self.recurrent_kernel(s)
        pre = torch.empty_like(s)
        act = ACTIVATIONS[self.activation]
        in_place = {"tanh": torch.Tensor.tanh_, "sigmoid": torch.Tensor.sigmoid_}.get(self.activation)
        prev, a = s, self.leak_rate
        for inp_t, out_t in zip(inp.unbind(0), out.unbind(0)):              # views from two C calls
            recurrent(prev, pre)                                             # W s
            pre.add_(inp_t)
            if in_place is not None:
                in_place(pre)
            else:
                pre = act(pre)
            torch.lerp(prev, pre, a, out=out_t)
            prev = out_t

    def _start_state(self, state: torch.Tensor | None, B: int, unbatched: bool) -> torch.Tensor:
        if state is None:
            return self.initial_state(B)
        want = (self.reservoir_size,) if unbatched else (B, self.reservoir_size)
        if tuple(state.shape) != want:
            raise ESNShapeError(f"state must have shape {want}, got {tuple(state.shape)}")
        return state.reshape(B, self.reservoir_size)

    def forward(self, z: torch.Tensor, state: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Run the reservoir over ``z`` and read out; returns ``(y, last_state)``."""
        states = self.run_reservoir(z, state)
        y = self.readout(self.features(states, z))
        return y, states[-1]

    # ---------------------------------------------------------------- fitting
    def _sequences(self, inputs, targets) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Normalise the ways of passing data to a list of ``(T_i, B_i, n)`` pairs."""
        if isinstance(inputs, torch.Tensor):
            inputs, targets = [inputs], [targets]
        if not isinstance(inputs, Sequence) or not isinstance(targets, Sequence) or len(inputs) != len(targets):
            raise ESNShapeError("inputs and targets must be tensors or equally long sequences of tensors")
        if len(inputs) == 0:
            raise ESNShapeError("no training sequences given")
        pairs = []
        for i, (z, y) in enumerate(zip(inputs, targets)):
            zb, unbatched = self._as_batched(z, f"inputs[{i}]")
            check_tensor(f"targets[{i}]", y, last=self.output_size, ndims=(2,) if unbatched else (3,))
            yb = y.unsqueeze(1) if unbatched else y
            if yb.shape[:2] != zb.shape[:2]:
                raise ESNShapeError(
                    f"targets[{i}] has shape {tuple(y.shape)}, inputs[{i}] {tuple(z.shape)}: time and batch must match"
                )
            pairs.append((zb, yb.to(zb.dtype)))
        return pairs

    def _post_washout(self, pairs, washout: int, min_samples: int = 1):
        """For each ``(z, y)`` of ``pairs`` (from :meth:`_sequences`): the reservoir run from the
        zero state over the whole sequence, ``states (T, B, N_r)``, and the features and targets
        after the washout, ``phi (T-w, B, F)``, ``y (T-w, B, O)``."""
        check_int("washout", washout, 0)
        for i, (zb, yb) in enumerate(pairs):
            if zb.shape[0] - washout < min_samples:
                raise ESNShapeError(f"sequence {i} of length {zb.shape[0]} leaves fewer than {min_samples} "
                                    f"sample(s) after washout {washout}")
            states = self.run_reservoir(zb)
            yield states, self.features(states[washout:], zb[washout:]), yb[washout:]

    @torch.no_grad()
    def statistics(self, inputs, targets, *, washout: int = 0) -> Statistics:
        """Sufficient statistics ``G, C`` over sequences, dropping ``washout`` steps of each.

        Each sequence starts from the zero state; ``inputs`` is a tensor
        ``(T, B, n_in)`` / ``(T, n_in)`` or a list of such, ``targets`` alike.
        """
        F, O = self.n_features, self.output_size
        stats = Statistics.zeros(F, O, dtype=self.vals.dtype, device=self.vals.device)
        for states, phi, y in self._post_washout(self._sequences(inputs, targets), washout):
            stats.add(phi.reshape(-1, F), y.reshape(-1, O))
            stats.last_states.append(states[-1])
        return stats

    @torch.no_grad()
    def fold_statistics(self, inputs, targets, *, washout: int = 0, folds: int | str = "auto") -> list[Statistics]:
        """Statistics of disjoint folds of the samples, for :func:`~esn_torch.ridge.cross_validate`.

        ``folds="sequences"``: one fold per sequence (held-out sequences test
        what a new start, or a new episode, will see). An int ``k``: the
        post-washout samples of each sequence are cut into ``k`` contiguous
        blocks in time and fold ``j`` gathers block ``j`` of every sequence
        (blocked, since neighbouring samples are correlated). ``"auto"``:
        ``"sequences"`` for 3 or more sequences, else 5 blocks. The reservoir
        runs over each whole sequence, so the folds add up to :meth:`statistics`.
        """
        pairs = self._sequences(inputs, targets)
        if folds == "auto":
            folds = "sequences" if len(pairs) >= 3 else 5
        if folds == "sequences":
            if len(pairs) < 2:
                raise ESNConfigError(f"folds='sequences' needs at least 2 sequences, got {len(pairs)}")
        elif isinstance(folds, bool) or not isinstance(folds, int) or folds < 2:
            raise ESNConfigError(f"folds must be 'auto', 'sequences' or an int >= 2, got {folds!r}")
        by_sequence = folds == "sequences"
        k = len(pairs) if by_sequence else folds
        F, O = self.n_features, self.output_size
        out = [Statistics.zeros(F, O, dtype=self.vals.dtype, device=self.vals.device) for _ in range(k)]
        for i, (states, phi, y) in enumerate(self._post_washout(pairs, washout, 1 if by_sequence else k)):
            if by_sequence:
                out[i].add(phi.reshape(-1, F), y.reshape(-1, O))
                out[i].last_states.append(states[-1])
                continue
            for j, (pj, yj) in enumerate(zip(torch.tensor_split(phi, k), torch.tensor_split(y, k))):
                out[j].add(pj.reshape(-1, F), yj.reshape(-1, O))
            out[-1].last_states.append(states[-1])
        return out

    @torch.no_grad()
    def fit_cv(self, inputs, targets, *, washout: int = 0, ridges=DEFAULT_RIDGES,
               folds: int | str = "auto") -> tuple[Statistics, dict]:
        """Ridge readout with ``beta`` chosen by cross-validation; sets ``self.ridge`` to it.

        Scores every penalty in ``ridges`` by the held-out mean squared
        error of :meth:`fold_statistics` folds (closed form, one eigendecomposition
        per fold), keeps the best, and fits on all samples with it. Returns the
        statistics of all samples (for :meth:`make_rls`, which then uses the
        chosen ``beta`` too) and ``{"ridge", "ridges", "cv_mse", "folds"}``.
        """
        parts = self.fold_statistics(inputs, targets, washout=washout, folds=folds)
        ridges = [float(b) for b in ridges]
        for b in ridges:
            check_positive("ridges[i]", b)
        mse = cross_validate(parts, ridges)
        best = ridges[int(torch.argmin(mse))]
        stats = Statistics.merged(parts)
        self.ridge = best
        self.w_out.copy_(ridge_solve(stats, best))
        return stats, {"ridge": best, "ridges": ridges, "cv_mse": mse.tolist(), "folds": len(parts)}

    @torch.no_grad()
    def fit(self, inputs, targets, *, washout: int = 0, ridge: float | None = None) -> Statistics:
        """Ridge readout in closed form; returns the statistics (for :meth:`make_rls`)."""
        ridge = self.ridge if ridge is None else ridge
        check_positive("ridge", ridge)
        stats = self.statistics(inputs, targets, washout=washout)
        self.w_out.copy_(ridge_solve(stats, ridge))
        return stats

    def fit_sgd(self, inputs, targets, *, washout: int = 0, ridge: float | None = None, epochs: int = 500,
                lr: float = 1e-2, batch_size: int = 256, seed: int = 0) -> list[float]:
        """Readout by Adam on ``mean ||W phi - y||^2 + beta ||W||^2 / M``; returns the loss per epoch.

        Minimises the same objective as :meth:`fit` (scaled by ``1 / M``), so
        it converges to the ridge solution; useful when the features do not
        fit in memory as a Gram matrix or for a non-quadratic loss.
        """
        ridge = self.ridge if ridge is None else ridge
        check_positive("ridge", ridge)
        check_int("epochs", epochs, 1)
        check_int("batch_size", batch_size, 1)
        with torch.no_grad():
            phis, ys = [], []
            for zb, yb in self._sequences(inputs, targets):
                phis.append(self.features(self.run_reservoir(zb), zb)[washout:].reshape(-1, self.n_features))
                ys.append(yb[washout:].reshape(-1, self.output_size))
            phi, y = torch.cat(phis), torch.cat(ys)
        M = phi.shape[0]
        weight = nn.Parameter(self.w_out.clone())
        opt = torch.optim.Adam([weight], lr=lr)
        gen = torch.Generator().manual_seed(seed)
        losses = []
        for _ in range(epochs):
            perm = torch.randperm(M, generator=gen).to(phi.device)
            total = 0.0
            for i in range(0, M, batch_size):
                idx = perm[i:i + batch_size]
                loss = ((phi[idx] @ weight.T - y[idx]) ** 2).sum() / idx.numel() + ridge * (weight ** 2).sum() / M
                opt.zero_grad()
                loss.backward()
                opt.step()
                total += float(loss.detach()) * idx.numel() / M
            losses.append(total)
        with torch.no_grad():
            self.w_out.copy_(weight)
        return losses

    def make_rls(self, stats: Statistics | None = None, *, forgetting: float = 1.0, ridge: float | None = None) -> RLS:
        """An :class:`RLS` updater for ``w_out``.

        With ``stats`` from :meth:`fit`, ``P0 = (G + beta I)^{-1}`` so that the
        online updates continue the offline ridge fit exactly (for
        ``forgetting = 1``); without, ``P0 = I / beta``.
        """
        ridge = self.ridge if ridge is None else ridge
        rls = RLS(self.n_features, forgetting=forgetting, ridge=ridge, dtype=self.vals.dtype, device=self.vals.device)
        if stats is not None:
            chol = torch.linalg.cholesky(regularised(stats.gram, ridge))
            rls.reset(torch.cholesky_inverse(chol))
        return rls
