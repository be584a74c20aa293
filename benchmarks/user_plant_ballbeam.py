"""Ball on a beam, written from the esn-mpc README alone.

x = [r (m), r_dot (m/s), theta (rad), theta_dot (rad/s)], u = [torque on the beam (N m)], dt = 0.05 s.

True plant (Lagrangian, rolling ball):
    (J_b/R^2 + m) r_dd = m r th_d^2 - m g sin(th)
    (m r^2 + J + J_b) th_dd = u - 2 m r r_d th_d - m g r cos(th) - c_v th_d
integrated by RK4 with 4 substeps per sample.

Nominal model: the linearisation at r = 0, theta = 0, u = 0, without friction and with the beam
inertia J 30 % too high (0.026 instead of 0.02), discretised exactly (zero-order hold,
linearize_at(method="exact")).

Reference: ball at r = 0.2 m, at rest, beam level. There r_dd = 0 needs sin(theta) = 0, so
theta = 0, and theta_dd = 0 needs u = m g r cos(0) = m g 0.2 = 0.2158 N m: u_ref = m g r_ref.
(The nominal model keeps the -m g r term in its linearisation, so it agrees on this equilibrium.)
"""
import numpy as np
import torch

from mpc import DynamicsModel, MPCSettings, linearize_at, rk4
from mpc.experiment import Scenario

M, RAD, J_BEAM, G, C_V = 0.11, 0.015, 0.02, 9.81, 0.05
J_BALL = 0.4 * M * RAD ** 2
DT = 0.05
R_REF = 0.2
U_REF = M * G * R_REF
U_MAX = 3.0


class BallBeam(DynamicsModel):
    n_x, n_u = 4, 1
    dt = DT

    def rhs(self, x, u):
        r, rd, th, thd = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
        tau = u[..., 0]
        r_dd = (M * r * thd ** 2 - M * G * torch.sin(th)) / (J_BALL / RAD ** 2 + M)
        th_dd = (tau - 2 * M * r * rd * thd - M * G * r * torch.cos(th) - C_V * thd) / (M * r ** 2 + J_BEAM + J_BALL)
        return torch.stack([rd, r_dd, thd, th_dd], dim=-1)

    def stage(self, x, u, ctx=None):
        return rk4(self.rhs, x, u, DT, 4)


def practitioner_rhs(x, u):
    """What a practitioner writes: no friction, beam inertia 30 % high, evaluated at r = 0."""
    j_nom = 1.3 * J_BEAM
    r, rd, th, thd = x[0], x[1], x[2], x[3]
    r_dd = (M * r * thd ** 2 - M * G * torch.sin(th)) / (J_BALL / RAD ** 2 + M)
    th_dd = (u[0] - 2 * M * r * rd * thd - M * G * r * torch.cos(th)) / (M * r ** 2 + j_nom + J_BALL)
    return torch.stack([rd, r_dd, thd, th_dd])


def nominal_model(method="exact"):
    return linearize_at(practitioner_rhs, np.zeros(4), np.zeros(1), dt=DT, method=method)


REFERENCE = np.array([R_REF, 0.0, 0.0, 0.0])


def settings(**kw):
    base = dict(horizon=20, Q=np.diag([1000.0, 1.0, 10.0, 0.1]), R=np.array([[0.1]]),
                u_min=-U_MAX, u_max=U_MAX, u_ref=np.array([U_REF]),
                x_min=np.array([-0.5, -np.inf, -0.6, -np.inf]), x_max=np.array([0.5, np.inf, 0.6, np.inf]))
    base.update(kw)
    return MPCSettings(**base)


def ballbeam() -> Scenario:
    return Scenario(
        name="ballbeam", description="ball and beam against its ZOH linearisation at r=0 (J 30 % high, no friction)",
        plant=BallBeam(), nominal=nominal_model(), settings=settings(),
        x0=np.zeros(4), reference=REFERENCE, steps=100, dt=DT,
        B_n=torch.eye(4, dtype=torch.float64), B_z=torch.eye(5, dtype=torch.float64),
        train_x0=[np.array([-0.2, 0.0, 0.0, 0.0]), np.array([0.4, 0.0, 0.1, 0.0]), np.array([0.1, 0.2, -0.1, 0.0])],
        test_x0=[np.array([0.1, 0.0, 0.0, 0.0]), np.array([-0.1, 0.1, 0.0, 0.0]),
                 np.array([0.35, 0.0, -0.05, 0.0]), np.array([0.0, 0.0, 0.1, 0.3])],
        state_range=np.array([0.5, 0.5, 0.2, 1.0]),
        state_names=("r", "r_dot", "theta", "theta_dot"), input_names=("torque",))


def ballbeam_beam_rows() -> Scenario:
    """The residual on the beam's rows only (theta, theta_dot)."""
    sc = ballbeam()
    B_n = torch.zeros(4, 2, dtype=torch.float64)
    B_n[2, 0] = B_n[3, 1] = 1.0
    sc.B_n = B_n
    sc.name = "ballbeam_beam_rows"
    return sc


def ballbeam_noisy() -> Scenario:
    sc = ballbeam()
    sc.measurement_noise = 0.01
    sc.name = "ballbeam_noisy"
    return sc
