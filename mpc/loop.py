"""The closed loop: controller, true plant and (optionally) online learning.

At each step ``k``:

    u_k       = controller(x_k)                     (timed: step_ms)
    x̂_{k+1}  = model(x_k, u_k)                      (one-step prediction)
    x_{k+1}   = plant(x_k, u_k)
    phi, y    = model.observe(x_k, u_k, x_{k+1})    (compensated model only)
    RLS update of the readout with (phi, y)          (timed: update_ms)

With a controller that prepares ahead (``prepare_ahead=True``), each step, after
the update, also calls ``controller.prepare(x̂_{k+1})`` (timed: prepare_ms), the
part of the next step that needs neither ``x_{k+1}`` nor the update: the call
at ``k + 1`` then only applies the readout as updated and solves the QP. In a
real-time loop the update waits for ``x_{k+1}``, so the time from a
measurement to its input is update_ms + step_ms.

The stage cost ``(x_k - r)' Q (x_k - r) + u_k' R u_k`` is summed on the true
trajectory for ``k = 0 .. steps-1``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from esn_torch import RLS

from .controller import MPCController
from .errors import MPCConfigError, MPCShapeError
from .models import CompensatedModel, DynamicsModel


@dataclass
class Trajectory:
    """Arrays of one closed-loop run: ``x (T+1, n_x)``, ``u (T, n_u)``, ``x_pred (T, n_x)``,
    ``stage_cost (T,)``, ``step_ms (T,)``, ``update_ms`` (updates made), ``prepare_ms``
    (preparations made, with ``prepare_ahead``)."""

    x: np.ndarray
    u: np.ndarray
    x_pred: np.ndarray
    stage_cost: np.ndarray
    step_ms: np.ndarray
    update_ms: np.ndarray
    stats: dict = field(default_factory=dict)
    measured: np.ndarray | None = None
    prepare_ms: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def cost(self) -> float:
        return float(self.stage_cost.sum())

    @property
    def prediction_rmse(self) -> float:
        """RMS over steps and states of ``x̂_{k+1} - x_{k+1}``."""
        return float(np.sqrt(np.mean((self.x_pred - self.x[1:]) ** 2)))

    def summary(self) -> dict:
        med = lambda a: float(np.median(a)) if len(a) else None
        return {
            "cost": self.cost,
            "final_state": self.x[-1].tolist(),
            "prediction_rmse": self.prediction_rmse,
            "step_ms_median": med(self.step_ms),
            "update_ms_median": med(self.update_ms),
            "prepare_ms_median": med(self.prepare_ms),
            **{k: v for k, v in self.stats.items() if k != "sqp_iterations"},
            "sqp_iterations_mean": float(np.mean(self.stats.get("sqp_iterations", [0]) or [0])),
        }


def stage_costs(x: np.ndarray, u: np.ndarray, r: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``(x_k - r)' Q (x_k - r) + u_k' R u_k`` for ``x (T, n_x)``, ``u (T, n_u)`` -> ``(T,)``."""
    e = x - r
    return np.einsum("ti,ij,tj->t", e, Q, e) + np.einsum("ti,ij,tj->t", u, R, u)


def run_closed_loop(plant: DynamicsModel, controller: MPCController, x0, steps: int, *,
                    rls: RLS | None = None, callback=None, measure=None, disturb=None) -> Trajectory:
    """Run ``steps`` steps from ``x0``; ``rls`` (with a compensated model) learns online.

    ``measure(k, x) -> y`` turns the true state into what the controller and
    the learner see (default: ``y = x``; for sensor noise or injected faults);
    ``disturb(k, x_next) -> x_next`` perturbs the plant's step (process noise).
    ``callback(k, record)`` is called after each step with a dict of that
    step's numbers (for logging); it must not change anything.
    """
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise MPCConfigError(f"steps must be an int >= 1, got {steps!r}")
    x0 = np.asarray(x0, dtype=float)
    if x0.shape != (plant.n_x,) or not np.all(np.isfinite(x0)):
        raise MPCShapeError(f"x0 must be finite of shape ({plant.n_x},), got {x0.tolist()}")
    measure = measure or (lambda k, x: x)
    disturb = disturb or (lambda k, x: x)
    model = controller.model
    if rls is not None and not isinstance(model, CompensatedModel):
        raise TypeError("online RLS needs the controller's model to be a CompensatedModel")
    controller.reset()
    model.reset()
    dtype = torch.float64
    x = torch.as_tensor(np.asarray(x0, float), dtype=dtype)
    xs, us, preds, step_ms, update_ms, prepare_ms = [x], [], [], [], [], []
    ys = []
    ref = controller.reference if controller.reference.ndim == 1 else None
    Q, R = controller.qp.Q, controller.qp.R
    ahead = controller.prepare_ahead
    y = measure(0, x)
    ys.append(y)
    for k in range(steps):
        t0 = time.perf_counter()
        u = controller(y)
        step_ms.append((time.perf_counter() - t0) * 1e3)
        with torch.no_grad():
            x_pred = model(y, u)
            x_next = disturb(k, plant.stage(x, u))
            y_next = measure(k + 1, x_next)
            ys.append(y_next)
            learned = model.observe(y, u, y_next)
            if rls is not None and learned is not None:
                t1 = time.perf_counter()
                rls.update(model.esn.w_out, *learned)
                update_ms.append((time.perf_counter() - t1) * 1e3)
            if ahead and k + 1 < steps:
                t1 = time.perf_counter()
                controller.prepare(x_pred)
                prepare_ms.append((time.perf_counter() - t1) * 1e3)
        us.append(u)
        preds.append(x_pred)
        xs.append(x_next)
        if callback is not None:
            r_k = ref if ref is not None else controller.reference[min(k, len(controller.reference) - 1)]
            e = (x - torch.as_tensor(r_k)).numpy()                       # true state, not the measurement
            callback(k, {"x": x.numpy(), "u": u.numpy(), "stage_cost": float(e @ Q @ e + u.numpy() @ R @ u.numpy()),
                         "prediction_error": float(torch.linalg.norm(x_pred - x_next))})
        x, y = x_next, y_next
    X = torch.stack(xs).numpy()
    U = torch.stack(us).numpy()
    r = ref if ref is not None else controller.reference[np.minimum(np.arange(steps), len(controller.reference) - 1)]
    traj = Trajectory(X, U, torch.stack(preds).numpy(), stage_costs(X[:-1], U, r, Q, R),
                      np.asarray(step_ms), np.asarray(update_ms), dict(controller.stats), torch.stack(ys).numpy(),
                      np.asarray(prepare_ms))
    if rls is not None:
        traj.stats["rls_updates"] = rls.updates
        traj.stats["rls_skipped"] = rls.skipped
    if isinstance(model, CompensatedModel):
        traj.stats.update(model.stats)
    return traj
