"""A plant written from the README alone by a first-time user, with nothing of the library
changed for it (``docs/benchmarks.md``): an overhead gantry crane.

    python benchmarks/never_worse.py --scenarios benchmarks.user_plant_crane:crane benchmarks.user_plant_crane:crane_all_states

State x = [p (m), v (m/s), th (rad), w (rad/s)]: the cart's position and velocity, the rope's
angle and rate. Input u = the force on the cart (N), |u| <= 20. dt = 0.05 s.
True plant: the full nonlinear cart-pendulum (cart 2 kg, load 1 kg, rope 0.8 m), Coulomb and
viscous friction on the cart, 2 tanh(v / 0.05) + 1.5 v, and air drag on the load,
0.05 w |w|; RK4 with 4 substeps. Nominal: the small-angle linearisation about the hanging load,
no friction, the load 20 % light (0.8 kg), discretised exactly. The task: move the load from
p = 0 to 1.5 m with the swing kept within 0.3 rad (a soft bound). ``crane`` puts the residual on
the two accelerations, as the user first did; ``crane_all_states`` on all four states (through
the exact discretisation a wrong acceleration also moves the next position and angle).
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from mpc import DynamicsModel, MPCSettings, linearize_at, rk4
from mpc.experiment import Scenario

DT, G = 0.05, 9.81
M_CART, M_LOAD, L_ROPE = 2.0, 1.0, 0.8
M_LOAD_NOMINAL = 0.8                                   # the practitioner's load mass, 20 % low


class Crane(DynamicsModel):
    """The cart-pendulum with friction and drag: ``x = [p, v, th, w]``, ``u = [F]``."""

    n_x, n_u = 4, 1
    dt = DT

    def rhs(self, x, u):
        v, th, w = x[..., 1], x[..., 2], x[..., 3]
        M, m, l = M_CART, M_LOAD, L_ROPE
        friction = 2.0 * torch.tanh(v / 0.05) + 1.5 * v
        drag = 0.05 * w * torch.abs(w)                 # a torque on the rope angle
        s, c = torch.sin(th), torch.cos(th)
        # [[M + m, m l c], [m l c, m l^2]] [p'', th''] = [F - F_f + m l w^2 s, -m g l s - drag]
        r1 = u[..., 0] - friction + m * l * w**2 * s
        r2 = -m * G * l * s - drag
        a11, a12, a22 = M + m, m * l * c, m * l**2
        det = a11 * a22 - a12**2
        return torch.stack([v, (a22 * r1 - a12 * r2) / det, w, (a11 * r2 - a12 * r1) / det], dim=-1)

    def stage(self, x, u, ctx=None):
        return rk4(self.rhs, x, u, DT, 4)


def nominal_rhs(x, u):
    """Small angles, no friction, no drag, the load 20 % light."""
    v, th, w = x[..., 1], x[..., 2], x[..., 3]
    F = u[..., 0]
    M, m, l = M_CART, M_LOAD_NOMINAL, L_ROPE
    return torch.stack([v, (F + m * G * th) / M, w, -(F + (M + m) * G * th) / (M * l)], dim=-1)


def crane() -> Scenario:
    inf = np.inf
    settings = MPCSettings(horizon=30, Q=np.diag([10.0, 1.0, 5.0, 0.5]), R=np.array([[0.01]]), u_min=-20.0,
                           u_max=20.0, x_min=[-inf, -inf, -0.3, -inf], x_max=[inf, inf, 0.3, inf])
    B_n = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0], [0.0, 1.0]], dtype=torch.float64)
    return Scenario(name="crane", description="gantry crane against its small-angle linearisation, load 20 % light",
                    plant=Crane(), nominal=linearize_at(nominal_rhs, np.zeros(4), np.zeros(1), dt=DT, method="exact"),
                    settings=settings, x0=np.zeros(4), reference=np.array([1.5, 0.0, 0.0, 0.0]), steps=120, dt=DT,
                    B_n=B_n, B_z=torch.eye(5, dtype=torch.float64),
                    train_x0=[np.array([0.5, 0.0, 0.0, 0.0]), np.array([0.0, 0.0, 0.2, 0.0]),
                              np.array([-0.5, 0.5, 0.0, 0.0])],
                    test_x0=[np.array([0.3, 0.0, 0.0, 0.0]), np.array([0.0, 0.0, 0.15, 0.0]),
                             np.array([-0.3, 0.0, -0.1, 0.0]), np.array([0.8, -0.3, 0.0, 0.5])],
                    state_names=("p", "v", "th", "w"), input_names=("F",))


def crane_all_states() -> Scenario:
    return replace(crane(), name="crane_all_states", B_n=torch.eye(4, dtype=torch.float64))
