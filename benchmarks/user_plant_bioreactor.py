"""A chemostat with substrate-inhibited (Haldane) growth, written from the README alone.

    python evaluate.py --gap benchmarks.user_plant_bioreactor:bioreactor
    python train.py --scenario benchmarks.user_plant_bioreactor:bioreactor && python evaluate.py

- ``x = [X, S]``: biomass and substrate (g/L); ``u = [D, S_f]``: dilution rate (1/h) and feed
  substrate concentration (g/L), hard bounds D in [0.05, 0.6], S_f in [5, 40]; dt = 0.5 h.
- true plant: dX/dt = (mu(S) - D) X, dS/dt = D (S_f - S) - mu(S) X / Y,
  mu(S) = mu_max S / (K_s + S + S^2 / K_i), mu_max 0.5 1/h, K_s 1.0 g/L, K_i 20 g/L, Y 0.5.
- the practitioner's model: mu_max 16 % low (0.42), K_i 20 % low (16), Y 20 % high (0.6),
  linearised at its own steady state for D = 0.25 1/h, S_f = 20 g/L.
- the reference: the true plant's steady state on the stable (low-substrate) branch for
  D = 0.3 1/h, S_f = 20 g/L; ``u_ref`` is that input.
"""
from __future__ import annotations

import numpy as np
import torch
from scipy.optimize import fsolve

from mpc import DynamicsModel, MPCSettings, linearize_at, rk4
from mpc.experiment import Scenario

DT = 0.5                                     # h
SUBSTEPS = 5
TRUE = dict(mu_max=0.5, K_s=1.0, K_i=20.0, Y=0.5)
PRACT = dict(mu_max=0.42, K_s=1.0, K_i=16.0, Y=0.6)
U_MIN, U_MAX = np.array([0.05, 5.0]), np.array([0.6, 40.0])


def haldane(S, p):
    S = torch.clamp(S, min=0.0)
    return p["mu_max"] * S / (p["K_s"] + S + S ** 2 / p["K_i"])


def chemostat_rhs(x, u, p):
    X, S = x[..., 0], x[..., 1]
    D, S_f = u[..., 0], u[..., 1]
    mu = haldane(S, p)
    return torch.stack([(mu - D) * X, D * (S_f - S) - mu * X / p["Y"]], dim=-1)


def steady_state(p, D, S_f, S_guess=1.0):
    """The low-substrate (stable) steady state for inputs (D, S_f): mu(S) = D, X = Y (S_f - S)."""
    mu = lambda s: p["mu_max"] * s / (p["K_s"] + s + s ** 2 / p["K_i"])
    S = float(fsolve(lambda s: mu(s[0]) - D, [S_guess])[0])
    return np.array([p["Y"] * (S_f - S), S])


class Chemostat(DynamicsModel):
    """The true plant: x = [X, S] (g/L), u = [D (1/h), S_f (g/L)], dt = 0.5 h."""
    n_x, n_u = 2, 2

    def rhs(self, x, u):
        return chemostat_rhs(x, u, TRUE)

    def stage(self, x, u, ctx=None):
        return rk4(self.rhs, x, u, DT, SUBSTEPS)


def bioreactor() -> Scenario:
    plant = Chemostat()
    u_ref = np.array([0.3, 20.0])
    x_ref = steady_state(TRUE, *u_ref)                          # about [9.14, 1.72]
    u_op = np.array([0.25, 20.0])
    x_op = steady_state(PRACT, *u_op)                           # about [10.95, 1.75]
    nominal = linearize_at(lambda x, u: chemostat_rhs(x, u, PRACT), x_op, u_op, dt=DT)
    settings = MPCSettings(horizon=20, Q=np.diag([1.0, 2.0]), R=np.diag([20.0, 0.005]),
                           R_delta=np.diag([5.0, 0.002]), u_ref=u_ref,
                           u_min=U_MIN, u_max=U_MAX, x_min=[0.0, 0.0], x_max=[25.0, 40.0])
    return Scenario(name="bioreactor",
                    description="Haldane chemostat against a linearised model with mu_max, K_i, Y off",
                    plant=plant, nominal=nominal, settings=settings,
                    x0=np.array([3.0, 8.0]), reference=x_ref, steps=80, dt=DT,
                    B_n=torch.eye(2, dtype=torch.float64), B_z=torch.eye(4, dtype=torch.float64),
                    train_x0=[np.array([14.0, 0.5]), np.array([6.0, 4.0]), np.array([2.0, 1.0])],
                    test_x0=[np.array([4.0, 6.0]), np.array([12.0, 3.0]), np.array([8.0, 0.8]),
                             np.array([2.5, 2.5]), np.array([15.0, 1.0]), np.array([5.0, 10.0])],
                    state_names=("biomass X", "substrate S"), input_names=("dilution D", "feed S_f"),
                    state_range=[15.0, 10.0])
