"""The closed loop: controller, true plant, and the model's online learning.

A run starts with ``controller.reset()`` and ``controller.model.reset(y_0)`` (the measured start:
the model's live reservoir settled on it and the input reference, its counters and trust weights
restarted; a loop of one's own that leaves it out starts from where the last run left the model).
At each step ``k``:

    u_k      = controller(y_k)                      (timed: step_ms)
    x̂_{k+1} = model(y_k, u_k)                      (one-step prediction)
    model.expect(y_k, u_k)                          (timed with prepare_ms: needs no measurement)
    x_{k+1}  = plant(x_k, u_k),  y_{k+1} = measure(x_{k+1})
    model.observe(y_k, u_k, y_{k+1})                (timed: update_ms; a learning model updates)
    controller.prepare(x̂_{k+1})                    (with prepare_ahead; timed with prepare_ms)

In a real-time loop the time from a measurement to its input is update_ms +
step_ms; what is timed as prepare_ms runs while the plant moves. A controller
with ``learn_after_input`` takes the measurement first, and the model learns
from it after the input is out:

    u_k = controller(y_k);  model.observe(y_{k-1}, u_{k-1}, y_k);  model.expect(y_k, u_k);
    controller.prepare(x̂_{k+1});  x_{k+1} = plant(x_k, u_k), y_{k+1} = measure(x_{k+1})

so the time from a measurement to its input is step_ms alone (the last
transition is learned from after the loop). A controller with ``jacobians_ahead``
or ``fold_ahead`` (``prepares_before_learning``) is prepared before the model learns
from the measurement, and the model learns before the next call as usual:

    u_k = controller(y_k);  model.expect(y_k, u_k);  controller.prepare(x̂_{k+1});
    x_{k+1} = plant(x_k, u_k), y_{k+1} = measure(x_{k+1});  model.observe(y_k, u_k, y_{k+1})

so the time from a measurement to its input is update_ms + step_ms, as by default. The stage cost
``(x_k - r)' Q (x_k - r) + (u_k - u_ref,k)' R (u_k - u_ref,k) [+ du_k' R_delta du_k]``
is summed on the true trajectory for ``k = 0 .. steps-1`` (``u_ref,k`` the controller's input reference at
step ``k``: ``settings.u_ref`` unless it was given one).

A loop whose true state stops being finite has **diverged**: it ends there, with
``status = "diverged"`` and the step, never a NaN cost.
"""
from __future__ import annotations

import time
import warnings
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from .controller import MPCController
from .errors import ConfigError, NonFiniteError, ShapeError
from .models import DynamicsModel
from .models.base import checked_stage
from .models.learning import LearnsResidual
from .models.trust import TRUST_OFF
from .threads import LOOP_THREADS, check_threads, limited_threads

#: ``Trajectory.status`` values.
OK, DIVERGED = "ok", "diverged"


@dataclass
class Trajectory:
    """Arrays of one closed-loop run: ``x (T+1, n_x)``, ``u (T, n_u)``, ``x_pred (T, n_x)``,
    ``stage_cost (T,)``, ``step_ms (T,)``, ``update_ms`` (updates made), ``prepare_ms``;
    ``measured (T+1, n_x)`` what the controller saw; ``smoothed (T+1, n_x)`` the measurements as
    smoothed before a residual was learned from them (:mod:`mpc.smoothing`; ``None`` where they were
    not); ``trust (T, n_d)`` the trust weights the
    model planned each step with (``None`` for a model without them); ``bound_violation (T+1,)`` how
    far the true state lay outside the MPC's state bounds at each step (:func:`bound_violation`;
    ``None`` without bounds): soft bounds are not in the stage cost, so a cost alone does not show
    a controller that buys it by leaving them; ``bound_violation_by_state (n_x,)`` each state's
    largest violation after the start, in its own units (0 inside its bounds or without any;
    :func:`state_violations`), and ``bound_violation_state`` the state whose violation is the
    largest for its bounds' scale (:func:`violation_scale`; ``None`` where none left). ``stats``: the
    controller's counters (:class:`~mpc.controller.ControllerStats`) and, for a model that learns a
    residual, its own (:class:`~mpc.models.learning.ModelStats`) with ``rls_updates`` and
    ``rls_skipped`` (0 without a learner). ``status`` is
    ``"ok"`` or ``"diverged"`` (the true state left the finite numbers after ``diverged_at`` steps,
    and ``T`` is that)."""

    x: np.ndarray
    u: np.ndarray
    x_pred: np.ndarray
    stage_cost: np.ndarray
    step_ms: np.ndarray
    update_ms: np.ndarray
    stats: dict = field(default_factory=dict)
    measured: np.ndarray | None = None
    prepare_ms: np.ndarray = field(default_factory=lambda: np.zeros(0))
    status: str = OK
    diverged_at: int | None = None
    trust: np.ndarray | None = None
    bound_violation: np.ndarray | None = None
    smoothed: np.ndarray | None = None
    bound_violation_state: int | None = None
    bound_violation_by_state: np.ndarray | None = None

    @property
    def diverged(self) -> bool:
        return self.status == DIVERGED

    @property
    def cost(self) -> float:
        """The summed stage cost; ``inf`` for a loop that diverged."""
        return float("inf") if self.diverged else float(self.stage_cost.sum())

    @property
    def prediction_rmse(self) -> float:
        """RMS over steps and states of ``x̂_{k+1} - x_{k+1}``."""
        return float(np.sqrt(np.mean((self.x_pred - self.x[1:]) ** 2))) if len(self.x_pred) else float("nan")

    def summary(self) -> dict:
        """JSON-ready numbers (a diverged loop: ``cost`` and ``prediction_rmse`` are ``None``)."""
        med = lambda a: float(np.median(a)) if len(a) else None
        return {
            "status": self.status,
            "diverged_at": self.diverged_at,
            "cost": None if self.diverged else self.cost,
            "final_state": None if self.diverged else self.x[-1].tolist(),
            "prediction_rmse": None if self.diverged else self.prediction_rmse,
            "step_ms_median": med(self.step_ms),
            "update_ms_median": med(self.update_ms),
            "prepare_ms_median": med(self.prepare_ms),
            **{k: v for k, v in self.stats.items() if k != "sqp_iterations"},
            "sqp_iterations_mean": float(np.mean(self.stats.get("sqp_iterations", [0]) or [0])),
            **trust_summary(self.trust),
            **violation_summary(self.bound_violation, self.bound_violation_state, self.bound_violation_by_state),
        }


#: A state outside its bound by no more than this, times the bound's size where that is above 1,
#: counts as inside (rounding at an active bound: 1e-9 of a pressure bound of 9e6 Pa is 9e-3 Pa).
VIOLATION_TOL = 1e-9


def _outside(x: np.ndarray, lo: np.ndarray | None, hi: np.ndarray | None) -> np.ndarray | None:
    """``(T, n_x)``: how far each state of ``x (T, n_x)`` lies below ``lo`` or above ``hi`` (negative
    inside, 0 within :data:`VIOLATION_TOL` of the bound's scale; ``-inf`` where neither side binds);
    ``None`` where no bound is finite."""
    n = x.shape[1]
    lo = np.full(n, -np.inf) if lo is None else lo
    hi = np.full(n, np.inf) if hi is None else hi
    if not (np.isfinite(lo).any() or np.isfinite(hi).any()):
        return None
    out = np.maximum(lo - x, x - hi)
    size = np.maximum(np.where(np.isfinite(lo), np.abs(lo), 0.0), np.where(np.isfinite(hi), np.abs(hi), 0.0))
    tol = VIOLATION_TOL * np.maximum(1.0, size)                            # rounding, in the bound's own scale
    return np.where(out > tol, out, np.minimum(out, 0.0))


def bound_violation(x: np.ndarray, lo: np.ndarray | None, hi: np.ndarray | None) -> np.ndarray | None:
    """``(T,)``: for each row of ``x (T, n_x)`` the largest amount by which a state lies below ``lo`` or
    above ``hi`` (``(n_x,)`` each, ``None`` or infinite entries do not bind), 0 inside the bounds;
    ``None`` where no bound is finite."""
    out = _outside(x, lo, hi)
    return None if out is None else np.maximum(out.max(1), 0.0)


def state_violations(x: np.ndarray, lo: np.ndarray | None, hi: np.ndarray | None) -> np.ndarray | None:
    """``(n_x,)``: each state's largest violation of its bounds over the rows of ``x (T+1, n_x)`` after
    the start (row 0), in its own units; 0 inside the bounds, without bounds and within
    :data:`VIOLATION_TOL`. ``None`` where no bound is finite."""
    out = _outside(x[1:], lo, hi)
    if out is None:
        return None
    return np.maximum(out.max(0), 0.0) if len(out) else np.zeros(x.shape[1])   # within rounding: 0 already


def violation_scale(lo: np.ndarray | None, hi: np.ndarray | None, n: int, state_range=None) -> np.ndarray:
    """``(n,)``: the scale by which violations of different states' bounds are compared: a state's
    ``state_range`` where given (a number or one per state, > 0), else its bounds' width, else
    the size of its one finite bound; 0 where none is known (a lone bound at 0, no bound)."""
    lo = np.full(n, -np.inf) if lo is None else np.asarray(lo, dtype=float)
    hi = np.full(n, np.inf) if hi is None else np.asarray(hi, dtype=float)
    one = np.where(np.isfinite(lo), np.abs(lo), np.where(np.isfinite(hi), np.abs(hi), 0.0))
    width = np.where(np.isfinite(lo) & np.isfinite(hi), hi - lo, 0.0)
    scale = np.where(width > 0, width, one)
    if state_range is not None:
        rng = np.broadcast_to(np.asarray(state_range, dtype=float), (n,))
        scale = np.where(rng > 0, rng, scale)
    return scale


def worst_bound_state(by_state: np.ndarray | None, scale: np.ndarray) -> int | None:
    """The state whose violation in ``by_state (n_x,)`` (:func:`state_violations`) is the largest for
    its ``scale (n_x,)`` (:func:`violation_scale`): a position 0.05 m past a bound 0.1 m wide before
    a pressure 1,000 Pa past one 9 MPa wide. ``None`` where none is outside."""
    if by_state is None or not (by_state > 0).any():
        return None
    return int(np.argmax(by_state / np.where(scale > 0, scale, 1.0)))   # no scale known: its own units


def violation_summary(violation: np.ndarray | None, state: int | None = None,
                      by_state: np.ndarray | None = None) -> dict:
    """``state_bound_violation_max`` and ``state_bound_violation_steps`` (steps outside the bounds by more
    than :data:`VIOLATION_TOL`; a largest violation within it counts as 0) of a :func:`bound_violation`
    record ``(T+1,)``, over the states the controller reached (after the start, which it is given);
    with ``state`` (:func:`worst_bound_state`) and ``by_state`` (:func:`state_violations`) the maximum
    is that state's, in its units, and ``state_bound_violation_state`` and
    ``state_bound_violation_by_state`` are given too; empty for ``None``."""
    if violation is None or len(violation) < 2:
        return {}
    reached = violation[1:]
    top = float(reached.max()) if state is None or by_state is None else float(by_state[state])
    out = {"state_bound_violation_max": top if top > VIOLATION_TOL else 0.0,
           "state_bound_violation_steps": int((reached > VIOLATION_TOL).sum())}
    if state is not None:
        out["state_bound_violation_state"] = state
    if by_state is not None:
        out["state_bound_violation_by_state"] = [float(v) for v in by_state]
    return out


def trust_summary(trust: np.ndarray | None) -> dict:
    """``trust_mean``, ``trust_final`` (per output) and ``trust_off_fraction`` (the share of steps whose
    every weight is below :data:`TRUST_OFF`) of a ``trust (T, n_d)`` record; empty for ``None``."""
    if trust is None or not len(trust):
        return {}
    return {"trust_mean": trust.mean(0).tolist(), "trust_final": trust[-1].tolist(),
            "trust_off_fraction": float((trust.max(1) < TRUST_OFF).mean())}


def reference_rows(reference, T: int, n_x: int) -> np.ndarray:
    """``(T, n_x)``: the reference of steps ``0 .. T-1``: a constant one ``(n_x,)`` at every step, a
    trajectory ``(T_r, n_x)`` held at its last row past its end, as the controller holds it."""
    r = np.asarray(reference, dtype=float)
    return np.broadcast_to(r, (T, n_x)) if r.ndim == 1 else r[np.minimum(np.arange(T), len(r) - 1)]


def stage_costs(x: np.ndarray, u: np.ndarray, r: np.ndarray, Q: np.ndarray, R: np.ndarray,
                u_ref: np.ndarray | None = None, R_delta: np.ndarray | None = None,
                u_before: np.ndarray | None = None) -> np.ndarray:
    """The cost of each step ``(T,)`` for ``x (T, n_x)``, ``u (T, n_u)``: the MPC's stage cost, with
    the input change of the first row taken from ``u_before`` (default ``u_ref``'s first row, or
    zero); ``u_ref`` ``(n_u,)`` or one row a step ``(T, n_u)``."""
    e = x - r
    du = u if u_ref is None else u - u_ref
    cost = np.einsum("ti,ij,tj->t", e, Q, e) + np.einsum("ti,ij,tj->t", du, R, du)
    if R_delta is not None and len(u):
        first = None if u_ref is None else np.asarray(u_ref, dtype=float).reshape(-1, u.shape[1])[0]
        before = u_before if u_before is not None else first if first is not None else np.zeros(u.shape[1])
        steps = np.diff(u, axis=0, prepend=np.asarray(before, dtype=float)[None])
        cost = cost + np.einsum("ti,ij,tj->t", steps, R_delta, steps)
    return cost


def _observe(model: DynamicsModel, y, u, y_next) -> float:
    """``model.observe(y, u, y_next)``; its time in ms."""
    t0 = time.perf_counter()
    model.observe(y, u, y_next)
    return (time.perf_counter() - t0) * 1e3


def _hook(name: str, fn, n_x: int):
    """``fn(k, x)`` whose result is taken as a float64 tensor ``(n_x,)`` (a tensor, an array or a list),
    or a one-line :class:`ShapeError` naming the hook; the identity where ``fn`` is ``None``."""
    if fn is None:
        return lambda k, x: x

    def hooked(k, x):
        out = fn(k, x)
        try:
            y = torch.as_tensor(out, dtype=torch.float64)
        except (TypeError, ValueError, RuntimeError):
            y = None
        if y is None or y.shape != (n_x,):
            got = f"shape {tuple(y.shape)}" if y is not None else type(out).__name__
            raise ShapeError(f"{name}(k, x) must return a state of shape ({n_x},) (a tensor or an array), got {got}")
        return y

    return hooked


def run_closed_loop(plant: DynamicsModel, controller: MPCController, x0, steps: int, *,
                    callback=None, measure=None, disturb=None, threads: int | None = LOOP_THREADS) -> Trajectory:
    """Run ``steps`` steps from ``x0``; the controller's model learns as it does (see the module docstring).

    ``measure(k, x) -> y`` turns the true state ``x (n_x,)`` (a float64 tensor) into what the
    controller and the learner see (default: ``y = x``; for sensor noise or injected faults);
    ``disturb(k, x_next) -> x_next`` perturbs the plant's step (process noise). Either may return
    a tensor, an array or a list of ``n_x`` numbers.
    ``callback(k, record)`` is called after each step with a dict of that
    step's numbers (for logging); it must not change anything.
    ``threads``: BLAS and torch threads while the loop runs (process-wide; restored after it). One,
    by default: a step's operations are small, and more threads only wait for each other where other
    processes share the cores (:mod:`mpc.threads`); ``None`` leaves them as they are.
    """
    check_threads(threads)
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ConfigError(f"steps must be an int >= 1, got {steps!r}", field="steps")
    try:
        x0 = np.asarray(x0, dtype=float)
    except (TypeError, ValueError):
        raise ShapeError(f"x0 must be a state of {plant.n_x} numbers, got {x0!r}") from None
    if x0.shape != (plant.n_x,) or not np.all(np.isfinite(x0)):
        kind = ShapeError if x0.shape != (plant.n_x,) else NonFiniteError
        raise kind(f"x0 must be finite of shape ({plant.n_x},), got "
                   f"{x0.tolist() if x0.shape == (plant.n_x,) else f'shape {x0.shape}'}")
    measure = _hook("measure", measure, plant.n_x)
    disturb = _hook("disturb", disturb, plant.n_x)
    model = controller.model
    dtype = torch.float64
    x = torch.as_tensor(x0, dtype=dtype)
    xs, us, preds, step_ms, update_ms, prepare_ms, taus = [x], [], [], [], [], [], []
    ref = controller.reference if controller.reference.ndim == 1 else None
    for what, traj, rows in (("reference", None if ref is not None else controller.reference, steps + 1),
                             ("input reference", getattr(controller, "input_reference", None), steps)):
        if traj is not None and len(traj) < rows:                        # held at its last row past its end
            warnings.warn(f"the {what} trajectory has {len(traj)} rows for a run of {steps} steps: from step "
                          f"{len(traj) - 1} on it is held at its last row", UserWarning, stacklevel=2)
    w = controller.qp.weights
    u_refs = getattr(controller, "input_reference_at", lambda k: w.u_ref)   # the input R charges against at k
    ahead = controller.prepare_ahead
    late = getattr(controller, "learn_after_input", False)             # observe after the input is out
    early = getattr(controller, "prepares_before_learning", False)     # prepare before the model learns
    with limited_threads(threads):
        pending = None                                                     # (y_k, u_k, y_k+1) not yet learned
        y = measure(0, x)
        ys = [y]
        controller.reset()
        model.reset(y)                                                     # from what a real system knows
        status, diverged_at = OK, None
        for k in range(steps):
            if model.trust_weights is not None:
                taus.append(model.trust_weights.detach().cpu().double().numpy().copy())
            plant.at_step(k)
            t0 = time.perf_counter()
            u = controller(y)
            step_ms.append((time.perf_counter() - t0) * 1e3)
            with torch.no_grad():
                if pending is not None:
                    t = _observe(model, *pending)
                    if model.learns:
                        update_ms.append(t)
                    pending = None
                x_pred = model(y, u)
                t1 = time.perf_counter()
                model.expect(y, u)
                if early and k + 1 < steps:
                    controller.prepare(x_pred)
                t_expect = time.perf_counter() - t1
                x_next = disturb(k, checked_stage(plant, x, u))
                us.append(u)
                preds.append(x_pred)
                if not bool(torch.isfinite(x_next).all()):
                    status, diverged_at = DIVERGED, k + 1
                    break
                y_next = measure(k + 1, x_next)
                ys.append(y_next)
                if late:
                    pending = (y, u, y_next)
                else:
                    t = _observe(model, y, u, y_next)
                    if model.learns:
                        update_ms.append(t)
                if k + 1 < steps and (ahead or model.learns):
                    t1 = time.perf_counter()
                    if ahead and not early:
                        controller.prepare(x_pred)
                    prepare_ms.append((time.perf_counter() - t1 + t_expect) * 1e3)
            xs.append(x_next)
            if callback is not None:
                r_k = ref if ref is not None else controller.reference[min(k, len(controller.reference) - 1)]
                cost_k = stage_costs(x.numpy()[None], u.numpy()[None], np.asarray(r_k)[None], w.Q, w.R,
                                     u_refs(k), w.R_delta, us[-2].numpy() if k else None)
                rec = {"x": x.numpy(), "u": u.numpy(), "stage_cost": float(cost_k[0]),
                       "prediction_error": float(torch.linalg.norm(x_pred - x_next))}
                if taus:
                    rec["trust"] = taus[-1]
                if controller.stats.sqp_iterations:
                    rec["sqp_iterations"] = controller.stats.sqp_iterations[-1]
                callback(k, rec)
            x, y = x_next, y_next
        if pending is not None:                                            # the last transition, learned too
            with torch.no_grad():
                t = _observe(model, *pending)
            if model.learns:
                update_ms.append(t)
    T = len(us)
    X = torch.stack(xs).numpy()
    U = torch.stack(us).numpy()
    costs = stage_costs(X[:T], U, reference_rows(controller.reference, T, X.shape[1]), w.Q, w.R, u_refs(np.arange(T)),
                        w.R_delta)
    by_state = state_violations(X, w.x_min, w.x_max)
    stats = asdict(controller.stats)
    learner = getattr(model, "learner", None)
    if isinstance(model, LearnsResidual):                                  # the same keys with a learner or none
        stats.update(asdict(model.stats))
        stats["rls_updates"], stats["rls_skipped"] = (0, 0) if learner is None else (learner.updates, learner.skipped)
    elif learner is not None:
        stats["rls_updates"], stats["rls_skipped"] = learner.updates, learner.skipped
    return Trajectory(X, U, torch.stack(preds).numpy()[:len(X) - 1], costs, np.asarray(step_ms),
                      np.asarray(update_ms), stats, torch.stack(ys).numpy(), np.asarray(prepare_ms), status,
                      diverged_at, np.asarray(taus[:T]) if taus else None, bound_violation(X, w.x_min, w.x_max),
                      bound_violation_state=worst_bound_state(by_state, violation_scale(w.x_min, w.x_max, X.shape[1])),
                      bound_violation_by_state=by_state)
