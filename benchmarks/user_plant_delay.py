"""A plant written from the README alone by a first-time user, with nothing of the library
changed for it (``docs/benchmarks.md``): a steam-heated heat exchanger with a transport delay.

    python benchmarks/never_worse.py --scenarios benchmarks.user_plant_delay:hx_delay [--measurement-noise 0.01]

State x = [T_out (degC), u(k-1), u(k-2), ..., u(k-D)]: the outlet temperature and a shift
register of the past valve openings. Input u = steam valve opening in [0, 1]. dt = 2 s.
True plant: the valve acts after D = 5 samples (10 s), installed valve characteristic
v(u) = u (1.3 - 0.3 u), heat-transfer coefficient rising with temperature.
Nominal: first-order linear at the operating point, dead time 4 samples (one short),
gain 15 % low, time constant 15 % long.
"""
from __future__ import annotations

import numpy as np
import torch

from mpc import DynamicsModel, MPCSettings, linearize_at, rk4
from mpc.experiment import Scenario

DT = 2.0
D = 5                 # true dead time (samples)
D_NOM = 4             # the practitioner's dead time
TAU, T_IN, T_S, K = 20.0, 20.0, 150.0, 0.05


def valve(u):
    return u * (1.3 - 0.3 * u)


def h(T):
    return 1.0 + 0.004 * (T - 60.0)


def temp_rhs(T, u):
    """dT/dt with T (..., 1), u (..., 1) the delayed valve opening."""
    return (T_IN - T) / TAU + K * h(T) * valve(u) * (T_S - T)


def u_steady(T):
    v = (T - T_IN) / (TAU * K * h(T) * (T_S - T))
    return (1.3 - np.sqrt(1.69 - 1.2 * v)) / 0.6


class HeatExchangerDelay(DynamicsModel):
    n_x, n_u = 1 + D, 1
    dt = DT

    def stage(self, x, u, ctx=None):
        T = x[..., :1]
        u_del = x[..., D:D + 1]                      # u(k-D)
        T_next = rk4(temp_rhs, T, u_del, DT, 4)
        reg = torch.cat([u[..., :1], x[..., 1:D]], dim=-1)   # shift: [u(k), u(k-1), .., u(k-D+1)]
        return torch.cat([T_next, reg], dim=-1)


def state_at(T, u_hist=None):
    """A start: temperature T with the register holding u_hist (default: T's steady input)."""
    u = u_steady(T) if u_hist is None else u_hist
    return np.concatenate([[T], np.full(D, u)])


T_OP = 65.0
U_OP = float(u_steady(T_OP))


def practitioner(x, u):
    """Discrete first-order model with dead time D_NOM, gain -15 %, time constant +15 %."""
    # the true plant's linearisation at the operating point
    a = 1.0 / TAU + K * h(T_OP) * valve(U_OP) - K * 0.004 * valve(U_OP) * (T_S - T_OP)
    b = K * h(T_OP) * (1.3 - 0.6 * U_OP) * (T_S - T_OP)
    tau_true, gain_true = 1.0 / a, b / a
    tau_n, gain_n = 1.15 * tau_true, 0.85 * gain_true
    phi = float(np.exp(-DT / tau_n))
    T_next = T_OP + phi * (x[0] - T_OP) + gain_n * (1.0 - phi) * (x[D_NOM] - U_OP)
    reg = torch.cat([u[:1], x[1:D]])
    return torch.cat([T_next.reshape(1), reg])


def reference_profile(steps, horizon):
    r = np.tile(state_at(T_OP), (steps + horizon + 1, 1))
    r[:, 1:] = U_OP
    r[: steps // 3, 0] = 65.0
    r[steps // 3: 2 * steps // 3, 0] = 50.0
    r[2 * steps // 3:, 0] = 75.0
    return r


def hx_delay() -> Scenario:
    plant = HeatExchangerDelay()
    x_op = state_at(T_OP)
    nominal = linearize_at(practitioner, x_op, [U_OP])      # discrete-time: no dt
    steps, N = 150, 20
    Q = np.diag([1.0] + [0.0] * D)
    settings = MPCSettings(horizon=N, Q=Q, R=np.array([[1.0]]), R_delta=np.array([[20.0]]),
                           u_min=0.0, u_max=1.0, u_ref=[U_OP])
    B_n = torch.zeros(1 + D, 1, dtype=torch.float64)
    B_n[0, 0] = 1.0                                         # only the temperature equation is doubted
    return Scenario(name="hx_delay", description="heat exchanger, 10 s dead time; nominal: 8 s, gain -15 %, tau +15 %",
                    plant=plant, nominal=nominal, settings=settings,
                    x0=state_at(40.0), reference=reference_profile(steps, N), steps=steps, dt=DT,
                    B_n=B_n, B_z=torch.eye(2 + D, dtype=torch.float64),
                    train_x0=[state_at(30.0), state_at(80.0), state_at(55.0, 0.0)],
                    test_x0=[state_at(35.0), state_at(50.0), state_at(85.0), state_at(60.0, 1.0),
                             state_at(70.0, 0.2), state_at(45.0, 0.9)],
                    state_range=np.array([65.0] + [0.0] * D),
                    state_names=("T_out",) + tuple(f"u_k-{i}" for i in range(1, D + 1)),
                    input_names=("valve",))
