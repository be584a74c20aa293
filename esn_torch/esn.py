"""The Echo State Network module."""
from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import fields

import torch
from torch import nn

from . import kernels
from ._validate import check_int, check_positive, check_tensor, set_input_normalisation
from .activations import ACTIVATIONS
from .config import ESNConfig
from .errors import ConfigError, ShapeError
from .reservoir import make_reservoir, spectral_radius
from .ridge import GramAccumulator, Statistics, fit_selected, regularised, ridge_solve
from .rls import RLS

#: Ridge penalties :meth:`ESN.fit_cv` chooses from by default: 1e-6 to 1e3, two per decade.
DEFAULT_RIDGES = tuple(10.0 ** (e / 2) for e in range(-12, 7))

#: The warm start (:meth:`ESN.warm_state`) iterates the update with the input held until the
#: state moves less than this in a step (a fixed point to the precision the features need) ...
WARMUP_TOL = 1e-10
#: ... or for at most this many steps (a reservoir that does not settle is left where it got).
WARMUP_MAX_STEPS = 1000
#: Convergence is checked every this many steps (a check costs as much as a step).
WARMUP_CHECK_EVERY = 25
#: :meth:`ESN.statistics` runs the reservoir in chunks of this many steps, adding each chunk's
#: Gram matrix in a worker thread while the next one runs.
STATISTICS_CHUNK = 1024


class ESN(nn.Module):
    r"""Leaky echo state network with a fixed sparse reservoir and a linear readout.

    Reservoir update (leak rate ``a``, activation ``f``, normalised input
    ``z~ = (z - z_center) / z_scale``, input term ``i(z) = W_in z~ + b``):

        s(t+1) = (1 - a) s(t) + a f(W s(t) + i(z(t)))

    Readout on the features ``phi = [1; s(t+1); z~(t)]`` (the input part only
    when ``input_to_readout``), ``W_out = [w_bias, W_state, W_input]``:

        y(t) = W_out phi(t)

    ``W`` has exactly ``degree`` incoming connections per unit (the paper's
    "sparsity = 3" read as three connections per unit, i.e. a connectivity of
    ``degree / reservoir_size``), uniform(-1, 1) weights rescaled so that its
    computed spectral radius equals ``spectral_radius``. ``W_in`` is
    uniform(-input_scaling, input_scaling), ``b`` uniform(-bias_scaling,
    bias_scaling). All of them, the input normalisation and ``W_out`` are
    buffers: ``W_out`` is set by :meth:`fit` (ridge, closed form),
    :meth:`fit_sgd` or an :class:`~esn_torch.RLS` updater, never by an optimizer
    that owns it. ``reservoir_size = 0`` leaves the readout on ``[1; z~]``
    alone: a memoryless linear model with the same fitting and online updates.

    A sequence starts from the zero state, or with ``start="warm"`` from the
    state the reservoir settles in with its first input held (:meth:`warm_state`),
    so that no step has to be washed out.

    The update is written once: :meth:`step` (pure, differentiable) and the
    in-place :meth:`cell` that every loop calls (:meth:`drive`, and through it
    :meth:`run_reservoir`, :meth:`warm_state` and the compensated model's rollouts),
    tested against each other.

    Args:
        input_size: ``n_in``, the size of ``z``.
        output_size: ``n_out``, the size of ``y``.
        reservoir_size, degree, spectral_radius, leak_rate, input_scaling, bias_scaling,
        ridge, input_to_readout, activation, seed, start: see :class:`~esn_torch.ESNConfig`,
            which checks them.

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
        reservoir_size: int = ESNConfig.reservoir_size,
        *,
        degree: int = ESNConfig.degree,
        spectral_radius: float = ESNConfig.spectral_radius,
        leak_rate: float = ESNConfig.leak_rate,
        input_scaling: float = ESNConfig.input_scaling,
        bias_scaling: float = ESNConfig.bias_scaling,
        ridge: float = ESNConfig.ridge,
        input_to_readout: bool = ESNConfig.input_to_readout,
        activation: str = ESNConfig.activation,
        seed: int = ESNConfig.seed,
        start: str = ESNConfig.start,
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        check_int("input_size", input_size, 1)
        check_int("output_size", output_size, 1)
        cfg = ESNConfig(reservoir_size=reservoir_size, degree=degree, spectral_radius=spectral_radius,
                        leak_rate=leak_rate, input_scaling=input_scaling, bias_scaling=bias_scaling, ridge=ridge,
                        input_to_readout=input_to_readout, activation=activation, seed=seed, start=start)
        self.input_size = input_size
        self.output_size = output_size
        for f in fields(ESNConfig):
            setattr(self, f.name, getattr(cfg, f.name))
        self.spectral_radius, self.leak_rate = float(spectral_radius), float(leak_rate)
        self.input_scaling, self.bias_scaling, self.ridge = float(input_scaling), float(bias_scaling), float(ridge)
        self.act = ACTIVATIONS[activation]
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

    @classmethod
    def from_config(cls, input_size: int, output_size: int, config: ESNConfig, **kw) -> ESN:
        """The network of ``config`` (``kw``: ``dtype``, ``device``)."""
        return cls(input_size, output_size, **config.as_dict(), **kw)

    # ------------------------------------------------------------------ setup
    @property
    def n_features(self) -> int:
        """``F = 1 + N_r (+ n_in)``: bias, reservoir state and optionally the input."""
        return 1 + self.reservoir_size + (self.input_size if self.input_to_readout else 0)

    @property
    def dtype(self) -> torch.dtype:
        return self.vals.dtype

    @torch.no_grad()
    def reset_parameters(self) -> None:
        """Draw ``W``, ``W_in`` and ``b`` from ``seed``; zero the readout."""
        gen = torch.Generator().manual_seed(self.seed)
        if self.reservoir_size:
            cols, vals = make_reservoir(self.reservoir_size, self.degree, self.spectral_radius, gen, self.vals.dtype)
            self.cols.copy_(cols)
            self.vals.copy_(vals)
        shape = self.w_in.shape
        self.w_in.copy_((torch.rand(shape, generator=gen, dtype=torch.float64) * 2 - 1) * self.input_scaling)
        self.bias.copy_((torch.rand(self.reservoir_size, generator=gen, dtype=torch.float64) * 2 - 1) * self.bias_scaling)
        self.w_out.zero_()

    def extra_repr(self) -> str:
        return f"input_size={self.input_size}, output_size={self.output_size}, " + ", ".join(
            f"{k}={v!r}" for k, v in self.config().as_dict().items())

    def config(self) -> ESNConfig:
        """The settings that rebuild this network (with the same seed); ``ridge`` as chosen by a fit."""
        return ESNConfig(**{f.name: getattr(self, f.name) for f in fields(ESNConfig)})

    def measured_spectral_radius(self) -> float:
        """Spectral radius of the stored ``W``, recomputed from the buffers."""
        return spectral_radius(self.cols, self.vals, self.reservoir_size) if self.reservoir_size else 0.0

    def set_input_normalisation(self, center: torch.Tensor, scale: torch.Tensor) -> None:
        """Inputs are fed as ``(z - center) / scale``; ``scale`` must be > 0."""
        set_input_normalisation(self, center, scale)

    def normalise(self, z: torch.Tensor) -> torch.Tensor:
        return (z - self.z_center) / self.z_scale

    # --------------------------------------------------------- the readout's parts
    @property
    def readout_bias(self) -> torch.Tensor:
        """``w_bias (n_out,)``: the readout's weight on the constant feature (a view of ``w_out``)."""
        return self.w_out[:, 0]

    @property
    def readout_state(self) -> torch.Tensor:
        """``W_state (n_out, N_r)``: the readout's weights on the reservoir state (a view)."""
        return self.w_out[:, 1:1 + self.reservoir_size]

    @property
    def readout_input(self) -> torch.Tensor | None:
        """``W_input (n_out, n_in)`` on the normalised input (a view), or ``None`` without ``input_to_readout``."""
        return self.w_out[:, 1 + self.reservoir_size:] if self.input_to_readout else None

    def affine_input(self, B: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(W_v, b_v)`` with ``i(B v) = W_v v + b_v`` for inputs ``z = B v`` (``B (n_in, n_v)``):
        ``W_v = W_in S B``, ``b_v = b - W_in S c``, ``S = diag(1 / z_scale)``, ``c = z_center``."""
        w_in = self.w_in * (1.0 / self.z_scale)                             # (N_r, n_in)
        return w_in @ B, self.bias - w_in @ self.z_center

    def affine_readout(self, B: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(G, D, d0)`` with ``W_out [1; s; z~] = G s + D v + d0`` for ``z = B v``: ``G = W_state``,
        ``D = W_input S B`` (zero without ``input_to_readout``), ``d0 = w_bias - W_input S c``."""
        d0, w_z = self.readout_bias, self.readout_input
        if w_z is None:
            return self.readout_state, d0.new_zeros(self.output_size, B.shape[1]), d0
        w_z = w_z * (1.0 / self.z_scale)                                    # (n_out, n_in)
        return self.readout_state, w_z @ B, d0 - w_z @ self.z_center

    # ------------------------------------------------------- the reservoir update
    def input_term(self, z: torch.Tensor) -> torch.Tensor:
        """``i(z) = W_in z~ + b``: ``(..., n_in) -> (..., N_r)``."""
        zn = self.normalise(z)
        return torch.addmm(self.bias, zn.reshape(-1, self.input_size), self.w_in.T).view(*zn.shape[:-1], -1)

    def recurrent(self, state: torch.Tensor) -> torch.Tensor:
        """``W s``: ``(..., N_r) -> (..., N_r)``; ``cols``/``vals`` are ``(degree, N_r)``."""
        src = state.index_select(-1, self.cols.flatten())                   # (..., d N_r)
        src = src.unflatten(-1, self.cols.shape)                            # (..., d, N_r)
        return (src * self.vals).sum(-2)                                     # (..., N_r)

    def update(self, state: torch.Tensor, inp: torch.Tensor) -> torch.Tensor:
        """``lerp(s, f(W s + inp), a)`` for input terms ``inp (..., N_r)``. Pure, differentiable."""
        return torch.lerp(state, self.act.f(self.recurrent(state) + inp), self.leak_rate)

    def step(self, z: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """One leaky update: ``(..., n_in), (..., N_r) -> (..., N_r)``. Pure; no checks (hot path)."""
        return self.update(state, self.input_term(z))

    def recurrent_kernel(self, like: torch.Tensor) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
        """``kernel(state, out)``: ``W state`` into ``out``, for states shaped like ``like (..., N_r)``.

        The arithmetic of :meth:`recurrent` with the index views and the scratch
        made once here, so that a call allocates nothing and costs three torch
        operations (in the loops the per-call overhead, not the flops, is the cost).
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

    def cell(self, like: torch.Tensor):
        """The update of :meth:`update` in place, for states shaped like ``like (..., N_r)``:

            ``cell(s, inp, act, out, recur=None)``:  ``recur <- W s``,
            ``act <- f(inp + recur)``, ``out <- lerp(s, act, a)``

        ``act`` may be ``inp`` itself (its input terms are then replaced by the
        activations), ``recur`` a buffer that keeps ``W s`` (else a scratch), and
        ``out`` must not be ``s``. No autograd; nothing is allocated per call. A single
        state on the CPU takes the whole step in one compiled call (:func:`esn_torch.kernels.cell`).
        """
        recurrent = self.recurrent_kernel(like)
        scratch = torch.empty_like(like)
        f_, a = self.act.f_, self.leak_rate
        if like.dim() == 1 and self._compiled(like):
            cols, vals, code = self.cols.numpy(), self.vals.numpy(), kernels.CODES[self.act.name]

            def compiled(s, inp, act, out, recur=None):
                kernels.cell(cols, vals, s, inp, a, code, act, out, recur)

            return compiled

        def cell(s, inp, act, out, recur=None):
            r = scratch if recur is None else recur
            recurrent(s, r)                                                   # W s
            if act is inp:
                act.add_(r)
            else:
                torch.add(inp, r, out=act)
            f_(act)                                                           # f(pre)
            torch.lerp(s, act, a, out=out)

        return cell

    def _compiled(self, like: torch.Tensor) -> bool:
        """Whether the compiled loops of :mod:`esn_torch.kernels` serve states like ``like``."""
        return (self.reservoir_size > 0 and like.dtype == self.vals.dtype and self.vals.device.type == "cpu"
                and kernels.usable(like, self.act.name))

    @torch.no_grad()
    def drive(self, inp: torch.Tensor, state: torch.Tensor, out: torch.Tensor | None = None, *,
              acts: torch.Tensor | None = None, recurs: torch.Tensor | None = None,
              feedback: Callable[[int, torch.Tensor], None] | None = None) -> torch.Tensor:
        """The reservoir driven by input terms: ``s_{k+1} = lerp(s_k, f(W s_k + inp[k]), a)``, in place.

        Args:
            inp: ``(T, ..., N_r)`` input terms ``i(z_k)`` (read, and overwritten by the
                activations when ``acts`` is ``inp``).
            state: ``(..., N_r)`` the start ``s_0``.
            out: ``(T, ..., N_r)`` for ``s_1 .. s_T`` (default: a new tensor); may be a strided view.
            acts: ``(T, ..., N_r)`` to keep the activations ``f(pre_k)``, or ``inp`` to keep them there.
            recurs: ``(T, ..., N_r)`` to keep ``W s_k``.
            feedback: ``feedback(k, s_{k+1})``, called after step ``k``; it may write into
                ``inp[k+1]`` (a closed-loop rollout, where the next input depends on the state).

        Returns ``out``. Every loop over the reservoir runs through here.
        """
        T = inp.shape[0]
        out = inp.new_empty(T, *state.shape) if out is None else out
        if T == 0:
            return out
        if feedback is None and state.dim() in (1, 2) and self._compiled(state):   # one compiled call
            as3 = (lambda t: t.detach().unsqueeze(1)) if state.dim() == 1 else (lambda t: t.detach())
            kernels.drive(self.cols.numpy(), self.vals.numpy(), as3(state[None])[0], as3(inp), self.leak_rate,
                          self.act.name, as3(out), None if acts is None else as3(acts),
                          None if recurs is None else as3(recurs))
            return out
        cell = self.cell(state)
        scratch = torch.empty_like(state) if acts is None else None
        ins, outs = inp.unbind(0), out.unbind(0)                           # views from two C calls
        act_k = (scratch,) * T if acts is None else ins if acts is inp else acts.unbind(0)
        rec_k = (None,) * T if recurs is None else recurs.unbind(0)
        prev = state
        for k in range(T):
            cell(prev, ins[k], act_k[k], outs[k], rec_k[k])
            if feedback is not None:
                feedback(k, outs[k])
            prev = outs[k]
        return out

    def _as_batched(self, z: torch.Tensor, name: str = "z") -> tuple[torch.Tensor, bool]:
        check_tensor(name, z, last=self.input_size, ndims=(2, 3))
        if z.dtype != self.vals.dtype or z.device != self.vals.device:
            raise ShapeError(
                f"{name} has dtype {z.dtype} on {z.device}, the network {self.vals.dtype} on {self.vals.device}"
            )
        return (z.unsqueeze(1), True) if z.dim() == 2 else (z, False)

    def run_reservoir(self, z: torch.Tensor, state: torch.Tensor | None = None) -> torch.Tensor:
        """States after each input: ``(T, B, n_in) -> (T, B, N_r)`` (or unbatched ``(T, n_in) -> (T, N_r)``).

        Without ``state`` the sequence starts from :meth:`initial_state` (warmed up on ``z[0]``
        with ``start="warm"``).
        """
        zb, unbatched = self._as_batched(z)
        T, B, _ = zb.shape
        s = self._start_state(state, zb[0], unbatched)
        inp = self.input_term(zb)                                            # (T, B, N_r)
        if torch.is_grad_enabled() and (inp.requires_grad or s.requires_grad):
            states = []
            for t in range(T):                                               # the differentiable form
                s = self.update(s, inp[t])
                states.append(s)
            out = torch.stack(states)
        elif B == 1:                                 # 1-D operations: cheaper reductions than over (1, d, N_r)
            out = self.drive(inp[:, 0], s[0], acts=inp[:, 0]).unsqueeze(1)
        else:
            out = self.drive(inp, s, acts=inp)
        return out.squeeze(1) if unbatched else out

    def _start_state(self, state: torch.Tensor | None, z0: torch.Tensor, unbatched: bool) -> torch.Tensor:
        B = z0.shape[0]
        if state is None:
            return self.initial_state(B, z=z0)
        want = (self.reservoir_size,) if unbatched else (B, self.reservoir_size)
        if tuple(state.shape) != want:
            raise ShapeError(f"state must have shape {want}, got {tuple(state.shape)}")
        return state.reshape(B, self.reservoir_size)

    def initial_state(self, *batch: int, z: torch.Tensor | None = None) -> torch.Tensor:
        """The state a sequence starts from, ``(*batch, N_r)``: zero, or with ``start="warm"``
        :meth:`warm_state` of ``z (n_in,)`` or ``(*batch, n_in)``, the input held before the start."""
        if self.start == "zero":
            return self.vals.new_zeros(*batch, self.reservoir_size)
        if z is None:
            raise ConfigError("a warm-started reservoir (start='warm') needs the input to warm up on", field="start")
        return self.warm_state(z.expand(*batch, self.input_size) if batch else z)

    @torch.no_grad()
    def warm_state(self, z: torch.Tensor) -> torch.Tensor:
        """The state the reservoir settles in under the input ``z (..., n_in)`` held: the update
        iterated from zero until a step moves it less than :data:`WARMUP_TOL` (at most
        :data:`WARMUP_MAX_STEPS` steps). Deterministic, so training and control start alike."""
        inp = self.input_term(z.to(self.vals.dtype))                        # (..., N_r)
        s, nxt, act = torch.zeros_like(inp), torch.empty_like(inp), torch.empty_like(inp)
        if self.reservoir_size == 0:
            return s
        cell = self.cell(s)
        for k in range(1, WARMUP_MAX_STEPS + 1):
            cell(s, inp, act, nxt)
            if k % WARMUP_CHECK_EVERY == 0 and float((nxt - s).abs().max()) < WARMUP_TOL:
                return nxt
            s, nxt = nxt, s
        return s

    def features(self, state: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """``phi = [1; s; z~]``: ``(..., N_r), (..., n_in) -> (..., F)``."""
        parts = [state.new_ones(*state.shape[:-1], 1), state]
        if self.input_to_readout:
            parts.append(self.normalise(z).expand(*state.shape[:-1], self.input_size))
        return torch.cat(parts, dim=-1)

    def readout(self, phi: torch.Tensor) -> torch.Tensor:
        """``y = W_out phi``: ``(..., F) -> (..., n_out)``."""
        return phi @ self.w_out.T

    def forward(self, z: torch.Tensor, state: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Run the reservoir over ``z`` and read out; returns ``(y, last_state)``."""
        states = self.run_reservoir(z, state)
        y = self.readout(self.features(states, z))
        return y, states[-1]

    # ---------------------------------------------------------------- fitting
    def _sequences(self, inputs, targets, starts=None) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """The ways of passing data as a list of ``(z (T_i, B_i, n_in), y (T_i, B_i, n_out), s0 (B_i, N_r))``.

        ``starts`` (with ``start="warm"``): per sequence the input ``(n_in,)`` or ``(B_i, n_in)``
        held before it; by default its first input.
        """
        if isinstance(inputs, torch.Tensor):
            inputs, targets = [inputs], [targets]
            starts = [starts] if isinstance(starts, torch.Tensor) else starts
        if not isinstance(inputs, Sequence) or not isinstance(targets, Sequence) or len(inputs) != len(targets):
            raise ShapeError("inputs and targets must be tensors or equally long sequences of tensors")
        if len(inputs) == 0:
            raise ShapeError("no training sequences given")
        if starts is not None and len(starts) != len(inputs):
            raise ShapeError(f"starts must give one input per sequence ({len(inputs)}), got {len(starts)}")
        out = []
        for i, (z, y) in enumerate(zip(inputs, targets)):
            zb, unbatched = self._as_batched(z, f"inputs[{i}]")
            check_tensor(f"targets[{i}]", y, last=self.output_size, ndims=(2,) if unbatched else (3,))
            yb = y.unsqueeze(1) if unbatched else y
            if yb.shape[:2] != zb.shape[:2]:
                raise ShapeError(
                    f"targets[{i}] has shape {tuple(y.shape)}, inputs[{i}] {tuple(z.shape)}: time and batch must match"
                )
            z0 = zb[0]
            if starts is not None and starts[i] is not None:
                z0 = check_tensor(f"starts[{i}]", starts[i], last=self.input_size, ndims=(1, 2)).to(zb.dtype)
            out.append((zb, yb.to(zb.dtype), self.initial_state(zb.shape[1], z=z0)))
        return out

    def _post_washout(self, seqs, washout: int, min_samples: int = 1):
        """For each ``(z, y, s0)`` of ``seqs`` (from :meth:`_sequences`): the reservoir run over the
        whole sequence, ``states (T, B, N_r)``, and the features and targets after the washout,
        ``phi (T-w, B, F)``, ``y (T-w, B, O)``."""
        check_int("washout", washout, 0)
        for i, (zb, yb, s0) in enumerate(seqs):
            _check_length(i, zb.shape[0], washout, min_samples)
            states = self.run_reservoir(zb, s0)
            yield states, self.features(states[washout:], zb[washout:]), yb[washout:]

    @torch.no_grad()
    def statistics(self, inputs, targets, *, washout: int = 0, starts=None) -> Statistics:
        """Sufficient statistics ``G, C`` over sequences, dropping ``washout`` steps of each.

        Each sequence starts from :meth:`initial_state` (``starts``: see :meth:`fit`);
        ``inputs`` is a tensor ``(T, B, n_in)`` / ``(T, n_in)`` or a list of such, ``targets`` alike.
        """
        F, O = self.n_features, self.output_size
        stats = Statistics.zeros(F, O, dtype=self.vals.dtype, device=self.vals.device)
        check_int("washout", washout, 0)
        gram = GramAccumulator(F, dtype=self.vals.dtype, device=self.vals.device)
        # The reservoir runs in chunks of STATISTICS_CHUNK steps in a worker thread (the compiled loop
        # and torch's kernels release the GIL) while this thread adds the last chunk's features into
        # G by BLAS syrk: the loop and the Gram matrix, the fit's two costs, overlap.

        @torch.no_grad()
        def run(zc, s):
            return self.run_reservoir(zc, s)

        with ThreadPoolExecutor(max_workers=1) as pool:
            for i, (zb, yb, s0) in enumerate(self._sequences(inputs, targets, starts)):
                T = zb.shape[0]
                _check_length(i, T, washout, 1)
                starts_ = range(0, T, STATISTICS_CHUNK)
                ahead = pool.submit(run, zb[:STATISTICS_CHUNK], s0)
                for a in starts_:
                    zc = zb[a:a + STATISTICS_CHUNK]
                    states = ahead.result()                                  # (C, B, N_r)
                    if a + STATISTICS_CHUNK < T:                             # the next chunk, meanwhile
                        ahead = pool.submit(run, zb[a + STATISTICS_CHUNK:a + 2 * STATISTICS_CHUNK], states[-1])
                    lo = max(washout - a, 0)
                    if lo >= zc.shape[0]:
                        continue
                    phi = self.features(states[lo:], zc[lo:]).reshape(-1, F)
                    y = yb[a + lo:a + zc.shape[0]].reshape(-1, O)
                    gram.add(phi)
                    stats.cross.addmm_(phi.T, y)
                    stats.target_sq.add_((y * y).sum(0))
                    stats.count += phi.shape[0]
                stats.last_states.append(states[-1])
        stats.gram.copy_(gram.total())
        return stats

    @torch.no_grad()
    def fold_statistics(self, inputs, targets, *, washout: int = 0, folds: int | str = "auto",
                        starts=None) -> list[Statistics]:
        """Statistics of disjoint folds of the samples, for :func:`~esn_torch.ridge.cross_validate`.

        ``folds="sequences"``: one fold per sequence (held-out sequences test
        what a new start, or a new episode, will see). An int ``k``: the
        post-washout samples of each sequence are cut into ``k`` contiguous
        blocks in time and fold ``j`` gathers block ``j`` of every sequence
        (blocked, since neighbouring samples are correlated). ``"auto"``:
        ``"sequences"`` for 3 or more sequences, else 5 blocks. The reservoir
        runs over each whole sequence, so the folds add up to :meth:`statistics`.
        """
        seqs = self._sequences(inputs, targets, starts)
        by_sequence, k = fold_layout(len(seqs), folds)
        F, O = self.n_features, self.output_size
        out = [Statistics.zeros(F, O, dtype=self.vals.dtype, device=self.vals.device) for _ in range(k)]
        for i, (states, phi, y) in enumerate(self._post_washout(seqs, washout, 1 if by_sequence else k)):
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
               folds: int | str = "auto", starts=None) -> tuple[Statistics, dict]:
        """Ridge readout with ``beta`` chosen by cross-validation; sets ``self.ridge`` to it.

        Scores every penalty in ``ridges`` by the held-out mean squared
        error of :meth:`fold_statistics` folds (closed form, one eigendecomposition
        per fold), keeps the best, and fits on all samples with it. Returns the
        statistics of all samples (for :meth:`make_rls`, which then uses the
        chosen ``beta`` too) and ``{"ridge", "ridges", "cv_mse", "folds"}``.
        """
        parts = self.fold_statistics(inputs, targets, washout=washout, folds=folds, starts=starts)
        return fit_selected(self, parts, ridges)

    @torch.no_grad()
    def fit(self, inputs, targets, *, washout: int = 0, ridge: float | None = None, starts=None) -> Statistics:
        """Ridge readout in closed form; returns the statistics (for :meth:`make_rls`).

        ``starts``: with ``start="warm"``, the input held before each sequence
        (``(n_in,)`` or ``(B, n_in)`` per sequence; default: its first input).
        """
        ridge = self.ridge if ridge is None else check_positive("ridge", ridge)
        stats = self.statistics(inputs, targets, washout=washout, starts=starts)
        self.w_out.copy_(ridge_solve(stats, ridge))
        return stats

    def fit_sgd(self, inputs, targets, *, washout: int = 0, ridge: float | None = None, epochs: int = 500,
                lr: float = 1e-2, batch_size: int = 256, seed: int = 0, starts=None) -> list[float]:
        """Readout by Adam on ``mean ||W phi - y||^2 + beta ||W||^2 / M``; returns the loss per epoch.

        Minimises the same objective as :meth:`fit` (scaled by ``1 / M``), so
        it converges to the ridge solution; useful when the features do not
        fit in memory as a Gram matrix or for a non-quadratic loss.
        """
        ridge = self.ridge if ridge is None else check_positive("ridge", ridge)
        check_int("epochs", epochs, 1)
        check_int("batch_size", batch_size, 1)
        check_positive("lr", lr)
        with torch.no_grad():
            phis, ys = [], []
            for _, phi, y in self._post_washout(self._sequences(inputs, targets, starts), washout):
                phis.append(phi.reshape(-1, self.n_features))
                ys.append(y.reshape(-1, self.output_size))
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


def _check_length(i: int, T: int, washout: int, min_samples: int) -> None:
    if T - washout < min_samples:
        raise ShapeError(f"sequence {i} of length {T} leaves fewer than {min_samples} sample(s) after washout {washout}")


def fold_layout(n_sequences: int, folds: int | str) -> tuple[bool, int]:
    """``(by_sequence, k)`` for :meth:`ESN.fold_statistics`'s ``folds`` over ``n_sequences`` sequences."""
    if folds == "auto":
        folds = "sequences" if n_sequences >= 3 else 5
    if folds == "sequences":
        if n_sequences < 2:
            raise ConfigError(f"folds='sequences' needs at least 2 sequences, got {n_sequences}", field="folds")
        return True, n_sequences
    if isinstance(folds, bool) or not isinstance(folds, int) or folds < 2:
        raise ConfigError(f"folds must be 'auto', 'sequences' or an int >= 2, got {folds!r}", field="folds")
    return False, folds
