"""A plant written from the README alone by a first-time user, with nothing of the library
changed for it (``docs/benchmarks.md``): a car's lateral dynamics, its front tyres driven past
their peak force, against the linear bicycle model.

    python benchmarks/never_worse.py --scenarios benchmarks.user_plant_vehicle:vehicle_slalom benchmarks.user_plant_vehicle:vehicle

``x = [v_y, r, e_y, e_psi]`` (lateral velocity m/s, yaw rate rad/s, lateral offset m, heading
error rad), ``u = [delta]`` (front steering angle, +-0.3 rad), dt = 0.05 s, 15 m/s forward.
True plant: Pacejka magic-formula tyres (peak mu F_z, C = 1.3: the force falls a little past the
peak). Nominal: the linear bicycle model with linear tyres, the front cornering stiffness 25 %
high, the rear 20 % low, the mass 10 % and the yaw inertia 20 % low. The residual is learned on
``v_y`` and ``r`` from ``v_y``, ``r`` and ``delta``. ``vehicle``: a lane change from 4 m off the
centre (little to recover); ``vehicle_slalom``: a slalom of 2.25 m and 3.5 s, where the nominal
controller slides.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import torch

from mpc import DynamicsModel, MPCSettings, linearize_at, rk4
from mpc.experiment import Scenario

VX = 15.0          # m/s, constant forward speed
DT = 0.05          # s
G = 9.81

# true vehicle
M, IZ, LF, LR = 1500.0, 2500.0, 1.2, 1.6
CF, CR = 80_000.0, 100_000.0   # cornering stiffness per axle, N/rad
MU = 0.9
FZF, FZR = M * G * LR / (LF + LR), M * G * LF / (LF + LR)
PAC_C = 1.3


def pacejka(alpha, c_alpha, fz):
    d = MU * fz
    b = c_alpha / (PAC_C * d)
    return d * torch.sin(PAC_C * torch.atan(b * alpha))


class Bicycle(DynamicsModel):
    """Dynamic bicycle model, Pacejka tyres, road straight (reference curvature zero)."""
    n_x, n_u = 4, 1
    dt = DT

    def rhs(self, x, u):
        vy, r, epsi = x[..., 0], x[..., 1], x[..., 3]
        delta = u[..., 0]
        alpha_f = delta - torch.atan((vy + LF * r) / VX)
        alpha_r = -torch.atan((vy - LR * r) / VX)
        fyf, fyr = pacejka(alpha_f, CF, FZF), pacejka(alpha_r, CR, FZR)
        dvy = (fyf * torch.cos(delta) + fyr) / M - VX * r
        dr = (LF * fyf * torch.cos(delta) - LR * fyr) / IZ
        dey = vy * torch.cos(epsi) + VX * torch.sin(epsi)
        depsi = r
        return torch.stack([dvy, dr, dey, depsi], dim=-1)

    def stage(self, x, u, ctx=None):
        return rk4(self.rhs, x, u, DT, 2)


# what the practitioner models: linear tyres, stiffnesses 25 % / 20 % high, mass 10 % low, inertia 20 % low
CF_N, CR_N, M_N, IZ_N = 1.25 * CF, 0.8 * CR, 0.9 * M, 0.8 * IZ


def nominal_rhs(x, u):
    vy, r, epsi, delta = x[0], x[1], x[3], u[0]
    fyf = CF_N * (delta - (vy + LF * r) / VX)
    fyr = CR_N * (-(vy - LR * r) / VX)
    return torch.stack([(fyf + fyr) / M_N - VX * r, (LF * fyf - LR * fyr) / IZ_N, vy + VX * epsi, r])


def vehicle() -> Scenario:
    plant = Bicycle()
    x_op, u_op = np.zeros(4), np.zeros(1)
    nominal = linearize_at(nominal_rhs, x_op, u_op, dt=DT)
    settings = MPCSettings(horizon=30, Q=np.diag([0.1, 1.0, 2.0, 5.0]), R=np.array([[1.0]]),
                           R_delta=np.array([[20.0]]), u_min=-0.3, u_max=0.3)
    B_n = torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0], [0.0, 0.0]], dtype=torch.float64)  # v_y, r doubted
    B_z = torch.tensor([[1.0, 0, 0, 0, 0], [0, 1.0, 0, 0, 0], [0, 0, 0, 0, 1.0]], dtype=torch.float64)  # v_y, r, delta
    return Scenario(name="vehicle", description="bicycle model, Pacejka tyres, against linear tyres",
                    plant=plant, nominal=nominal, settings=settings,
                    x0=np.array([0.0, 0.0, 4.0, 0.0]),          # 4 m off the lane centre: a hard lane change
                    reference=np.zeros(4), steps=100, dt=DT,
                    B_n=B_n, B_z=B_z,
                    train_x0=[np.array([0.0, 0.0, -3.0, 0.0]), np.array([0.0, 0.0, 2.0, 0.1])],
                    test_x0=[np.array([0.0, 0.0, 3.0, 0.0]), np.array([0.0, 0.0, -4.5, 0.0]),
                             np.array([0.5, 0.2, 1.0, -0.1])],
                    state_range=np.array([2.0, 1.0, 5.0, 0.5]),
                    state_names=("v_y", "r", "e_y", "e_psi"), input_names=("delta",))


def slalom_reference(steps=100, horizon=30, amp=2.25, period=3.5):
    """A slalom: e_y_ref = amp sin(2 pi t / period), with consistent heading and yaw-rate targets."""
    t = np.arange(steps + horizon + 1) * DT
    w = 2 * np.pi / period
    ey = amp * np.sin(w * t)
    epsi = amp * w * np.cos(w * t) / VX
    r = -amp * w * w * np.sin(w * t) / VX
    return np.stack([np.zeros_like(t), r, ey, epsi], axis=1)


def vehicle_slalom() -> Scenario:
    """The same car through a slalom (2.25 m, 3.5 s period), from the lane centre."""
    sc = vehicle()
    return dataclasses.replace(sc, name="vehicle_slalom", description="bicycle model through a slalom",
                               x0=np.zeros(4), reference=slalom_reference(),
                               train_x0=[np.array([0.0, 0.0, -1.0, 0.0]), np.array([0.0, 0.0, 1.0, 0.05])],
                               test_x0=[np.array([0.0, 0.0, 0.5, 0.0]), np.array([0.0, 0.0, -1.5, 0.0]),
                                        np.array([0.3, 0.1, 0.0, -0.05])])
