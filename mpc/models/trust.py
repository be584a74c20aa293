r"""How far the model the QP plans with leans on the learned residual: a trust weight per output.

A compensated model plans with

    x_next = f_nom(x, u) + B_n diag(tau) g(d),      tau in [0, 1]^{n_d},

while its learner keeps fitting the whole residual ``g(d)`` (the target does not change).
``tau`` is earned online from what is measured; the nominal model's prediction is free at
every step, so the question each rule answers is "does adding ``tau`` of the residual to
the nominal model predict the plant better than the nominal model alone?":

- :class:`HorizonTrust`: every step, from the measured state ``L <= N``
  steps back (and the reservoir state the measurements drove it to), the model predicts
  those ``L`` steps open loop under the inputs that were applied, once for each ``tau`` of a
  grid (one batched rollout). The errors, projected on the residual's outputs by
  ``pinv(B_n)``, are averaged over the window and exponentially over steps (memory
  ``memory`` steps); ``tau_i`` is the minimiser of output ``i``'s averaged error, refined
  between grid points by a parabola. This is the error MPC plans with: a readout that is
  right one step ahead but wrong in what the inputs do over the horizon loses its trust.
- :class:`OneStepTrust`: ``tau_i`` is ``gain`` times the
  least-squares coefficient of the measured residual ``y_i`` on the predicted one ``d_i``,
  ``beta_i = sum rho^j d_i y_i / sum rho^j d_i^2``, clipped to [0, 1]. ``beta_i`` is the best
  one-step weight, but biased low when the predicted residual carries errors of its own (the
  errors-in-variables attenuation); every weight up to ``2 beta_i`` predicts no worse than the
  nominal model one step ahead, so a ``gain`` in (1, 2) leans a little past ``beta_i``. Under
  noise (:meth:`Trust.expect_noise`) ``beta_i`` is the posterior mean under a prior
  ``beta_i ~ N(1, prior^2)`` taken as one pseudo-transition at the run's start and forgotten
  with the transitions, ``(sum rho^j d_i y_i + rho^n kappa_i) / (sum rho^j d_i^2 + rho^n kappa_i)``
  after ``n`` transitions, with ``kappa_i = v_i / prior^2`` and ``v_i`` the variance that the
  noise alone (of the sensors, or of the plant itself) gives the measured ``y_i``: the first
  noisy transitions of a run no longer drop a residual that the evidence does not condemn,
  and after a few memories the weight rests on the measurements alone (a prior that stayed
  held a small but harmful residual in; docs/benchmarks.md); without noise ``kappa = 0``. With
  ``leverage > 0`` the weight is further divided by ``1 + leverage * phi' P phi``, the
  readout's own covariance at the live features (large where the features leave the data the
  readout was fitted on).

- :class:`CheckedTrust` (the default of the scripts): another rule's weights ``w`` (the one-step
  rule's by default), checked where they make a hybrid: two outputs' weights more than
  ``spread`` (:data:`CHECK_SPREAD`) apart, such as some output's residual dropped (its weight
  below :data:`TRUST_OFF`) while another's is kept in full. Such a model is neither the readout
  nor the nominal model (a readout fitted on all its outputs with part of one removed, beside
  the outputs it feeds), and it can plan far worse than both. Over the same window as
  :class:`HorizonTrust`, in the MPC's state weight ``Q``, ``w`` is compared with one weight
  for every output, its largest and its smallest; ``w`` is kept while its open-loop error is
  within ``1 + tolerance`` of the better of them, and replaced by that one otherwise. The
  window's error cannot judge weights in general: on a reactor, and on the spring-damper
  under measurement noise, a larger shared weight predicted the window better and planned
  worse, and with weights all low a reactor run planned with the smaller one lost most of
  its gain. So only the hybrid, the failure it was built for, is checked (weights within
  ``spread`` of each other are not).

The rules start at ``init``. What they average (``d y`` and ``d^2`` for the one-step rule, the
window's errors for the others) is averaged exponentially over about ``memory`` steps, but the
weights themselves are not smoothed: without noise one transition can take a one-step weight
from 1 to 0. A readout that keeps predicting well keeps ``tau = 1`` and one that makes
predictions worse ends near 0: the compensated model is then the nominal one, never worse than
it for long. An output with no evidence yet (its predicted residual exactly 0 so far) keeps its
own last weight, ``init`` at first, not one that sharing or the leverage made of it. A gap in the
measurements (a skipped transition) starts the window of the open-loop rules afresh.

Shape: ``tau (n_d,)``; :meth:`Trust.observe` takes one measured transition.
"""
from __future__ import annotations

from collections import deque

import numpy as np
import torch

from esn_torch.validate import Mode

from ..arrays import as_array
from ..errors import ConfigError

#: :class:`OneStepTrust`'s default ``gain`` (see the module docstring).
DEFAULT_GAIN = 1.25

#: The scripts' ``leverage`` where the online learner learns from measured transitions: small
#: enough to leave weights alone where the live features lie near the fitted data (``phi' P phi``
#: of 0.02-0.09 along the default readouts' loops), large enough to hold back a readout that
#: interpolates its data, whose loop transitions lie far outside it (the paper's own settings on
#: ``paper``: a median of 215; docs/benchmarks.md, *Never worse than nominal*).
LEVERAGE = 1e-3

#: :class:`OneStepTrust`'s default ``prior``: the width of the prior ``beta ~ N(1, prior^2)`` on its
#: coefficient under sensor noise (the same width as the smoothing's prior on its input gain,
#: :data:`mpc.smoothing.GAIN_PRIOR`).
TRUST_PRIOR = 1.0

#: A weight below this (nearly) drops its output's residual, one above ``1 - TRUST_OFF`` keeps it in
#: full: a step whose every weight is below it planned with about the nominal model, and one with
#: a dropped output beside a kept one, with a hybrid (:class:`CheckedTrust`).
TRUST_OFF = 0.1

#: :class:`CheckedTrust` checks the weights where two outputs' differ by more than this: on a
#: two-link arm written from the README the one-step weights held one position's residual at
#: about 0.6 beside the others' at 1, and the loop from unseen starts cost more than the nominal
#: controller (recovered -0.843, one start -3.7); checked from this spread 0.968 (min 0.891),
#: every other plant measured within 0.005 of checking only a dropped output beside a kept one.
CHECK_SPREAD = 0.3


class TrustRule(Mode):
    """How far the plan leans on the residual (``CompensatedModel(trust=...)``, ``--trust``): by
    :class:`HorizonTrust`, :class:`OneStepTrust`, :class:`BothTrust` or :class:`CheckedTrust`, or
    the full residual always (``"off"``)."""

    HORIZON = "horizon"
    ONE_STEP = "one_step"
    BOTH = "both"
    CHECKED = "checked"
    OFF = "off"


#: The rules that weigh the one-step trust (and so take its ``leverage``).
ONE_STEP_RULES = frozenset({TrustRule.ONE_STEP, TrustRule.BOTH, TrustRule.CHECKED})


#: The trust rules' classes by name.
TRUST_RULES: dict[TrustRule, type] = {}


def _rule(name: TrustRule):
    def deco(cls):
        cls.name = name
        TRUST_RULES[name] = cls
        return cls
    return deco


class Trust:
    """Base of the trust rules: the weights ``tau (n_d,)``, their start ``init`` and the averaging memory.

    Args:
        init: ``tau`` before anything is measured, in [0, 1].
        memory: steps the averages remember (their exponential rate is ``1 - 1 / memory``), >= 1.
    """

    name = "base"
    #: which weights were planned with at the last step: the rule's own (``"rule"``), or what a check
    #: put in their place (:class:`CheckedTrust`)
    chosen = "rule"
    #: whether the rule predicts its window open loop (:class:`Window`), between a measurement and its input
    rolls_out = False

    def __init__(self, *, init: float = 1.0, memory: float = 20.0, shared: bool = False) -> None:
        if not isinstance(shared, bool):
            raise ConfigError(f"trust_shared must be true or false, got {shared!r}", field="trust_shared")
        self.shared = shared
        if isinstance(init, bool) or not isinstance(init, (int, float)) or not 0.0 <= init <= 1.0:
            raise ConfigError(f"trust_init must be a number in [0, 1], got {init!r}", field="trust_init")
        if isinstance(memory, bool) or not isinstance(memory, (int, float)) or not memory >= 1.0 \
                or memory == float("inf"):
            raise ConfigError(f"trust_memory must be a finite number >= 1 (steps), got {memory!r}",
                              field="trust_memory")
        self.init, self.memory = float(init), float(memory)
        self.rho = 1.0 - 1.0 / self.memory
        self.tau: torch.Tensor | None = None

    def extra(self) -> str:
        return f"init={self.init}, memory={self.memory}" + (", shared=True" if self.shared else "")

    def expect_noise(self, variance) -> None:
        """Take ``variance (n_d,)``, the variance that noise alone (of the sensors or of the plant)
        gives each output's measured residual (:meth:`~mpc.models.learning.LearnsResidual.expect_noise`
        forms it), for the runs started after it; ``None``: noise-free. Only the one-step rule uses it (see the module
        docstring); the others pass it on to the one-step rule they hold."""

    def share(self, tau):
        """``tau`` itself, or with ``shared`` every entry its smallest (in place for an array, a new
        tensor otherwise): one weight for every output, so that no output's residual is dropped
        while the outputs it was fitted with, and that it feeds, keep theirs."""
        if not self.shared or len(tau) < 2:
            return tau
        if isinstance(tau, np.ndarray):
            tau[:] = tau.min()
            return tau
        return tau.min().expand(tau.shape).clone()

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.extra()})"

    def start(self, n_d: int, dtype: torch.dtype) -> torch.Tensor:
        """Start a run: ``tau = init`` ``(n_d,)``; forget every average."""
        self.tau = torch.full((n_d,), self.init, dtype=dtype)
        return self.tau

    def observe(self, model, x, u, s, x_next, d, y, leverage) -> torch.Tensor:
        """Take the measured transition ``x -> x_next`` under ``u`` (``s`` the reservoir state before
        it, or ``None``; ``d (n_d,)`` the residual the model predicted for it, ``y (n_d,)`` the
        measured one, ``leverage`` ``phi' P phi`` or ``None``); returns the new ``tau``: the rule's
        :meth:`weights` through :meth:`share`."""
        self.tau = self.share(self.weights(model, x, u, s, x_next, d, y, leverage))
        return self.tau

    def weights(self, model, x, u, s, x_next, d, y, leverage) -> torch.Tensor:
        """The rule itself: ``tau (n_d,)`` after the transition of :meth:`observe` (``self.tau`` is the
        one before it)."""
        raise NotImplementedError


@_rule(TrustRule.ONE_STEP)
class OneStepTrust(Trust):
    """``tau_i`` = the least-squares coefficient of the measured residual on the predicted one (see the
    module docstring), times ``1 / (1 + leverage * phi' P phi)`` when ``leverage > 0``."""

    def __init__(self, *, init: float = 1.0, memory: float = 20.0, leverage: float = 0.0,
                 gain: float = DEFAULT_GAIN, shared: bool = False, prior: float | None = TRUST_PRIOR) -> None:
        super().__init__(init=init, memory=memory, shared=shared)
        if prior is not None and (isinstance(prior, bool) or not isinstance(prior, (int, float))
                                  or not 0.0 < prior < float("inf")):
            raise ConfigError(f"trust_prior must be a finite number > 0 or None, got {prior!r}", field="trust_prior")
        self.prior = None if prior is None else float(prior)
        self.noise_var: np.ndarray | None = None
        if isinstance(gain, bool) or not isinstance(gain, (int, float)) or not 0.0 < gain < float("inf"):
            raise ConfigError(f"trust_gain must be a finite number > 0, got {gain!r}", field="trust_gain")
        self.gain = float(gain)
        if isinstance(leverage, bool) or not isinstance(leverage, (int, float)) or not 0.0 <= leverage < float("inf"):
            raise ConfigError(f"trust_leverage must be a finite number >= 0, got {leverage!r}", field="trust_leverage")
        self.leverage = float(leverage)

    def extra(self) -> str:
        return super().extra() + f", gain={self.gain}, leverage={self.leverage}, prior={self.prior}"

    def expect_noise(self, variance) -> None:
        if variance is None:
            self.noise_var = None
            return
        v = np.array(variance, dtype=float).reshape(-1)
        if not (np.isfinite(v).all() and (v >= 0).all()):
            raise ConfigError(f"the measured residual's noise variance must be finite and >= 0, got {v.tolist()}",
                              field="measurement_noise")
        self.noise_var = v

    def start(self, n_d: int, dtype: torch.dtype) -> torch.Tensor:
        self.dy = np.zeros(n_d)                                             # sum rho^j d y
        self.dd = np.zeros(n_d)                                             # sum rho^j d^2
        v = self.noise_var
        if v is not None and v.shape != (n_d,):
            raise ConfigError(f"the measured residual's noise variance must be one per output ({n_d}), got "
                              f"{v.shape[0]}", field="measurement_noise")
        self.kappa = np.zeros(n_d) if v is None or self.prior is None else v / self.prior ** 2   # the prior's weight,
        # forgotten with the transitions (times rho at each)
        self.raw = np.full(n_d, self.init)                                  # each output's own weight: unshared,
        # before the leverage's division (an output without evidence keeps it)
        return super().start(n_d, dtype)

    def weights(self, model, x, u, s, x_next, d, y, leverage) -> torch.Tensor:
        # vectors of n_d elements: numpy, a fraction of torch's per-call cost
        d, y = as_array(d), as_array(y)
        self.dy *= self.rho
        self.dy += d * y
        self.dd *= self.rho
        self.dd += d * d
        self.kappa *= self.rho                                              # the prior, as old as the run
        dy, dd = self.dy + self.kappa, self.dd + self.kappa                # beta ~ N(1, prior^2)
        seen = dd > 0
        self.raw[seen] = np.clip(self.gain * dy[seen] / dd[seen], 0.0, 1.0)
        tau = self.raw.copy()
        if self.leverage and leverage is not None:                         # phi' P phi, >= 0 but for rounding
            tau /= 1.0 + self.leverage * max(float(leverage), 0.0)
        t = torch.from_numpy(tau)
        return t if t.dtype == self.tau.dtype else t.to(self.tau.dtype)


class Window:
    """The last ``horizon`` measured transitions and open-loop predictions over them.

    :meth:`errors` predicts, from the oldest measured state of the window (and the reservoir
    state the measurements drove it to), the ``L <= horizon`` steps since under the inputs that
    were applied, once for each row of ``scale (G, n_d)`` (one batched rollout), and returns the
    predictions' errors against what was measured, ``(G, L, n_x)``.
    """

    def __init__(self, horizon: int) -> None:
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise ConfigError(f"the trust window must be an int >= 1, got {horizon!r}", field="horizon")
        self.horizon = horizon
        self.clear()

    def clear(self) -> None:
        self.hist: deque = deque(maxlen=self.horizon)                       # (x, u, s, x_next)
        self.pending: tuple | None = None                                   # pushed later, see push

    def push(self, x, u, s, x_next, later: bool = False) -> None:
        """Take a transition; one that does not start where the last ended (a gap: transitions
        skipped for a non-finite measurement) starts the window afresh. ``later``: hold it until the
        next :meth:`flush`, push or :meth:`errors` (the same window then; :meth:`flush` can run where
        time does not count, after the input is out)."""
        if self.pending is not None:
            self.flush()
        if later:
            self.pending = (x, u, s, x_next)
            return
        hist = self.hist
        if hist:
            last = hist[-1][3]
            if last is not x and not torch.equal(last, x):
                hist.clear()
        hist.append((x, u, s, x_next))

    def flush(self) -> None:
        """Push the transition held by ``push(..., later=True)``, if one is."""
        held, self.pending = self.pending, None
        if held is not None:
            self.push(*held)

    def errors(self, model, scale: torch.Tensor) -> torch.Tensor:
        self.flush()
        x0, _, s0, _ = self.hist[0]
        U = torch.stack([h[1] for h in self.hist])[None]                     # (1, L, n_u)
        X = torch.stack([h[3] for h in self.hist])                           # (L, n_x) measured
        pred = model.predict(x0[None], U, None if s0 is None else s0[None], scale=scale)[:, 0, 1:]   # (G, L, n_x)
        return pred - X


@_rule(TrustRule.HORIZON)
class HorizonTrust(Trust):
    """``tau_i`` = the minimiser over a grid of output ``i``'s averaged open-loop error over the last
    ``horizon`` measured steps (see the module docstring).

    Args:
        horizon: the window ``N`` (steps predicted open loop), the MPC's horizon by default.
        grid: grid points of ``tau`` in [0, 1] (>= 3), evenly spaced.
    """

    rolls_out = True

    def __init__(self, *, init: float = 1.0, memory: float = 20.0, horizon: int = 20, grid: int = 11,
                 shared: bool = False) -> None:
        super().__init__(init=init, memory=memory, shared=shared)
        self.window = Window(horizon)
        if isinstance(grid, bool) or not isinstance(grid, int) or grid < 3:
            raise ConfigError(f"trust_grid must be an int >= 3, got {grid!r}", field="trust_grid")
        self.grid = grid

    def extra(self) -> str:
        return super().extra() + f", horizon={self.window.horizon}, grid={self.grid}"

    def start(self, n_d: int, dtype: torch.dtype) -> torch.Tensor:
        self.taus = torch.linspace(0.0, 1.0, self.grid, dtype=dtype)        # (G,)
        self.err = torch.zeros(self.grid, n_d, dtype=dtype)                 # averaged errors (G, n_d)
        self.seen = 0
        self.window.clear()
        return super().start(n_d, dtype)

    def weights(self, model, x, u, s, x_next, d, y, leverage) -> torch.Tensor:
        self.window.push(x, u, s, x_next)
        scale = self.taus[:, None].expand(self.grid, self.tau.shape[0])      # (G, n_d)
        e = self.window.errors(model, scale) @ model.B_n_pinv.T              # (G, L, n_d)
        e2 = (e * e).mean(1)                                                 # (G, n_d)
        if not bool(torch.isfinite(e2).all()):
            return self.tau
        self.err.mul_(self.rho).add_(e2)
        self.seen += 1
        return _argmin_on_grid(self.taus, self.err)


@_rule(TrustRule.BOTH)
class BothTrust(Trust):
    """``tau_i`` = the smaller of :class:`OneStepTrust`'s and :class:`HorizonTrust`'s weights: the residual
    leans only as far as it predicts both one step and the horizon ahead. One rule alone misses a
    readout that is right one step ahead and wrong in what the inputs do over the horizon
    (``one_step``), or one that the open loop over the window forgives (``horizon``).

    Args: those of the two rules (``init`` and ``memory`` are shared).
    """

    rolls_out = True

    def __init__(self, *, init: float = 1.0, memory: float = 20.0, horizon: int = 20, grid: int = 11,
                 leverage: float = 0.0, gain: float = DEFAULT_GAIN, shared: bool = False,
                 prior: float | None = TRUST_PRIOR) -> None:
        super().__init__(init=init, memory=memory, shared=shared)
        self.one_step = OneStepTrust(init=init, memory=memory, leverage=leverage, gain=gain, prior=prior)
        self.over_horizon = HorizonTrust(init=init, memory=memory, horizon=horizon, grid=grid)

    def extra(self) -> str:
        return f"{self.one_step.extra()}, horizon={self.over_horizon.window.horizon}, grid={self.over_horizon.grid}"

    def expect_noise(self, variance) -> None:
        self.one_step.expect_noise(variance)

    def start(self, n_d: int, dtype: torch.dtype) -> torch.Tensor:
        self.one_step.start(n_d, dtype)
        self.over_horizon.start(n_d, dtype)
        return super().start(n_d, dtype)

    def weights(self, model, x, u, s, x_next, d, y, leverage) -> torch.Tensor:
        a = self.one_step.observe(model, x, u, s, x_next, d, y, leverage)
        b = self.over_horizon.observe(model, x, u, s, x_next, d, y, leverage)
        return torch.minimum(a.to(self.tau.dtype), b.to(self.tau.dtype))


@_rule(TrustRule.CHECKED)
class CheckedTrust(Trust):
    """Another rule's weights ``w`` (the one-step rule's by default), checked where two outputs'
    weights differ by more than ``spread`` (a hybrid, such as an output's residual dropped beside
    another's kept), against one weight for every output, ``w``'s largest or smallest, over the
    last ``horizon`` measured steps (see the module docstring).

    At such a step each of ``w``, ``max(w) 1`` and ``min(w) 1`` predicts the window open loop under
    the applied inputs (:class:`Window`, one batched rollout of three) and scores its mean error
    ``e' Q e``, averaged exponentially over those steps (the inner rule's ``memory``; each step's
    candidates are scored as proposed); ``w`` is kept while ``J(w) <= (1 + tolerance) J_ref``, the
    better shared weight's, and that weight is planned with otherwise. At any other step ``w`` is
    planned with as it is, and nothing runs.

    The rollouts lie between a measurement and its input, one compiled call where it serves
    (:meth:`~mpc.models.CompensatedModel.predict`): 0.2-0.5 ms at 200 units on a 2-core machine,
    against 4.4-10 ms for the torch loop (docs/benchmarks.md). Checked a step later, once the input was applied, the
    decision came one step late, and on a four-tank plant that one step of a hybrid plan cost a
    start 0.18 of its recovered fraction.

    Args:
        inner: the rule whose weights are checked (its ``shared`` applies before the check, this
            rule's after it).
        horizon: the window, the MPC's horizon by default.
        weight: ``Q (n_x, n_x)``, symmetric positive semidefinite, the MPC's state weight (identity
            when ``None``).
        tolerance: how much worse than the better shared weight ``w`` may predict and be kept, >= 0.
        spread: the largest difference between two outputs' weights that is planned with unchecked,
            in [0, 1).
    """

    rolls_out = True

    def __init__(self, inner: Trust | None = None, *, horizon: int = 20, weight=None, tolerance: float = 0.1,
                 spread: float = CHECK_SPREAD, shared: bool = False) -> None:
        inner = OneStepTrust() if inner is None else inner
        if not isinstance(inner, Trust) or isinstance(inner, CheckedTrust):
            raise ConfigError(f"a checked trust checks another rule (a Trust), got {inner!r}", field="trust")
        super().__init__(init=inner.init, memory=inner.memory, shared=shared)
        if isinstance(tolerance, bool) or not isinstance(tolerance, (int, float)) or not 0.0 <= tolerance < float("inf"):
            raise ConfigError(f"trust_tolerance must be a finite number >= 0, got {tolerance!r}",
                              field="trust_tolerance")
        if isinstance(spread, bool) or not isinstance(spread, (int, float)) or not 0.0 <= spread < 1.0:
            raise ConfigError(f"the checked trust's spread must be a number in [0, 1), got {spread!r}", field="trust")
        self.inner, self.tolerance, self.window = inner, float(tolerance), Window(horizon)
        self.spread = float(spread)
        self.weight = None if weight is None else torch.as_tensor(np.asarray(weight, dtype=float))
        if self.weight is not None and (self.weight.ndim != 2 or self.weight.shape[0] != self.weight.shape[1]
                                        or not bool(torch.isfinite(self.weight).all())):
            raise ConfigError(f"the checked trust's weight must be a finite square matrix (Q), got shape "
                              f"{tuple(self.weight.shape)}", field="trust")
        self.chosen = "rule"                                                 # or "highest", "lowest"

    def extra(self) -> str:
        return f"{self.inner!r}, horizon={self.window.horizon}, tolerance={self.tolerance}, spread={self.spread}" + \
            (", shared=True" if self.shared else "")

    def expect_noise(self, variance) -> None:
        self.inner.expect_noise(variance)

    def start(self, n_d: int, dtype: torch.dtype) -> torch.Tensor:
        self.inner.start(n_d, dtype)
        self.window.clear()
        self.err = torch.zeros(3, dtype=dtype)                               # averaged J of the candidates
        self.chosen = "rule"
        return super().start(n_d, dtype)

    def weights(self, model, x, u, s, x_next, d, y, leverage) -> torch.Tensor:
        return self.checked(model, x, u, s, x_next, self.inner.observe(model, x, u, s, x_next, d, y, leverage))

    def checked(self, model, x, u, s, x_next, w: torch.Tensor, hybrid: bool | None = None) -> torch.Tensor:
        """Take the transition into the window and check the inner rule's new weights ``w`` on it
        (``hybrid``: whether ``max(w) - min(w) > spread``, where the caller knows); returns ``w``, or one
        weight for every output, its largest or smallest (:attr:`chosen`)."""
        w = w if w.dtype == self.tau.dtype else w.to(self.tau.dtype)
        a = None if hybrid is not None else as_array(w).tolist()           # n_d numbers: Python's reductions
        if hybrid is None:
            hybrid = max(a) - min(a) > self.spread
        self.window.push(x, u, s, x_next, later=not hybrid)                 # read only for a hybrid's check
        if not hybrid:                                                       # outputs weighed alike
            self.chosen = "rule"
            return w
        self._decide(model, w)
        if self.chosen == "rule":
            return w
        a = as_array(w).tolist() if a is None else a
        return torch.full_like(w, max(a) if self.chosen == "highest" else min(a))

    def _decide(self, model, w: torch.Tensor) -> None:
        scale = torch.stack([w, w.max().expand_as(w), w.min().expand_as(w)])   # (3, n_d)
        e = self.window.errors(model, scale)                                 # (3, L, n_x)
        Q = torch.eye(e.shape[-1], dtype=e.dtype) if self.weight is None else self.weight.to(e.dtype)
        J = torch.einsum("gli,ij,glj->g", e, Q, e) / e.shape[1]             # (3,)
        if not bool(torch.isfinite(J).all()):
            return
        J = self.err.mul_(self.rho).add_(J)                                  # averaged over steps
        ref = 1 + int(J[2] < J[1])                                          # the better shared weight
        self.chosen = "rule" if J[0] <= (1.0 + self.tolerance) * J[ref] else ("highest", "lowest")[ref - 1]


def _argmin_on_grid(taus: torch.Tensor, err: torch.Tensor) -> torch.Tensor:
    """Per column of ``err (G, n)``, the minimiser over the evenly spaced ``taus (G,)``, refined by the
    parabola through the best point and its neighbours (clipped to the grid's ends)."""
    G = taus.shape[0]
    j = err.argmin(0)                                                        # (n,)
    jc = j.clamp(1, G - 2)
    cols = torch.arange(err.shape[1])
    lo, mid, hi = err[jc - 1, cols], err[jc, cols], err[jc + 1, cols]
    curv = lo - 2 * mid + hi
    h = taus[1] - taus[0]
    shift = 0.5 * (lo - hi) / curv.clamp_min(torch.finfo(err.dtype).tiny)
    t = torch.where(curv > 0, taus[jc] + h * shift.clamp(-1.0, 1.0), taus[j])
    return torch.minimum(torch.maximum(t, taus[j] - h), taus[j] + h).clamp(0.0, 1.0)


def make_trust(rule, *, init: float = 1.0, memory: float = 20.0, horizon: int = 20, leverage: float = 0.0,
               gain: float = DEFAULT_GAIN, grid: int = 11, shared: bool = False, weight=None,
               tolerance: float = 0.1, prior: float | None = TRUST_PRIOR) -> Trust | None:
    """A trust rule by name (``"horizon"``, ``"one_step"``, ``"both"``, ``"checked"``: the one-step rule
    checked in the state weight ``weight``; ``"off"`` or ``None``: none), or ``rule`` itself when it is
    a :class:`Trust` already."""
    if rule is None or isinstance(rule, Trust):
        return rule
    rule = TrustRule.parse("trust", rule)
    if rule == TrustRule.OFF:
        return None
    if rule == TrustRule.HORIZON:
        return HorizonTrust(init=init, memory=memory, horizon=horizon, grid=grid, shared=shared)
    if rule == TrustRule.CHECKED:
        return CheckedTrust(OneStepTrust(init=init, memory=memory, leverage=leverage, gain=gain, shared=shared,
                                         prior=prior),
                            horizon=horizon, weight=weight, tolerance=tolerance)
    if rule == TrustRule.BOTH:
        return BothTrust(init=init, memory=memory, horizon=horizon, grid=grid, leverage=leverage, gain=gain,
                         shared=shared, prior=prior)
    return OneStepTrust(init=init, memory=memory, leverage=leverage, gain=gain, shared=shared, prior=prior)
