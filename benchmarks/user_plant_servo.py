"""A plant written from the README alone after every default was settled, to check the defaults on
one they were not chosen on (``docs/benchmarks.md``): a DC motor swinging an unbalanced arm.

    python benchmarks/never_worse.py --scenarios benchmarks.user_plant_servo:servo --measurement-noise 0.01

``x = [arm angle (rad), speed (rad/s), armature current (A)]``, ``u`` the armature voltage (V),
dt = 0.02 s. The plant has Coulomb friction (smoothed), the arm's gravity torque and the coil's
inductance; the practitioner's model is linear: no Coulomb friction and no arm (the gravity
torque left out), the inertia 20 % low, the viscous friction 50 % low, the torque constant 10 %
high and the resistance 15 % low. An angle trajectory (+1 rad, then -0.5 rad), soft current
bounds and an input-rate weight.
"""
from __future__ import annotations

import numpy as np
import torch

from mpc import DynamicsModel, MPCSettings, linearize_at, rk4
from mpc.experiment import Scenario

SERVO_DT, SERVO_STEPS, SERVO_HORIZON = 0.02, 150, 20
TRUE = dict(J=0.01, b=0.02, K=0.5, R=2.0, L=0.05, Tc=0.3, ws=0.5, mgl=0.6)
PRACTITIONER = dict(J=0.008, b=0.01, K=0.55, R=1.7, L=0.05, Tc=0.0, ws=0.5, mgl=0.0)


def servo_rhs(x, u, p):
    th, w, i = x[..., 0], x[..., 1], x[..., 2]
    torque = p["K"] * i - p["b"] * w - p["Tc"] * torch.tanh(w / p["ws"]) - p["mgl"] * torch.sin(th)
    return torch.stack([w, torque / p["J"], (u[..., 0] - p["R"] * i - p["K"] * w) / p["L"]], dim=-1)


class Servo(DynamicsModel):
    """The motor and arm, integrated by RK4 (4 substeps a step)."""

    n_x, n_u = 3, 1
    dt = SERVO_DT

    def stage(self, x, u, ctx=None):
        return rk4(lambda a, b: servo_rhs(a, b, TRUE), x, u, SERVO_DT, 4)


def servo() -> Scenario:
    ref = np.zeros((SERVO_STEPS + SERVO_HORIZON, 3))                   # the horizon's rows past the run too
    ref[:75, 0], ref[75:, 0] = 1.0, -0.5
    nominal = linearize_at(lambda x, u: servo_rhs(x, u, PRACTITIONER), np.zeros(3), np.zeros(1), dt=SERVO_DT)
    settings = MPCSettings(horizon=SERVO_HORIZON, Q=np.diag([10.0, 0.01, 0.0]), R=np.array([[0.01]]),
                           R_delta=np.array([[0.001]]), u_min=-12.0, u_max=12.0,
                           x_min=[-np.inf, -np.inf, -6.0], x_max=[np.inf, np.inf, 6.0])
    return Scenario(name="servo", description="DC motor with an unbalanced arm against a linear motor model",
                    plant=Servo(), nominal=nominal, settings=settings, x0=np.zeros(3), reference=ref,
                    steps=SERVO_STEPS, dt=SERVO_DT, B_n=torch.eye(3, dtype=torch.float64),
                    B_z=torch.eye(4, dtype=torch.float64),
                    train_x0=[np.array([0.5, 0.0, 0.0]), np.array([-1.0, 2.0, 0.0])],
                    test_x0=[np.array([1.5, 0.0, 0.0]), np.array([-0.5, -3.0, 1.0]), np.array([0.2, 5.0, 0.0])],
                    state_names=("angle", "speed", "current"), input_names=("voltage",),
                    state_range=[np.pi, 20.0, 10.0])
