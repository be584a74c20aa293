"""A plant written from the README alone by a first-time user, with nothing of the library
changed for it (``docs/benchmarks.md``): a heated two-body thermal process with coolant flow and
a lagged sensor.

    python benchmarks/never_worse.py --scenarios benchmarks.user_plant_thermal:thermal --measurement-noise 0.01

``x = [T1 heater block, T2 product, T3 sensor at the pipe's end]`` (deg C above ambient),
``u = [heater command, coolant flow]``, dt = 0.5 s. The plant has a saturating heater
(``Pmax tanh(u / Pmax)``), a radiation-like loss ``r T1^2``, a bilinear coolant term ``u2 T2``
and a first-order pipe for the transport lag; the practitioner's model is the same equations
linearised at an operating point with the parameters 10-30 % off and no radiation loss. The
product's set point steps 20 -> 26 -> 14 over 240 steps.
"""
from __future__ import annotations

import numpy as np
import torch

from mpc import DynamicsModel, MPCSettings, linearize_at, rk4
from mpc.experiment import Scenario

DT = 0.5


def thermal_rhs(x, u, C1=1.0, C2=2.0, k12=0.5, h1=0.05, r=0.002, pmax=15.0, cw=0.5, tau=3.0, sat=True):
    T1, T2, T3 = x[..., 0], x[..., 1], x[..., 2]
    heat = pmax * torch.tanh(u[..., 0] / pmax) if sat else u[..., 0]
    dT1 = (heat - k12 * (T1 - T2) - h1 * T1 - r * T1 * T1) / C1
    dT2 = (k12 * (T1 - T2) - cw * u[..., 1] * T2) / C2
    dT3 = (T2 - T3) / tau
    return torch.stack([dT1, dT2, dT3], dim=-1)


class Thermal(DynamicsModel):
    n_x, n_u = 3, 2
    dt = DT

    def rhs(self, x, u):
        return thermal_rhs(x, u)

    def stage(self, x, u, ctx=None):
        return rk4(self.rhs, x, u, DT, 2)


X_OP = np.array([30.0, 20.0, 20.0])
# heater holding T1=30: k12*10 + h1*30 + r*900 = 8.3 = 15 tanh(u/15)
U_OP = np.array([15.0 * np.arctanh(8.3 / 15.0), 0.5])

def _steady(T2, flow=0.5):
    T1 = T2 * (1.0 + 0.5 * flow / 0.5)
    return np.array([T1, T2, T2])


STEPS, HORIZON = 240, 20
# set points of the product temperature: 20, then 26, then 14 (the heater's gain changes threefold)
REFERENCE = np.array([_steady(20.0)] * 80 + [_steady(26.0)] * 80 + [_steady(14.0)] * (80 + HORIZON))


def practitioner(x, u):
    # same structure, parameters 10-30 % off, no radiation loss; heater gain from a mis-identified pmax
    return thermal_rhs(x, u, C1=1.2, C2=1.6, k12=0.6, h1=0.06, r=0.0, pmax=12.0, cw=0.6, tau=2.4)


def thermal() -> Scenario:
    plant = Thermal()
    nominal = linearize_at(practitioner, X_OP, U_OP, dt=DT)
    settings = MPCSettings(horizon=HORIZON, Q=np.diag([0.01, 0.01, 5.0]), R=np.diag([0.01, 1.0]),
                           u_min=[0.0, 0.0], u_max=[25.0, 2.0], u_ref=U_OP)
    return Scenario(name="thermal", description="thermal process, saturating heater, lagged sensor",
                    plant=plant, nominal=nominal, settings=settings,
                    x0=X_OP.copy(), reference=REFERENCE, steps=STEPS, dt=DT,
                    B_n=torch.eye(3, dtype=torch.float64), B_z=torch.eye(5, dtype=torch.float64),
                    train_x0=[np.array([38.0, 28.0, 30.0]), np.array([15.0, 8.0, 5.0])],
                    test_x0=[np.array([26.0, 18.0, 15.0]), np.array([35.0, 24.0, 25.0]), np.array([18.0, 10.0, 12.0])],
                    state_range=(30.0, 20.0, 20.0),
                    state_names=("T1", "T2", "T3"), input_names=("heater", "coolant"))
