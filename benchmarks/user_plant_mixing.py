"""A plant written from the README alone: a two-input, two-output mixing tank.

    python train.py --scenario benchmarks.user_plant_mixing:mixing && python evaluate.py

``x = [liquid level h (m), tank temperature T (deg C)]``, ``u = [hot flow, cold flow]`` (m^3/s,
each in [0, 0.04]), dt = 5 s. Outflow through a valve, k sqrt(h); the temperature's balance is
bilinear, (q_h (T_h - T) + q_c (T_c - T)) / (A h). The practitioner's model is the same equations
linearised at h = 1 m, T = 40 deg C, with the cross-section 15 % high and the valve coefficient
10 % low. Set point change at step 60 from (1.0 m, 40 C) to (1.4 m, 50 C).
"""
from __future__ import annotations

import numpy as np
import torch

from mpc import DynamicsModel, MPCSettings, linearize_at, rk4
from mpc.experiment import Scenario

MIX_DT, MIX_STEPS, MIX_HORIZON = 5.0, 120, 20
T_HOT, T_COLD, U_MAX = 70.0, 15.0, 0.04
TRUE = dict(A=1.0, k=0.02)
PRACTITIONER = dict(A=1.15, k=0.018)


def mixing_rhs(x, u, p):
    h = torch.clamp(x[..., 0], min=1e-3)
    temp = x[..., 1]
    qh, qc = u[..., 0], u[..., 1]
    dh = (qh + qc - p["k"] * torch.sqrt(h)) / p["A"]
    dT = (qh * (T_HOT - temp) + qc * (T_COLD - temp)) / (p["A"] * h)
    return torch.stack([dh, dT], dim=-1)


def holding_flows(h, temp, k=TRUE["k"]):
    """The hot and cold flows that hold level h and temperature temp on the true plant."""
    q = k * np.sqrt(h)
    qh = q * (temp - T_COLD) / (T_HOT - T_COLD)
    return np.array([qh, q - qh])


class MixingTank(DynamicsModel):
    """The tank, integrated by RK4 (4 substeps a step)."""

    n_x, n_u = 2, 2
    dt = MIX_DT

    def rhs(self, x, u):
        return mixing_rhs(x, u, TRUE)

    def stage(self, x, u, ctx=None):
        return rk4(self.rhs, x, u, MIX_DT, 4)


def mixing() -> Scenario:
    x_op = np.array([1.0, 40.0])
    u_op = holding_flows(*x_op)
    ref = np.zeros((MIX_STEPS + MIX_HORIZON, 2))
    ref[:60] = x_op
    ref[60:] = [1.4, 50.0]
    nominal = linearize_at(lambda x, u: mixing_rhs(x, u, PRACTITIONER), x_op, u_op, dt=MIX_DT)
    settings = MPCSettings(horizon=MIX_HORIZON, Q=np.diag([100.0, 1.0]), R=np.diag([100.0, 100.0]),
                           R_delta=np.diag([1e4, 1e4]), u_ref=u_op, u_min=0.0, u_max=U_MAX,
                           x_min=[0.2, -np.inf], x_max=[1.8, np.inf])
    return Scenario(name="mixing", description="mixing tank (level, temperature) against a linearisation "
                    "with a wrong cross-section and valve", plant=MixingTank(), nominal=nominal,
                    settings=settings, x0=np.array([0.6, 30.0]), reference=ref, steps=MIX_STEPS, dt=MIX_DT,
                    B_n=torch.eye(2, dtype=torch.float64), B_z=torch.eye(4, dtype=torch.float64),
                    train_x0=[np.array([1.5, 55.0]), np.array([0.4, 20.0])],
                    test_x0=[np.array([0.8, 50.0]), np.array([1.3, 25.0]), np.array([0.3, 45.0]),
                             np.array([1.7, 35.0])],
                    state_names=("level", "temperature"), input_names=("hot flow", "cold flow"),
                    state_range=[2.0, 55.0],
                    input_reference=np.array([holding_flows(*row) for row in ref]))
