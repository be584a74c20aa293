"""A plant written from the README alone by a first-time user, with nothing of the library
changed for it (``docs/benchmarks.md``): a surge tank whose level is set through an
equal-percentage valve with a lagged actuator.

    python benchmarks/never_worse.py --scenarios benchmarks.user_plant_surge:surge_tank [--measurement-noise 0.01]

``x = [h, v]`` (level in m, valve stem position in [0, 1]), ``u = [valve command]`` in [0, 1], dt = 1 s.

True plant:       dh/dt = (qmax * R**(v - 1) - k * sqrt(h)) / A,   dv/dt = (u - v) / tau_v
Practitioner:     linear valve through the origin and the design point (q = c v), A +20 %,
                  k -15 %, tau_v +25 %; linearised at the operating point (exact discretisation).
"""
from __future__ import annotations

import numpy as np
import torch

from mpc import DynamicsModel, MPCSettings, linearize_at, rk4
from mpc.experiment import Scenario

A, K, QMAX, RANGE, TAU_V, DT = 1.5, 0.4, 1.2, 20.0, 3.0, 1.0
H_OP = 2.0
Q_OP = K * np.sqrt(H_OP)
V_OP = 1.0 + np.log(Q_OP / QMAX) / np.log(RANGE)     # valve position that holds H_OP (about 0.75)


class SurgeTank(DynamicsModel):
    n_x, n_u = 2, 1
    dt = DT

    def rhs(self, x, u):
        h, v = x[..., 0], x[..., 1]
        q_in = QMAX * RANGE ** (v - 1.0)                        # equal-percentage characteristic
        q_out = K * torch.sqrt(torch.clamp(h, min=1e-6))       # gravity outflow
        return torch.stack([(q_in - q_out) / A, (u[..., 0] - v) / TAU_V], dim=-1)

    def stage(self, x, u, ctx=None):
        return rk4(self.rhs, x, u, DT, 4)


def practitioner(x, u):
    """What the engineer modelled: a linear valve, and A, k, tau_v off by 20 %, -15 %, +25 %."""
    c = Q_OP / V_OP                                            # linear valve through the design point
    h, v = x[0], x[1]
    q_out = 0.85 * K * torch.sqrt(torch.clamp(h, min=1e-6))
    return torch.stack([(c * v - q_out) / (1.2 * A), (u[0] - v) / (1.25 * TAU_V)])


def surge_tank() -> Scenario:
    x_op = np.array([H_OP, V_OP])
    nominal = linearize_at(practitioner, x_op, [V_OP], dt=DT)
    settings = MPCSettings(horizon=20, Q=np.diag([10.0, 0.1]), R=np.array([[1.0]]), u_ref=[V_OP],
                           u_min=0.0, u_max=1.0, x_min=[0.2, 0.0], x_max=[3.8, 1.0])
    return Scenario(name="surge_tank", description="surge tank, equal-percentage valve, lagged actuator, "
                    "against a linear-valve linearisation 15-25 % off", plant=SurgeTank(), nominal=nominal,
                    settings=settings, x0=np.array([1.0, 0.55]), reference=x_op, steps=150, dt=DT,
                    B_n=torch.eye(2, dtype=torch.float64), B_z=torch.eye(3, dtype=torch.float64),
                    train_x0=[np.array([3.2, 0.9]), np.array([0.6, 0.5])],
                    test_x0=[np.array([0.5, 0.4]), np.array([3.0, 0.85]), np.array([1.5, 0.7]),
                             np.array([3.5, 0.6])],
                    state_range=np.array([4.0, 1.0]),
                    state_names=("level", "valve"), input_names=("valve_cmd",))
