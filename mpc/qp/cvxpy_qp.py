"""The MPC QP built once with CVXPY parameters and re-solved.

For a horizon ``N`` and affine stage models ``(A_k, B_k, c_k)`` (the cost of
:class:`~mpc.qp.MPCSettings`)::

    min  sum_{k<N} (x_k - r_k)' Q (x_k - r_k) + (u_k - u_ref)' R (u_k - u_ref)
                   [+ (u_k - u_{k-1})' R_delta (u_k - u_{k-1})]
         + (x_N - r_N)' P_f (x_N - r_N) + rho_1 sum(eps) + rho_2 ||eps||^2
    s.t. x_0 = x̂,  x_{k+1} = A_k x_k + B_k u_k + c_k [+ sum_{j<k} H_{k,j} [x_j; u_j]],
         u_min <= u_k <= u_max                         (hard)
         x_min - eps_k <= x_k <= x_max + eps_k, eps >= 0 (soft, k = 1..N)

The model enters through three stacked parameters, ``A (n_x, N n_x)``,
``B (n_x, N n_u)`` and ``c (n_x, N)`` (and, built with ``memory=True`` for a model
linearised through its memory, ``H (N n_x, N (n_x + n_u))``), plus ``x̂ (n_x,)``,
``r (n_x, N+1)`` and, with ``R_delta``, the last applied input ``u_{-1} (n_u,)``; the problem is DPP,
so CVXPY canonicalises it once and each solve only maps new parameter values to
the solver's data. The L1 slack weight ``rho_1`` is an exact penalty: for
``rho_1`` above the constraints' multipliers the soft bounds hold whenever they
can, and the QP is feasible whatever the state.
"""
from __future__ import annotations

import time
import warnings

import numpy as np

from ..errors import ConfigError, SolverFailure
from .protocol import (
    QPSolution,
    check_input_reference,
    check_memory,
    check_plan,
    check_stage_data,
    check_vector,
    plan_bounds,
)
from .settings import MPCSettings, checked_weights, sym_sqrt

#: The ``cvxpy`` module, imported by the first :class:`CvxpyQP` (it takes about a second, which a
#: program that solves with another backend, or refuses its settings, need not wait for).
cp = None

#: ``Parameter.save_value`` stores a value without CVXPY's validation (CVXPY 1.x); set with ``cp``.
_SAVE_VALUE = False


def _import_cvxpy() -> None:
    global cp, _SAVE_VALUE
    if cp is None:
        import cvxpy
        _SAVE_VALUE = callable(getattr(cvxpy.Parameter, "save_value", None))
        cp = cvxpy


def _store(param, value: np.ndarray) -> None:
    """Write a checked value into ``param`` (a ``cvxpy.Parameter``; see :meth:`CvxpyQP.load`)."""
    if _SAVE_VALUE:
        param.save_value(np.array(value, dtype=np.float64))
    else:                                                                  # pragma: no cover - older CVXPY
        param.value = value


class CvxpyQP:
    """The parameterised QP of the module docstring (implements :class:`~mpc.qp.QP`)."""

    def __init__(self, n_x: int, n_u: int, settings: MPCSettings, P_f: np.ndarray | None = None, *,
                 memory: bool = False) -> None:
        _import_cvxpy()
        N = settings.horizon
        self.memory = bool(memory)
        w = checked_weights(n_x, n_u, settings, P_f)
        self.n_x, self.n_u, self.N, self.settings, self.weights = n_x, n_u, N, settings, w
        self.Q, self.R, self.P_f, self.u_min, self.u_max = w.Q, w.R, w.P_f, w.u_min, w.u_max
        self._bounds = plan_bounds(w.u_min, w.u_max, n_u)
        Qh, Rh, Ph = (sym_sqrt(M, n, definite=False) for M, n in ((w.Q, "Q"), (w.R, "R"), (w.P_f, "P_f")))
        if settings.solver not in cp.installed_solvers():
            raise ConfigError(f"solver {settings.solver!r} is not installed; have {cp.installed_solvers()}",
                              field="solver")
        self.solver_options = settings.options()

        x = cp.Variable((n_x, N + 1), name="x")
        u = cp.Variable((n_u, N), name="u")
        self.A = cp.Parameter((n_x, N * n_x), name="A")
        self.B = cp.Parameter((n_x, N * n_u), name="B")
        self.c = cp.Parameter((n_x, N), name="c")
        self.x0 = cp.Parameter(n_x, name="x0")
        self.r = cp.Parameter((n_x, N + 1), name="r")
        # The dynamics as one constraint and the tracking cost as one sum of squares: the same
        # QP as one constraint a stage and three sums, with fewer CVXPY objects to map values
        # through and duals back out of.
        nxt = [self.A[:, k * n_x:(k + 1) * n_x] @ x[:, k] + self.B[:, k * n_u:(k + 1) * n_u] @ u[:, k]
               + self.c[:, k] for k in range(N)]
        if self.memory:
            self.H = cp.Parameter((N * n_x, N * (n_x + n_u)), name="H")
            xu = cp.vec(cp.vstack([x[:, :N], u]), order="F")                # [x_0; u_0; x_1; u_1; ..]
            cons = [x[:, 0] == self.x0, cp.vec(x[:, 1:], order="F") == cp.hstack(nxt) + self.H @ xu]
        else:
            cons = [x[:, 0] == self.x0, x[:, 1:] == cp.vstack(nxt).T]
        err = x - self.r
        self.u_ref = cp.Parameter((n_u, N), name="u_ref")                  # each stage's; settings.u_ref at each
        self.u_ref.value = np.repeat(w.u_ref[:, None], N, axis=1)
        du = u - self.u_ref
        terms = [cp.vec(Qh @ err[:, :N], order="F"), Ph @ err[:, N], cp.vec(Rh @ du, order="F")]
        self.u_prev = None
        if w.R_delta is not None:
            self.u_prev = cp.Parameter(n_u, name="u_prev")
            steps = cp.hstack([u[:, :1] - cp.reshape(self.u_prev, (n_u, 1), order="F"), u[:, 1:] - u[:, :-1]])
            terms.append(cp.vec(sym_sqrt(w.R_delta, "R_delta", definite=False) @ steps, order="F"))
        cost = cp.sum_squares(cp.hstack(terms))

        for bnd, sign in ((w.u_min, 1), (w.u_max, -1)):
            if bnd is not None:
                idx = np.flatnonzero(np.isfinite(bnd))
                if idx.size:
                    cons.append(sign * (u[idx, :] - bnd[idx, None]) >= 0)
        self.slack = None
        soft = [(b, s) for b, s in ((w.x_min, 1), (w.x_max, -1)) if b is not None and np.isfinite(b).any()]
        if soft and settings.hard_state_bounds:
            for bnd, sign in soft:
                idx = np.flatnonzero(np.isfinite(bnd))
                cons.append(sign * (x[idx, 1:] - bnd[idx, None]) >= 0)
        elif soft:
            self.slack = cp.Variable((n_x, N), nonneg=True, name="slack")
            for bnd, sign in soft:
                idx = np.flatnonzero(np.isfinite(bnd))
                cons.append(sign * (x[idx, 1:] - bnd[idx, None]) + self.slack[idx, :] >= 0)
            cost = cost + settings.slack_l1 * cp.sum(self.slack) + settings.slack_l2 * cp.sum_squares(self.slack)
        self.problem = cp.Problem(cp.Minimize(cost), cons)
        assert self.problem.is_dpp(), "MPC QP must be DPP so that it is canonicalised once"
        self._x, self._u = x, u
        self.solves, self.loaded = 0, False

    def load(self, A: np.ndarray, B: np.ndarray, c: np.ndarray, r: np.ndarray, H: np.ndarray | None = None) -> None:
        """Write the stage models and the reference (shapes as in :class:`~mpc.qp.QP`); a
        :meth:`solve_from` then needs only the initial state.

        The shapes are checked here and the values must be finite, so the values go in through
        ``Parameter.save_value``, skipping CVXPY's own validation of each assignment (about
        85 us a parameter); without that method, through ``.value``.
        """
        N, nx, nu = self.N, self.n_x, self.n_u
        self.loaded = False
        r = check_stage_data(A, B, c, r, N, nx, nu)
        H = check_memory(H, self.memory, N, nx, nu)
        if self.memory:
            _store(self.H, H.reshape(N * nx, N * (nx + nu)))
        # (N, nx, nx) -> (nx, N*nx): column block k is A_k.
        values = (A.transpose(1, 0, 2).reshape(nx, N * nx), B.transpose(1, 0, 2).reshape(nx, N * nu), c.T, r.T)
        for param, v in zip((self.A, self.B, self.c, self.r), values):
            _store(param, v)
        self.loaded = True

    def load_input_reference(self, u_ref) -> None:
        """The input each stage's ``R`` charges ``u_k`` against for the following solves, ``u_ref (N, n_u)``
        (by default ``settings.u_ref`` at every stage)."""
        _store(self.u_ref, check_input_reference(u_ref, self.N, self.n_u).T)

    def solve(self, A, B, c, x0, r, u_prev=None, H=None) -> QPSolution:
        """:meth:`load`, then :meth:`solve_from`."""
        self.load(A, B, c, r, H)
        return self.solve_from(x0, u_prev)

    def solve_from(self, x0, u_prev=None) -> QPSolution:
        """Solve the loaded QP from the initial state ``x0 (n_x,)`` (and the last applied input
        ``u_prev``, default ``u_ref``, with ``R_delta``)."""
        if not self.loaded:
            raise SolverFailure("solve_from before any load: the QP holds no stage models")
        _store(self.x0, check_vector(x0, self.n_x, "x0"))
        if self.u_prev is not None:
            _store(self.u_prev, check_vector(self.weights.u_ref if u_prev is None else u_prev, self.n_u, "u_prev"))
        t0 = time.perf_counter()
        try:
            with warnings.catch_warnings():                                # an inaccurate status is ours to judge
                warnings.filterwarnings("ignore", message="Solution may be inaccurate", category=UserWarning)
                self.problem.solve(solver=self.settings.solver, warm_start=True, **self.solver_options)
        except cp.error.SolverError as err:
            if self.settings.solver_options and "nrecognized setting" in str(err):   # a misspelt option, not a QP
                raise ConfigError(f"solver_options {sorted(self.settings.solver_options)}: {self.settings.solver} "
                                  f"says {err}", field="solver_options") from None
            raise SolverFailure(f"{self.settings.solver} failed: {err}") from err
        elapsed = time.perf_counter() - t0
        status = self.problem.status
        ok = (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) if self.settings.accept_inaccurate else (cp.OPTIMAL,)
        if status not in ok:
            hint = ": the hard state bounds cannot be kept from this state" if (
                status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE) and self.settings.hard_state_bounds) else ""
            raise SolverFailure(f"{self.settings.solver} returned status {status!r}{hint}")
        u = None if self._u.value is None else self._u.value.T.copy()
        check_plan(u, self._bounds, self.settings.solver)
        self.solves += 1
        slack = 0.0 if self.slack is None else float(np.max(self.slack.value))
        return QPSolution(u, self._x.value.T.copy(), status, elapsed, slack)
