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
over ``w`` samples, centred, so it needs the whole record: for phase 2). It uses no model, so it
does not pull the record towards the nominal model that the residual is meant to correct (a
Kalman smoother on the nominal model does, and lost most of the gain on a spring-damper whose
nominal model has no spring). Each state's window is the widest for which the smoothing removes
no more than the noise, the discrepancy principle:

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
from scipy.signal import savgol_coeffs, savgol_filter

from .errors import ConfigError, NonFiniteError, ShapeError

#: The local polynomial's degree and the narrowest and widest windows tried.
ORDER, MIN_WINDOW, MAX_WINDOW = 3, 5, 61


def smooth_measurements(Y, noise_std, *, target: float = 1.0,
                        max_window: int = MAX_WINDOW) -> tuple[np.ndarray, np.ndarray]:
    """Smooth the measured states ``Y (T, n_x)`` whose sensor noise has standard deviation
    ``noise_std`` (a number, or one per state; 0 leaves that state as it is).

    Returns ``(S (T, n_x), windows (n_x,))``: the smoothed states and each state's window (0 where
    it was left as measured). ``target`` is the share of each state's noise variance the smoothing
    may remove on average (see the module docstring).
    """
    Y = np.asarray(Y, dtype=float)
    if Y.ndim != 2:
        raise ShapeError(f"smooth_measurements needs measured states of shape (T, n_x), got shape {Y.shape}")
    if not np.all(np.isfinite(Y)):
        raise NonFiniteError(f"smooth_measurements needs finite measured states; rows "
                             f"{np.flatnonzero(~np.isfinite(Y).all(axis=1))[:5].tolist()} are not")
    std = np.asarray(noise_std, dtype=float)
    if std.ndim == 0:
        std = np.full(Y.shape[1], float(std))
    if std.shape != (Y.shape[1],) or not np.all(np.isfinite(std)) or np.any(std < 0):
        raise ConfigError(f"noise_std must be a finite number >= 0 or one per state ({Y.shape[1]}), got {noise_std!r}")
    if isinstance(target, bool) or not isinstance(target, (int, float)) or not 0 < target < float("inf"):
        raise ConfigError(f"target must be a finite number > 0, got {target!r}")
    S, windows = Y.copy(), np.zeros(Y.shape[1], dtype=int)
    widest = min(int(max_window), Y.shape[0] if Y.shape[0] % 2 else Y.shape[0] - 1)
    for i, sigma in enumerate(std):
        if sigma == 0.0:
            continue
        allowed = target * sigma ** 2
        for w in range(MIN_WINDOW, widest + 1, 2):                         # the residual grows with w
            s = savgol_filter(Y[:, i], w, ORDER, mode="interp")
            if np.mean((Y[:, i] - s) ** 2) > allowed:
                break
            S[:, i], windows[i] = s, w
    return S, windows


def record_windows(records, noise_std) -> np.ndarray:
    """The windows ``(n_x,)`` for smoothing online like the records ``[(T_r, n_x), ...]`` were
    smoothed: each state's narrowest over the records (0, as measured, if any record left it)."""
    return np.min([smooth_measurements(Y, noise_std)[1] for Y in records], axis=0)


class LaggedSmoother:
    r"""Each state smoothed as :func:`smooth_measurements` smooths a whole record (the same values),
    ``lag`` steps late: once sample ``k`` is pushed, sample ``k - lag`` is smoothed by its centred
    window ``s_{j,i} = sum_m c_{i,m} y_{j+m,i}``, ``|m| <= (w_i - 1) / 2``. The first ``lag + 1``
    samples come together when ``2 lag + 1`` are in, from the polynomial fitted over the first window
    (``mode="interp"``). A window of 0 takes the sample as measured.

    Args:
        windows: one odd window >= 5 per state, or 0.

    Shape: :meth:`push` takes ``y (n_x,)`` and returns the newly smoothed ``[(j, s_j (n_x,)), ...]``.
    """

    def __init__(self, windows) -> None:
        w = np.asarray(windows)
        if w.ndim != 1 or not np.issubdtype(w.dtype, np.integer) or \
                not all(v == 0 or (v >= MIN_WINDOW and v % 2) for v in w.tolist()):
            raise ConfigError(f"windows must be one int per state, each 0 or odd and >= {MIN_WINDOW}, got "
                              f"{np.asarray(windows).tolist()}")
        self.windows = w.astype(int)
        self.half = (np.maximum(self.windows, 1) - 1) // 2                # (n_x,)
        self.lag = int(self.half.max(initial=0))
        self.coeffs = [savgol_coeffs(v, ORDER, use="dot") if v else None for v in self.windows.tolist()]
        self.reset()

    def reset(self) -> None:
        """Forget every sample: a new record starts."""
        self.buffer: deque = deque(maxlen=2 * self.lag + 1)
        self.n = 0

    def push(self, y) -> list[tuple[int, np.ndarray]]:
        self.buffer.append(np.asarray(y, dtype=float))
        self.n += 1
        size = 2 * self.lag + 1
        if self.n < size:
            return []
        B = np.stack(self.buffer)                                         # (2 lag + 1, n_x), oldest first
        if self.n == size:                                                # the start, as on a whole record
            S = B.copy()
            for i, v in enumerate(self.windows.tolist()):
                if v:
                    S[:, i] = savgol_filter(B[:, i], v, ORDER, mode="interp")
            return [(j, S[j]) for j in range(self.lag + 1)]
        s = B[self.lag].copy()
        for i, c in enumerate(self.coeffs):
            if c is not None:
                h = self.half[i]
                s[i] = c @ B[self.lag - h:self.lag + h + 1, i]
        return [(self.n - 1 - self.lag, s)]
