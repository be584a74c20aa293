r"""The condensing of :class:`~mpc.qp.CondensedQP` compiled with numba, for stage models without
memory terms.

With ``x_{k+1} = A_k x_k + B_k u_k + c_k`` the predicted states ``X = S_x x_0 + S_u U + s`` follow
by one forward recursion over the stages (block row ``k`` holds ``x_{k+1}``):

    S_x[0] = A_0,          S_x[k] = A_k S_x[k-1]
    S_u[0] = [B_0 0 ..],   S_u[k] = A_k S_u[k-1] + [0 .. B_k (block column k) .. 0]
    s[0]   = c_0,          s[k]   = A_k s[k-1] + c_k

and then ``G = 2 (Qb S_u)'`` and ``P = G S_u + Rb2`` (``Qb = blkdiag(Q, .., Q, P_f)``), each
block row of ``S_u`` only as far as its last non-zero column. This is what the
block-triangular solve of :meth:`~mpc.qp.condensed.CondensedQP.load` computes (the tests
compare the two), at the cost of a few small loops in place of a dozen numpy calls.
:data:`ENABLED` is false where numba is missing; the numpy path then serves.
"""
from __future__ import annotations

import numpy as np

try:
    import numba
except ImportError:                                                        # pragma: no cover - numba is a dependency
    numba = None

#: Whether the compiled condensing is used (numba imported; set False for the numpy path).
ENABLED = numba is not None


def _offsets_term(A, c, s):
    """Fill ``s (N n_x,)`` by ``s[0] = c_0``, ``s[k] = A_k s[k-1] + c_k`` (the module docstring's ``s``
    alone, for offsets ``c (N, n_x)`` of stage models whose ``A (N, n_x, n_x)`` are loaded already).
    Returns whether ``s`` is finite."""
    N, nx = c.shape
    finite = True
    for i in range(nx):
        s[i] = c[0, i]
    for k in range(1, N):
        r0, p0 = k * nx, (k - 1) * nx
        for i in range(nx):
            acc = c[k, i]
            for m in range(nx):
                acc += A[k, i, m] * s[p0 + m]
            s[r0 + i] = acc
    for i in range(N * nx):
        finite = finite and np.isfinite(s[i])
    return finite


if numba is not None:
    _offsets_term = numba.njit(cache=True, nogil=True)(_offsets_term)


def _condense(A, B, c, Q, P_f, Rb2, Sx, Su, s, G, P):
    """Fill ``Sx (N n_x, n_x)``, ``Su (N n_x, N n_u)``, ``s (N n_x,)``, ``G (N n_u, N n_x)`` and
    ``P (N n_u, N n_u)`` from ``A (N, n_x, n_x)``, ``B (N, n_x, n_u)``, ``c (N, n_x)``, the weights
    ``Q``, ``P_f (n_x, n_x)`` and ``Rb2 (N n_u, N n_u)``. Returns whether ``P`` is finite."""
    N, nx, nu = B.shape
    nU = N * nu
    Su[:, :] = 0.0
    for i in range(nx):
        for j in range(nx):
            Sx[i, j] = A[0, i, j]
        for j in range(nu):
            Su[i, j] = B[0, i, j]
    for k in range(1, N):
        r0, p0, width = k * nx, (k - 1) * nx, k * nu
        for i in range(nx):
            for j in range(nx):
                acc = 0.0
                for m in range(nx):
                    acc += A[k, i, m] * Sx[p0 + m, j]
                Sx[r0 + i, j] = acc
            for j in range(width):
                acc = 0.0
                for m in range(nx):
                    acc += A[k, i, m] * Su[p0 + m, j]
                Su[r0 + i, j] = acc
            for j in range(nu):
                Su[r0 + i, width + j] = B[k, i, j]
    _offsets_term(A, c, s)                                                 # s, by its own recursion
    for k in range(N):
        W = P_f if k == N - 1 else Q
        r0, width = k * nx, (k + 1) * nu
        for j in range(nU):
            for i in range(nx):
                acc = 0.0
                if j < width:
                    for m in range(nx):
                        acc += W[i, m] * Su[r0 + m, j]
                G[j, r0 + i] = 2.0 * acc
    finite = True
    for a in range(nU):
        first = (a // nu) * nx                                             # rows above are zero in column a
        for b in range(a, nU):
            acc = 0.0
            for m in range(max(first, (b // nu) * nx), N * nx):
                acc += G[a, m] * Su[m, b]
            v = acc + Rb2[a, b]
            P[a, b] = v
            P[b, a] = v
            finite = finite and np.isfinite(v)
    return finite


def _linear_term(Sx, s, G, rb, q0, x0, du, rows, lower0, upper0, base, q, lower, upper):
    """From ``x0``: ``base = Sx x0 + s``, ``q = G (base - rb) + q0`` (less ``du`` on the first
    input, the input-rate term of the last input), and the bounds ``lower0, upper0`` of the
    inputs and of the state rows ``rows``, those shifted by ``-base[rows]``. Returns whether ``q``
    is finite."""
    M, nx = Sx.shape
    nU = G.shape[0]
    for i in range(M):
        acc = s[i]
        for j in range(nx):
            acc += Sx[i, j] * x0[j]
        base[i] = acc
    finite = True
    for a in range(nU):
        acc = q0[a]
        for m in range(M):
            acc += G[a, m] * (base[m] - rb[m])
        if a < du.shape[0]:
            acc -= du[a]
        q[a] = acc
        finite = finite and np.isfinite(acc)
    for a in range(nU):
        lower[a], upper[a] = lower0[a], upper0[a]
    for j in range(rows.shape[0]):
        b = base[rows[j]]
        lower[nU + j] = lower0[nU + j] - b
        upper[nU + j] = upper0[nU + j] - b
    return finite


def plan_change(new, prev, shifted, scale):
    """``(max |new - prev'|, max |new - prev'| / scale)`` over a plan ``new (N, n_u)``, where ``prev'`` is
    ``prev (N, n_u)`` or, with ``shifted``, ``prev`` shifted by one stage (its last row repeated):
    how far a QP's plan moved from the points it was linearised at (the SQP stopping test)."""
    N, nu = new.shape
    big, rel = 0.0, 0.0
    for k in range(N):
        kp = min(k + 1, N - 1) if shifted else k
        for j in range(nu):
            d = abs(new[k, j] - prev[kp, j])
            big = max(big, d)
            rel = max(rel, d / scale[j])
    return big, rel


def plan_fault(u, lo, hi, tol):
    """0 where the plan ``u (N, n_u)`` is finite and within ``lo - e, hi + e`` (``lo, hi (n_u,)``, -inf/inf
    where unbounded; ``e = tol (1 + max |u|)``), 1 where it is not finite, 2 where it leaves the bounds:
    :func:`mpc.qp.protocol.check_plan` in one pass."""
    N, nu = u.shape
    big = 0.0
    for k in range(N):
        for j in range(nu):
            v = u[k, j]
            if not np.isfinite(v):
                return 1
            big = max(big, abs(v))
    e = tol * (1.0 + big)
    for k in range(N):
        for j in range(nu):
            if u[k, j] < lo[j] - e or u[k, j] > hi[j] + e:
                return 2
    return 0


def all_finite(A, B, c, r):
    """Whether every entry of ``A (N, n_x, n_x)``, ``B (N, n_x, n_u)``, ``c (N, n_x)`` and ``r`` (any
    shape, any strides) is finite."""
    N, nx, nu = B.shape
    for k in range(N):
        for i in range(nx):
            if not np.isfinite(c[k, i]):
                return False
            for j in range(nx):
                if not np.isfinite(A[k, i, j]):
                    return False
            for j in range(nu):
                if not np.isfinite(B[k, i, j]):
                    return False
    return bool(np.all(np.isfinite(r)))


if numba is not None:
    _condense = numba.njit(cache=True, nogil=True)(_condense)
    _linear_term = numba.njit(cache=True, nogil=True)(_linear_term)
    plan_change = numba.njit(cache=True, nogil=True)(plan_change)
    plan_fault = numba.njit(cache=True, nogil=True)(plan_fault)
    all_finite = numba.njit(cache=True, nogil=True)(all_finite)


def linear_term(Sx, s, G, rb, q0, x0, du, rows, lower0, upper0):
    """``(base, q, lower, upper, finite)`` of ``_linear_term``, in new arrays."""
    nU = G.shape[0]
    base, q = np.empty(Sx.shape[0]), np.empty(nU)
    lower, upper = np.empty(lower0.shape[0]), np.empty(lower0.shape[0])
    finite = _linear_term(Sx, s, G, rb, q0, x0, du, rows, lower0, upper0, base, q, lower, upper)
    return base, q, lower, upper, bool(finite)


def condense(A, B, c, Q, P_f, Rb2):
    """``(Sx, Su, s, G, P, finite)`` of the module docstring, in new float64 arrays."""
    N, nx, nu = B.shape
    M, nU = N * nx, N * nu
    Sx, Su, s = np.empty((M, nx)), np.empty((M, nU)), np.empty(M)
    G, P = np.empty((nU, M)), np.empty((nU, nU))
    finite = _condense(A, B, c, Q, P_f, Rb2, Sx, Su, s, G, P)
    return Sx, Su, s, G, P, bool(finite)


def offsets_term(A, c):
    """``(s, finite)`` of ``_offsets_term`` in a new float64 array."""
    s = np.empty(c.shape[0] * c.shape[1])
    return s, bool(_offsets_term(A, c, s))
