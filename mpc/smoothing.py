r"""Smoothing noisy measured states before a residual is learned from them.

A residual learned from noisy measurements is biased, not just noisy. With ``y_k = x_k + e_k``,
the target ``y_{k+1} - f_nom(y_k, u_k)`` holds ``-A e_k`` and the regressor ``y_k`` holds ``e_k``,
so least squares learns a slope of about ``-A var(e) / (var(x) + var(e))`` on top of the true
residual (the errors-in-variables bias). Where the closed loop settles, ``var(x)`` is small and
the bias is large: on a course-unstable ship under 1 % sensor noise the learned yaw dynamics
became stable (slope 0.85 where the plant's is 1.03), and the compensated MPC planned far worse
than the nominal one. Targets from smoothed states, ``s_{k+1} - f_nom(s_k, u_k)``, no longer hold
``e_k``; the regressors stay as measured, which is what the reservoir sees in the closed loop,
and their noise now only shrinks the learned residual towards zero (towards the nominal model),
the way a ridge does. (Smoothed regressors as well lost that shrinkage: on a four-state reactor
the learned model then reversed an input's effect, six times the nominal gain.)

:func:`smooth_measurements` smooths each state by a Savitzky-Golay filter (a local cubic fitted
over ``w`` samples, centred, so it needs the whole record: for phase 2). Given the nominal
model's ``(A, B)`` it smooths the measurements less that model's response to the inputs inside
each window (from zero at the window's start) and adds the response back, so that a state an
input moves within a step keeps its step (a centred window otherwise carries the step into the
samples before it, and the learned input gain with it: on that reactor, reversed). It does not
pull the record towards the nominal model's own dynamics, which the residual is meant to correct
(a Kalman smoother on the nominal model does, and lost most of the gain on a spring-damper whose
nominal model has no spring).

The nominal response is right in shape more often than in size: where a dead zone or static
friction swallows a small input, or a valve is weaker than modelled, the plant moves less than
the nominal model says, and a record smoothed with the nominal response moves as the model says
(the learned residual then loses the dead zone). So each window fits the response's gain ``g``
with the cubic, with a prior ``g ~ N(1, gain_prior^2)`` on the nominal gain and the sensor noise
``sigma``: with ``r`` the response over the window and ``r_perp`` its part off the cubics,

    g = (r_perp . y + kappa) / (r_perp . r_perp + kappa),   kappa = (sigma / gain_prior)^2,

and the window's centre is the cubic's value of ``y - g r`` plus ``g r``. Where the inputs barely
move within the window (``r_perp`` small against the noise), ``g`` stays at the nominal 1.

Each state's window is the widest for which the smoothing removes no more than the noise, the
discrepancy principle:

    w_i = max { w odd, 5 <= w <= max_window : mean_k (y_{k,i} - s_{k,i}(w))^2 <= target sigma_i^2 }

and a state for which even ``w = 5`` removes more than that is left as measured.

:class:`LaggedSmoother` gives the same smoothing online, ``lag = max_i (w_i - 1) / 2`` steps
late, for a learner that takes its targets from it during a run
(``CompensatedModel.learn_from_smoothed``); :func:`record_windows` chooses its windows from
the phase-1 records.
"""
from __future__ import annotations

from collections import deque

import numpy as np

from .errors import ConfigError, NonFiniteError, ShapeError

#: The local polynomial's degree and the narrowest and widest windows tried. The widest bounds the
#: online learner's lag at 10 steps: on twelve plants under 1 % noise a cap of 21 recovered as much as
#: one of 61 on every row, and more on two (a heater's protocol runs 0.899 against 0.723, a ship's
#: 0.942 against 0.915), whose windows had been wider.
ORDER, MIN_WINDOW, MAX_WINDOW = 3, 5, 21

#: The prior standard deviation of each window's gain on the nominal model's input response, around
#: 1 (the module docstring). Over seventeen plants under 1 % sensor noise the fitted gain took the
#: worst run from 0.108 to 0.385 (a dead zone's unseen starts 0.839 -> 0.938) against the nominal
#: gain held (``gain_prior=None``); docs/benchmarks.md.
GAIN_PRIOR = 1.0


def _response(A, B, U) -> np.ndarray:
    """The zero-state response ``v (len(U) + 1, n_x)`` of ``v_{t+1} = A v_t + B u_t``, ``v_0 = 0``."""
    v = np.zeros((len(U) + 1, A.shape[0]))
    for t in range(len(U)):
        v[t + 1] = A @ v[t] + B @ U[t]
    return v


def window_terms(w: int, i: int, model=None) -> tuple[np.ndarray, np.ndarray | None]:
    """The centred window of state ``i``: ``s_j = c . y_{j-h..j+h} + sum(g * u_{j-h..j+h-1})``,
    ``h = (w - 1) / 2``: ``c (w,)`` the Savitzky-Golay weights and ``g (w - 1, n_u)`` (``None``
    without a ``model``) the input terms that smooth ``y - v`` in place of ``y`` and add ``v_j``
    back, ``v`` the response of ``model = (A, B)`` to the window's inputs from zero at its start."""
    from scipy.signal import savgol_coeffs  # here: scipy.signal takes a second to import

    c = savgol_coeffs(w, ORDER, use="dot")
    if model is None:
        return c, None
    A, B = model
    h = (w - 1) // 2
    H = [B]
    for _ in range(w - 2):
        H.append(A @ H[-1])
    H = np.stack(H)[:, i, :]                                              # (w - 1, n_u): (A^r B)_i
    g = np.zeros((w - 1, B.shape[1]))
    for tp in range(w - 1):                                               # the input u_{j + t}
        t = tp - h
        if t <= -1:
            g[tp] += H[-1 - t]                                            # its part of v_j
        for m in range(t + 1, h + 1):                                     # ... less that of sum c_m v_{j+m}
            g[tp] -= c[m + h] * H[m - 1 - t]
    return c, g


def response_terms(w: int, i: int, model) -> tuple[np.ndarray, np.ndarray]:
    """For the fitted gain: ``L (w, (w - 1) n_u)``, state ``i``'s response over a window of ``w``
    samples to its ``w - 1`` inputs (flattened, oldest first) from zero at its start, and ``Q (w, w)``
    the projection off the cubics (``r_perp = Q r``)."""
    A, B = model
    H = [B]
    for _ in range(w - 2):
        H.append(A @ H[-1])
    H = np.stack(H)[:, i, :]                                              # (w - 1, n_u): (A^r B)_i
    L = np.zeros((w, w - 1, B.shape[1]))
    for t in range(1, w):                                                 # r_t = sum_{tau < t} H_{t-1-tau} u_tau
        L[t, :t] = H[t - 1::-1]
    h = (w - 1) // 2
    P = np.vander(np.arange(-h, h + 1, dtype=float), ORDER + 1)
    return L.reshape(w, -1), np.eye(w) - P @ np.linalg.pinv(P)


def fitted_gain(Yw, Rp, sigma: float, gain_prior: float):
    """Each window's gain on the response (the module docstring): ``Yw, Rp (..., w)`` the windows'
    samples and the responses' parts off the cubics (``Q r``, :func:`response_terms`); ``(...)``."""
    kappa = (sigma / gain_prior) ** 2
    dot = lambda a, b: (a[..., None, :] @ b[..., :, None])[..., 0, 0]   # one window's in ~1 us, as a batch's
    return (dot(Rp, Yw) + kappa) / (dot(Rp, Rp) + kappa)


def _edge(y, U, i: int, model) -> np.ndarray:
    """State ``i`` over one window at a record's edge: the cubic fitted to ``y - v`` (``v`` the
    model's response from zero at the window's start; 0 without a model), plus ``v``."""
    v = np.zeros(len(y)) if model is None else _response(*model, U)[:, i]
    t = np.arange(len(y), dtype=float)
    return np.polynomial.polynomial.polyval(t, np.polynomial.polynomial.polyfit(t, y - v, ORDER)) + v


def smooth_state(y, i: int, w: int, U=None, model=None, sigma: float | None = None,
                 gain_prior: float | None = GAIN_PRIOR) -> np.ndarray:
    """State ``i``'s record ``y (T,)`` smoothed by window ``w`` (see :func:`window_terms`; at the
    record's first and last ``h`` samples the cubic fitted over its first and last window, as
    ``scipy.signal.savgol_filter(mode="interp")``, which this is without a ``model``). ``U (T - 1,
    n_u)``: the inputs between the samples, needed with a model. With ``sigma`` (the state's noise
    std) and ``gain_prior`` each window fits the response's gain (:func:`fitted_gain`); else the
    nominal response is taken as it is."""
    T, h = len(y), (w - 1) // 2
    c, g = window_terms(w, i, model)
    Yw = np.lib.stride_tricks.sliding_window_view(y, w)                   # (T - w + 1, w)
    s = Yw @ c                                                            # samples h .. T-1-h
    if g is not None:
        Uw = np.lib.stride_tricks.sliding_window_view(U, (w - 1, U.shape[1]))[:, 0].reshape(T - w + 1, -1)
        d = Uw @ g.reshape(-1)                                            # the response's part of each centre
        if sigma is not None and gain_prior is not None:
            L, Q = response_terms(w, i, model)
            d = d * fitted_gain(Yw, Uw @ (Q @ L).T, sigma, gain_prior)
        s = s + d
    out = np.empty(T)
    out[h:T - h] = s
    out[:h] = _edge(y[:w], None if model is None else U[:w - 1], i, model)[:h]
    out[T - h:] = _edge(y[T - w:], None if model is None else U[T - w:T - 1], i, model)[w - h:]
    return out


def _check_model(model, n_x: int, U, T: int):
    if model is None:
        return None
    A, B = (np.asarray(m, dtype=float) for m in model)
    if A.shape != (n_x, n_x) or B.ndim != 2 or B.shape[0] != n_x:
        raise ShapeError(f"model must be (A (n_x, n_x), B (n_x, n_u)) with n_x = {n_x}, got shapes "
                         f"{A.shape}, {B.shape}")
    if U is not None and np.shape(U) != (T - 1, B.shape[1]):
        raise ShapeError(f"U must hold the inputs between the samples, ({T - 1}, {B.shape[1]}), got {np.shape(U)}")
    if U is None:
        raise ShapeError("smoothing with a model needs the inputs U between the samples")
    return A, B


def smooth_measurements(Y, noise_std, *, U=None, model=None, target: float = 1.0,
                        max_window: int = MAX_WINDOW,
                        gain_prior: float | None = GAIN_PRIOR) -> tuple[np.ndarray, np.ndarray]:
    """Smooth the measured states ``Y (T, n_x)`` whose sensor noise has standard deviation
    ``noise_std`` (a number, or one per state; 0 leaves that state as it is).

    With ``model = (A, B)`` (a linear model's matrices) and the inputs ``U (T - 1, n_u)`` between
    the samples, what is smoothed is ``y`` less the model's response to the inputs within each
    window, which is added back: a state that an input moves within a step keeps that step, and
    the smoothed record does not carry an input's effect to the samples before it.

    Returns ``(S (T, n_x), windows (n_x,))``: the smoothed states and each state's window (0 where
    it was left as measured). ``target`` is the share of each state's noise variance the smoothing
    may remove on average; ``gain_prior`` the prior std of each window's gain on the model's response
    (``None``: the response as the model gives it); see the module docstring.
    """
    Y = np.asarray(Y, dtype=float)
    if Y.ndim != 2:
        raise ShapeError(f"smooth_measurements needs measured states of shape (T, n_x), got shape {Y.shape}")
    if not np.all(np.isfinite(Y)):
        raise NonFiniteError(f"smooth_measurements needs finite measured states; rows "
                             f"{np.flatnonzero(~np.isfinite(Y).all(axis=1))[:5].tolist()} are not")
    std = per_state_std(noise_std, Y.shape[1])
    if isinstance(target, bool) or not isinstance(target, (int, float)) or not 0 < target < float("inf"):
        raise ConfigError(f"target must be a finite number > 0, got {target!r}")
    _check_gain_prior(gain_prior)
    model = _check_model(model, Y.shape[1], U, Y.shape[0])
    U = None if model is None else np.asarray(U, dtype=float)
    if U is not None and not np.all(np.isfinite(U)):
        raise NonFiniteError(f"smooth_measurements needs finite inputs U; rows "
                             f"{np.flatnonzero(~np.isfinite(U.reshape(len(U), -1)).all(axis=1))[:5].tolist()} are not")
    S, windows = Y.copy(), np.zeros(Y.shape[1], dtype=int)
    widest = min(int(max_window), Y.shape[0] if Y.shape[0] % 2 else Y.shape[0] - 1)
    for i, sigma in enumerate(std):
        if sigma == 0.0:
            continue
        allowed = target * sigma ** 2
        for w in range(MIN_WINDOW, widest + 1, 2):                         # the residual grows with w
            s = smooth_state(Y[:, i], i, w, U, model, sigma, gain_prior)
            if np.mean((Y[:, i] - s) ** 2) > allowed:
                break
            S[:, i], windows[i] = s, w
    return S, windows


def record_windows(records, noise_std, *, inputs=None, model=None, gain_prior: float | None = GAIN_PRIOR) -> np.ndarray:
    """The windows ``(n_x,)`` for smoothing online like the records ``[(T_r, n_x), ...]`` (with their
    ``inputs [(T_r - 1, n_u), ...]`` where there is a ``model``) were smoothed: each state's narrowest
    over the records (0, as measured, if any record left it)."""
    inputs = [None] * len(records) if inputs is None else inputs
    windows = []
    for i, (Y, U) in enumerate(zip(records, inputs)):
        try:
            windows.append(smooth_measurements(Y, noise_std, U=U, model=model, gain_prior=gain_prior)[1])
        except NonFiniteError as err:
            raise NonFiniteError(f"record {i}: {err}") from None
    return np.min(windows, axis=0)


def per_state_std(noise_std, n: int, name: str = "noise_std") -> np.ndarray:
    """``noise_std`` (a number, or one per state; ``None``: 0) as ``(n,)``, each finite and >= 0
    (:class:`ConfigError` naming it ``name`` otherwise)."""
    std = np.zeros(n) if noise_std is None else np.asarray(noise_std, dtype=float)
    std = np.full(n, float(std)) if std.ndim == 0 else std
    if std.shape != (n,) or not np.all(np.isfinite(std)) or np.any(std < 0):
        raise ConfigError(f"{name} must be a finite number >= 0 or one per state ({n}), got {noise_std!r}",
                          field=name)
    return std


def _check_gain_prior(gain_prior) -> None:
    if gain_prior is not None and (isinstance(gain_prior, bool) or not isinstance(gain_prior, (int, float))
                                   or not 0 < gain_prior < float("inf")):
        raise ConfigError(f"gain_prior must be a finite number > 0 or None (the nominal response as it is), "
                          f"got {gain_prior!r}", field="denoise_gain_prior")


class LaggedSmoother:
    r"""Each state smoothed as :func:`smooth_measurements` smooths a whole record (the same values),
    ``lag`` steps late: once sample ``k`` is pushed, sample ``k - lag`` is smoothed by its centred
    window (:func:`window_terms`). The first ``lag + 1`` samples come together when ``2 lag + 1``
    are in, those before a state's first centred window from the cubic fitted over it. A window of
    0 takes the sample as measured.

    Args:
        windows: one odd window >= 5 per state, or 0.
        model: ``(A, B)`` whose response to the inputs is taken out before smoothing, or ``None``.
        noise_std: each state's sensor noise std (a number or one per state), with which each
            window fits the response's gain as :func:`smooth_measurements` does; ``None``: the
            response as the model gives it.
        gain_prior: the prior std of that gain (``None``: the response as the model gives it).

    Shape: :meth:`push` takes ``y (n_x,)`` and the input ``u (n_u,)`` that led to it from the
    previous sample (``None`` for the first), and returns the newly smoothed ``[(j, s_j (n_x,)), ...]``.
    """

    def __init__(self, windows, model=None, noise_std=None, gain_prior: float | None = GAIN_PRIOR) -> None:
        w = np.asarray(windows)
        if w.ndim != 1 or not np.issubdtype(w.dtype, np.integer) or \
                not all(v == 0 or (v >= MIN_WINDOW and v % 2) for v in w.tolist()):
            raise ConfigError(f"windows must be one int per state, each 0 or odd and >= {MIN_WINDOW}, got "
                              f"{np.asarray(windows).tolist()}")
        self.windows = w.astype(int)
        self.model = None if model is None else tuple(np.asarray(m, dtype=float) for m in model)
        if self.model is not None and self.model[0].shape != (len(w), len(w)):
            raise ShapeError(f"model A must be ({len(w)}, {len(w)}), got {self.model[0].shape}")
        self.half = (np.maximum(self.windows, 1) - 1) // 2                # (n_x,)
        self.lag = int(self.half.max(initial=0))
        self.terms = [window_terms(v, i, self.model) if v else None for i, v in enumerate(self.windows.tolist())]
        _check_gain_prior(gain_prior)
        fits = noise_std is not None and gain_prior is not None and self.model is not None
        self.sigma = per_state_std(noise_std, len(w)) if fits else None
        self.gain_prior = gain_prior
        self.responses = [None] * len(w)                                  # Q L: r_perp = Q L u
        for i, v in enumerate(self.windows.tolist()):
            if v and fits:
                L, Q = response_terms(v, i, self.model)
                self.responses[i] = Q @ L
        self.reset()

    def reset(self) -> None:
        """Forget every sample: a new record starts."""
        self.buffer: deque = deque(maxlen=2 * self.lag + 1)
        self.inputs: deque = deque(maxlen=2 * self.lag)
        self.n = 0

    def _centred(self, Y, U, p: int, i: int) -> float:
        c, g = self.terms[i]
        h = self.half[i]
        y = Y[p - h:p + h + 1, i]
        out = c @ y
        if g is None:
            return out
        u = U[p - h:p + h]
        d = float(np.sum(g * u))
        if self.responses[i] is not None:
            d *= float(fitted_gain(y, self.responses[i] @ u.reshape(-1), self.sigma[i], self.gain_prior))
        return out + d

    def push(self, y, u=None) -> list[tuple[int, np.ndarray]]:
        """Take the measured ``y (n_x,)`` and the input ``u (n_u,)`` that led to it (``None`` for the
        first sample); return the samples smoothed by it, ``[(j, s_j (n_x,)), ...]``."""
        if self.n and self.model is not None:                              # the inputs matter with a model only
            if u is None:
                raise ShapeError("a smoother with a model needs the input that led to each sample after the first")
            self.inputs.append(np.asarray(u, dtype=float))
        self.buffer.append(np.asarray(y, dtype=float))
        self.n += 1
        size = 2 * self.lag + 1
        if self.n < size:
            return []
        Y = np.stack(self.buffer)                                         # (2 lag + 1, n_x), oldest first
        U = np.stack(self.inputs) if self.model is not None and self.lag else None
        if self.n == size:                                                # the start, as on a whole record
            S = Y[:self.lag + 1].copy()
            for i, v in enumerate(self.windows.tolist()):
                if not v:
                    continue
                h = self.half[i]
                S[:h, i] = _edge(Y[:v, i], None if U is None else U[:v - 1], i, self.model)[:h]
                for p in range(h, self.lag + 1):
                    S[p, i] = self._centred(Y, U, p, i)
            return [(j, S[j]) for j in range(self.lag + 1)]
        s = Y[self.lag].copy()
        for i, v in enumerate(self.windows.tolist()):
            if v:
                s[i] = self._centred(Y, U, self.lag, i)
        return [(self.n - 1 - self.lag, s)]
