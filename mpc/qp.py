"""The MPC quadratic program, built once with CVXPY parameters and re-solved.

For a horizon ``N`` and affine stage models ``(A_k, B_k, c_k)``:

    min  sum_{k<N} (x_k - r_k)' Q (x_k - r_k) + u_k' R u_k
         + (x_N - r_N)' P_f (x_N - r_N)
         + rho_1 sum(eps) + rho_2 ||eps||^2
    s.t. x_0 = x̂,  x_{k+1} = A_k x_k + B_k u_k + c_k,
         u_min <= u_k <= u_max                         (hard)
         x_min - eps_k <= x_k <= x_max + eps_k, eps >= 0 (soft, k = 1..N)

The model enters through three stacked parameters, ``A (n_x, N n_x)``,
``B (n_x, N n_u)`` and ``c (n_x, N)``, plus ``x̂ (n_x,)`` and ``r (n_x, N+1)``;
the problem is DPP, so CVXPY canonicalises it once and each solve only maps
new parameter values to the solver's data. The L1 slack weight ``rho_1`` is
an exact penalty: for ``rho_1`` above the constraints' multipliers the soft
bounds hold whenever they can, and the QP is feasible whatever the state.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import cvxpy as cp
import numpy as np
import scipy.linalg

from .errors import MPCConfigError, MPCShapeError, SolverFailure


#: Solver settings that make OSQP accurate enough to match a Riccati solution
#: to ~1e-6 (polishing solves the active-set KKT system exactly).
def _osqp_defaults() -> dict:
    try:
        import osqp
        major = int(osqp.__version__.split(".")[0])
    except (ImportError, ValueError, AttributeError):  # pragma: no cover
        major = 1
    return {"eps_abs": 1e-7, "eps_rel": 1e-7, "max_iter": 20000, ("polishing" if major >= 1 else "polish"): True}


OSQP_DEFAULTS = _osqp_defaults()

#: Eigenvalue tolerance when checking that Q and P_f are PSD (relative to their norm).
PSD_TOL = 1e-10


def _sym_sqrt(M: np.ndarray, name: str, *, definite: bool) -> np.ndarray:
    """Symmetric square root of a PSD (or PD) matrix, with a clear error otherwise."""
    if M.ndim != 2 or M.shape[0] != M.shape[1]:
        raise MPCShapeError(f"{name} must be square, got shape {M.shape}")
    if not np.all(np.isfinite(M)):
        raise MPCConfigError(f"{name} holds non-finite values")
    if not np.allclose(M, M.T, atol=1e-12 * max(1.0, np.abs(M).max())):
        raise MPCConfigError(f"{name} must be symmetric")
    w, V = np.linalg.eigh(M)
    lo = PSD_TOL * max(1.0, np.abs(w).max())
    if (definite and w.min() <= lo) or w.min() < -lo:
        kind = "positive definite" if definite else "positive semidefinite"
        raise MPCConfigError(f"{name} must be {kind}; its smallest eigenvalue is {w.min():.3g}")
    return (V * np.sqrt(np.clip(w, 0, None))) @ V.T


def _bound(b, n: int, name: str) -> np.ndarray | None:
    if b is None:
        return None
    arr = np.broadcast_to(np.asarray(b, dtype=float), (n,)).copy()
    if np.isnan(arr).any():
        raise MPCConfigError(f"{name} holds NaN")
    return arr


@dataclass
class MPCSettings:
    """Settings of the MPC problem.

    ``terminal``: ``"Q"`` (``P_f = Q``), ``"dare"`` (the infinite-horizon LQR
    cost of the nominal model, set by :meth:`resolve_terminal`) or a matrix.
    Bounds are arrays of size ``n_u`` / ``n_x`` or scalars; ``None`` or
    infinite entries mean no bound. ``backend`` picks the QP implementation
    (:data:`BACKENDS`); ``solver`` the CVXPY solver of the ``"cvxpy"`` one.
    A solution the solver calls inaccurate counts as a failure (the controller
    falls back) unless ``accept_inaccurate``.
    """

    horizon: int = 20
    Q: np.ndarray = field(default_factory=lambda: np.diag([1.0, 0.1]))
    R: np.ndarray = field(default_factory=lambda: np.array([[0.1]]))
    terminal: object = "Q"
    u_min: object = None
    u_max: object = None
    x_min: object = None
    x_max: object = None
    slack_l1: float = 1e4
    slack_l2: float = 1e2
    solver: str = "OSQP"
    solver_options: dict = field(default_factory=dict)
    backend: str = "cvxpy"
    accept_inaccurate: bool = False


#: ``"cvxpy"``: the CVXPY-parameterised QP (any CVXPY solver); ``"osqp"``: the
#: same QP assembled once and solved through OSQP's own interface (fast path).
BACKENDS = ("cvxpy", "osqp")


def terminal_weight(settings: MPCSettings, A: np.ndarray | None = None, B: np.ndarray | None = None) -> np.ndarray:
    """``P_f`` from ``settings.terminal``; ``"dare"`` needs the nominal ``A, B``."""
    term = settings.terminal
    if isinstance(term, str):
        if term == "Q":
            return np.asarray(settings.Q, dtype=float)
        if term == "dare":
            if A is None or B is None:
                raise MPCConfigError("terminal='dare' needs the nominal A and B")
            return scipy.linalg.solve_discrete_are(A, B, np.asarray(settings.Q, float), np.asarray(settings.R, float))
        raise MPCConfigError(f"terminal must be 'Q', 'dare' or a matrix, got {term!r}")
    return np.asarray(term, dtype=float)


def validate_weights(n_x: int, n_u: int, settings: MPCSettings, P_f) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Check horizon, ``Q`` (PSD), ``R`` (PD), ``P_f`` (PSD) and their shapes; return them as arrays."""
    N = settings.horizon
    if isinstance(N, bool) or not isinstance(N, int) or N < 1:
        raise MPCConfigError(f"horizon must be an int >= 1, got {N!r}")
    Q = np.asarray(settings.Q, float)
    R = np.asarray(settings.R, float)
    if Q.shape != (n_x, n_x) or R.shape != (n_u, n_u):
        raise MPCShapeError(f"Q must be ({n_x}, {n_x}) and R ({n_u}, {n_u}), got {Q.shape}, {R.shape}")
    P_f = terminal_weight(settings) if P_f is None else np.asarray(P_f, float)
    if P_f.shape != (n_x, n_x):
        raise MPCShapeError(f"terminal weight must be ({n_x}, {n_x}), got {P_f.shape}")
    _sym_sqrt(Q, "Q", definite=False)
    _sym_sqrt(R, "R", definite=True)
    _sym_sqrt(P_f, "P_f", definite=False)
    if settings.backend not in BACKENDS:
        raise MPCConfigError(f"backend must be one of {BACKENDS}, got {settings.backend!r}")
    return Q, R, P_f


def osqp_settings(settings: MPCSettings) -> dict:
    """OSQP options: the accurate defaults, then the user's ``solver_options``."""
    return {**OSQP_DEFAULTS, "verbose": False, **settings.solver_options}


#: Slack on the input bounds when checking a returned plan (solver tolerance is ~1e-7).
BOUND_CHECK_TOL = 1e-5


def check_stage_data(A, B, c, r, N: int, nx: int, nu: int) -> np.ndarray:
    """Check the shapes of the stage data; return the reference broadcast to ``(N+1, n_x)``.

    Non-finite data raise :class:`SolverFailure` (no usable solution can come of them; the
    controller then falls back), wrong shapes :class:`MPCShapeError`.
    """
    if A.shape != (N, nx, nx) or B.shape != (N, nx, nu) or c.shape != (N, nx):
        raise MPCShapeError(
            f"expected A ({N}, {nx}, {nx}), B ({N}, {nx}, {nu}), c ({N}, {nx}); "
            f"got {A.shape}, {B.shape}, {c.shape}"
        )
    try:
        r = np.broadcast_to(r, (N + 1, nx))
    except ValueError as err:
        raise MPCShapeError(f"reference must be ({nx},) or ({N + 1}, {nx}), got {np.shape(r)}") from err
    if not np.isfinite(A.sum() + B.sum() + c.sum() + r.sum()):              # one check in the hot path
        for name, v in (("A", A), ("B", B), ("c", c), ("reference", r)):
            if not np.all(np.isfinite(v)):
                raise SolverFailure(f"QP data {name} holds non-finite values")
        raise SolverFailure("QP data overflow: their sum is not finite")
    return r


def check_initial_state(x0, nx: int) -> np.ndarray:
    """``x0`` as a float64 ``(n_x,)`` array; wrong shape: :class:`MPCShapeError`, non-finite: :class:`SolverFailure`."""
    x0 = np.asarray(x0, dtype=np.float64)
    if x0.shape != (nx,):
        raise MPCShapeError(f"expected x0 ({nx},), got {x0.shape}")
    if not np.isfinite(x0.sum()):
        raise SolverFailure("QP data x0 holds non-finite values")
    return x0


def check_plan(u: np.ndarray | None, u_min, u_max, name: str) -> None:
    """Raise :class:`SolverFailure` unless ``u (N, n_u)`` is finite and within the bounds."""
    if u is None or not np.all(np.isfinite(u)):
        raise SolverFailure(f"{name} returned no finite plan")
    scale = BOUND_CHECK_TOL * (1 + np.abs(u).max())
    if (u_min is not None and np.any(u < u_min - scale)) or (u_max is not None and np.any(u > u_max + scale)):
        raise SolverFailure(f"{name} returned a plan outside the input bounds")


@dataclass
class QPSolution:
    """``u (N, n_u)``, ``x (N+1, n_x)``, ``slack`` max, solver status and wall time (s)."""

    u: np.ndarray
    x: np.ndarray
    status: str
    solve_time: float
    max_slack: float = 0.0


#: ``Parameter.save_value`` stores a value without CVXPY's validation (CVXPY 1.x).
_SAVE_VALUE = callable(getattr(cp.Parameter, "save_value", None))


def _store(param: cp.Parameter, value: np.ndarray) -> None:
    """Write a checked value into ``param`` (see :meth:`MPCQP.load`)."""
    if _SAVE_VALUE:
        param.save_value(np.array(value, dtype=np.float64))
    else:                                                                  # pragma: no cover - older CVXPY
        param.value = value


class MPCQP:
    """The parameterised QP of the module docstring, for fixed sizes and weights.

    Shape:
        ``solve(A (N, n_x, n_x), B (N, n_x, n_u), c (N, n_x), x0 (n_x,), r (N+1, n_x) | (n_x,))``
        -> :class:`QPSolution`; the same in two phases: ``load(A, B, c, r)``, then
        ``solve_from(x0)`` (any number of times).
    """

    def __init__(self, n_x: int, n_u: int, settings: MPCSettings, P_f: np.ndarray | None = None) -> None:
        N = settings.horizon
        Q, R, P_f = validate_weights(n_x, n_u, settings, P_f)
        self.n_x, self.n_u, self.N, self.settings = n_x, n_u, N, settings
        Qh, Rh, Ph = _sym_sqrt(Q, "Q", definite=False), _sym_sqrt(R, "R", definite=True), _sym_sqrt(P_f, "P_f", definite=False)
        self.Q, self.R, self.P_f = Q, R, P_f
        if settings.solver not in cp.installed_solvers():
            raise MPCConfigError(f"solver {settings.solver!r} is not installed; have {cp.installed_solvers()}")
        self.solver_options = osqp_settings(settings) if settings.solver == "OSQP" else dict(settings.solver_options)

        x = cp.Variable((n_x, N + 1), name="x")
        u = cp.Variable((n_u, N), name="u")
        self.A = cp.Parameter((n_x, N * n_x), name="A")
        self.B = cp.Parameter((n_x, N * n_u), name="B")
        self.c = cp.Parameter((n_x, N), name="c")
        self.x0 = cp.Parameter(n_x, name="x0")
        self.r = cp.Parameter((n_x, N + 1), name="r")
        # The dynamics as one constraint and the tracking cost as one sum of squares: the same
        # QP as one constraint a stage and three sums, with fewer CVXPY objects to map values
        # through and duals back out of (2.94 against 3.15 ms a solve at N = 20 here).
        nxt = [self.A[:, k * n_x:(k + 1) * n_x] @ x[:, k] + self.B[:, k * n_u:(k + 1) * n_u] @ u[:, k]
               + self.c[:, k] for k in range(N)]
        cons = [x[:, 0] == self.x0, x[:, 1:] == cp.vstack(nxt).T]
        err = x - self.r
        cost = cp.sum_squares(cp.hstack([cp.vec(Qh @ err[:, :N], order="F"), Ph @ err[:, N],
                                         cp.vec(Rh @ u, order="F")]))

        self.u_min, self.u_max = _bound(settings.u_min, n_u, "u_min"), _bound(settings.u_max, n_u, "u_max")
        for bnd, sign in ((self.u_min, 1), (self.u_max, -1)):
            if bnd is not None:
                idx = np.flatnonzero(np.isfinite(bnd))
                if idx.size:
                    cons.append(sign * (u[idx, :] - bnd[idx, None]) >= 0)
        if self.u_min is not None and self.u_max is not None and np.any(self.u_min > self.u_max):
            raise MPCConfigError(f"u_min {self.u_min} exceeds u_max {self.u_max}")
        self.x_min, self.x_max = _bound(settings.x_min, n_x, "x_min"), _bound(settings.x_max, n_x, "x_max")
        self.slack = None
        soft = [(b, s) for b, s in ((self.x_min, 1), (self.x_max, -1)) if b is not None and np.isfinite(b).any()]
        if soft:
            self.slack = cp.Variable((n_x, N), nonneg=True, name="slack")
            for bnd, sign in soft:
                idx = np.flatnonzero(np.isfinite(bnd))
                cons.append(sign * (x[idx, 1:] - bnd[idx, None]) + self.slack[idx, :] >= 0)
            cost = cost + settings.slack_l1 * cp.sum(self.slack) + settings.slack_l2 * cp.sum_squares(self.slack)
        self.problem = cp.Problem(cp.Minimize(cost), cons)
        assert self.problem.is_dpp(), "MPC QP must be DPP so that it is canonicalised once"
        self._x, self._u = x, u
        self.solves, self.loaded = 0, False

    def load(self, A: np.ndarray, B: np.ndarray, c: np.ndarray, r: np.ndarray) -> None:
        """Write the stage models and the reference (shapes as in the class docstring); a
        :meth:`solve_from` then needs only the initial state.

        The shapes are checked here and the values must be finite, so the values go in through
        ``Parameter.save_value``, skipping CVXPY's own validation of each assignment (about
        85 us a parameter, 0.43 ms a step here); without that method, through ``.value``.
        """
        N, nx, nu = self.N, self.n_x, self.n_u
        self.loaded = False
        r = check_stage_data(A, B, c, r, N, nx, nu)
        # (N, nx, nx) -> (nx, N*nx): column block k is A_k.
        values = (A.transpose(1, 0, 2).reshape(nx, N * nx), B.transpose(1, 0, 2).reshape(nx, N * nu), c.T, r.T)
        for param, v in zip((self.A, self.B, self.c, self.r), values):
            _store(param, v)
        self.loaded = True

    def assign(self, A, B, c, x0, r) -> None:
        """:meth:`load` and the initial state: every parameter of one solve."""
        self.load(A, B, c, r)
        _store(self.x0, check_initial_state(x0, self.n_x))

    def solve(self, A, B, c, x0, r) -> QPSolution:
        """Assign and solve; raises :class:`SolverFailure` when no usable solution comes back."""
        self.load(A, B, c, r)
        return self.solve_from(x0)

    def solve_from(self, x0) -> QPSolution:
        """Solve the loaded QP from the initial state ``x0 (n_x,)`` (the feedback phase of a
        step prepared ahead: only ``x̂`` changes)."""
        if not self.loaded:
            raise SolverFailure("solve_from before any load: the QP holds no stage models")
        _store(self.x0, check_initial_state(x0, self.n_x))
        t0 = time.perf_counter()
        try:
            self.problem.solve(solver=self.settings.solver, warm_start=True, **self.solver_options)
        except cp.error.SolverError as err:
            raise SolverFailure(f"{self.settings.solver} failed: {err}") from err
        elapsed = time.perf_counter() - t0
        status = self.problem.status
        ok = (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) if self.settings.accept_inaccurate else (cp.OPTIMAL,)
        if status not in ok:
            raise SolverFailure(f"{self.settings.solver} returned status {status!r}")
        u = None if self._u.value is None else self._u.value.T.copy()
        check_plan(u, self.u_min, self.u_max, self.settings.solver)
        self.solves += 1
        slack = 0.0 if self.slack is None else float(np.max(self.slack.value))
        return QPSolution(u, self._x.value.T.copy(), status, elapsed, slack)
