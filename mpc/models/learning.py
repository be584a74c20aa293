"""Online learning of a residual model's readout from measured transitions, shared by the residual models."""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
import torch

from ..arrays import as_array, on_host
from ..errors import ConfigError, ShapeError
from ..smoothing import GAIN_PRIOR, LaggedSmoother, per_state_std
from . import kernels
from .linear import LinearModel
from .trust import CheckedTrust, OneStepTrust, Trust


@dataclass
class ModelStats:
    """A residual model's counters over a run (``metrics.json`` keeps them under each controller):
    ``skipped_observations``, transitions not learned from (a non-finite part); ``held_states``,
    steps whose live context was held (a non-finite state or input); ``input_gains_kept``, entries
    ``B_k[i, j]`` of the linearisations' input gains that the floor raised to its share of the
    nominal model's (each linearisation has ``N n_x n_u`` of them, and a step with SQP iterations
    linearises more than once: a 120-step run of a cart-pole, ``N = 30``, ``n_x = 4``, counted
    17,499); ``trust_overrides``, steps whose trust weights a check replaced
    (:class:`~mpc.models.trust.CheckedTrust`: a hybrid planned with one shared weight)."""

    skipped_observations: int = 0
    held_states: int = 0
    input_gains_kept: int = 0
    trust_overrides: int = 0


@dataclass
class Expected:
    """What :meth:`LearnsResidual.expect` prepared for the next :meth:`~LearnsResidual.observe`:
    the transition's ``x, u``, whether both are finite, ``f_nom(x, u)`` (the target's base) and,
    for a trust rule, the live context ``context`` before the transition, the residual
    ``predicted`` a priori and the RLS ``leverage`` ``phi' P phi`` (``None`` without RLS), and whether
    that residual was finite (``finite_features``: the features a model of a user's own forms may not be;
    the transition is then not learned from, nor judged by the trust)."""

    x: torch.Tensor
    u: torch.Tensor
    ok: bool
    nominal_next: torch.Tensor | None
    context: torch.Tensor | None = None
    predicted: torch.Tensor | None = None
    leverage: torch.Tensor | None = None
    finite_features: bool = True
    #: the compiled update's arguments (gathered by ``LearnsResidual.expect``): views of this model's
    #: arrays, so a copy of the model (a deep copy, a pickle) drops them and takes the reference path once
    fast: tuple | None = None

    def __getstate__(self) -> dict:
        return {**self.__dict__, "fast": None}


def _matrix(name: str, M, dtype: torch.dtype) -> torch.Tensor:
    """``M`` (a tensor, an array or nested lists) as a 2-D tensor of ``dtype``; :class:`ShapeError` otherwise."""
    try:
        t = torch.as_tensor(np.asarray(M, dtype=float) if not isinstance(M, torch.Tensor) else M).to(dtype)
    except (TypeError, ValueError, RuntimeError):
        raise ShapeError(f"{name} must be a matrix (a torch.Tensor or a numpy array), got {type(M).__name__}") from None
    if t.dim() != 2:
        raise ShapeError(f"{name} must be a matrix (2-D), got shape {tuple(t.shape)}")
    return t


class SmoothedFeed:
    """The transitions a learner takes with smoothed targets (:meth:`LearnsResidual.learn_from_smoothed`):
    a :class:`~mpc.smoothing.LaggedSmoother`, the live features and inputs of the transitions whose
    targets are not smoothed yet (``smoother.lag`` steps of them), the last smoothed state, and the
    transitions ready to be learned (at the next :meth:`~LearnsResidual.expect`, once the input is out)."""

    def __init__(self, windows, model=None, noise_std=None, gain_prior=GAIN_PRIOR) -> None:
        self.smoother = LaggedSmoother(windows, model, noise_std, gain_prior)
        self.ready: list = []                                             # (phi_j, target_j) not yet learned
        self.start()

    def start(self, waiting: bool = False) -> None:
        """A new record from the next measurement; ``waiting``: from the next finite one (after a
        non-finite one)."""
        self.waiting = waiting
        self.smoother.reset()
        self.pending: deque = deque()                                     # (phi_j, u_j), oldest first
        self.previous: torch.Tensor | None = None


class LearnsResidual:
    """``expect`` / ``observe`` for a model ``x_next = f_nom(x, u) + B_n d(...)`` whose readout ``w_out``
    a ``learner`` (an :class:`~esn_torch.RLS`, or ``None``) updates from measured transitions.

    A subclass sets its parts by ``_set_residual`` and ``stats`` (a :class:`ModelStats`), and defines
    :meth:`advance`, which takes the applied input into the live context and returns the
    features the readout sees for this transition. A non-finite measurement never reaches the
    live context or the learner: the context is held (``stats.held_states``) or the update
    skipped (``stats.skipped_observations``).

    **Learning from smoothed targets.** After :meth:`learn_from_smoothed` the learner takes each
    transition ``lag`` steps late (its update at the :meth:`expect` after the measurement that
    completed it): its features as the readout saw them live, and its target from the smoothed
    measurements, so that the target no longer carries the sensor noise of the
    regressors, whose correlation biases what it learns (:mod:`mpc.smoothing`); the trust rule still
    judges the live transition.

    **Trust.** With a ``trust`` rule (:mod:`mpc.models.trust`) the model plans with
    ``B_n diag(tau)`` in place of ``B_n`` (``B_n_full`` keeps the full one): every measured
    transition updates ``tau (n_d,)`` from how well the residual predicts, while the learner
    keeps fitting the whole residual. Without one ``tau`` is 1 throughout.
    """

    def _set_residual(self, nominal, B_n: torch.Tensor, B_z: torch.Tensor, residual_bound, learner, *, n_in: int,
                      n_out: int, n_features: int, dtype: torch.dtype, trust: Trust | None = None) -> None:
        """Check and set ``nominal``, ``n_x``, ``n_u``, ``B_n (n_x, n_out)``, ``B_z (n_in, n_x + n_u)``,
        ``B_n_pinv``, the guard's ``residual_bound`` ``(n_out,)`` (> 0, or ``None``) and a ``learner``
        of ``n_features`` features (or ``None``) and a ``trust`` rule (or ``None``), all in ``dtype``."""
        if not isinstance(nominal, LinearModel):
            raise ConfigError(f"the nominal model must be a mpc.models.LinearModel (x+ = A x + B u + c; "
                              f"mpc.models.linearize_at makes one of a model of your own), got {type(nominal).__name__}",
                              field="nominal")
        if nominal.A.dtype != dtype:
            raise ShapeError(f"the nominal model is {nominal.A.dtype}, the residual {dtype}: build both in one dtype "
                             f"(ESN(..., dtype={nominal.A.dtype}))")
        self.nominal = nominal
        self.n_x, self.n_u = nominal.n_x, nominal.n_u
        self.B_n, self.B_z = (_matrix(name, M, dtype) for name, M in (("B_n", B_n), ("B_z", B_z)))
        if self.B_n.shape != (self.n_x, n_out):
            raise ShapeError(f"B_n must be ({self.n_x}, {n_out}): the nominal model's {self.n_x} states by the "
                             f"residual's {n_out} outputs, got {tuple(B_n.shape)}")
        if self.B_z.shape != (n_in, self.n_x + self.n_u):
            raise ShapeError(f"B_z must be ({n_in}, {self.n_x + self.n_u}), got {tuple(B_z.shape)}")
        rank = int(torch.linalg.matrix_rank(self.B_n)) if self.B_n.numel() else 0
        if rank < n_out:
            raise ShapeError(f"B_n must have independent columns (rank {n_out}, each a direction the residual "
                             f"enters by), got rank {rank}")
        self.B_n_full = self.B_n
        self.B_n_pinv = torch.linalg.pinv(self.B_n)
        if residual_bound is not None:
            residual_bound = torch.as_tensor(residual_bound, dtype=dtype).reshape(-1)
            if residual_bound.shape != (n_out,) or not bool((residual_bound > 0).all()):
                raise ConfigError(f"residual_bound must be ({n_out},) and > 0, got {residual_bound.tolist()}",
                                  field="residual_bound")
        self.residual_bound = residual_bound
        if learner is not None and learner.n_features != n_features:
            raise ShapeError(f"learner has {learner.n_features} features, the residual {n_features}")
        P = getattr(learner, "P", None)
        if isinstance(P, torch.Tensor) and P.dtype != dtype:               # an RLS made without dtype=
            raise ShapeError(f"the learner's covariance P is {P.dtype}, the readout {dtype}: make it with "
                             f"dtype={dtype} (esn_torch.RLS(n_features, ..., dtype=...))")
        self.learner = learner
        if trust is not None and not isinstance(trust, Trust):
            raise ConfigError(f"trust must be a mpc.models.trust.Trust or None, got {type(trust).__name__}",
                              field="trust")
        self.trust = trust
        self.feed: SmoothedFeed | None = None
        self._start_run()

    @property
    def _learns_live(self) -> bool:
        """Whether the learner takes each transition as measured (it has no smoothed feed)."""
        return self.learner is not None and self.feed is None

    def learn_from_smoothed(self, windows, model=None, noise_std=None, gain_prior=GAIN_PRIOR) -> None:
        """Let the learner learn with targets from the measurements smoothed by ``windows`` (one per
        state), ``model`` (``(A, B)`` or ``None``), the sensor noise ``noise_std`` and ``gain_prior``,
        as :class:`~mpc.smoothing.LaggedSmoother` takes them (give the ``noise_std`` and ``gain_prior``
        the record was smoothed with, so that online and offline smoothing agree); ``windows=None``:
        as measured again."""
        if windows is not None and self.learner is None:
            raise ConfigError("learning from smoothed measurements needs a learner (online learning)", field="online")
        if windows is not None and len(windows) != self.n_x:
            raise ShapeError(f"windows must be one per state ({self.n_x}), got {list(windows)}")
        self.feed = None if windows is None else SmoothedFeed(windows, model, noise_std, gain_prior)
        self._start_run()

    def expect_noise(self, sensor_std=None, process_std=None, at=None) -> None:
        """Tell the trust rule the noise on what the model learns from, for the runs started after it
        (:meth:`~mpc.models.CompensatedModel.reset`): the sensors' ``sensor_std`` and the plant's
        ``process_std`` (a number, or one std per state, each; ``None``: none). The measured residual
        ``y = pinv(B_n) (x_next - f_nom(x, u))`` then carries the noise ``pinv(B_n) (n' - A n + w)``,
        of variance ``diag(pinv(B_n) (S + A S A' + W) pinv(B_n)')`` with ``S = diag(sensor_std^2)``,
        ``W = diag(process_std^2)`` and ``A`` the nominal model's state Jacobian (its ``A``, or at
        ``at = (x, u)`` where it is not linear; the identity where neither is known), which the
        one-step trust weighs its evidence against (:mod:`mpc.models.trust`)."""
        if self.trust is None:
            return
        if sensor_std is None and process_std is None:
            self.trust.expect_noise(None)
            return
        dt = self.B_n_pinv.dtype
        S, W = (torch.diag(torch.as_tensor(per_state_std(v, self.n_x, name), dtype=dt) ** 2)
                for name, v in (("sensor_std", sensor_std), ("process_std", process_std)))
        A = getattr(self.nominal, "A", None)
        if not isinstance(A, torch.Tensor) and at is not None:
            x, u = (torch.as_tensor(np.asarray(v, dtype=float), dtype=dt).reshape(1, -1) for v in at)
            with torch.enable_grad():
                A = self.nominal.stage_jacobians(x, u, None)[0][0]
        A = torch.eye(self.n_x, dtype=dt) if not isinstance(A, torch.Tensor) else A.detach().to(dt)
        P = self.B_n_pinv
        self.trust.expect_noise(torch.diagonal(P @ (S + A @ S @ A.T + W) @ P.T).numpy().copy())

    def _learn_smoothed(self, ok: bool, x, u, x_next) -> None:
        """Push the measured ``x_next`` into the feed and learn from every transition it completes: the
        live features of transition ``j`` (what the readout saw then) against the target of the smoothed
        states, ``pinv(B_n) (s_{j+1} - f_nom(s_j, u_j))``."""
        f = self.feed
        if not ok or not bool(torch.isfinite(x_next).all()):
            f.start(waiting=True)                                          # a new record after the gap
            return
        smoothed = []                                                      # (j, s_j): with lag 0 every push gives one
        if f.waiting:
            f.start()
            smoothed += f.smoother.push(as_array(x_next))
        else:
            if f.smoother.n == 0:
                smoothed += f.smoother.push(as_array(x))
            smoothed += f.smoother.push(as_array(x_next), as_array(u))
        dtype = self._readout().dtype
        for _, s in smoothed:
            s = torch.from_numpy(s).to(dtype)
            if f.previous is not None:
                phi, u_j = f.pending.popleft()
                f.ready.append((phi, self.target(f.previous, u_j, s)))
            f.previous = s

    def _learn_ready(self) -> None:
        """The RLS updates of the smoothed transitions completed by the last measurement: done here, in
        :meth:`expect`, after the input is out, so that they add nothing to the time from a
        measurement to its input."""
        f = self.feed
        W = self._readout()
        for phi, y in f.ready:
            self.learner.update(W, phi, y)
        f.ready.clear()

    # ---------------------------------------------------------- trust
    def _start_run(self) -> None:
        """``tau = trust.init`` (or 1 without a rule), the planning ``B_n`` from it, and the smoothed feed
        from the live context."""
        tau = None if self.trust is None else self.trust.start(self.B_n_full.shape[1], self.B_n_full.dtype)
        self._set_tau(tau)
        self._expected = None          # a transition expected before the restart is not learned after it
        self._update_s = None          # the last live RLS correction's W += s g' coefficients, this transition
        if self.feed is not None:
            self.feed.start()
            self.feed.ready.clear()

    def _set_tau(self, tau: torch.Tensor | None) -> None:
        """Plan with ``B_n = B_n_full diag(tau)`` (``tau`` ``None``: the full ``B_n``)."""
        self.B_n = self.B_n_full if tau is None else self.B_n_full * tau
        self._tau_planned = tau

    @property
    def trust_weights(self) -> torch.Tensor | None:
        """``tau (n_d,)`` the model plans with now, or ``None`` without a trust rule."""
        return None if self.trust is None else self.trust.tau

    def _planned_residual(self, d: torch.Tensor, scale: torch.Tensor | None) -> torch.Tensor:
        """``g(d) diag(scale) B_n_full^T`` (``scale`` ``(..., n_d)``, default the trust weights)."""
        g = self.guard(d)
        if scale is None:
            return g @ self.B_n.T
        return (g * scale) @ self.B_n_full.T

    @staticmethod
    def _prediction_batch(x0: torch.Tensor, w_out: torch.Tensor | None, scale: torch.Tensor | None):
        """For :meth:`predict`: the leading batch ``(R,)`` of ``R`` readouts ``w_out (R, n_d, F)`` or weights
        ``scale (R, n_d)`` (``()`` for neither), and ``scale`` shaped to broadcast over the starts."""
        batched = w_out if w_out is not None else scale
        lead = () if batched is None else (batched.shape[0],)
        if scale is not None and x0.dim() > 1:
            scale = scale[:, None, :]
        return lead, scale

    def z(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """What the residual sees: ``B_z [x; u]`` ``(..., n_z)``."""
        return torch.cat([x, u], dim=-1) @ self.B_z.T

    def guard(self, d: torch.Tensor) -> torch.Tensor:
        """``b * tanh(d / b)``, or ``d`` when there is no bound."""
        b = self.residual_bound
        return d if b is None else b * torch.tanh(d / b)

    def advance(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    @property
    def learns(self) -> bool:
        return self.learner is not None

    def _readout(self) -> torch.Tensor:
        raise NotImplementedError

    def target(self, x, u, x_next, nominal_next: torch.Tensor | None = None) -> torch.Tensor:
        """What the residual should output: ``pinv(B_n) (x_next - f_nom(x, u))`` (``nominal_next``:
        ``f_nom(x, u)`` when it is known already)."""
        if nominal_next is None:
            nominal_next = self.nominal.stage(x, u)
        return (x_next - nominal_next) @ self.B_n_pinv.T

    @torch.no_grad()
    def expect(self, x, u) -> None:
        """Take the applied input into the live context and prepare the learner's update with the
        features (no measurement needed). A non-finite ``x`` or ``u`` holds the context."""
        if self.feed is not None and self.feed.ready:
            self._learn_ready()
        window = getattr(self.trust, "window", None)
        if window is not None:                                             # a transition the check held: the
            window.flush()                                                 # input is out, its time is free
        ok = bool(torch.isfinite(x).all()) and bool(torch.isfinite(u).all())
        self._expected = e = Expected(x, u, ok, self.nominal.stage(x, u) if ok else None)
        self._update_s = None
        if not ok:
            self.stats.held_states += 1
            return
        s = self._context()
        phi = self.advance(x, u)
        live = self._learns_live                                           # the learner takes this transition
        if live:
            self.learner.prepare(phi, self._readout())
        elif self.feed is not None and not self.feed.waiting:               # ... or takes it smoothed, later
            self.feed.pending.append((phi.clone(), u.clone()))
        if self.trust is not None:                                         # the residual predicted, a priori
            gain = self.learner.gain if live else None
            leverage = None if gain is None else gain[1] - self.learner.forgetting
            predicted = self.guard(phi @ self._readout().T)
            if math.isfinite(float(predicted.sum())):
                e.context, e.predicted, e.leverage = s, predicted, leverage
            else:
                e.finite_features = False
        if e.finite_features:
            e.fast = self._compiled_update(e)

    def observe(self, x, u, x_next) -> None:
        """Complete the learner's update with the measured target (:meth:`expect` first, unless
        done for this ``x, u``). A transition with a non-finite part is not learned from. Runs
        without gradients: in a ``no_grad`` context only where they are on, since it lies between a
        measurement and its input, where :func:`~mpc.run_closed_loop` has them off already."""
        e = self._expected
        if e is not None and e.fast is not None and e.x is x and e.u is u and self.feed is None \
                and not torch.is_grad_enabled():                           # the compiled update, called
            self._expected = None                                          # without the layers below
            if self._observe_compiled(e, x_next):
                return
            self._expected = e                                             # not taken: the whole path
        if torch.is_grad_enabled():
            with torch.no_grad():
                return self._observe(x, u, x_next)
        return self._observe(x, u, x_next)

    def _observe(self, x, u, x_next) -> None:
        e = self._expected
        if e is None or not (e.x is x or torch.equal(e.x, x)) or not (e.u is u or torch.equal(e.u, u)):
            self.expect(x, u)
        e, self._expected = self._expected, None
        self._observe_live(e, x, u, x_next)
        if self.feed is not None:
            self._learn_smoothed(e.ok, x, u, x_next)

    def _observe_live(self, e: Expected, x, u, x_next) -> None:
        if e.ok and e.finite_features and self._observe_compiled(e, x_next):
            return
        ok = e.ok
        live = self._learns_live
        y = self.target(x, u, x_next, e.nominal_next) if ok else None
        if not ok or not e.finite_features or not bool(torch.isfinite(y).all()):
            self.stats.skipped_observations += 1
            if live and ok:
                self.learner.correct(self._readout(), y)                  # counted as skipped there, no change
            return
        if live:
            gain = self.learner.gain                                       # (g, denom) of the prepared step
            err = self.learner.correct(self._readout(), y)
            if gain is not None:
                self._update_s = err.detach().cpu().double().numpy() / gain[1]   # as correct() formed it
        if e.predicted is not None:
            self._take_trust(self.trust.observe(self, x, u, e.context, x_next, e.predicted, y, e.leverage))

    def _compiled_update(self, e: Expected) -> tuple | None:
        """What :meth:`_observe_compiled` hands :func:`mpc.models.kernels.observe_from` besides the measured
        ``x_next``, gathered by :meth:`expect`, before the measurement: ``(W, args, s_out, old, planned,
        held)`` (``args`` the kernel's arguments after ``x_next``, ``W`` the readout tensor whose view they
        hold, ``old`` the weights planned with, ``planned`` the new weights' tensor that the kernel fills,
        ``None`` without a trust rule; ``held`` the learner, trust and rule's weights they were gathered
        from), or ``None`` where the compiled call does not serve: numba missing, not float64 on the
        CPU, an RLS not prepared on its BLAS path, a rule other than the one-step trust (alone or inside
        a checked trust)."""
        learner, trust = (self.learner if self.feed is None else None), self.trust
        rule = trust.inner if type(trust) is CheckedTrust else trust        # the one-step rule it updates
        if not kernels.ENABLED or (learner is None and trust is None) or \
                (rule is not None and type(rule) is not OneStepTrust):
            return None
        pinv = self._host_view(self.B_n_pinv)
        if pinv is None or not on_host(e.nominal_next, e.predicted):
            return None
        g = denom = w_phi = W = Wt = None
        if learner is not None:
            step = learner.prepared_step
            Wt = self._readout()
            W = self._host_view(Wt)
            if step is None or W is None or not W.flags.c_contiguous:
                return None
            g, denom, w_phi = step
        shrink, raw, dy, dd, kappa, rho, gain, old, shared = 1.0, None, None, None, None, 0.0, 0.0, None, False
        if rule is not None:
            if rule.leverage and e.leverage is not None:
                shrink = 1.0 + rule.leverage * max(float(e.leverage), 0.0)
            old = rule.tau
            raw, dy, dd, kappa, rho, gain, shared = rule.raw, rule.dy, rule.dd, rule.kappa, rule.rho, rule.gain, rule.shared
        s_out = None if learner is None else np.empty(pinv.shape[0])
        gap = trust.spread if rule is not trust else math.inf                # what the check calls a hybrid
        args, tau_out = kernels.observe_args(
            e.nominal_next.numpy(), pinv, w_phi, g, denom, W, None if trust is None else e.predicted.numpy(), dy, dd,
            kappa, rho, gain, raw, s_out, shrink, shared, None if old is None else old.numpy(), gap)
        return Wt, args, s_out, old, None if old is None else torch.from_numpy(tau_out), (learner, trust, raw)

    def _observe_compiled(self, e: Expected, x_next: torch.Tensor) -> bool:
        """:meth:`observe`'s target, RLS correction and one-step trust in one compiled call
        (:func:`mpc.models.kernels.observe_from` on what :meth:`_compiled_update` gathered before the
        measurement) where it serves: an ``x_next`` on the host, and the readout, learner, trust rule
        and its averages those it was gathered from (not replaced, nor a smoothed feed set, since).
        Returns false, having changed nothing, elsewhere and where the measured residual is not
        finite: the numpy and torch path (the reference) then runs.

        It lies between a measurement and its input, so all it reads but ``x_next`` was gathered by
        :meth:`expect`, and it plans with the new trust weights without forming ``B_n`` again where
        they did not move."""
        fast = e.fast
        if fast is None or not on_host(x_next):
            return False
        Wt, args, s_out, old, planned, (learner, trust, raw) = fast
        if Wt is not None and (self._readout() is not Wt or self.learner is not learner or self.feed is not None):
            return False                                                    # replaced since expect: the whole path
        rule = None if trust is None else trust.inner if type(trust) is CheckedTrust else trust
        if self.trust is not trust or (rule is not None and rule.raw is not raw):
            return False
        code = kernels.observe_from(x_next.numpy(), args)
        if not code:
            return False
        if Wt is not None:
            self.learner.corrected()
            self._update_s = s_out
        if old is None:
            return True
        rule.tau = planned                                                  # the kernel's weights
        if rule is not trust:
            trust.tau = trust.share(trust.checked(self, e.x, e.u, e.context, x_next, planned, hybrid=code & 4 > 0))
        if trust.chosen != "rule":
            self.stats.trust_overrides += 1
        if not (not code & 2 and trust.tau is planned and self._tau_planned is old):
            self._set_tau(trust.tau)
        else:
            self._tau_planned = trust.tau                                  # the same numbers as planned with
        return True

    def _host_view(self, t: torch.Tensor) -> np.ndarray | None:
        """``t.numpy()`` where :func:`~mpc.arrays.on_host` (else ``None``), held per tensor: made again only
        for another tensor, or where the held view no longer lies on the tensor's memory (a copy of
        the model)."""
        views = self.__dict__.setdefault("_host_views", {})
        held = views.get(id(t))
        if held is not None and held[0] is t and held[2] == t.data_ptr() and not t.requires_grad:
            return held[1]
        if not on_host(t):
            return None
        if len(views) > 8:                                                 # replaced tensors: forget them
            views.clear()
        a = t.numpy()
        views[id(t)] = (t, a, a.ctypes.data)
        return a

    def _take_trust(self, tau: torch.Tensor) -> None:
        """Plan with the trust rule's new weights; count a step whose weights a check replaced."""
        if self.trust.chosen != "rule":
            self.stats.trust_overrides += 1
        self._set_tau(tau)

    def _context(self) -> torch.Tensor | None:
        """The live context before a transition (the reservoir state), for the trust's history."""
        return None
