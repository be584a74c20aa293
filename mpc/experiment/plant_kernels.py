r"""Stage Jacobians of the spring-damper plant compiled with numba: RK4 and its tangents in one call.

The oracle linearises the true plant at every stage of every SQP iteration; through autograd that
is a graph of some 600 small torch operations a stage (ten RK4 substeps), whose per-call cost is
most of a whole evaluation. For ``x' = f(x, u)`` integrated by RK4 with step ``h``, the tangents
``Phi = d x / d [x_0; u]`` follow the same substeps (the variational equations, exact for the
discrete map):

    k1 = f(x),                   dk1 = f_x(x) Phi + f_u(x) E
    k2 = f(x + h/2 k1),          dk2 = f_x(.) (Phi + h/2 dk1) + f_u(.) E       (k3, k4 alike)
    x   += h/6 (k1 + 2 k2 + 2 k3 + k4),   Phi += h/6 (dk1 + 2 dk2 + 2 dk3 + dk4)

with ``Phi = [I 0]`` and ``E = [0 I]`` at the start of each stage. The plant's torch ``stage``
stays the definition; the tests compare these Jacobians with autograd through it.
:data:`ENABLED` is false where numba is missing; autograd then serves.
"""
from __future__ import annotations

import math

import numpy as np

try:
    import numba
except ImportError:                                                        # pragma: no cover - numba is a dependency
    numba = None

#: Whether the compiled Jacobians are used (numba imported; set False for autograd).
ENABLED = numba is not None


def _spring_damper_rhs(s, v, F, p, out):
    """``out = [f (2), f_x (2 x 2) row-major, f_u (2)]`` of ``m v' = F - k s - k3 s^3 - b v - fc tanh(v / v_c)``
    for ``p = [m, k, b, k3, fc, v_c]``."""
    m, k, b, k3, fc, vc = p[0], p[1], p[2], p[3], p[4], p[5]
    t = math.tanh(v / vc)
    out[0] = v
    out[1] = (F - k * s - k3 * s * s * s - b * v - fc * t) / m
    out[2], out[3] = 0.0, 1.0
    out[4] = (-k - 3.0 * k3 * s * s) / m
    out[5] = (-b - fc * (1.0 - t * t) / vc) / m
    out[6], out[7] = 0.0, 1.0 / m


def _spring_damper_jacobians(X, U, p, dt, substeps, A, B, f):
    """``A (N, 2, 2)``, ``B (N, 2, 1)`` and ``f (N, 2)`` of the RK4 stage at ``X (N, 2)``, ``U (N, 1)``."""
    N = X.shape[0]
    h = dt / substeps
    out = np.empty(8)
    Phi = np.empty((2, 3))
    dk = np.empty((4, 2, 3))
    ks = np.empty((4, 2))
    for n in range(N):
        x0, x1, F = X[n, 0], X[n, 1], U[n, 0]
        Phi[:, :] = 0.0
        Phi[0, 0] = 1.0
        Phi[1, 1] = 1.0
        for _ in range(substeps):
            for stage in range(4):
                if stage == 0:
                    a, y0, y1 = 0.0, x0, x1
                else:
                    a = h if stage == 3 else 0.5 * h
                    y0, y1 = x0 + a * ks[stage - 1, 0], x1 + a * ks[stage - 1, 1]
                _spring_damper_rhs(y0, y1, F, p, out)
                ks[stage, 0], ks[stage, 1] = out[0], out[1]
                for c in range(3):                                        # dk = f_x (Phi + a dk_prev) + f_u E
                    d0, d1 = Phi[0, c], Phi[1, c]
                    if stage > 0:
                        d0 += a * dk[stage - 1, 0, c]
                        d1 += a * dk[stage - 1, 1, c]
                    e = 1.0 if c == 2 else 0.0
                    dk[stage, 0, c] = out[2] * d0 + out[3] * d1 + out[6] * e
                    dk[stage, 1, c] = out[4] * d0 + out[5] * d1 + out[7] * e
            w = h / 6.0
            x0 += w * (ks[0, 0] + 2.0 * ks[1, 0] + 2.0 * ks[2, 0] + ks[3, 0])
            x1 += w * (ks[0, 1] + 2.0 * ks[1, 1] + 2.0 * ks[2, 1] + ks[3, 1])
            for r in range(2):
                for c in range(3):
                    Phi[r, c] += w * (dk[0, r, c] + 2.0 * dk[1, r, c] + 2.0 * dk[2, r, c] + dk[3, r, c])
        f[n, 0], f[n, 1] = x0, x1
        for r in range(2):
            A[n, r, 0], A[n, r, 1], B[n, r, 0] = Phi[r, 0], Phi[r, 1], Phi[r, 2]


if numba is not None:
    _spring_damper_rhs = numba.njit(cache=True, nogil=True, inline="always")(_spring_damper_rhs)
    _spring_damper_jacobians = numba.njit(cache=True, nogil=True)(_spring_damper_jacobians)


def spring_damper_jacobians(X: np.ndarray, U: np.ndarray, params, dt: float, substeps: int):
    """``(A (N, 2, 2), B (N, 2, 1), f (N, 2))`` of the spring-damper's RK4 stage (module docstring)."""
    N = X.shape[0]
    A, B, f = np.empty((N, 2, 2)), np.empty((N, 2, 1)), np.empty((N, 2))
    _spring_damper_jacobians(np.ascontiguousarray(X, dtype=np.float64), np.ascontiguousarray(U, dtype=np.float64),
                             np.asarray(params, dtype=np.float64), float(dt), int(substeps), A, B, f)
    return A, B, f
