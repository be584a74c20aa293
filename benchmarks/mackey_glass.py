"""The Mackey-Glass series, generated here (no download).

    dx/dt = beta x(t - tau) / (1 + x(t - tau)^n) - gamma x(t),
    beta = 0.2, gamma = 0.1, n = 10, tau = 17,

integrated by RK4 with step ``h = 0.1`` (the delayed value held at the
nearest stored grid point, linear interpolation for the half step), sampled
every ``1.0`` time unit, constant history ``x = 1.2``; a transient of 1000
samples is dropped, then the series is scaled to [-1, 1].
"""
from __future__ import annotations

import numpy as np

BETA, GAMMA, POWER = 0.2, 0.1, 10


def mackey_glass(n_samples: int, tau: float = 17.0, h: float = 0.1, sample_every: float = 1.0,
                 x0: float = 1.2, transient: int = 1000) -> np.ndarray:
    per = int(round(sample_every / h))
    lag = int(round(tau / h))
    total = (n_samples + transient) * per
    x = np.empty(total + lag + 1)
    x[: lag + 1] = x0
    f = lambda xt, xd: BETA * xd / (1 + xd ** POWER) - GAMMA * xt
    for i in range(lag, lag + total):
        xd0, xd1 = x[i - lag], x[i - lag + 1]
        xdm = 0.5 * (xd0 + xd1)
        k1 = f(x[i], xd0)
        k2 = f(x[i] + 0.5 * h * k1, xdm)
        k3 = f(x[i] + 0.5 * h * k2, xdm)
        k4 = f(x[i] + h * k3, xd1)
        x[i + 1] = x[i] + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    s = x[lag::per][transient: transient + n_samples]
    return 2 * (s - s.min()) / (s.max() - s.min()) - 1
