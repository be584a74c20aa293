r"""The compensated model's linearisation after the measurement, compiled with numba: read-out, fold,
input-gain floor and offsets of a prepared pass in one call.

For a pass whose feature sensitivities ``dphi (F - 1, N, n_xu)`` were prepared before the
measurement (:class:`~mpc.models.compensated.AutogradJacobians`,
:class:`~mpc.models.compensated.ClosedFormJacobians`), with the readout ``W (n_d, F)`` as it is
after the measurement:

    d_k   = W phi_k,                    h_k = tanh(d_k / b) (guard) or d_k
    fx_k  = nom_k + B_n diag(b) h_k     (B_n diag(1) h_k without a guard)
    J_k   = M + B_n diag(g'_k) W[:, 1:] dphi_k,      g'_k = 1 - h_k^2 (guard) or 1
    B_k   = J_k[:, n_x:] kept at least ``floor`` in the direction ``sign`` (where ``floor > -inf``)
    c_k   = fx_k - J_k xu_k

which :meth:`~mpc.models.CompensatedModel.read_out`, :func:`~mpc.models.compensated.fold_readout`,
the input-gain floor and :func:`~mpc.models.compensated.affine_jacobian` compute in a dozen
numpy calls (the reference the tests compare against). The two products over the ``F``
features stay BLAS calls; the rest is one compiled call. :data:`ENABLED` is false where numba is
missing; those then serve.
"""
from __future__ import annotations

import math

import numpy as np

try:
    import numba
except ImportError:                                                        # pragma: no cover - numba is a dependency
    numba = None

#: Whether the compiled finishing is used (numba imported; set False for the numpy path).
ENABLED = numba is not None


def _finish(d, inner, nom, B_n, bound, M, xu, sign, floor, J, fx, h, c):
    """Fill ``J (N, n_x, n_xu)``, ``fx (N, n_x)``, ``h (N, n_d)`` and ``c (N, n_x)`` (module docstring)
    from the raw readouts ``d (N, n_d)`` and ``inner (n_d, N, n_xu) = W[:, 1:] dphi_k``. ``bound (n_d,)``
    or empty (no guard); ``sign, floor (n_x, n_u)`` or empty (no floor). Returns how many input
    gains the floor raised."""
    N, nd = d.shape
    nx = nom.shape[1]
    nxu = xu.shape[1]
    guard = bound.shape[0] > 0
    slope = np.empty((N, nd))
    for k in range(N):
        for o in range(nd):
            if guard:
                t = math.tanh(d[k, o] / bound[o])
                h[k, o] = t
                slope[k, o] = 1.0 - t * t
            else:
                h[k, o] = d[k, o]
                slope[k, o] = 1.0
        for i in range(nx):
            acc = nom[k, i]
            for o in range(nd):
                acc += B_n[i, o] * h[k, o] * (bound[o] if guard else 1.0)
            fx[k, i] = acc
    kept = 0
    floors = floor.shape[0] > 0
    for k in range(N):
        for i in range(nx):
            for j in range(nxu):
                acc = M[i, j]
                for o in range(nd):
                    acc += B_n[i, o] * slope[k, o] * inner[o, k, j]
                if floors and j >= nx:
                    s, lo = sign[i, j - nx], floor[i, j - nx]
                    if acc * s < lo:
                        acc = s * lo
                        kept += 1
                J[k, i, j] = acc
            acc = fx[k, i]
            for j in range(nxu):
                acc -= J[k, i, j] * xu[k, j]
            c[k, i] = acc
    return kept


if numba is not None:
    _finish = numba.njit(cache=True, nogil=True)(_finish)

_EMPTY1 = np.zeros(0)
_EMPTY2 = np.zeros((0, 0))


def finish(Phi, W, nom, B_n, bound, dphi, M, xu, sign, floor):
    """``(J, fx, h, c, kept)`` of ``_finish`` in new float64 arrays (``bound``, ``sign``/``floor``:
    ``None`` for no guard, no floor)."""
    N, nxu = xu.shape
    nx, nd = nom.shape[1], W.shape[0]
    d = Phi @ W.T                                                          # (N, n_d): BLAS, the two
    inner = (W[:, 1:] @ dphi.reshape(dphi.shape[0], N * nxu)).reshape(nd, N, nxu)   # products in F
    J, fx, h, c = np.empty((N, nx, nxu)), np.empty((N, nx)), np.empty((N, nd)), np.empty((N, nx))
    kept = _finish(d, inner, nom, B_n, _EMPTY1 if bound is None else bound, M, xu,
                   _EMPTY2 if sign is None else sign, _EMPTY2 if floor is None else floor, J, fx, h, c)
    return J, fx, h, c, int(kept)
