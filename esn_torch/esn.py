"""The Echo State Network module."""
from __future__ import annotations

import math
from dataclasses import fields

import numpy as np
import torch
from torch import nn

from . import kernels
from .activations import ACTIVATIONS
from .config import ESNConfig, Start
from .errors import ConfigError, ShapeError
from .fitting import DEFAULT_RIDGES, STATISTICS_CHUNK, ReadoutFitting, fold_layout
from .loop import ReservoirLoop
from .reservoir import make_reservoir, spectral_radius
from .validate import check_int, check_tensor, set_input_normalisation, set_input_normalisation_from

#: The warm start (:meth:`ESN.warm_state`) iterates the update with the input held until the
#: state moves less than this in a step (a fixed point to the precision the features need) ...
WARMUP_TOL = 1e-10
#: ... or for at most this many steps (a reservoir that does not settle is left where it got).
WARMUP_MAX_STEPS = 1000
#: Convergence is checked every this many steps (a check costs as much as a step).
WARMUP_CHECK_EVERY = 25
#: The random stream that picks the fast units (``fast_units``) from the seed, apart from the weights'.
FAST_UNITS_STREAM = 0xFA57
#: Settings that a state dict's buffers do not carry and that change what the network computes
#: (``seed`` only through the fast units' positions): a state dict saved under others is refused.
STEPPING_SETTINGS = ("leak_rate", "fast_units", "activation", "start")
#: Settings that the buffers embody (the weights' draw) or a fit leaves (the ridge chosen): taken
#: from a state dict that has them, so that :meth:`ESN.config` rebuilds the network loaded.
TAKEN_SETTINGS = ("spectral_radius", "input_scaling", "bias_scaling", "seed", "ridge", "input_ridge_factor")
#: The key under which ``nn.Module.state_dict`` keeps :meth:`ESN.get_extra_state`.
EXTRA_STATE_KEY = "_extra_state"
#: Settings that size the network's buffers: a state dict of other ones is refused by name.
SIZE_SETTINGS = ("reservoir_size", "degree", "input_to_readout")


class ESN(ReadoutFitting, ReservoirLoop, nn.Module):
    r"""Leaky echo state network with a fixed sparse reservoir and a linear readout.

    Reservoir update (leak rate ``a``, activation ``f``, normalised input
    ``z~ = (z - z_center) / z_scale``, input term ``i(z) = W_in z~ + b``):

        s(t+1) = (1 - a) s(t) + a f(W s(t) + i(z(t)))

    with ``a = leak_rate`` for every unit, or, with ``fast_units = q > 0``, ``a_i = 1`` for
    ``round(q N_r)`` units drawn from ``seed`` (memoryless: they answer the input at once) and
    ``leak_rate`` for the rest (:attr:`leak`, the buffer ``leak_units``): a slow reservoir that carries
    the recent history beside a few units that react to the input as it comes.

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
        reservoir_size: and ``degree``, ``spectral_radius``, ``leak_rate``, ``input_scaling``,
            ``bias_scaling``, ``ridge``, ``input_to_readout``, ``input_ridge_factor``, ``activation``,
            ``seed``, ``start``:
            see :class:`~esn_torch.ESNConfig`, which checks them.

    Shape:
        - ``forward(z (T, B, n_in), state (B, N_r) | None)`` ->
          ``(y (T, B, n_out), last_state (B, N_r))``; unbatched ``(T, n_in)``
          gives ``(T, n_out)`` and ``(N_r,)``.
        - ``step(z (..., n_in), state (..., N_r))`` -> ``state (..., N_r)``.
        - ``features(state (..., N_r), z (..., n_in))`` -> ``phi (..., F)``.
    """

    #: Its features carry a state along a sequence (washout and warm starts apply; see :class:`ResidualNet`).
    memoryless = False
    #: The buffers its seed draws (a checkpoint must hold the same ones).
    seeded_buffers = ("cols", "vals", "w_in", "bias")

    def __init__(
        self,
        input_size: int,
        output_size: int,
        reservoir_size: int = ESNConfig.reservoir_size,
        *,
        degree: int = ESNConfig.degree,
        spectral_radius: float = ESNConfig.spectral_radius,
        leak_rate: float = ESNConfig.leak_rate,
        fast_units: float = ESNConfig.fast_units,
        input_scaling: float = ESNConfig.input_scaling,
        bias_scaling: float = ESNConfig.bias_scaling,
        ridge: float = ESNConfig.ridge,
        input_to_readout: bool = ESNConfig.input_to_readout,
        input_ridge_factor: float = ESNConfig.input_ridge_factor,
        activation: str = ESNConfig.activation,
        seed: int = ESNConfig.seed,
        start: Start | str = ESNConfig.start,
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        check_int("input_size", input_size, 1)
        check_int("output_size", output_size, 1)
        cfg = ESNConfig(reservoir_size=reservoir_size, degree=degree, spectral_radius=spectral_radius,
                        leak_rate=leak_rate, fast_units=fast_units, input_scaling=input_scaling,
                        bias_scaling=bias_scaling, ridge=ridge,
                        input_to_readout=input_to_readout, input_ridge_factor=input_ridge_factor,
                        activation=activation, seed=seed, start=start)
        self.input_size = input_size
        self.output_size = output_size
        for f in fields(ESNConfig):
            setattr(self, f.name, getattr(cfg, f.name))
        self.start = Start.parse("start", start)
        self.spectral_radius, self.leak_rate = float(spectral_radius), float(leak_rate)
        self.fast_units = float(fast_units)
        self.input_scaling, self.bias_scaling, self.ridge = float(input_scaling), float(bias_scaling), float(ridge)
        self.input_ridge_factor = float(input_ridge_factor)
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
        # each unit's leak rate: drawn from the seed with the rest, so not saved in a state dict
        self.register_buffer("leak_units", torch.zeros(n, dtype=dtype, device=device), persistent=False)
        self.reset_parameters()

    @classmethod
    def from_config(cls, input_size: int, output_size: int, config: ESNConfig, **kw) -> ESN:
        """The network of ``config`` (``kw``: ``dtype``, ``device``)."""
        return cls(input_size, output_size, **config.as_dict(), **kw)

    @classmethod
    def from_state_dict(cls, state_dict: dict, **kw) -> ESN:
        """The network a state dict was saved from (``torch.save(esn.state_dict())``), built from the
        settings it keeps and loaded: its sizes from the readout ``w_out (n_out, F)``, ``F = 1 + N_r
        (+ n_in)`` (``kw``: ``dtype``, ``device``; the dtype is the readout's by default)."""
        extra, w_out = state_dict.get(EXTRA_STATE_KEY), state_dict.get("w_out")
        if not isinstance(extra, dict) or "config" not in extra or not isinstance(w_out, torch.Tensor):
            raise ConfigError("the state dict holds no network settings (one saved by an older version, or not an "
                              "ESN's): build the network with ESN.from_config and load it into that", field="config")
        config = ESNConfig(**extra["config"])
        n_in = w_out.shape[1] - 1 - config.reservoir_size
        if not config.input_to_readout:
            raise ConfigError("a network without input_to_readout does not keep its input size in its state dict: "
                              "build it with ESN.from_config and load it into that", field="input_to_readout")
        net = cls.from_config(n_in, w_out.shape[0], config, **{"dtype": w_out.dtype, **kw})
        net.load_state_dict(state_dict)
        return net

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
        n = self.reservoir_size
        rates = np.full(n, self.leak_rate)
        fast = int(round(self.fast_units * n))
        if fast:                                                           # its own stream: W, W_in, b as without
            rates[np.random.default_rng([self.seed, FAST_UNITS_STREAM]).permutation(n)[:fast]] = 1.0
        self._leak_rates = rates                                           # float64, as the compiled loops take it
        self.leak_units.copy_(torch.from_numpy(rates))

    @property
    def leak(self) -> float | torch.Tensor:
        """The leak rate of the update: ``leak_rate`` where every unit has it, else ``leak_units (N_r,)``
        (``fast_units`` of them at 1)."""
        return self.leak_units if self.fast_units and self.reservoir_size else self.leak_rate

    def extra_repr(self) -> str:
        return f"input_size={self.input_size}, output_size={self.output_size}, " + ", ".join(
            f"{k}={v!r}" for k, v in self.config().as_dict().items())

    def config(self) -> ESNConfig:
        """The settings that rebuild this network (with the same seed); ``ridge`` as chosen by a fit."""
        return ESNConfig(**{f.name: getattr(self, f.name) for f in fields(ESNConfig)})

    def get_extra_state(self) -> dict:
        """What a state dict keeps beside the buffers: the settings (:meth:`config`), so that
        loading it into a network that steps otherwise is refused (:meth:`set_extra_state`)."""
        return {"config": self.config().as_dict()}

    def set_extra_state(self, state) -> None:
        """Check a state dict's settings against this network's: one that steps otherwise (another
        leak rate, share of fast units and their seed, activation or start) raises
        :class:`~esn_torch.ConfigError` naming each; the settings of the weights' draw and the ridge a
        fit chose are taken over (the sizes are checked by the buffers' shapes)."""
        saved = state.get("config", {}) if isinstance(state, dict) else {}
        mine = self.config().as_dict()
        names = STEPPING_SETTINGS + (("seed",) if mine["fast_units"] else ())
        differ = [f"{k} {saved[k]!r} saved, {mine[k]!r} here" for k in names if k in saved and saved[k] != mine[k]]
        if differ:
            raise ConfigError(f"the state dict is of a network with other settings ({'; '.join(differ)}): build "
                              "the network with the saved ones (ESN.from_config) before loading it", field=names[0])
        for k in TAKEN_SETTINGS:
            if k in saved:
                setattr(self, k, type(mine[k])(saved[k]))

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                              error_msgs) -> None:
        extra = state_dict.get(prefix + EXTRA_STATE_KEY)                   # the sizes named, before torch's
        saved = extra.get("config", {}) if isinstance(extra, dict) else {}  # "size mismatch for cols"
        mine = self.config().as_dict()
        differ = [f"{k} {saved[k]!r} saved, {mine[k]!r} here" for k in SIZE_SETTINGS if k in saved and saved[k] != mine[k]]
        w_out = state_dict.get(prefix + "w_out")
        if not differ and isinstance(w_out, torch.Tensor) and w_out.shape != self.w_out.shape:
            differ.append(f"a readout (outputs, features) of {tuple(w_out.shape)} saved, {tuple(self.w_out.shape)} here")
        if differ:
            raise ConfigError(f"the state dict is of a network of other sizes ({'; '.join(differ)}): build the network "
                              "with the saved settings (ESN.from_config) before loading it", field="reservoir_size")
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                                      error_msgs)
        key = prefix + EXTRA_STATE_KEY                                     # a state dict saved without the
        if key not in state_dict and key in missing_keys:                  # settings (older) loads as before
            missing_keys.remove(key)

    def measured_spectral_radius(self) -> float:
        """Spectral radius of the stored ``W``, recomputed from the buffers."""
        return spectral_radius(self.cols, self.vals, self.reservoir_size) if self.reservoir_size else 0.0

    def set_input_normalisation(self, center: torch.Tensor, scale: torch.Tensor) -> None:
        """Inputs are fed as ``(z - center) / scale``, ``center, scale (n_in,)``; each ``scale`` at
        least ``1e-6 max(1, |center|)`` (:func:`~esn_torch.validate.set_input_normalisation`)."""
        set_input_normalisation(self, center, scale)

    def set_input_normalisation_from(self, Z: torch.Tensor, names=None) -> list[int]:
        """Normalise by the data ``Z (..., n_in)``: its mean and standard deviation, an input that did
        not move in them held at scale ``max(1, |center|)`` with a warning (naming it by ``names``,
        one per input, where given); returns those inputs."""
        return set_input_normalisation_from(self, Z, names)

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

    def input_term_into(self, zn: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        """``out <- W_in zn + b`` for normalised inputs ``zn (..., n_in)`` into ``out (..., N_r)`` (contiguous)."""
        return torch.addmm(self.bias, zn.reshape(-1, self.input_size), self.w_in.T, out=out.view(-1, self.reservoir_size))

    def recurrent(self, state: torch.Tensor) -> torch.Tensor:
        """``W s``: ``(..., N_r) -> (..., N_r)``; ``cols``/``vals`` are ``(degree, N_r)``."""
        # gathered from 2-d: torch's index_select on more dimensions is several times slower
        src = state.reshape(math.prod(state.shape[:-1]), state.shape[-1]).index_select(-1, self.cols.flatten())
        src = src.view(*state.shape[:-1], *self.cols.shape)                 # (..., d, N_r)
        return (src * self.vals).sum(-2)                                     # (..., N_r)

    def update(self, state: torch.Tensor, inp: torch.Tensor) -> torch.Tensor:
        """``lerp(s, f(W s + inp), a)`` for input terms ``inp (..., N_r)``. Pure, differentiable."""
        return torch.lerp(state, self.act.f(self.recurrent(state) + inp), self.leak)

    def step(self, z: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """One leaky update: ``(..., n_in), (..., N_r) -> (..., N_r)``. Pure; no checks (hot path)."""
        return self.update(state, self.input_term(z))

    def _as_batched(self, z: torch.Tensor, name: str = "z") -> tuple[torch.Tensor, bool]:
        check_tensor(name, z, last=self.input_size, ndims=(2, 3))
        if z.dtype != self.vals.dtype or z.device != self.vals.device:
            raise ShapeError(
                f"{name} has dtype {z.dtype} on {z.device}, the network {self.vals.dtype} on {self.vals.device}: "
                f"convert it with .to(dtype={self.vals.dtype}, device='{self.vals.device}'), or build the network "
                f"with dtype={z.dtype}"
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
        if self.start == Start.ZERO:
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

    def fit_features(self, inputs, targets, **kw) -> None:
        """Nothing: the reservoir is fixed, only the readout is fitted (:meth:`fit`)."""

    @torch.no_grad()
    def predict_sequence(self, z: torch.Tensor, start: torch.Tensor | None = None) -> torch.Tensor:
        """One-step predictions ``(T, n_out)`` along ``z (T, n_in)``, from the state a warm start settles in
        under ``start (n_in,)`` (default: :meth:`initial_state` of the first input)."""
        return self(z, None if start is None else self.initial_state(z=start))[0]

    def forward(self, z: torch.Tensor, state: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Run the reservoir over ``z`` and read out; returns ``(y, last_state)``.

        Without autograd on the CPU the states are read out on the way and never kept, in one
        compiled call (:func:`esn_torch.kernels.drive_read`): no ``(T, N_r)`` array is formed.
        """
        if self.reservoir_size and not torch.is_grad_enabled() and self._compiled(self.vals):
            zb, unbatched = self._as_batched(z)
            s0 = self._start_state(state, zb[0], unbatched)
            y, last = self._read_compiled(zb, s0)
            return (y[:, 0], last[0]) if unbatched else (y, last)
        states = self.run_reservoir(z, state)
        y = self.readout(self.features(states, z))
        return y, states[-1]

    def _read_compiled(self, zb: torch.Tensor, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(y (T, B, n_out), last_state (B, N_r))`` for ``zb (T, B, n_in)`` from ``s (B, N_r)`` by
        :func:`esn_torch.kernels.drive_read`: no torch operation between the steps, so none of torch's
        worker threads runs beside the loop."""
        T, B, m = zb.shape
        w_z = self.readout_input
        w_z = zb.new_zeros(self.output_size, m) if w_z is None else w_z      # on z~, not z
        y, last = zb.new_empty(T, B, self.output_size), s.new_empty(B, self.reservoir_size)
        kernels.drive_read(self.cols.numpy(), self.vals.numpy(), self.w_in, self.bias, self.normalise(zb).contiguous(),
                           s.contiguous(), self._leak_rates, self.act.name, self.readout_state, w_z, self.readout_bias,
                           y, last)
        return y, last


__all__ = ["DEFAULT_RIDGES", "ESN", "STATISTICS_CHUNK", "WARMUP_CHECK_EVERY", "WARMUP_MAX_STEPS", "WARMUP_TOL",
           "fold_layout"]
