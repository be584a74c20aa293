"""The MPC QP of :mod:`mpc.qp.cvxpy_qp`, assembled once as sparse matrices and solved by OSQP directly.

The same problem as :class:`~mpc.qp.CvxpyQP` (same cost, bounds and slack
penalty), written in OSQP's form ``min 1/2 v'Pv + q'v  s.t.  l <= Av <= u``
over ``v = [x_0 .. x_N, u_0 .. u_{N-1}, eps]`` (stage-major). The sparsity
pattern of ``A`` is fixed at build time; each solve writes the stage models
``A_k, B_k`` into the stored positions of its data array (``Ax``), the
offsets ``c_k`` and the initial state into ``l = u``, and the reference (and,
with ``R_delta``, the last applied input) into ``q``, then calls ``update``
and ``solve``: no CVXPY canonicalisation and no re-factorisation of the
pattern. OSQP warm-starts from the previous solution. Selected by
``MPCSettings(backend="osqp")``; the tests check it against the CVXPY path to 1e-6.
"""
from __future__ import annotations

import time

import numpy as np
import osqp
import scipy.sparse as sp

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
from .settings import MPCSettings, checked_weights

_SOLVED = ("solved", "solved inaccurate")


class OsqpQP:
    """The QP of the module docstring through OSQP's own interface (implements :class:`~mpc.qp.QP`)."""

    def __init__(self, n_x: int, n_u: int, settings: MPCSettings, P_f: np.ndarray | None = None, *,
                 memory: bool = False) -> None:
        N = settings.horizon
        self.memory = bool(memory)
        w = checked_weights(n_x, n_u, settings, P_f)
        self.n_x, self.n_u, self.N, self.settings, self.weights = n_x, n_u, N, settings, w
        self.Q, self.R, self.P_f, self.u_min, self.u_max = w.Q, w.R, w.P_f, w.u_min, w.u_max
        self._bounds = plan_bounds(w.u_min, w.u_max, n_u)
        inf = np.inf
        lo_u, hi_u = self._bounds.lo, self._bounds.hi
        lo_x = np.full(n_x, -inf) if w.x_min is None else w.x_min
        hi_x = np.full(n_x, inf) if w.x_max is None else w.x_max
        ub = np.flatnonzero(np.isfinite(lo_u) | np.isfinite(hi_u))      # bounded inputs
        sb = np.flatnonzero(np.isfinite(lo_x) | np.isfinite(hi_x))      # bounded states
        hard = settings.hard_state_bounds
        nX, nU, nS = (N + 1) * n_x, N * n_u, 0 if hard else N * len(sb)
        self.nX, self.nU, self.nS = nX, nU, nS
        xi = lambda k: k * n_x + np.arange(n_x)
        ui = lambda k: nX + k * n_u + np.arange(n_u)

        # Cost: 1/2 v'Pv + q'v with P = 2 blkdiag(Q.., P_f, R.. [+ R_delta differences], l2 I),
        # q = [-2 Q r_k.., -2 P_f r_N, -2 R u_ref.. (- 2 R_delta u_prev on u_0), l1].
        blocks = [w.Q] * N + [w.P_f] + [w.R] * N + ([settings.slack_l2 * np.eye(nS)] if nS else [])
        P = 2 * sp.block_diag(blocks, format="csc")
        if w.R_delta is not None:
            Dif = sp.eye(N, format="csc") - sp.eye(N, k=-1, format="csc")      # (u_k - u_{k-1}) rows
            Dif = sp.kron(Dif, sp.eye(n_u), format="csc")
            Pd = 2 * (Dif.T @ sp.kron(sp.eye(N), w.R_delta) @ Dif)
            P = P + sp.block_diag([sp.csc_matrix((nX, nX)), Pd, sp.csc_matrix((nS, nS))], format="csc")
        self.P = sp.triu(P, format="csc")
        self.q = np.zeros(nX + nU + nS)
        self.q[nX:nX + nU] = np.tile(-2 * w.R @ w.u_ref, N)
        self.q_u0 = self.q[nX:nX + n_u].copy()                           # u_0's entries before u_prev's term
        self.q[nX + nU:] = settings.slack_l1

        rows, cols, vals, lo, hi = [], [], [], [], []
        row = 0

        def add(r, c, v):
            rows.extend(r)
            cols.extend(c)
            vals.extend(v)

        # x_0 = x̂
        add(row + np.arange(n_x), xi(0), np.ones(n_x))
        self.row_x0 = row + np.arange(n_x)
        row += n_x
        # x_{k+1} - A_k x_k - B_k u_k [- H_{k,j} [x_j; u_j], j < k] = c_k ; entries recorded in coo order
        self.row_dyn = row + np.arange(N * n_x)
        a_pos, b_pos, h_pos, h_idx = [], [], [], []
        nxu = n_x + n_u
        for k in range(N):
            r = row + k * n_x
            add(r + np.arange(n_x), xi(k + 1), np.ones(n_x))
            ii, jj = np.meshgrid(np.arange(n_x), np.arange(n_x), indexing="ij")
            a_pos.append(len(vals) + np.arange(n_x * n_x))
            add((r + ii).ravel(), xi(k)[jj.ravel()], np.ones(n_x * n_x))
            ii, jj = np.meshgrid(np.arange(n_x), np.arange(n_u), indexing="ij")
            b_pos.append(len(vals) + np.arange(n_x * n_u))
            add((r + ii).ravel(), ui(k)[jj.ravel()], np.ones(n_x * n_u))
            for j in range(k if self.memory else 0):                      # the memory terms, j < k
                ii, cc = np.meshgrid(np.arange(n_x), np.arange(nxu), indexing="ij")
                h_pos.append(len(vals) + np.arange(n_x * nxu))
                h_idx.append(((k * n_x + ii) * (N * nxu) + j * nxu + cc).ravel())   # into H.ravel()
                add((r + ii).ravel(), np.concatenate([xi(j), ui(j)])[cc.ravel()], np.ones(n_x * nxu))
        row += N * n_x
        lo.append(np.zeros(n_x + N * n_x))
        hi.append(np.zeros(n_x + N * n_x))
        # hard input bounds
        for k in range(N):
            add(row + np.arange(len(ub)), ui(k)[ub], np.ones(len(ub)))
            lo.append(lo_u[ub])
            hi.append(hi_u[ub])
            row += len(ub)
        # hard state bounds on x_1..x_N: x_min <= x <= x_max
        for k in range(N if hard else 0):
            add(row + np.arange(len(sb)), xi(k + 1)[sb], np.ones(len(sb)))
            lo.append(lo_x[sb])
            hi.append(hi_x[sb])
            row += len(sb)
        # soft state bounds on x_1..x_N: x + eps >= x_min, x - eps <= x_max, eps >= 0
        for k in range(0 if hard else N):
            eps = nX + nU + k * len(sb) + np.arange(len(sb))
            for sign, low, high in ((1.0, lo_x[sb], np.full(len(sb), inf)), (-1.0, np.full(len(sb), -inf), hi_x[sb])):
                add(np.repeat(row + np.arange(len(sb)), 2), np.stack([xi(k + 1)[sb], eps], 1).ravel(),
                    np.tile([1.0, sign], len(sb)))
                lo.append(low)
                hi.append(high)
                row += len(sb)
        if nS:
            add(row + np.arange(nS), nX + nU + np.arange(nS), np.ones(nS))
            lo.append(np.zeros(nS))
            hi.append(np.full(nS, inf))
            row += nS
        self.l, self.u = np.concatenate(lo), np.concatenate(hi)
        ids = np.arange(1, len(vals) + 1, dtype=float)                   # tag each entry, find it in CSC order
        tagged = sp.csc_matrix((ids, (rows, cols)), shape=(row, nX + nU + nS))
        self.perm = tagged.data.astype(np.int64) - 1                      # csc position -> coo entry
        self.coo_vals = np.asarray(vals, dtype=float)
        self.a_pos, self.b_pos = np.concatenate(a_pos), np.concatenate(b_pos)
        self.h_pos = np.concatenate(h_pos) if h_pos else np.zeros(0, dtype=np.int64)
        self.h_idx = np.concatenate(h_idx) if h_idx else np.zeros(0, dtype=np.int64)
        A = sp.csc_matrix((self.coo_vals[self.perm], tagged.indices, tagged.indptr), shape=tagged.shape)
        self.solver = osqp.OSQP()
        try:
            self.solver.setup(self.P, self.q, A, self.l, self.u, **settings.options())
        except (ValueError, TypeError) as err:                             # a misspelt solver option
            raise ConfigError(f"solver_options {sorted(settings.solver_options)}: OSQP says {err}",
                              field="solver_options") from None
        self.solves, self.loaded, self._r, self._u_prev = 0, False, None, None

    def load(self, A, B, c, r, H=None) -> None:
        """Write the stage models into the stored pattern and hand them to OSQP (which refactors
        its KKT matrix here), the reference into ``q`` (sent only when it moved), and the offsets
        into the stored ``l = u``, which :meth:`solve_from` sends together with ``x0``."""
        N, nx, nu = self.N, self.n_x, self.n_u
        self.loaded = False
        r = check_stage_data(A, B, c, r, N, nx, nu)
        H = check_memory(H, self.memory, N, nx, nu)
        self.coo_vals[self.a_pos] = -A.ravel()
        self.coo_vals[self.b_pos] = -B.ravel()
        if self.memory:
            self.coo_vals[self.h_pos] = -H.ravel()[self.h_idx]
        self.l[self.row_dyn] = self.u[self.row_dyn] = c.ravel()
        if self._r is None or not np.array_equal(r, self._r):             # q only when the reference moved
            q = self.q
            q[: N * nx] = -2 * (r[:N] @ self.Q).ravel()
            q[N * nx: (N + 1) * nx] = -2 * r[N] @ self.P_f
            self.solver.update(q=q)
            self._r = r.copy()
        self.solver.update(Ax=self.coo_vals[self.perm])
        self.loaded = True

    def load_input_reference(self, u_ref) -> None:
        """The input each stage's ``R`` charges ``u_k`` against for the following solves, ``u_ref (N, n_u)``
        (by default ``settings.u_ref`` at every stage): the inputs' entries of ``q``, sent at once."""
        nX, nU, nu = self.nX, self.nU, self.n_u
        self.q[nX:nX + nU] = -2 * (check_input_reference(u_ref, self.N, nu) @ self.weights.R.T).ravel()
        self.q_u0 = self.q[nX:nX + nu].copy()
        self._u_prev = None                                               # u_0's rate term: by the next solve
        self.solver.update(q=self.q)

    def solve(self, A, B, c, x0, r, u_prev=None, H=None) -> QPSolution:
        """:meth:`load`, then :meth:`solve_from`."""
        self.load(A, B, c, r, H)
        return self.solve_from(x0, u_prev)

    def solve_from(self, x0, u_prev=None) -> QPSolution:
        """Solve the loaded QP from ``x0 (n_x,)``: only the bounds of the initial-state rows change
        (and, with ``R_delta``, the ``q`` entries of ``u_0``, from ``u_prev``, default ``u_ref``)."""
        if not self.loaded:
            raise SolverFailure("solve_from before any load: the QP holds no stage models")
        N, nx, nu = self.N, self.n_x, self.n_u
        self.l[self.row_x0] = self.u[self.row_x0] = check_vector(x0, nx, "x0")
        Rd = self.weights.R_delta
        if Rd is not None:
            up = check_vector(self.weights.u_ref if u_prev is None else u_prev, nu, "u_prev")
            if self._u_prev is None or not np.array_equal(up, self._u_prev):
                self.q[self.nX:self.nX + nu] = self.q_u0 - 2 * Rd @ up
                self.solver.update(q=self.q)
                self._u_prev = up.copy()
        t0 = time.perf_counter()
        self.solver.update(l=self.l, u=self.u)
        res = self.solver.solve(raise_error=False)
        elapsed = time.perf_counter() - t0
        status = res.info.status
        if status not in (_SOLVED if self.settings.accept_inaccurate else _SOLVED[:1]) or res.x is None:
            hint = ": the hard state bounds cannot be kept from this state" if (
                "infeasible" in status and self.settings.hard_state_bounds) else ""
            raise SolverFailure(f"OSQP returned status {status!r}{hint}")
        v = res.x
        X = v[: self.nX].reshape(N + 1, nx)
        U = v[self.nX: self.nX + self.nU].reshape(N, nu)
        check_plan(U, self._bounds, "OSQP")
        self.solves += 1
        slack = float(v[self.nX + self.nU:].max()) if self.nS else 0.0
        return QPSolution(U.copy(), X.copy(), status, elapsed, max(slack, 0.0))
