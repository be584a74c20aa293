r"""The MPC QP of :mod:`mpc.qp.cvxpy_qp` condensed in the inputs and solved by DAQP, a dual active-set solver.

The states are eliminated: with ``X = [x_1; ..; x_N]`` (``N n_x``) and ``U = [u_0; ..; u_{N-1}]``
(``N n_u``), the stage models (and the memory terms ``H``) give one block lower-triangular system

    L X = E x_0 + Bb U + c,        L = I - (blocks A_k, H_{k,j} on x_j, j >= 1, below the diagonal),

so one triangular solve gives ``X = S_x x_0 + S_u U + s`` (without memory terms, one forward
recursion over the stages, compiled: :mod:`mpc.qp.kernels`). The cost of
:class:`~mpc.qp.MPCSettings` becomes ``1/2 U' P U + q' U + const`` with

    P = 2 (S_u' Qb S_u + Rb + D' Rdb D),     Qb = blkdiag(Q, .., Q, P_f),  Rb = blkdiag(R, ..),
    q = 2 S_u' Qb (S_x x_0 + s - r) - 2 Rb U_ref - 2 D' Rdb e_0 u_prev,

(``D`` the first differences of ``U``), a dense problem in ``N n_u`` variables. The input bounds
are DAQP's simple bounds; each soft state bound is one constraint row
``x_min - base <= (S_u U)_i <= x_max - base`` (``base = S_x x_0 + s``) marked soft, with DAQP's
penalty ``w e + e^2 / (2 rho)`` on its violation ``e`` set to ``slack_l1 e + slack_l2 e^2``: the
same penalty as the slack variables of the other backends (a state cannot violate both of its
bounds at once); with ``hard_state_bounds`` the rows are plain constraints.
:meth:`CondensedQP.load` forms ``P`` and the constraint rows;
:meth:`CondensedQP.solve_from` forms only ``q`` and the row bounds from ``x_0`` and hands
everything to DAQP, which factors ``P`` there. DAQP keeps
its working set between solves (a warm start). Selected by ``MPCSettings(backend="daqp")``; the
tests check it against CVXPY/CLARABEL.
"""
from __future__ import annotations

import time

import numpy as np
import scipy.linalg

from ..errors import ConfigError, ShapeError, SolverFailure
from . import kernels
from .protocol import (
    QPSolution,
    check_input_reference,
    check_memory,
    check_plan,
    check_stage_data,
    check_vector,
    plan_bounds,
)
from .settings import MPCSettings, checked_weights

try:
    import daqp
except ImportError:                                                        # pragma: no cover - a core dependency
    daqp = None

#: DAQP's exit flags that carry a solution: optimal, optimal with soft constraints violated.
_SOLVED = (1, 2)
#: What DAQP's failure flags mean (its ``constants.h``), for the messages.
_FLAGS = {-1: "infeasible", -2: "the active-set method cycled", -3: "unbounded below", -4: "iteration limit reached",
          -5: "its factorisation of the condensed Hessian failed (not positive definite to working precision: "
              "stage models that amplify the inputs over the horizon make it ill-conditioned; a shorter horizon, a "
              "larger R or the osqp backend may solve it)", -6: "initial working set overdetermined",
          -7: "time limit reached", -8: "not supported"}


def _flag(flag: int) -> str:
    """``"exit flag -4, iteration limit reached"``."""
    return f"exit flag {flag}" + (f", {_FLAGS[flag]}" if flag in _FLAGS else "")


#: DAQP's flag for a soft constraint row.
_SOFT = 8
#: What DAQP reads as an infinite bound.
_INF = 1e30
#: No input-rate term (``R_delta`` unset).
_NO_TERM = np.zeros(0)


class CondensedQP:
    """The condensed QP of the module docstring (implements :class:`~mpc.qp.QP`).

    ``settings.solver_options`` are DAQP settings (``primal_tol``, ``iter_limit``, ...);
    ``settings.time_limit`` is DAQP's ``time_limit``.
    """

    def __init__(self, n_x: int, n_u: int, settings: MPCSettings, P_f: np.ndarray | None = None, *,
                 memory: bool = False) -> None:
        if daqp is None:                                                   # pragma: no cover
            raise ConfigError("backend 'daqp' needs the daqp package: pip install daqp", field="backend")
        N = settings.horizon
        self.memory = bool(memory)
        w = checked_weights(n_x, n_u, settings, P_f)
        self.n_x, self.n_u, self.N, self.settings, self.weights = n_x, n_u, N, settings, w
        self.Q, self.R, self.P_f, self.u_min, self.u_max = w.Q, w.R, w.P_f, w.u_min, w.u_max
        self._bounds = plan_bounds(w.u_min, w.u_max, n_u)
        M, nU = N * n_x, N * n_u
        self.Qb = scipy.linalg.block_diag(*([w.Q] * (N - 1) + [w.P_f]))    # (N n_x, N n_x), weights x_1..x_N
        Rb = np.kron(np.eye(N), w.R)
        self.q0 = -2 * np.tile(w.R @ w.u_ref, N)                          # -2 Rb U_ref
        if w.R_delta is not None:
            Dif = np.kron(np.eye(N) - np.eye(N, k=-1), np.eye(n_u))
            Rb = Rb + Dif.T @ np.kron(np.eye(N), w.R_delta) @ Dif
        self.Rb2 = 2 * Rb
        lo_x = np.full(n_x, -np.inf) if w.x_min is None else w.x_min
        hi_x = np.full(n_x, np.inf) if w.x_max is None else w.x_max
        sb = np.flatnonzero(np.isfinite(lo_x) | np.isfinite(hi_x))
        self.rows = (np.arange(N)[:, None] * n_x + sb[None]).ravel()       # rows of X under a state bound
        nS = len(self.rows)
        self.x_lo = np.tile(lo_x[sb], N).clip(-_INF, _INF)
        self.x_hi = np.tile(hi_x[sb], N).clip(-_INF, _INF)
        self.lower = np.concatenate([np.tile(self._bounds.lo, N).clip(-_INF, _INF), self.x_lo])
        self.upper = np.concatenate([np.tile(self._bounds.hi, N).clip(-_INF, _INF), self.x_hi])
        self.hard = settings.hard_state_bounds
        self.sense = np.concatenate([np.zeros(nU), np.full(nS, 0 if self.hard else _SOFT)]).astype(np.int32)
        self.nS = nS
        # the system L X = E x0 + Bb U + c, as (N, n_x, N, n_x) and (N, n_x, N, n_u) blocks
        self.L = np.zeros((N, n_x, N, n_x))
        self.L[np.arange(N), :, np.arange(N), :] = np.eye(n_x)
        self.E = np.zeros((N, n_x, n_x))                                  # only E[0] = A_0 without memory
        self.Bb = np.zeros((N, n_x, N, n_u))                              # B_k on the diagonal
        self.lower_tri = np.tril(np.ones((N, N), dtype=bool), -1)[:, None, :, None]  # j < k
        self.M, self.nU = M, nU
        self.model = None                                                   # DAQP's workspace, from the first solve
        self.options = self._options(settings)
        self.A_soft = np.zeros((0, nU))
        self.started = False
        self.solves, self.loaded = 0, False
        self.A_loaded: np.ndarray | None = None

    @staticmethod
    def _options(settings: MPCSettings) -> dict:
        known = set(daqp.Model().settings)
        bad = sorted(set(settings.solver_options) - known)
        if bad:
            raise ConfigError(f"solver_options {bad} are not DAQP settings; DAQP has {sorted(known)}",
                              field="solver_options")
        opts = dict(settings.solver_options)
        if settings.time_limit is not None:
            opts["time_limit"] = float(settings.time_limit)
        return opts

    def load(self, A, B, c, r, H=None) -> None:
        """Eliminate the states (one triangular solve), form ``P`` and the soft rows ``S_u[rows]``
        for :meth:`solve_from`, which hands them to DAQP."""
        N, nx, nu = self.N, self.n_x, self.n_u
        self.loaded = False
        r = check_stage_data(A, B, c, r, N, nx, nu)
        H = check_memory(H, self.memory, N, nx, nu)
        self.A_loaded = None if H is not None else np.array(A, dtype=np.float64)   # for load_offsets
        if H is None and kernels.ENABLED:
            f64 = np.float64
            self.Sx, Su, self.s, self.G, P, finite = kernels.condense(
                np.asarray(A, f64), np.asarray(B, f64), np.asarray(c, f64), self.Q, self.P_f, self.Rb2)
            if not finite:
                raise SolverFailure("the condensed QP is not finite (the stage models blow up over the horizon)")
            self._loaded(Su, P, r)
            return
        L, M, i = self.L, self.M, np.arange(N)
        L[i[1:], :, i[:-1], :] = -A[1:]
        E, Bb = self.E, self.Bb
        E[0] = A[0]
        Bb[i, :, i, :] = B
        if self.memory:
            Hb = H.reshape(N, nx, N, nx + nu) * self.lower_tri              # only j < k counts
            E, Bb, L = E + Hb[:, :, 0, :nx], Bb + Hb[:, :, :, nx:], L.copy()
            L[:, :, :-1, :] -= Hb[:, :, 1:, :nx]
        rhs = np.concatenate([E.reshape(M, nx), Bb.reshape(M, self.nU), c.reshape(M, 1)], axis=1)
        S = scipy.linalg.solve_triangular(L.reshape(M, M), rhs, lower=True, unit_diagonal=True, check_finite=False)
        self.Sx, Su, self.s = S[:, :nx], S[:, nx:nx + self.nU], S[:, -1]
        QSu = self.Qb @ Su
        P = Su.T @ QSu
        P += P.T                                                            # 2 S_u' Qb S_u, symmetric
        P += self.Rb2
        if not np.isfinite(P.sum()):
            raise SolverFailure("the condensed QP is not finite (the stage models blow up over the horizon)")
        QSu *= 2.0
        self.G = QSu.T                                                      # q = G (base - r) + q0
        self._loaded(Su, P, r)

    def load_input_reference(self, u_ref) -> None:
        """The input each stage's ``R`` charges ``u_k`` against for the following solves, ``u_ref (N, n_u)``
        (by default ``settings.u_ref`` at every stage): only the linear term's ``q0 = -2 Rb U_ref`` changes."""
        self.q0 = -2 * (check_input_reference(u_ref, self.N, self.n_u) @ self.R.T).ravel()

    def load_offsets(self, c) -> None:
        """Take new offsets ``c (N, n_x)`` for the stage models loaded last (their ``A``, ``B`` kept): only
        ``s`` of the condensing changes (:func:`~mpc.qp.kernels.offsets_term`), not ``P`` or ``G``."""
        if not self.loaded or self.A_loaded is None:
            raise SolverFailure("load_offsets needs stage models loaded first (by a load that succeeded, without "
                                "memory terms)")
        c = np.asarray(c, dtype=np.float64)
        if c.shape != (self.N, self.n_x):
            raise ShapeError(f"c must have shape ({self.N}, {self.n_x}), got {c.shape}")
        if kernels.ENABLED:
            s, finite = kernels.offsets_term(self.A_loaded, c)
        else:
            s = np.empty(self.N * self.n_x)
            x = np.zeros(self.n_x)
            for k in range(self.N):
                x = self.A_loaded[k] @ x + c[k] if k else c[0].copy()
                s[k * self.n_x:(k + 1) * self.n_x] = x
            finite = bool(np.isfinite(s).all())
        if not finite:
            raise SolverFailure("the condensed QP's offsets are not finite (the predicted states overflow)")
        self.s = s

    def _loaded(self, Su: np.ndarray, P: np.ndarray, r: np.ndarray) -> None:
        self.Su, self.P = Su, P
        if self.nS:
            self.A_soft = Su[self.rows]
        self.rb = np.array(r[1:]).reshape(-1)                               # the reference of x_1 .. x_N (a copy)
        self.loaded = True

    def solve(self, A, B, c, x0, r, u_prev=None, H=None) -> QPSolution:
        """:meth:`load`, then :meth:`solve_from`."""
        self.load(A, B, c, r, H)
        return self.solve_from(x0, u_prev)

    def solve_from(self, x0, u_prev=None) -> QPSolution:
        """Solve the loaded QP from ``x0 (n_x,)`` (and, with ``R_delta``, ``u_prev``, default ``u_ref``)."""
        if not self.loaded:
            raise SolverFailure("solve_from before any load: the QP holds no stage models")
        x0 = check_vector(x0, self.n_x, "x0")
        Rd = self.weights.R_delta
        du = _NO_TERM if Rd is None else 2 * Rd @ check_vector(self.weights.u_ref if u_prev is None else u_prev,
                                                                self.n_u, "u_prev")   # the last input's rate term
        if kernels.ENABLED:
            base, q, lower, upper, finite = kernels.linear_term(self.Sx, self.s, self.G, self.rb, self.q0, x0, du,
                                                                self.rows, self.lower, self.upper)
            if not finite:
                raise SolverFailure("the condensed QP's linear term is not finite (the predicted states overflow)")
            return self._solve(x0, base, q, lower, upper)
        with np.errstate(over="ignore", invalid="ignore"):
            base = self.Sx @ x0 + self.s
            q = self.G @ (base - self.rb) + self.q0
        if not np.isfinite(q.sum()):
            raise SolverFailure("the condensed QP's linear term is not finite (the predicted states overflow)")
        q[:du.shape[0]] -= du
        nU = self.nU
        lower, upper = self.lower.copy(), self.upper.copy()
        if self.nS:
            b = base[self.rows]
            lower[nU:] -= b
            upper[nU:] -= b
        return self._solve(x0, base, q, lower, upper)

    def _solve(self, x0, base, q, lower, upper) -> QPSolution:
        t0 = time.perf_counter()
        if not self.started:
            self._setup(q, lower, upper)
        else:
            flag = self.model.update(H=self.P, f=q, A=self.A_soft if self.nS else None, bupper=upper, blower=lower)
            if flag < 0:
                raise SolverFailure(f"DAQP could not take the QP data ({_flag(flag)})")
        v, _, flag, _ = self.model.solve()
        elapsed = time.perf_counter() - t0
        if flag not in _SOLVED:
            self.started = False                                            # start the next solve afresh
            hint = ": the hard state bounds cannot be kept from this state" if flag == -1 and self.hard else ""
            raise SolverFailure(f"DAQP returned {_flag(flag)}{hint}")
        U = np.asarray(v, dtype=np.float64).reshape(self.N, self.n_u)
        check_plan(U, self._bounds, "DAQP")
        X = np.empty((self.N + 1, self.n_x))
        X[0] = x0
        X[1:] = (base + self.Su @ v).reshape(self.N, self.n_x)
        slack = 0.0
        if self.nS:
            xs = X[1:].ravel()[self.rows]
            slack = float(max(0.0, np.max(self.x_lo - xs), np.max(xs - self.x_hi)))
        self.solves += 1
        return QPSolution(U, X, "optimal" if flag == 1 else "optimal (soft bounds violated)", elapsed, slack)

    def _setup(self, q, lower, upper) -> None:
        m = self.model = daqp.Model()
        m.settings = self.options
        flag, _ = m.setup(self.P, q, self.A_soft, upper, lower, self.sense)
        if flag < 0:
            raise SolverFailure(f"DAQP setup failed ({_flag(flag)})")
        if self.nS and not self.hard:
            l1, l2 = float(self.settings.slack_l1), float(self.settings.slack_l2)
            n = self.nU + self.nS
            rho, wl = np.full(n, 1.0 / (2 * l2)), np.full(n, l1)
            m.soft_weights(rho_l=rho, rho_u=rho, w_l=wl, w_u=wl)
        self.started = True
