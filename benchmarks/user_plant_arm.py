"""A plant written from the README alone by a first-time user, with nothing of the library
changed for it (``docs/benchmarks.md``): a planar two-link arm in the vertical plane, two joint
torques, the first MIMO plant of this kind; on it the defaults lose on some unseen starts.

    python benchmarks/never_worse.py --scenarios benchmarks.user_plant_arm:arm benchmarks.user_plant_arm:arm_rates

x = [q1, q2, dq1, dq2] (rad, rad/s), u = [tau1, tau2] (N m), dt = 0.02 s.
True plant: full rigid-body dynamics (configuration-dependent inertia, Coriolis, gravity)
plus joint friction (viscous + smoothed Coulomb).
Nominal: a practitioner's model with the second link's mass 30 % too high and no friction,
linearised at the operating point (exact discretisation). ``arm_rates``: the residual on the
two rate equations only.
"""
from __future__ import annotations

import numpy as np
import torch

from mpc import DynamicsModel, MPCSettings, linearize_at, rk4
from mpc.experiment import Scenario

DT = 0.02
G = 9.81
L1, LC1, LC2 = 1.0, 0.5, 0.5
M1 = 1.0


def arm_rhs(x, u, m2=1.0, b=1.0, fc=1.5):
    q1, q2, dq1, dq2 = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
    I1, I2 = M1 * L1 ** 2 / 12, m2 * L1 ** 2 / 12
    c2, s2 = torch.cos(q2), torch.sin(q2)
    m11 = M1 * LC1 ** 2 + m2 * (L1 ** 2 + LC2 ** 2 + 2 * L1 * LC2 * c2) + I1 + I2
    m12 = m2 * (LC2 ** 2 + L1 * LC2 * c2) + I2
    m22 = m2 * LC2 ** 2 + I2
    h = -m2 * L1 * LC2 * s2
    cor1 = h * (2 * dq1 * dq2 + dq2 ** 2)
    cor2 = -h * dq1 ** 2
    g1 = (M1 * LC1 + m2 * L1) * G * torch.cos(q1) + m2 * LC2 * G * torch.cos(q1 + q2)
    g2 = m2 * LC2 * G * torch.cos(q1 + q2)
    f1 = b * dq1 + fc * torch.tanh(dq1 / 0.05)
    f2 = b * dq2 + fc * torch.tanh(dq2 / 0.05)
    r1 = u[..., 0] - cor1 - g1 - f1
    r2 = u[..., 1] - cor2 - g2 - f2
    det = m11 * m22 - m12 ** 2
    a1 = (m22 * r1 - m12 * r2) / det
    a2 = (-m12 * r1 + m11 * r2) / det
    return torch.stack([dq1, dq2, a1, a2], dim=-1)


class TwoLinkArm(DynamicsModel):
    n_x, n_u = 4, 2
    dt = DT

    def rhs(self, x, u):
        return arm_rhs(x, u)

    def stage(self, x, u, ctx=None):
        return rk4(self.rhs, x, u, DT, 2)


def practitioner(x, u):
    """Unbatched (like the quickstart's): m2 30 % heavy, no friction."""
    return arm_rhs(x, u, m2=1.3, b=0.0, fc=0.0)


X_OP = np.array([np.pi / 4, np.pi / 4, 0.0, 0.0])


def gravity_torque(q, m2):
    q1, q2 = q
    g1 = (M1 * LC1 + m2 * L1) * G * np.cos(q1) + m2 * LC2 * G * np.cos(q1 + q2)
    g2 = m2 * LC2 * G * np.cos(q1 + q2)
    return np.array([g1, g2])


U_OP_NOM = gravity_torque(X_OP[:2], 1.3)     # what the practitioner thinks holds the set point
U_OP_TRUE = gravity_torque(X_OP[:2], 1.0)


def settings():
    return MPCSettings(horizon=25, Q=np.diag([20.0, 20.0, 0.5, 0.5]), R=np.diag([0.01, 0.01]),
                       u_min=[-30.0, -12.0], u_max=[30.0, 12.0], u_ref=U_OP_NOM)


def arm(B_n=None) -> Scenario:
    plant = TwoLinkArm()
    nominal = linearize_at(practitioner, X_OP, U_OP_NOM, dt=DT)
    if B_n is None:
        B_n = torch.eye(4, dtype=torch.float64)
    return Scenario(name="arm", description="two-link arm vs a linearised, frictionless, heavy model",
                    plant=plant, nominal=nominal, settings=settings(),
                    x0=np.array([1.2, 0.3, 0.0, 0.0]), reference=X_OP, steps=150, dt=DT,
                    B_n=B_n, B_z=torch.eye(6, dtype=torch.float64),
                    train_x0=[np.array([1.3, -0.2, 0.0, 0.0]), np.array([0.3, 1.2, 0.5, -0.5])],
                    test_x0=[np.array([0.0, 0.0, 0.0, 0.0]), np.array([0.1, 0.2, 0.0, 0.0]),
                             np.array([0.5, 1.3, 0.0, 0.0])],
                    state_range=np.array([1.5, 1.5, 3.0, 3.0]),
                    state_names=("q1", "q2", "dq1", "dq2"), input_names=("tau1", "tau2"))


def arm_rates() -> Scenario:
    """B_n on the two rate equations only."""
    B_n = torch.zeros(4, 2, dtype=torch.float64)
    B_n[2, 0] = B_n[3, 1] = 1.0
    sc = arm(B_n)
    sc.name = "arm_rates"
    return sc
