r"""The reservoir loop compiled with numba: a whole driven sequence (read out or not), or one step, in one call.

For a reservoir stored as ``cols, vals`` ``(d, N_r)`` (see :mod:`esn_torch.reservoir`) and
input terms ``inp`` ``(T, B, N_r)``,

    r_k    = W s_k,               (W s)_i = sum_j vals[j, i] s[cols[j, i]]
    t_k    = f(inp_k + r_k)
    s_k+1  = lerp(s_k, t_k, a)    = s_k + a (t_k - s_k)

(``a (N_r,)`` each unit's leak rate; a number where the wrappers take one for every unit) with ``f`` one of :data:`CODES` (tanh as ``sign(p) (1 - e) / (1 + e)``, ``e = exp(-2 |p|)``, within
2.3e-16 of the correctly rounded value; in :func:`drive` through an ``expm1`` of plain arithmetic
that the compiler vectorises (``_tanh_lerp_``, which takes the leaky step in its last pass), several times cheaper than the C library's
``tanh``). :func:`drive` runs all ``T`` steps (keeping ``t_k`` and ``r_k`` where asked) without
the GIL and without per-step Python; :func:`drive_read` does the same from the inputs themselves
and reads the states out on the way (``y_k = G s_k+1 + D z~_k + d0``), keeping none of them;
:func:`cell` is one step of one state, for loops whose next input depends on the state (a
closed-loop rollout); :func:`affine_rollout` is a whole such loop, the readout fed back through
an affine map into the next input (an ESN-compensated model predicting open loop). Where numba is missing, or for a device,
dtype or activation it does not serve, :func:`usable` is false and :class:`~esn_torch.ESN` runs
its plain torch loop, the reference these are tested against.
"""
from __future__ import annotations

import math

import numpy as np
import torch

try:
    import numba
except ImportError:                                                        # pragma: no cover - numba is a dependency
    numba = None

#: Activation name -> code of the compiled loops.
CODES = {"tanh": 0, "sigmoid": 1, "identity": 2}

#: An empty array for what a call does not keep.
_NONE = {np.float64: np.zeros((0, 0, 0)), np.float32: np.zeros((0, 0, 0), dtype=np.float32)}

#: Whether the compiled loops are used (numba imported; set False to run the torch loop).
ENABLED = numba is not None


def usable(like: torch.Tensor, activation: str) -> bool:
    """Whether the compiled loops serve states like ``like``: numba present (and :data:`ENABLED`),
    CPU, float32/64, no gradient, and an activation of :data:`CODES`."""
    return (ENABLED and like.device.type == "cpu" and like.dtype in (torch.float32, torch.float64)
            and activation in CODES and not (torch.is_grad_enabled() and like.requires_grad))


#: ``exp`` on ``[-40, 0]`` for the vectorised tanh: ``x = k ln 2 + r`` (Cody and Waite's two-part ``ln 2``,
#: ``k`` rounded by adding :data:`_MAGIC`), ``exp(r)`` by its Taylor polynomial of degree 13
#: (``|r| <= ln 2 / 2``: truncation below 1e-17), ``2^k`` written into a float's exponent bits.
_INV_LN2, _LN2_HI, _LN2_LO = 1.4426950408889634, 6.93147180369123816490e-01, 1.90821492927058770002e-10
_MAGIC = 6755399441055744.0                                                  # 2^52 + 2^51
_MAGIC_BITS = 0x4338000000000000                                             # its bit pattern
_TAYLOR = tuple(1.0 / math.factorial(i) for i in range(14))

if numba is not None:
    c1, c2, c3, c4, c5, c6, c7, c8, c9, c10, c11, c12, c13 = _TAYLOR[1:14]

    # error_model="numpy": a float division by zero gives inf, as in numpy, instead of a check
    # that raises; the check is a branch per element, and it kept the loops from vectorising.
    @numba.njit(nogil=True, cache=True, error_model="numpy", inline="always")
    def _tanh_lerp_(p, e, kb, s, a):
        """``p <- tanh(p)`` and the leaky step ``s <- s + a (p - s)`` in place for contiguous ``p, s
        (n,)`` (``a (n,)`` each unit's leak rate; ``e``, ``kb`` float64 work arrays). The tanh as ``-sign(p) m / (2 + m)``, ``m =
        exp(-2 |p|) - 1`` (its argument clamped at -40, where tanh is 1 to double precision; ``m``
        without cancellation near 0, so the relative error stays small there too): loops of plain
        arithmetic that the compiler vectorises, the leaky step in the last of them. The
        polynomial is evaluated by Estrin's scheme (pairs, then powers ``r^2, r^4, r^8``): a
        dependency chain of depth 5 instead of Horner's 13."""
        n = p.shape[0]
        kv = kb.view(np.int64)
        for i in range(n):
            x = max(-2.0 * abs(p[i]), -40.0)
            t = x * _INV_LN2 + _MAGIC
            k = t - _MAGIC
            r = (x - k * _LN2_HI) - k * _LN2_LO
            r2 = r * r
            r4 = r2 * r2
            b1 = (c1 + c2 * r) + (c3 + c4 * r) * r2
            b5 = (c5 + c6 * r) + (c7 + c8 * r) * r2
            b9 = (c9 + c10 * r) + (c11 + c12 * r) * r2
            e[i] = ((b1 + b5 * r4) + (b9 + c13 * r4) * (r4 * r4)) * r
            kb[i] = t
        for i in range(n):
            kv[i] = (kv[i] - _MAGIC_BITS + 1023) << 52
        for i in range(n):
            q = kb[i]
            m = q * e[i] + (q - 1.0)
            t = -m / (2.0 + m)
            t = t if p[i] >= 0 else -t
            p[i] = t
            s[i] += a[i] * (t - s[i])

    @numba.njit(nogil=True, cache=True, inline="always")
    def _dot(g, off, s):
        """``sum_i g[off + i] s[i]`` over ``s (n,)`` in eight partial sums (no single carried chain;
        a fixed order, so the same inputs give the same bits)."""
        n = s.shape[0]
        t0 = t1 = t2 = t3 = t4 = t5 = t6 = t7 = 0.0
        for i in range(0, n - 7, 8):
            j = off + i
            t0 += g[j] * s[i]
            t1 += g[j + 1] * s[i + 1]
            t2 += g[j + 2] * s[i + 2]
            t3 += g[j + 3] * s[i + 3]
            t4 += g[j + 4] * s[i + 4]
            t5 += g[j + 5] * s[i + 5]
            t6 += g[j + 6] * s[i + 6]
            t7 += g[j + 7] * s[i + 7]
        t = ((t0 + t1) + (t2 + t3)) + ((t4 + t5) + (t6 + t7))
        for i in range(n - n % 8, n):
            t += g[off + i] * s[i]
        return t

    @numba.njit(nogil=True, cache=True, inline="always")
    def _act(p, code):
        if code == 0:                                                      # tanh through exp: 2.5x libm's
            e = math.exp(-2.0 * abs(p))                                    # tanh here, within 2.3e-16
            t = (1.0 - e) / (1.0 + e)
            return t if p >= 0 else -t
        if code == 1:
            return 1.0 / (1.0 + math.exp(-p))
        return p

    @numba.njit(nogil=True, cache=True, inline="always")
    def _recurrent(cols, vals, s, r):
        """``r <- W s``: the common degree 3 unrolled, any other one connection of every unit at a
        time (loops without a carried sum)."""
        n, d = r.shape[0], cols.shape[0]
        if d == 3:
            c0, c1, c2, v0, v1, v2 = cols[0], cols[1], cols[2], vals[0], vals[1], vals[2]
            for i in range(n):
                r[i] = (v0[i] * s[c0[i]] + v1[i] * s[c1[i]]) + v2[i] * s[c2[i]]
            return
        c, v = cols[0], vals[0]
        for i in range(n):
            r[i] = v[i] * s[c[i]]
        for j in range(1, d):
            c, v = cols[j], vals[j]
            for i in range(n):
                r[i] += v[i] * s[c[i]]

    @numba.njit(nogil=True, cache=True, inline="always")
    def _recurrent_onto(cols, vals, s, base, r):
        """``r <- base + W s`` into a float64 ``r`` (``base`` must not be ``r``): ``W s`` summed as
        ``_recurrent`` sums it (the degree 3 unrolled), then ``base`` added in float64, so that the
        states are those of ``_recurrent`` followed by the addition, bit for bit, in float32 too."""
        n, d = r.shape[0], cols.shape[0]
        if d == 3:
            c0, c1, c2, v0, v1, v2 = cols[0], cols[1], cols[2], vals[0], vals[1], vals[2]
            for i in range(n):
                r[i] = base[i] + float((v0[i] * s[c0[i]] + v1[i] * s[c1[i]]) + v2[i] * s[c2[i]])
            return
        _recurrent(cols, vals, s, r)
        for i in range(n):
            r[i] = base[i] + r[i]

    @numba.njit(nogil=True, cache=True, error_model="numpy")
    def _drive(cols, vals, s0, inp, a, code, out, acts, recurs):
        T, B, n = inp.shape
        keep_acts, keep_recurs = acts.shape[0] > 0, recurs.shape[0] > 0
        prev, pre, r = np.empty(n, dtype=s0.dtype), np.empty(n), np.empty(n)    # contiguous, in cache
        e, kb = np.empty(n), np.empty(n)
        # Each pass is a loop without branches or a carried sum, which the compiler vectorises.
        for b in range(B):
            prev[:] = s0[b]
            for k in range(T):
                x = inp[k, b]
                if keep_recurs:
                    _recurrent(cols, vals, prev, r)                        # r = W s_k
                    recurs[k, b] = r
                    for i in range(n):                                     # pre = inp_k + W s_k
                        pre[i] = x[i] + r[i]
                else:
                    _recurrent_onto(cols, vals, prev, x, pre)
                if code == 0:                                              # s_k+1 = lerp(s_k, f(pre), a)
                    _tanh_lerp_(pre, e, kb, prev, a)
                else:
                    for i in range(n):
                        pre[i] = _act(pre[i], code)
                        prev[i] += a[i] * (pre[i] - prev[i])
                if keep_acts:
                    acts[k, b] = pre
                out[k, b] = prev

    @numba.njit(nogil=True, cache=True, error_model="numpy")
    def _drive_read(cols, vals, w_inT, bias, zn, s0, a, code, G, Dz, d0, y, last):
        T, B, m = zn.shape
        n, O = s0.shape[1], G.shape[0]
        prev, pre = np.empty(n), np.empty(n)
        e, kb = np.empty(n), np.empty(n)
        for b in range(B):
            prev[:] = s0[b]
            for k in range(T):
                _recurrent_onto(cols, vals, prev, bias, pre)               # pre = b + W s_k
                for q in range(m):                                         #     + W_in z~_k, by columns
                    w, col = zn[k, b, q], w_inT[q]
                    for i in range(n):
                        pre[i] += col[i] * w
                if code == 0:
                    _tanh_lerp_(pre, e, kb, prev, a)
                else:
                    for i in range(n):
                        pre[i] = _act(pre[i], code)
                        prev[i] += a[i] * (pre[i] - prev[i])
                for o in range(O):                                         # y = G s + D z~ + d0
                    u = d0[o]
                    for q in range(m):
                        u += Dz[o, q] * zn[k, b, q]
                    y[k, b, o] = u + _dot(G[o], 0, prev)
            last[b] = prev

    @numba.njit(nogil=True, cache=True)
    def _cell(cols, vals, s, inp, a, code, act, out, recur, keep_recur):
        n = s.shape[0]
        d = cols.shape[0]
        for i in range(n):
            r = 0.0
            for j in range(d):
                r += vals[j, i] * s[cols[j, i]]
            t = _act(inp[i] + r, code)
            if keep_recur:
                recur[i] = r
            act[i] = t
            out[i] = s[i] + a[i] * (t - s[i])


def affine_rollout(cols, vals, w_inT, bias, center, zscale, B_z, a, code, W, bound, A, B, c, B_n, S, x0, s0, U, X):
    """The reservoir read out and fed back through an affine map (an ESN-compensated model's
    open-loop rollouts: :meth:`mpc.models.CompensatedModel.predict`), once for each row of the residual's weights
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
    e, kb = np.empty(n), np.empty(n)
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
                _recurrent_onto(cols, vals, s, bias, r)                    # r <- pre = bias + W_r s
                for p in range(m):                                         #   + W_in z~, by columns:
                    w, col = zn[p], w_inT[p]                               # loops the compiler vectorises
                    for i in range(n):
                        r[i] += col[i] * w
                if code == 0:
                    _tanh_lerp_(r, e, kb, s, a)                            # vectorised: exp per unit costs
                else:
                    for i in range(n):
                        r[i] = _act(r[i], code)
                        s[i] += a[i] * (r[i] - s[i])
                for o in range(nd):
                    g = W[o]
                    acc = g[0] + _dot(g, 1, s)                             # W_state s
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
    affine_rollout = numba.njit(cache=True, nogil=True, error_model="numpy")(affine_rollout)


def leak_rates(a, n: int) -> np.ndarray:
    """Each unit's leak rate as the float64 ``(n,)`` array the loops take: ``a`` a number (every unit's)
    or one per unit."""
    if isinstance(a, np.ndarray) and a.dtype == np.float64 and a.shape == (n,) and a.flags.c_contiguous:
        return a
    return np.ascontiguousarray(np.broadcast_to(np.asarray(a, dtype=np.float64), (n,)))


def unsigned(cols: np.ndarray) -> np.ndarray:
    """``cols`` as unsigned integers, the same memory (the indices are never negative): numba then
    indexes without the wrap-around of negative indices, a select per connection that kept the
    gather a fifth slower."""
    return cols.view(np.uint64) if cols.dtype == np.int64 else cols


def drive(cols: np.ndarray, vals: np.ndarray, s0: torch.Tensor, inp: torch.Tensor, a, activation: str,
          out: torch.Tensor, acts: torch.Tensor | None, recurs: torch.Tensor | None) -> None:
    """The loop of the module docstring over ``inp (T, B, N_r)`` from ``s0 (B, N_r)`` into ``out``
    (and ``acts``, ``recurs`` when given; all ``(T, B, N_r)``, any strides; ``acts`` may be ``inp``)."""
    none = _NONE[vals.dtype.type]
    _drive(unsigned(cols), vals, s0.numpy(), inp.numpy(), leak_rates(a, vals.shape[1]), CODES[activation], out.numpy(),
           none if acts is None else acts.numpy(), none if recurs is None else recurs.numpy())


def drive_read(cols: np.ndarray, vals: np.ndarray, w_in: torch.Tensor, bias: torch.Tensor, zn: torch.Tensor,
               s0: torch.Tensor, a, activation: str, G: torch.Tensor, Dz: torch.Tensor, d0: torch.Tensor,
               y: torch.Tensor, last: torch.Tensor) -> None:
    """The loop of the module docstring with its input terms ``W_in z~_k + b`` formed on the way and its
    states read out, ``y_k = G s_k+1 + Dz z~_k + d0``: ``zn (T, B, m)`` from ``s0 (B, N_r)`` into
    ``y (T, B, O)`` and ``last (B, N_r)``, no ``(T, N_r)`` array formed (float32 or float64 in and out;
    the arithmetic in float64)."""
    _drive_read(unsigned(cols), vals, np.ascontiguousarray(w_in.numpy().T), bias.numpy(), zn.numpy(), s0.numpy(),
                leak_rates(a, vals.shape[1]), CODES[activation], G.numpy(), Dz.numpy(), d0.numpy(), y.numpy(), last.numpy())


def cell(cols: np.ndarray, vals: np.ndarray, s: torch.Tensor, inp: torch.Tensor, a, code: int,
         act: torch.Tensor, out: torch.Tensor, recur: torch.Tensor | None) -> None:
    """One step of one state ``s (N_r,)``: ``act <- f(inp + W s)``, ``out <- lerp(s, act, a)``,
    ``recur <- W s`` when given (``act`` may be ``inp``; ``out`` must not be ``s``)."""
    r = act.numpy() if recur is None else recur.numpy()
    _cell(unsigned(cols), vals, s.numpy(), inp.numpy(), leak_rates(a, vals.shape[1]), code, act.numpy(), out.numpy(), r,
          recur is not None)


def warm_up() -> None:
    """Compile (or load from numba's cache) the loops for float64 and float32 now, not on first use."""
    if numba is None:
        return
    for dt in (np.float64, np.float32):
        cols, vals = unsigned(np.zeros((1, 2), dtype=np.int64)), np.zeros((1, 2), dtype=dt)
        z = np.zeros((1, 1, 2), dtype=dt)
        _drive(cols, vals, z[0], z, np.full(2, 0.5), 0, z.copy(), _NONE[dt], _NONE[dt])
        v = np.zeros(2, dtype=dt)
        _cell(cols, vals, v, v, np.full(2, 0.5), 0, v.copy(), v.copy(), v.copy(), False)
    cols = unsigned(np.zeros((1, 2), dtype=np.int64))
    for dt in (np.float64, np.float32):
        w_inT, s = np.zeros((1, 2), dtype=dt), np.zeros((1, 2), dtype=dt)
        for O in (1, 2):                                                   # a row is contiguous, two are not
            w_out = np.zeros((O, 4), dtype=dt)                            # [bias, state (2), input], as views
            for w_z in (np.zeros((O, 1), dtype=dt), w_out[:, 3:]):
                _drive_read(cols, np.zeros((1, 2), dtype=dt), w_inT, np.zeros(2, dtype=dt), np.zeros((1, 1, 1), dtype=dt),
                            s, np.full(2, 0.5), 0, w_out[:, 1:3], w_z, w_out[:, 0], np.zeros((1, 1, O), dtype=dt), s.copy())
