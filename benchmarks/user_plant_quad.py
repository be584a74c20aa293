"""A plant written from the README alone by a first-time user, with nothing of the library
changed for it (``docs/benchmarks.md``): a planar quadrotor moving 4 m across and 1 m up.

    python benchmarks/never_worse.py --scenarios benchmarks.user_plant_quad:quad

x = [px, pz, theta, vx, vz, omega], u = [T1 (right rotor), T2 (left rotor)], each in [0, T_MAX].
True plant: rigid body, linear and quadratic drag, rotational drag, rotor 2 10 % weak, ground effect
``1 + 0.2 exp(-z / 0.25)``. Nominal: the hover linearisation of the ideal model (no drag, equal
rotors, the mass 4 % high). Its gap is small (nominal 2159.30 against the oracle's 2094.13 from x0).
"""
from __future__ import annotations

import numpy as np
import torch

from mpc import DynamicsModel, MPCSettings, linearize_at, rk4
from mpc.experiment import Scenario

G = 9.81
M_TRUE, M_NOM = 1.0, 1.04      # nominal mass 4 % off
I_YY, ARM = 0.012, 0.2          # pitch inertia (kg m^2), rotor arm (m)
T_MAX = 10.0                    # per rotor (N)
DT = 0.05
WEAK = 0.9                      # rotor 2 is 10 % weaker
C_LIN, C_QUAD = 0.25, 0.15      # translational drag (N/(m/s), N/(m/s)^2)
C_ROT = 0.002                   # rotational drag
GE_GAIN, GE_HEIGHT = 0.2, 0.25  # ground effect: thrust x (1 + GE_GAIN exp(-z / GE_HEIGHT))


class PlanarQuad(DynamicsModel):
    """True plant: rigid body, drag (linear + quadratic), weak rotor 2, ground effect."""
    n_x, n_u = 6, 2
    dt = DT

    def rhs(self, x, u):
        z, th, vx, vz, om = x[..., 1], x[..., 2], x[..., 3], x[..., 4], x[..., 5]
        ge = 1.0 + GE_GAIN * torch.exp(-torch.clamp(z, min=0.0) / GE_HEIGHT)
        t1 = u[..., 0] * ge
        t2 = WEAK * u[..., 1] * ge
        thrust = t1 + t2
        ax = (-thrust * torch.sin(th) - C_LIN * vx - C_QUAD * vx * torch.abs(vx)) / M_TRUE
        az = (thrust * torch.cos(th) - M_TRUE * G - C_LIN * vz - C_QUAD * vz * torch.abs(vz)) / M_TRUE
        aom = (ARM * (t1 - t2) - C_ROT * om) / I_YY
        return torch.stack([vx, vz, om, ax, az, aom], dim=-1)

    def stage(self, x, u, ctx=None):
        return rk4(self.rhs, x, u, DT, 2)


def ideal_rhs(x, u):
    """What the practitioner models: no drag, equal rotors, no ground effect, mass M_NOM."""
    th, vx, vz, om = x[..., 2], x[..., 3], x[..., 4], x[..., 5]
    thrust = u[..., 0] + u[..., 1]
    ax = -thrust * torch.sin(th) / M_NOM
    az = thrust * torch.cos(th) / M_NOM - G
    aom = ARM * (u[..., 0] - u[..., 1]) / I_YY
    return torch.stack([vx, vz, om, ax, az, aom], dim=-1)


def quad() -> Scenario:
    plant = PlanarQuad()
    target = np.array([4.0, 1.5, 0.0, 0.0, 0.0, 0.0])      # 4 m lateral, 1 m up
    u_hover = np.full(2, M_NOM * G / 2)                      # the nominal model's hover input
    nominal = linearize_at(ideal_rhs, target, u_hover, dt=DT)   # hover linearisation, exact discretisation
    settings = MPCSettings(horizon=25, Q=np.diag([10.0, 10.0, 1.0, 0.5, 0.5, 0.05]), R=np.diag([0.02, 0.02]),
                           u_min=0.0, u_max=T_MAX, u_ref=u_hover,
                           x_min=[-np.inf, 0.0, -0.8, -np.inf, -np.inf, -np.inf],
                           x_max=[np.inf, np.inf, 0.8, np.inf, np.inf, np.inf])
    B_z = torch.zeros(7, 8, dtype=torch.float64)              # everything but the lateral position
    for i, j in enumerate([1, 2, 3, 4, 5, 6, 7]):
        B_z[i, j] = 1.0
    return Scenario(name="quad", description="planar quadrotor, 4 m move, against its hover linearisation",
                    plant=plant, nominal=nominal, settings=settings,
                    x0=np.array([0.0, 0.5, 0.0, 0.0, 0.0, 0.0]), reference=target, steps=100, dt=DT,
                    B_n=torch.eye(6, dtype=torch.float64), B_z=B_z,
                    train_x0=[np.array([-1.0, 1.0, 0.0, 0.0, 0.0, 0.0]), np.array([1.0, 2.5, 0.0, 0.0, 0.0, 0.0])],
                    test_x0=[np.array([0.5, 1.0, 0.0, 0.0, 0.0, 0.0]), np.array([-0.5, 2.0, 0.0, 0.0, 0.0, 0.0]),
                             np.array([1.0, 0.3, 0.0, 0.0, 0.0, 0.0])],
                    state_range=np.array([5.0, 2.0, 1.0, 4.0, 2.0, 5.0]),
                    state_names=("x", "z", "pitch", "vx", "vz", "pitch_rate"), input_names=("T1", "T2"))
