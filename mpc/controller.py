"""Model predictive controller: linearise the model, solve the QP, apply the first input.

Each call ``u = controller(x)``:

1. takes the previous plan shifted by one stage (its last input repeated) as
   the linearisation inputs ``Ū`` (real-time iteration),
2. linearises the model along the rollout from ``x`` under ``Ū`` (a
   memoryless model: at the shifted predicted states, multiple shooting),
3. solves the QP, and repeats 2-3 ``sqp_iters`` times (or until the plan
   moves less than ``sqp_tol``),
4. returns the first input of the plan.

The torch/numpy crossing happens once per iteration, in :meth:`_solve_qp`.
If the solver fails, the controller falls back to the shifted previous plan
(counted in ``stats["fallbacks"]``) and the loop goes on.
"""
from __future__ import annotations

import logging
import time

import numpy as np
import torch

from .errors import MPCConfigError, SolverFailure
from .models import DynamicsModel, LinearModel, Linearization
from .qp import MPCQP, MPCSettings, terminal_weight
from .osqp_qp import OSQPQP

log = logging.getLogger(__name__)


def make_qp(n_x: int, n_u: int, settings: MPCSettings, P_f=None):
    """The QP of ``settings.backend``: :class:`MPCQP` (CVXPY) or :class:`OSQPQP`."""
    return (OSQPQP if settings.backend == "osqp" else MPCQP)(n_x, n_u, settings, P_f)


class MPCController:
    """Linearising MPC around any :class:`~mpc.models.DynamicsModel`.

    Args:
        model: the prediction model (nominal, compensated or the true plant).
        settings: QP settings (horizon, weights, bounds, solver).
        reference: ``(n_x,)`` setpoint or ``(T, n_x)`` trajectory.
        sqp_iters: QP solves per step (1 = real-time iteration).
        sqp_tol: stop iterating once ``max |U_new - U_old|`` falls below this.
        terminal_model: linear model for ``terminal='dare'`` (default: ``model`` if linear).

    Shape:
        ``controller(x (n_x,))`` -> ``u (n_u,)``, tensors of the model's dtype.
    """

    def __init__(self, model: DynamicsModel, settings: MPCSettings, reference, *, sqp_iters: int = 1,
                 sqp_tol: float = 0.0, terminal_model: LinearModel | None = None, qp: MPCQP | None = None) -> None:
        if isinstance(sqp_iters, bool) or not isinstance(sqp_iters, int) or sqp_iters < 1:
            raise MPCConfigError(f"sqp_iters must be an int >= 1, got {sqp_iters!r}")
        self.model, self.settings, self.sqp_iters, self.sqp_tol = model, settings, sqp_iters, float(sqp_tol)
        if qp is None:
            lin = terminal_model or (model if isinstance(model, LinearModel) else None)
            P_f = terminal_weight(settings, *(() if lin is None else (lin.A.numpy(), lin.B.numpy())))
            qp = make_qp(model.n_x, model.n_u, settings, P_f)
        self.qp = qp
        self.N = settings.horizon
        ref = np.asarray(reference, dtype=float)
        if ref.shape[-1] != model.n_x or ref.ndim not in (1, 2):
            raise MPCConfigError(f"reference must be ({model.n_x},) or (T, {model.n_x}), got {ref.shape}")
        self.reference = ref
        self.dtype = getattr(model, "dtype", torch.float64)
        self.reset()

    def reset(self) -> None:
        """Forget the previous plan and the counters."""
        self.plan = torch.zeros(self.N, self.model.n_u, dtype=torch.float64)
        self.states: torch.Tensor | None = None                            # predicted (N+1, n_x)
        self.k = 0
        self.stats = {"solver_failures": 0, "fallbacks": 0, "qp_solves": 0, "sqp_iterations": []}
        self.last: Linearization | None = None

    def _ref_window(self) -> np.ndarray:
        if self.reference.ndim == 1:
            return self.reference
        idx = np.minimum(np.arange(self.k, self.k + self.N + 1), len(self.reference) - 1)
        return self.reference[idx]

    def _solve_qp(self, lin: Linearization, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The numpy boundary: tensors in, the plan ``U (N, n_u)``, ``X (N+1, n_x)`` out (float64)."""
        as_np = lambda t: t.detach().cpu().double().numpy()
        sol = self.qp.solve(as_np(lin.A), as_np(lin.B), as_np(lin.c), as_np(x), self._ref_window())
        self.stats["qp_solves"] += 1
        return torch.from_numpy(sol.u), torch.from_numpy(sol.x)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        U = torch.cat([self.plan[1:], self.plan[-1:]])                    # shifted plan (N, nu)
        X = None if self.states is None else torch.cat([self.states[1:], self.states[-1:]])
        iters = 0
        try:
            for iters in range(1, self.sqp_iters + 1):
                lin = self.model.linearize(x, U.to(x.dtype), X)
                U_new, X_new = self._solve_qp(lin, x)
                moved = float((U_new - U).abs().max())
                U, X = U_new, X_new
                self.last = lin
                if moved < self.sqp_tol:
                    break
        except SolverFailure as err:
            self.stats["solver_failures"] += 1
            self.stats["fallbacks"] += 1
            log.warning("step %d: %s; applying the shifted previous plan", self.k, err)
        self.stats["sqp_iterations"].append(iters)
        self.plan, self.states = U, X
        self.k += 1
        return U[0].to(x.dtype).clone()
