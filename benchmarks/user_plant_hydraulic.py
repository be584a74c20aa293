"""A plant written from the README alone: a valve-controlled hydraulic cylinder positioning a load.

    python train.py --scenario benchmarks.user_plant_hydraulic:hydraulic && python evaluate.py

``x = [piston position (m), piston velocity (m/s), load pressure pL (MPa)]``, ``u`` the servo
valve's spool command in [-1, 1] (1 = fully open), dt = 0.01 s. A symmetric cylinder (area
1e-3 m^2, 10 kN at the 10 MPa supply) pushes a 1000 kg load against a 50 kN/m spring; 1 L of
oil between valve and piston gives a hydraulic natural frequency of about 12 Hz (lightly
damped, zeta ~ 0.1). The true valve is a critically centred 4-way orifice,
``Q = Kv u sqrt(Ps - sign(u) pL)``; internal leakage, viscous and (smoothed) Coulomb seal
friction. The practitioner's model linearises the valve at its null (flow gain
``Kv sqrt(Ps)``, pressure gain 0 at u = 0, pL = 0), takes the data-sheet bulk modulus
(25 % above the effective one of the plant, whose oil holds some air) and has no Coulomb
friction. Position set points +50 mm, then -30 mm; soft bounds +-0.1 m and +-9 MPa. No relief
valve or cavitation is modelled: a decelerated load can push pL past Ps.
"""
from __future__ import annotations

import numpy as np
import torch

from mpc import DynamicsModel, MPCSettings, linearize_at, rk4
from mpc.experiment import Scenario

HYD_DT, HYD_STEPS, HYD_HORIZON, HYD_SUBSTEPS = 0.01, 150, 20, 10
PS = 10.0                      # supply pressure (MPa), tank at 0
AREA = 1.0e-3                  # piston area (m^2)
MASS = 1000.0                  # moving mass (kg)
SPRING = 5.0e4                 # load spring (N/m)
VISCOUS = 5.0e3                # viscous friction (N s/m)
Q_RATED = 3.33e-4              # no-load flow at full opening (m^3/s, 20 L/min)
KV = Q_RATED / np.sqrt(PS)     # orifice coefficient (m^3/s per sqrt(MPa))
VT = 1.0e-3                    # total compressed volume (m^3)
LEAK = 2.0e-6                  # internal leakage (m^3/s per MPa)
TRUE = dict(beta=1400.0, coulomb=500.0, v_s=0.005)              # effective bulk modulus (MPa), seal friction (N)
PRACTITIONER = dict(beta=1750.0, coulomb=0.0, v_s=0.005)        # data-sheet bulk modulus, no Coulomb friction


def piston_accel(x, p):
    pos, vel, p_l = x[..., 0], x[..., 1], x[..., 2]
    force = AREA * p_l * 1e6 - SPRING * pos - VISCOUS * vel - p["coulomb"] * torch.tanh(vel / p["v_s"])
    return force / MASS


def true_rhs(x, u):
    vel, p_l, spool = x[..., 1], x[..., 2], u[..., 0]
    drop = torch.clamp(PS - torch.sign(spool) * p_l, min=1e-3)    # pressure across the metering edge
    flow = KV * spool * torch.sqrt(drop)
    dp = 4.0 * TRUE["beta"] / VT * (flow - AREA * vel - LEAK * p_l)
    return torch.stack([vel, piston_accel(x, TRUE), dp], dim=-1)


def practitioner_rhs(x, u):
    vel, p_l, spool = x[..., 1], x[..., 2], u[..., 0]
    flow = KV * np.sqrt(PS) * spool                                 # flow gain at the null, pressure gain 0
    dp = 4.0 * PRACTITIONER["beta"] / VT * (flow - AREA * vel - LEAK * p_l)
    return torch.stack([vel, piston_accel(x, PRACTITIONER), dp], dim=-1)


class HydraulicCylinder(DynamicsModel):
    """The valve, the oil column and the load, integrated by RK4 (10 substeps a step)."""

    n_x, n_u = 3, 1
    dt = HYD_DT

    def stage(self, x, u, ctx=None):
        return rk4(true_rhs, x, u, HYD_DT, HYD_SUBSTEPS)


def hold_pressure(pos):
    """The load pressure (MPa) that holds ``pos`` against the spring. The spool command that holds it
    (the leakage flow, 0.015 at +50 mm) is left out of ``u_ref``: one ``u_ref`` serves both set points."""
    return SPRING * pos / AREA / 1e6


def hydraulic() -> Scenario:
    p1, p2 = hold_pressure(0.05), hold_pressure(-0.03)
    ref = np.zeros((HYD_STEPS + HYD_HORIZON, 3))                       # the horizon's rows past the run too
    ref[:75] = [0.05, 0.0, p1]
    ref[75:] = [-0.03, 0.0, p2]
    nominal = linearize_at(practitioner_rhs, np.zeros(3), np.zeros(1), dt=HYD_DT)
    settings = MPCSettings(horizon=HYD_HORIZON, Q=np.diag([1.0e4, 10.0, 0.0]), R=np.array([[1.0]]),
                           R_delta=np.array([[0.1]]), u_min=-1.0, u_max=1.0,
                           x_min=[-0.1, -np.inf, -9.0], x_max=[0.1, np.inf, 9.0])
    return Scenario(name="hydraulic", description="valve-controlled cylinder against a valve linearised at its null",
                    plant=HydraulicCylinder(), nominal=nominal, settings=settings, x0=np.zeros(3), reference=ref,
                    steps=HYD_STEPS, dt=HYD_DT, B_n=torch.eye(3, dtype=torch.float64),
                    B_z=torch.eye(4, dtype=torch.float64),
                    train_x0=[np.array([0.03, 0.0, 1.5]), np.array([-0.06, 0.0, -3.0])],
                    test_x0=[np.array([0.08, 0.0, 4.0]), np.array([-0.02, 0.1, -1.0]),
                             np.array([0.0, -0.2, 0.0])],
                    state_names=("position (m)", "velocity (m/s)", "load pressure (MPa)"), input_names=("spool",),
                    state_range=[0.1, 0.5, 10.0])
