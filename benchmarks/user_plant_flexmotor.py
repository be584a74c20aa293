"""A plant written from the README alone by a first-time user, with nothing of the library
changed for it (``docs/benchmarks.md``): a DC motor driving an inertial load through a flexible
shaft.

    python benchmarks/never_worse.py --scenarios benchmarks.user_plant_flexmotor:flex_motor

``x = [phi shaft twist (rad), w_m motor speed, w_l load speed (rad/s)]``, ``u = [amplifier
command (V)]``, dt = 0.02 s. The plant has a saturating amplifier ``V = 12 tanh(u / 12)`` and a
smoothed Coulomb friction on the load; the practitioner's model is linear (``linearize_at``),
with an ideal amplifier, no Coulomb friction, the load inertia 25 % low, the shaft stiffness 20 %
high, the load damping 30 % low and the torque constant 15 % high. The task takes the load from
rest to 10 rad/s; the residual enters the two speed equations only (the twist's kinematics are
exact). ``state_range`` (for noise) is the user's reading of the task: the twist within 0.2 rad,
the speeds within 20 rad/s.
"""
from __future__ import annotations

import numpy as np
import torch

from mpc import DynamicsModel, MPCSettings, linearize_at, rk4
from mpc.experiment import Scenario

DT = 0.02
P_TRUE = dict(J_m=0.01, J_l=0.05, k=2.0, c=0.02, b_m=0.001, b_l=0.02, K_t=0.1, K_e=0.1, R=1.0, Tc=0.1, Vmax=12.0)
P_NOM = dict(P_TRUE, J_l=0.05 * 0.75, k=2.0 * 1.2, b_l=0.02 * 0.7, K_t=0.1 * 1.15)


def rhs_true(x, u, p=P_TRUE):
    phi, wm, wl = x[..., 0], x[..., 1], x[..., 2]
    V = p["Vmax"] * torch.tanh(u[..., 0] / p["Vmax"])
    i = (V - p["K_e"] * wm) / p["R"]
    shaft = p["k"] * phi + p["c"] * (wm - wl)
    dwm = (p["K_t"] * i - p["b_m"] * wm - shaft) / p["J_m"]
    dwl = (shaft - p["b_l"] * wl - p["Tc"] * torch.tanh(wl / 0.05)) / p["J_l"]
    return torch.stack([wm - wl, dwm, dwl], dim=-1)


def rhs_nominal(x, u, p=P_NOM):
    phi, wm, wl = x[..., 0], x[..., 1], x[..., 2]
    i = (u[..., 0] - p["K_e"] * wm) / p["R"]
    shaft = p["k"] * phi + p["c"] * (wm - wl)
    dwm = (p["K_t"] * i - p["b_m"] * wm - shaft) / p["J_m"]
    dwl = (shaft - p["b_l"] * wl) / p["J_l"]
    return torch.stack([wm - wl, dwm, dwl], dim=-1)


class FlexMotor(DynamicsModel):
    n_x, n_u = 3, 1
    dt = DT

    def rhs(self, x, u):
        return rhs_true(x, u)

    def stage(self, x, u, ctx=None):
        return rk4(self.rhs, x, u, DT, 4)


def nominal_operating_point(w=10.0, p=P_NOM):
    """The practitioner's equilibrium at load speed w (from the nominal model)."""
    load = p["b_l"] * w
    phi = load / p["k"]
    i = (load + p["b_m"] * w) / p["K_t"]
    V = p["R"] * i + p["K_e"] * w
    return np.array([phi, w, w]), np.array([V])


def flex_motor() -> Scenario:
    plant = FlexMotor()
    x_op, u_op = nominal_operating_point()
    nominal = linearize_at(rhs_nominal, x_op, u_op, dt=DT)
    settings = MPCSettings(horizon=25, Q=np.diag([0.01, 0.01, 10.0]), R=np.array([[0.05]]), u_min=-15.0, u_max=15.0,
                           u_ref=u_op)
    return Scenario(name="flex_motor", description="DC motor, flexible shaft, Coulomb friction, saturating amp",
                    plant=plant, nominal=nominal, settings=settings,
                    x0=np.zeros(3), reference=x_op, steps=150, dt=DT,
                    B_n=torch.eye(3, dtype=torch.float64)[:, 1:],   # doubt the two speed equations, not the kinematics
                    B_z=torch.eye(4, dtype=torch.float64),
                    train_x0=[np.array([0.0, 15.0, 15.0]), np.array([0.1, 0.0, 0.0])],
                    test_x0=[np.array([0.0, 5.0, 5.0]), np.array([0.0, 14.0, 14.0]), np.array([-0.05, -3.0, -3.0])],
                    state_names=("twist", "w_motor", "w_load"), input_names=("u_amp",),
                    state_range=(0.2, 20.0, 20.0))
