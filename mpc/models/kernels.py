r"""What a compensated model does after the measurement, compiled with numba: the measured
transition's learning (:func:`observe`: target, RLS correction and one-step trust in one call),
the linearisation's finishing (:func:`finish`: read-out, fold, input-gain floor and offsets of a
prepared pass in one call), and the open-loop rollouts that the checked trust scores
(:func:`predict`: every start and every weighting of the residual in one call).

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
numpy calls (the reference the tests compare against). All of it, the two products over
the ``F`` features included, is one compiled call. :data:`ENABLED` is false where numba is
missing; the numpy and torch paths then serve, for all three.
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
    gains the floor raised, or -1 where ``J`` or ``c`` is not finite."""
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
    finite = True
    for k in range(N):
        for i in range(nx):
            finite = finite and math.isfinite(c[k, i])
            for j in range(nxu):
                finite = finite and math.isfinite(J[k, i, j])
    return kept if finite else -1


if numba is not None:
    _finish = numba.njit(cache=True, nogil=True)(_finish)

_EMPTY1 = np.zeros(0)
_EMPTY2 = np.zeros((0, 0))


def _read_and_finish(Phi, W, dphi, nom, B_n, bound, M, xu, sign, floor, J, fx, h, c):
    """:func:`_finish` with its two products over the ``F`` features formed first, in the same call:
    ``d = Phi W'`` by BLAS (numba calls it without Python) and ``inner = W[:, 1:] dphi`` as an update of
    the whole ``(N, n_xu)`` block per feature, a loop the compiler vectorises (faster here than BLAS
    for a short ``W``)."""
    N, nxu = xu.shape
    nd, F = W.shape
    d = Phi @ W.T                                                          # (N, n_d), BLAS from here
    L = N * nxu
    flat = dphi.reshape(F - 1, L)                                          # contiguous: a view
    inner = np.zeros((nd, L))
    for o in range(nd):
        io = inner[o]
        for f in range(F - 1):
            w = W[o, f + 1]
            df = flat[f]
            for m in range(L):
                io[m] += w * df[m]
    return _finish(d, inner.reshape(nd, N, nxu), nom, B_n, bound, M, xu, sign, floor, J, fx, h, c)


if numba is not None:
    _read_and_finish = numba.njit(cache=True, nogil=True, error_model="numpy")(_read_and_finish)


def finish(Phi, W, nom, B_n, bound, dphi, M, xu, sign, floor):
    """``(J, fx, h, c, kept)`` of ``_finish`` in new float64 arrays (``dphi`` C-contiguous), the readout's two products included
    (``bound``, ``sign``/``floor``: ``None`` for no guard, no floor); ``kept`` is -1 where ``J`` or ``c``
    is not finite."""
    N, nxu = xu.shape
    nx, nd = nom.shape[1], W.shape[0]
    J, fx, h, c = np.empty((N, nx, nxu)), np.empty((N, nx)), np.empty((N, nd)), np.empty((N, nx))
    kept = _read_and_finish(Phi, W, dphi, nom, B_n, _EMPTY1 if bound is None else bound, M, xu,
                            _EMPTY2 if sign is None else sign, _EMPTY2 if floor is None else floor, J, fx, h, c)
    return J, fx, h, c, int(kept)


def _observe(x_next, nom, pinv, w_phi, g, denom, W, d, dy, dd, rho, gain, shrink, tau, y):
    """One measured transition of a model that learns by RLS and weighs its residual by the one-step
    trust, in one call (the numpy twins are :meth:`~mpc.models.learning.LearnsResidual.target`,
    :meth:`esn_torch.RLS.correct` and :meth:`~mpc.models.trust.OneStepTrust.observe`):

        y     = pinv (x_next - nom)                       the measured residual (n_d,)
        W    += (y - W phi) g' / denom                     (skipped with an empty ``W``)
        dy    = rho dy + d y,   dd = rho dd + d d          (skipped with an empty ``dy``)
        tau_o = clip(gain dy_o / dd_o, 0, 1) / shrink      where dd_o > 0

    Returns false, with nothing changed, where ``y`` is not finite."""
    nd, nx = pinv.shape
    for o in range(nd):
        acc = 0.0
        for i in range(nx):
            acc += pinv[o, i] * (x_next[i] - nom[i])
        if not math.isfinite(acc):
            return False
        y[o] = acc
    if W.shape[0] > 0:
        F = W.shape[1]
        for o in range(nd):
            s = (y[o] - w_phi[o]) / denom
            for j in range(F):
                W[o, j] += s * g[j]
    if dy.shape[0] > 0:
        for o in range(nd):
            dy[o] = dy[o] * rho + d[o] * y[o]
            dd[o] = dd[o] * rho + d[o] * d[o]
            if dd[o] > 0:
                t = gain * dy[o] / dd[o]
                tau[o] = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
            tau[o] /= shrink
    return True


if numba is not None:
    _observe = numba.njit(cache=True, nogil=True)(_observe)


def observe(x_next, nom, pinv, w_phi, g, denom, W, d, dy, dd, rho, gain, shrink, tau) -> bool:
    """Whether ``_observe`` took the transition (``W``, ``dy``, ``dd`` and ``tau`` updated in place;
    ``W`` ``None`` for no learner, ``dy`` ``None`` for no trust)."""
    ok = _observe(x_next, nom, pinv, _EMPTY1 if w_phi is None else w_phi, _EMPTY1 if g is None else g,
                  1.0 if denom is None else denom, _EMPTY2 if W is None else W, _EMPTY1 if d is None else d,
                  _EMPTY1 if dy is None else dy, _EMPTY1 if dd is None else dd, rho, gain, shrink,
                  _EMPTY1 if tau is None else tau, np.empty(pinv.shape[0]))
    return bool(ok)


if numba is not None:
    from esn_torch.kernels import activate as _activate
    from esn_torch.kernels import recurrent_into as _recurrent_into
    from esn_torch.kernels import tanh_inplace as _tanh_
else:                                                                      # pragma: no cover
    _activate = _recurrent_into = _tanh_ = None


def _predict(cols, vals, w_inT, bias, center, zscale, B_z, a, code, W, bound, A, B, c, B_n, S, x0, s0, U, X):
    """Open-loop rollouts of the compensated model, once for each row of the residual's weights
    ``S (R, n_d)``, from every start ``x0 (B, n_x)``, ``s0 (B, N_r)`` under ``U (B, L, n_u)`` into
    ``X (R, B, L + 1, n_x)``; ``w_inT = W_in^T (n_z, N_r)`` and ``W = W_out (n_d, F)`` C-contiguous:

        z~  = (B_z [x; u] - center) / zscale
        s'  = lerp(s, f(W_r s + W_in z~ + bias), a)
        d   = g(W [1; s'; z~]),              g = b tanh(. / b) (``bound`` (n_d,)) or the identity (empty)
        x'  = A x + B u + c + B_n diag(S_r) d

    (``z~`` in the features only where ``F = 1 + N_r + n_z``).
    """
    R, nd = S.shape
    Bt, L, nu = U.shape
    nx, n = x0.shape[1], s0.shape[1]
    m, F = B_z.shape[0], W.shape[1]
    nxu = nx + nu
    guard, readout_z = bound.shape[0] > 0, F > 1 + n
    s, r, xu, zn, d = np.empty(n), np.empty(n), np.empty(nxu), np.empty(m), np.empty(nd)
    e, kb, part = np.empty(n), np.empty(n), np.empty(4)
    for q in range(R):
        for b in range(Bt):
            s[:] = s0[b]
            for i in range(nx):
                X[q, b, 0, i] = x0[b, i]
            for k in range(L):
                for i in range(nx):
                    xu[i] = X[q, b, k, i]
                for j in range(nu):
                    xu[nx + j] = U[b, k, j]
                for p in range(m):
                    acc = 0.0
                    for j in range(nxu):
                        acc += B_z[p, j] * xu[j]
                    zn[p] = (acc - center[p]) / zscale[p]
                _recurrent_into(cols, vals, s, r)                          # r = W_r s
                for i in range(n):                                         # r <- pre, by columns:
                    r[i] += bias[i]                                        # loops the compiler vectorises
                for p in range(m):
                    w, col = zn[p], w_inT[p]
                    for i in range(n):
                        r[i] += col[i] * w
                if code == 0:
                    _tanh_(r, e, kb)                                       # vectorised: exp per unit costs
                else:
                    for i in range(n):
                        r[i] = _activate(r[i], code)
                for i in range(n):
                    s[i] += a * (r[i] - s[i])
                for o in range(nd):
                    g = W[o]
                    part[:] = 0.0                                          # W_state s by four partial
                    for i in range(0, n - 3, 4):                           # sums: no single carried chain
                        part[0] += g[1 + i] * s[i]
                        part[1] += g[2 + i] * s[i + 1]
                        part[2] += g[3 + i] * s[i + 2]
                        part[3] += g[4 + i] * s[i + 3]
                    acc = g[0] + ((part[0] + part[1]) + (part[2] + part[3]))
                    for i in range(n - n % 4, n):
                        acc += g[1 + i] * s[i]
                    if readout_z:
                        for p in range(m):
                            acc += g[1 + n + p] * zn[p]
                    if guard:
                        acc = bound[o] * math.tanh(acc / bound[o])
                    d[o] = acc * S[q, o]
                for i in range(nx):
                    acc = c[i]
                    for j in range(nx):
                        acc += A[i, j] * xu[j]
                    for j in range(nu):
                        acc += B[i, j] * xu[nx + j]
                    for o in range(nd):
                        acc += B_n[i, o] * d[o]
                    X[q, b, k + 1, i] = acc


if numba is not None:
    _predict = numba.njit(cache=True, nogil=True, error_model="numpy")(_predict)


def predict(cols, vals, w_in, bias, center, zscale, B_z, a, code, W, bound, A, B, c, B_n, S, x0, s0,
            U) -> np.ndarray:
    """``X (R, B, L + 1, n_x)`` of ``_predict`` in a new float64 array (``w_in (N_r, n_z)`` as the network
    keeps it; ``bound`` ``None``: no guard)."""
    X = np.empty((S.shape[0], x0.shape[0], U.shape[1] + 1, x0.shape[1]))
    _predict(cols, vals, np.ascontiguousarray(w_in.T), bias, center, zscale, B_z, float(a), int(code),
             np.ascontiguousarray(W), _EMPTY1 if bound is None else bound, A, B, c, B_n, S, x0, s0, U, X)
    return X
