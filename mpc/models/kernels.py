r"""What a compensated model does after the measurement, compiled with numba: the measured
transition's learning (:func:`observe_from`: target, RLS correction and one-step trust in one call),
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

from esn_torch import kernels as esn_kernels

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


def _products(Phi, W, dphi, d, inner):
    """``d = Phi W' (N, R)`` and ``inner = W[:, 1:] dphi (R, N, n_xu)`` for ``R`` rows ``W (R, F)``, as
    ``_read_and_finish`` and :func:`ahead_products` form them)."""
    N, nxu = d.shape[0], inner.shape[2]
    R, F = W.shape
    d[:, :] = Phi @ W.T
    L = N * nxu
    flat = dphi.reshape(F - 1, L)
    io2 = inner.reshape(R, L)
    io2[:, :] = 0.0
    for o in range(R):
        io = io2[o]
        for f in range(F - 1):
            w = W[o, f + 1]
            df = flat[f]
            for m in range(L):
                io[m] += w * df[m]


if numba is not None:
    _products = numba.njit(cache=True, nogil=True, error_model="numpy")(_products)


def _read_and_finish(Phi, W, dphi, nom, B_n, bound, M, xu, sign, floor, J, fx, h, c):
    """``_finish`` with its two products over the ``F`` features formed first, in the same call
    (``_products``): ``d = Phi W'`` by BLAS (numba calls it without Python) and ``inner = W[:, 1:] dphi``
    as an update of the whole ``(N, n_xu)`` block per feature, a loop the compiler vectorises
    (faster here than BLAS for a short ``W``)."""
    N, nxu = xu.shape
    nd = W.shape[0]
    d, inner = np.empty((N, nd)), np.empty((nd, N, nxu))
    _products(Phi, W, dphi, d, inner)
    return _finish(d, inner, nom, B_n, bound, M, xu, sign, floor, J, fx, h, c)


if numba is not None:
    _read_and_finish = numba.njit(cache=True, nogil=True, error_model="numpy")(_read_and_finish)


def _finish_after(d0, inner0, s, nom, B_n, bound, M, xu, sign, floor, J, fx, h, c):
    """``_finish`` for the readout ``W + s g'``, from products formed before ``s`` was known:
    ``d0 (N, n_d + 1)`` and ``inner0 (n_d + 1, N, n_xu)`` hold those of ``W``'s ``n_d`` rows and, last,
    of ``g`` (``_products`` on ``[W; g]``), so ``d = d0[:, :n_d] + d0[:, n_d] s'`` and
    ``inner_o = inner0_o + s_o inner0_{n_d}``."""
    N, R = d0.shape
    nd = R - 1
    nxu = xu.shape[1]
    d = np.empty((N, nd))
    inner = np.empty((nd, N, nxu))
    for k in range(N):
        for o in range(nd):
            d[k, o] = d0[k, o] + d0[k, nd] * s[o]
            for j in range(nxu):
                inner[o, k, j] = inner0[o, k, j] + s[o] * inner0[nd, k, j]
    return _finish(d, inner, nom, B_n, bound, M, xu, sign, floor, J, fx, h, c)


def _updated_by(W, W0, s, g):
    """Whether ``W (n_d, F)`` is ``W0 + s g'`` to the bit, as ``_observe`` and
    :meth:`esn_torch.RLS.correct` form it (``W0[o, j] + s_o g_j``)."""
    nd, F = W.shape
    for o in range(nd):
        for j in range(F):
            if W[o, j] != W0[o, j] + s[o] * g[j]:
                return False
    return True


if numba is not None:
    _finish_after = numba.njit(cache=True, nogil=True)(_finish_after)
    _updated_by = numba.njit(cache=True, nogil=True)(_updated_by)

#: What :func:`finish_after_from` returns where the readout is not the prepared update to the bit.
NOT_THE_UPDATE = -2


def _finish_after_checked(W, W0, s, g, d0, inner0, nom, B_n, bound, M, xu, sign, floor, J, fx, h, c):
    """``_finish_after`` where ``W`` is ``W0 + s g'`` to the bit (``_updated_by``), else
    :data:`NOT_THE_UPDATE` with nothing written."""
    if not _updated_by(W, W0, s, g):
        return NOT_THE_UPDATE
    return _finish_after(d0, inner0, s, nom, B_n, bound, M, xu, sign, floor, J, fx, h, c)


if numba is not None:
    _finish_after_checked = numba.njit(cache=True, nogil=True)(_finish_after_checked)


def ahead_products(Phi, W, g, dphi):
    """``(d0 (N, n_d + 1), inner0 (n_d + 1, N, n_xu))``: ``_products`` of the rows ``[W; g]`` (``g (F,)``
    the RLS gain of the pending update, zeros for none)."""
    Wg = np.vstack([W, g[None, :]])
    N, nxu = dphi.shape[1], dphi.shape[2]
    d0, inner0 = np.empty((N, Wg.shape[0])), np.empty((Wg.shape[0], N, nxu))
    _products(Phi, Wg, np.ascontiguousarray(dphi), d0, inner0)
    return d0, inner0


def updated_by(W, W0, s, g) -> bool:
    """Whether ``W`` is ``W0 + s g'`` to the bit."""
    return bool(_updated_by(W, W0, s, g))


def _outputs(nom, B_n, bound, xu, sign, floor) -> tuple:
    """``(J, fx, h, c, bound, sign, floor)``: new float64 arrays a finishing writes, and ``None`` for no
    guard or no floor as the empty arrays it takes."""
    N, nxu = xu.shape
    nx, nd = nom.shape[1], B_n.shape[1]
    return (np.empty((N, nx, nxu)), np.empty((N, nx)), np.empty((N, nd)), np.empty((N, nx)),
            _EMPTY1 if bound is None else bound, _EMPTY2 if sign is None else sign, _EMPTY2 if floor is None else floor)


def _finished(kernel, head, nom, B_n, bound, M, xu, sign, floor):
    """``(J, fx, h, c, kept)`` of ``kernel(*head, nom, B_n, bound, M, xu, sign, floor, J, fx, h, c)`` (a
    finishing) in new float64 arrays (:func:`_outputs`)."""
    J, fx, h, c, bound, sign, floor = _outputs(nom, B_n, bound, xu, sign, floor)
    kept = kernel(*head, nom, B_n, bound, M, xu, sign, floor, J, fx, h, c)
    return J, fx, h, c, int(kept)


def finish_after(d0, inner0, s, nom, B_n, bound, M, xu, sign, floor):
    """``(J, fx, h, c, kept)`` of :func:`finish` for the readout ``W + s g'``, from
    :func:`ahead_products` of ``[W; g]`` (``s (n_d,)`` the update's coefficients)."""
    return _finished(_finish_after, (d0, inner0, s), nom, B_n, bound, M, xu, sign, floor)


def finish_after_args(W0, g, d0, inner0, nom, B_n, bound, M, xu, sign, floor) -> tuple:
    """``(J, fx, h, c, args)``: the new float64 arrays :func:`finish_after_from` writes and the arguments it
    hands ``_finish_after_checked`` besides the readout, ``s`` and ``B_n`` (``B_n`` here only for its
    shape), gathered before the measurement (``W0``, ``g``, ``d0``, ``inner0`` as :func:`ahead_products`
    took and gave them)."""
    J, fx, h, c, bound, sign, floor = _outputs(nom, B_n, bound, xu, sign, floor)
    return J, fx, h, c, (W0, g, d0, inner0, nom, bound, M, xu, sign, floor, J, fx, h, c)


def finish_after_from(W, s, B_n, args: tuple) -> int:
    """:func:`finish_after` into the arrays of :func:`finish_after_args` (``args``) for the readout ``W``,
    where it is the prepared ``W0 + s g'`` to the bit (``s (n_d,)`` the update's coefficients, zeros for
    none), and ``B_n``; returns ``kept`` (-1 where ``J`` or ``c`` is not finite), or
    :data:`NOT_THE_UPDATE` with nothing written."""
    W0, g, d0, inner0, nom, bound, M, xu, sign, floor, J, fx, h, c = args
    return int(_finish_after_checked(W, W0, s, g, d0, inner0, nom, B_n, bound, M, xu, sign, floor, J, fx, h, c))


def finish(Phi, W, nom, B_n, bound, dphi, M, xu, sign, floor):
    """``(J, fx, h, c, kept)`` of ``_finish`` in new float64 arrays (``dphi`` C-contiguous), the readout's two products included
    (``bound``, ``sign``/``floor``: ``None`` for no guard, no floor); ``kept`` is -1 where ``J`` or ``c``
    is not finite."""
    return _finished(_read_and_finish, (Phi, W, dphi), nom, B_n, bound, M, xu, sign, floor)


def _observe(x_next, nom, pinv, w_phi, g, denom, W, d, dy, dd, kappa, rho, gain, tau, y, s_out, shrink, shared,
             old, tau_out, gap):
    """One measured transition of a model that learns by RLS and weighs its residual by the one-step
    trust, in one call (the numpy twins are :meth:`~mpc.models.learning.LearnsResidual.target`,
    :meth:`esn_torch.RLS.correct` and :meth:`~mpc.models.trust.OneStepTrust.observe`):

        y     = pinv (x_next - nom)                       the measured residual (n_d,)
        W    += s g',  s = (y - W phi) / denom             (skipped with an empty ``W``; ``s`` into ``s_out``)
        dy    = rho dy + d y,   dd = rho dd + d d,   kappa = rho kappa    (skipped with an empty ``dy``)
        tau_o = clip(gain (dy_o + kappa_o) / (dd_o + kappa_o), 0, 1)   where dd_o + kappa_o > 0 (else kept)
        w     = tau / shrink,  each entry min(w) where ``shared``          into ``tau_out`` (the planned weights)

    Returns 0, with nothing changed, where ``y`` is not finite; else 1, plus 2 where ``w`` before the
    sharing differs from ``old`` (the weights planned with) and 4 where ``max(w) - min(w) > gap`` (a
    hybrid, for the checked trust); 1 without a trust."""
    nd, nx = pinv.shape
    for o in range(nd):
        acc = 0.0
        for i in range(nx):
            acc += pinv[o, i] * (x_next[i] - nom[i])
        if not math.isfinite(acc):
            return 0
        y[o] = acc
    if W.shape[0] > 0:
        F = W.shape[1]
        for o in range(nd):
            s = (y[o] - w_phi[o]) / denom
            s_out[o] = s
            for j in range(F):
                W[o, j] += s * g[j]
    if dy.shape[0] == 0:
        return 1
    same = True
    for o in range(nd):
        dy[o] = dy[o] * rho + d[o] * y[o]
        dd[o] = dd[o] * rho + d[o] * d[o]
        kappa[o] = kappa[o] * rho
        if dd[o] + kappa[o] > 0:
            t = gain * (dy[o] + kappa[o]) / (dd[o] + kappa[o])
            tau[o] = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
        w = tau[o] / shrink if shrink != 1.0 else tau[o]
        tau_out[o] = w
        same = same and w == old[o]
    lo, hi = tau_out[0], tau_out[0]
    for o in range(1, nd):
        lo, hi = min(lo, tau_out[o]), max(hi, tau_out[o])
    if shared:
        for o in range(nd):
            tau_out[o] = lo
        hi = lo
    return 1 + (0 if same else 2) + (4 if hi - lo > gap else 0)


if numba is not None:
    _observe = numba.njit(cache=True, nogil=True)(_observe)


def observe_args(nom, pinv, w_phi, g, denom, W, d, dy, dd, kappa, rho, gain, tau, s_out=None, shrink=1.0,
                 shared=False, old=None, gap=math.inf) -> tuple:
    """``(args, tau_out)``: the arguments of ``_observe`` after ``x_next``, gathered before the measurement
    (:func:`observe_from` takes them), and the new array it writes the planned weights into. ``W``
    ``None`` for no learner, ``dy`` ``None`` for no trust, when ``kappa``, ``tau`` and ``old`` are ``None``
    too; ``s_out`` receives the correction's coefficients ``s (n_d,)`` where given."""
    nd = pinv.shape[0]
    tau_out = np.empty(nd)
    args = (nom, pinv, _EMPTY1 if w_phi is None else w_phi, _EMPTY1 if g is None else g,
            1.0 if denom is None else denom, _EMPTY2 if W is None else W, _EMPTY1 if d is None else d,
            _EMPTY1 if dy is None else dy, _EMPTY1 if dd is None else dd, _EMPTY1 if kappa is None else kappa,
            rho, gain, _EMPTY1 if tau is None else tau, np.empty(nd), np.empty(nd) if s_out is None else s_out,
            float(shrink), bool(shared) and nd > 1, _EMPTY1 if old is None else old, tau_out, float(gap))
    return args, tau_out


def observe_from(x_next, args: tuple) -> int:
    """``_observe``'s code for the transition to ``x_next (n_x,)`` with :func:`observe_args`' ``args``
    (``W``, ``dy``, ``dd``, ``kappa`` and ``tau`` updated in place): 0 not taken, else 1 plus 2 where the
    weights moved and 4 where they make a hybrid."""
    return int(_observe(x_next, *args))


def predict(cols, vals, w_in, bias, center, zscale, B_z, a, code, W, bound, A, B, c, B_n, S, x0, s0,
            U) -> np.ndarray:
    """``X (R, B, L + 1, n_x)``: open-loop rollouts of the compensated model (``w_in (N_r, n_z)`` as the
    network keeps it; ``bound`` ``None``: no guard), by :func:`esn_torch.kernels.affine_rollout`, whose
    loop it is (kept beside the reservoir helpers it inlines, so that numba's cache of it is
    renewed with them)."""
    X = np.empty((S.shape[0], x0.shape[0], U.shape[1] + 1, x0.shape[1]))
    esn_kernels.affine_rollout(esn_kernels.unsigned(cols), vals, np.ascontiguousarray(w_in.T), bias, center, zscale, B_z,
                               esn_kernels.leak_rates(a, vals.shape[1]), int(code),
                               np.ascontiguousarray(W), _EMPTY1 if bound is None else bound, A, B, c, B_n, S, x0, s0,
                               U, X)
    return X


def _offsets(Phi, W, nom, B_n, bound, J, xu, c):
    """Fill ``c (N, n_x)`` with ``fx_k - J_k xu_k``, ``fx_k = nom_k + B_n diag(b) tanh(W phi_k / b)`` (``B_n W
    phi_k`` without a guard: ``bound`` empty): the offsets of stage Jacobians ``J (N, n_x, n_xu)`` fixed
    earlier, with the readout ``W (n_d, F)`` as it is now. Returns whether ``c`` is finite."""
    N, nxu = xu.shape
    nd, F = W.shape
    nx = nom.shape[1]
    guard = bound.shape[0] > 0
    h = np.empty(nd)
    finite = True
    for k in range(N):
        for o in range(nd):
            acc = 0.0
            for f in range(F):
                acc += W[o, f] * Phi[k, f]
            h[o] = bound[o] * math.tanh(acc / bound[o]) if guard else acc
        for i in range(nx):
            acc = nom[k, i]
            for o in range(nd):
                acc += B_n[i, o] * h[o]
            for j in range(nxu):
                acc -= J[k, i, j] * xu[k, j]
            c[k, i] = acc
            finite = finite and math.isfinite(acc)
    return finite


if numba is not None:
    _offsets = numba.njit(cache=True, nogil=True, error_model="numpy")(_offsets)


def offsets(Phi, W, nom, B_n, bound, J, xu):
    """``(c, finite)`` of ``_offsets`` in a new float64 array (``bound``: ``None`` for no guard)."""
    c = np.empty((xu.shape[0], nom.shape[1]))
    return c, bool(_offsets(Phi, W, nom, B_n, _EMPTY1 if bound is None else bound, J, xu, c))
