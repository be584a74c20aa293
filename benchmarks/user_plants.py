"""Four plants written from the README alone, as a user brings one: the defaults were not chosen
on them, and they are not used to choose any. They check what the defaults do on plants of
another kind (``docs/benchmarks.md``, *Plants no setting was chosen on*):

    python benchmarks/never_worse.py --scenarios benchmarks.user_plants:quad_tank benchmarks.user_plants:maglev \
        benchmarks.user_plants:heater benchmarks.user_plants:ship

- ``quad_tank``: the quadruple-tank level process (Johansson's constants, minimum-phase
  setting), ``x = [h1, h2, h3, h4]`` (cm), ``u = [v1, v2]`` pump voltages (V), dt = 10 s; the
  practitioner's outlet areas 20 % low, pump gains 12 % high, valve splits 14 % / 17 % low;
  ``u_ref``, ``R_delta`` and soft level bounds set.
- ``maglev``: a steel ball under an electromagnet (open-loop unstable), ``x = [gap y (cm),
  velocity v (cm/s, + away from the magnet), coil current i (A)]``, ``u`` the coil voltage (V),
  dt = 0.01 s; the practitioner's force constant 20 % low, magnet offset 25 % low, coil
  resistance 15 % high, inductance 25 % high, no air drag.
- ``heater``: two heaters on one board with lagging sensors (a TCLab-like process),
  ``x = [T_H1, T_H2, T_S1, T_S2]`` (deg C), ``u = [Q1, Q2]`` heater power (%), dt = 10 s; the
  practitioner's Newton cooling with a datasheet coefficient and no radiation (about 40 % of
  the heat loss near the operating point missed), heater gains 15 % high, heat capacity 20 %
  high, coupling 25 % low; ``u_ref`` set, a set-point step from a warm board.
- ``ship``: ship heading with a Norrbin (cubic) yaw damping and a rudder servo, course-unstable,
  ``x = [heading (rad), yaw rate (rad/s), rudder angle (rad)]``, ``u`` the rudder command
  (rad), dt = 0.5 s, a steady wind moment; the practitioner's linear Nomoto model (no cubic
  term, no wind) with the gain 27 % low, time constant 25 % high, instability 40 % low and a
  25 % faster servo; ``R_delta`` and soft yaw-rate bounds set, a heading trajectory (+0.6 rad,
  then -0.3 rad).
"""
from __future__ import annotations

import numpy as np
import torch
from scipy.optimize import fsolve

from mpc import DynamicsModel, MPCSettings, linearize_at, rk4
from mpc.experiment import Scenario

G = 981.0
TANK_DT = 10.0
TRUE = dict(A=(28.0, 32.0, 28.0, 32.0), a=(0.071, 0.057, 0.071, 0.057), k=(3.33, 3.35), gam=(0.70, 0.60))
# the practitioner's parameters: outlet areas 20 % low, pump gains 12 % high, valve splits 14 % / 17 % low
PRACT = dict(A=(28.0, 32.0, 28.0, 32.0), a=(0.057, 0.046, 0.057, 0.046), k=(3.73, 3.75), gam=(0.60, 0.50))


def tank_rhs(x, u, p):
    A, a, k, (g1, g2) = p["A"], p["a"], p["k"], p["gam"]
    q = [a[i] * torch.sqrt(2 * G * torch.clamp(x[..., i], min=1e-3)) for i in range(4)]   # outflows
    v1, v2 = u[..., 0], u[..., 1]
    return torch.stack([(-q[0] + q[2] + g1 * k[0] * v1) / A[0],
                        (-q[1] + q[3] + g2 * k[1] * v2) / A[1],
                        (-q[2] + (1 - g2) * k[1] * v2) / A[2],
                        (-q[3] + (1 - g1) * k[0] * v1) / A[3]], dim=-1)


def steady_state(v, p=TRUE):
    (a1, a2, a3, a4), (k1, k2), (g1, g2) = p["a"], p["k"], p["gam"]
    v1, v2 = v
    h3 = ((1 - g2) * k2 * v2 / a3) ** 2 / (2 * G)
    h4 = ((1 - g1) * k1 * v1 / a4) ** 2 / (2 * G)
    h1 = ((g1 * k1 * v1 + (1 - g2) * k2 * v2) / a1) ** 2 / (2 * G)
    h2 = ((g2 * k2 * v2 + (1 - g1) * k1 * v1) / a2) ** 2 / (2 * G)
    return np.array([h1, h2, h3, h4])


class QuadTank(DynamicsModel):
    n_x, n_u = 4, 2

    def rhs(self, x, u):
        return tank_rhs(x, u, TRUE)

    def stage(self, x, u, ctx=None):
        return rk4(self.rhs, x, u, TANK_DT, 4)


def quad_tank() -> Scenario:
    plant = QuadTank()
    u_op = np.array([3.0, 3.0])
    x_op = steady_state(u_op)                                   # [12.26, 12.78, 1.63, 1.41]
    practitioner = lambda x, u: tank_rhs(x, u, PRACT)
    nominal = linearize_at(practitioner, x_op, u_op, dt=TANK_DT)     # affine, exact discretisation
    settings = MPCSettings(horizon=20, Q=np.diag([1.0, 1.0, 0.1, 0.1]), R=0.1 * np.eye(2),
                           u_min=[0.0, 0.0], u_max=[6.0, 6.0], u_ref=u_op, R_delta=np.diag([1.0, 1.0]),
                           x_min=[0.0, 0.0, 0.0, 0.0], x_max=[14.0, 14.0, 20.0, 20.0])
    return Scenario(name="quad_tank", description="quadruple tank, Johansson's constants, nominal model 12-20 % off",
                    plant=plant, nominal=nominal, settings=settings,
                    x0=steady_state([2.0, 2.0]), reference=x_op, steps=60, dt=TANK_DT,
                    B_n=torch.eye(4, dtype=torch.float64), B_z=torch.eye(6, dtype=torch.float64),
                    train_x0=[steady_state(v) for v in [(1.5, 2.0), (4.0, 3.5), (3.0, 2.0), (2.0, 3.5)]],
                    test_x0=[steady_state(v) for v in [(2.5, 3.5), (3.5, 2.5), (1.8, 1.8), (3.8, 3.8),
                                                       (2.2, 3.0), (3.2, 2.2)]],
                    state_range=np.array([20.0, 20.0, 5.0, 5.0]),
                    state_names=("h1", "h2", "h3", "h4"), input_names=("v1", "v2"))


D, R_COIL, L_COIL, B_AIR = 0.2, 10.0, 0.4, 1.0
C_FORCE = G * (D + np.log1p(np.exp(10.0)) / 10.0) ** 2         # so that i = 1 A holds the ball at y = 1 cm
MAGLEV_DT = 0.01


def maglev_rhs(x, u, c=C_FORCE, d=D, r=R_COIL, l=L_COIL, b=B_AIR):
    y, v, i = x[..., 0], x[..., 1], x[..., 2]
    gap = d + torch.nn.functional.softplus(y, beta=10.0)   # ~ y + d above 0.3 cm; bounded force at contact
    acc = G - c * i ** 2 / gap ** 2 - b * v
    di = (u[..., 0] - r * i) / l
    return torch.stack([v, acc, di], dim=-1)


class MagLev(DynamicsModel):
    n_x, n_u = 3, 1

    def rhs(self, x, u):
        return maglev_rhs(x, u)

    def stage(self, x, u, ctx=None):
        return rk4(self.rhs, x, u, MAGLEV_DT, 4)


def held(y):
    """The ball at rest at gap y, held there by the true plant's current."""
    gap = D + np.log1p(np.exp(10.0 * y)) / 10.0
    return np.array([y, 0.0, gap * np.sqrt(G / C_FORCE)])


def maglev() -> Scenario:
    plant = MagLev()
    x_op, u_op = np.array([1.0, 0.0, 1.0]), np.array([10.0])
    # the practitioner's model: force constant 20 % low, magnet offset 25 % low, coil resistance 15 % high,
    # inductance 25 % high, no air drag; linearised at the operating point, exact discretisation
    practitioner = lambda x, u: maglev_rhs(x, u, c=0.8 * C_FORCE, d=0.75 * D, r=1.15 * R_COIL,
                                           l=1.25 * L_COIL, b=0.0)
    nominal = linearize_at(practitioner, x_op, u_op, dt=MAGLEV_DT)
    settings = MPCSettings(horizon=20, Q=np.diag([100.0, 0.01, 1.0]), R=np.array([[0.01]]), u_ref=u_op,
                           u_min=0.0, u_max=25.0, x_min=[0.3, -np.inf, 0.0], x_max=[2.5, np.inf, np.inf])
    return Scenario(name="maglev", description="magnetic levitation against a linearisation with 15-25 % wrong "
                                               "parameters", plant=plant, nominal=nominal, settings=settings,
                    x0=held(1.5), reference=x_op, steps=100, dt=MAGLEV_DT,
                    B_n=torch.eye(3, dtype=torch.float64), B_z=torch.eye(4, dtype=torch.float64),
                    train_x0=[held(0.7), held(1.3)],
                    test_x0=[held(0.6), held(0.8), held(1.2), held(1.4), np.array([1.2, 5.0, 1.0])],
                    state_range=np.array([1.0, 20.0, 1.0]),
                    state_names=("gap", "velocity", "current"), input_names=("voltage",))


T_AMB, SIGMA, HEATER_DT = 23.0, 5.67e-8, 10.0                  # deg C, W/m^2/K^4, s


class TwoHeater(DynamicsModel):
    """Two heaters on one board, each with a sensor that lags it: x = [T_H1, T_H2, T_S1, T_S2] (deg C),
    u = [Q1, Q2] heater power (%). Natural convection whose coefficient grows with the temperature
    rise (h ~ dT^0.25, smoothed at zero), radiation to ambient and between the heaters."""

    n_x, n_u = 4, 2
    m_cp, area, area_s, h0, dT0, eps, alpha, tau_s = 2.0, 1.0e-3, 2.0e-4, 8.0, 20.0, 0.9, (0.010, 0.0075), 25.0

    def rhs(self, x, u):
        th1, th2, ts1, ts2 = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
        k1, k2, ka = th1 + 273.15, th2 + 273.15, T_AMB + 273.15
        d1, d2 = th1 - T_AMB, th2 - T_AMB
        h1 = self.h0 * ((d1 ** 2 + 1.0) ** 0.5 / self.dT0) ** 0.25
        h2 = self.h0 * ((d2 ** 2 + 1.0) ** 0.5 / self.dT0) ** 0.25
        rad = self.eps * SIGMA
        q12 = 10.0 * self.area_s * (th2 - th1) + rad * self.area_s * (k2 ** 4 - k1 ** 4)
        dth1 = (-h1 * self.area * d1 + rad * self.area * (ka ** 4 - k1 ** 4) + q12 + self.alpha[0] * u[..., 0]) / self.m_cp
        dth2 = (-h2 * self.area * d2 + rad * self.area * (ka ** 4 - k2 ** 4) - q12 + self.alpha[1] * u[..., 1]) / self.m_cp
        return torch.stack([dth1, dth2, (th1 - ts1) / self.tau_s, (th2 - ts2) / self.tau_s], dim=-1)

    def stage(self, x, u, ctx=None):
        return rk4(self.rhs, x, u, HEATER_DT, 5)


def heater_practitioner(x, u):
    """Newton cooling with a datasheet coefficient (10 W/m^2/K), no radiation; the heat capacity 20 %
    high, the heater gains 15 % high, the coupling 25 % low."""
    m_cp, ua, ua_s, a1, a2 = 1.2 * 2.0, 10.0 * 1.0e-3, 0.75 * 10.0 * 2.0e-4, 1.15 * 0.010, 1.15 * 0.0075
    th1, th2, ts1, ts2 = x[0], x[1], x[2], x[3]
    q12 = ua_s * (th2 - th1)
    return torch.stack([(-ua * (th1 - T_AMB) + q12 + a1 * u[0]) / m_cp, (-ua * (th2 - T_AMB) - q12 + a2 * u[1]) / m_cp,
                        (th1 - ts1) / 25.0, (th2 - ts2) / 25.0])


def heater_steady_state(u):
    """The true plant's steady state under the heater powers ``u`` (sensors at their heaters)."""
    plant, ut = TwoHeater(), torch.as_tensor(u, dtype=torch.float64)
    th = fsolve(lambda t: plant.rhs(torch.tensor([t[0], t[1], t[0], t[1]], dtype=torch.float64), ut)[:2].numpy(),
                [50.0, 45.0], xtol=1e-12)
    return np.array([th[0], th[1], th[0], th[1]])


def heater() -> Scenario:
    u_op = np.array([60.0, 45.0])
    x_op = heater_steady_state(u_op)                                  # about [59.1, 48.7, 59.1, 48.7]
    nominal = linearize_at(heater_practitioner, x_op, u_op, dt=HEATER_DT)
    settings = MPCSettings(horizon=20, Q=np.diag([0.2, 0.2, 1.0, 1.0]), R=np.diag([0.01, 0.01]),
                           u_min=[0.0, 0.0], u_max=[100.0, 100.0], u_ref=u_op)
    return Scenario(name="heater", description="two-heater thermal board (radiation, natural convection) against a "
                                               "constant-coefficient linear model", plant=TwoHeater(), nominal=nominal,
                    settings=settings, x0=heater_steady_state([40.0, 30.0]), reference=x_op, steps=100, dt=HEATER_DT,
                    B_n=torch.eye(4, dtype=torch.float64), B_z=torch.eye(6, dtype=torch.float64),
                    train_x0=[np.full(4, 23.0), np.array([70.0, 30.0, 65.0, 32.0]), np.array([35.0, 75.0, 38.0, 70.0]),
                              np.array([80.0, 80.0, 75.0, 75.0])],
                    test_x0=[np.array([28.0, 26.0, 27.0, 25.0]), np.array([60.0, 60.0, 55.0, 58.0]),
                             np.array([45.0, 23.0, 40.0, 23.0]), np.array([23.0, 55.0, 23.0, 50.0]),
                             np.array([85.0, 50.0, 80.0, 48.0]), np.array([40.0, 70.0, 45.0, 66.0])],
                    state_range=60.0, state_names=("T_heater1", "T_heater2", "T_sensor1", "T_sensor2"),
                    input_names=("Q1", "Q2"))


SHIP_DT, SHIP_STEPS, SHIP_HORIZON = 0.5, 160, 30


class NorrbinShip(DynamicsModel):
    """``T r' = -n1 r - n3 r^3 + K delta + w``, ``T_r delta' = delta_c - delta`` (``n1 < 0``: course-unstable)."""

    n_x, n_u = 3, 1
    dt = SHIP_DT

    def __init__(self, K=0.30, T=8.0, n1=-0.5, n3=100.0, T_r=2.0, wind=0.02):
        self.K, self.T, self.n1, self.n3, self.T_r, self.wind = K, T, n1, n3, T_r, wind

    def rhs(self, x, u):
        r, delta = x[..., 1], x[..., 2]
        r_dot = (-self.n1 * r - self.n3 * r ** 3 + self.K * delta + self.wind) / self.T
        return torch.stack([r, r_dot, (u[..., 0] - delta) / self.T_r], dim=-1)

    def stage(self, x, u, ctx=None):
        return rk4(self.rhs, x, u, SHIP_DT, 2)


def ship_practitioner(x, u):
    """Linear Nomoto from a zig-zag test: K 27 % low, T 25 % high, n1 40 % low, T_r 25 % fast."""
    K, T, n1, T_r = 0.22, 10.0, -0.3, 1.5
    return torch.stack([x[1], (-n1 * x[1] + K * x[2]) / T, (u[0] - x[2]) / T_r])


def ship() -> Scenario:
    ref = np.zeros((SHIP_STEPS + SHIP_HORIZON, 3))                    # the horizon's rows past the run too
    ref[:80, 0], ref[80:, 0] = 0.6, -0.3
    nominal = linearize_at(ship_practitioner, np.zeros(3), np.zeros(1), dt=SHIP_DT)
    settings = MPCSettings(horizon=SHIP_HORIZON, Q=np.diag([10.0, 1.0, 0.0]), R=np.array([[0.1]]),
                           R_delta=np.array([[0.5]]), u_min=-0.6, u_max=0.6,
                           x_min=[-np.inf, -0.2, -np.inf], x_max=[np.inf, 0.2, np.inf])
    return Scenario(name="ship", description="Norrbin ship heading against a linear Nomoto model",
                    plant=NorrbinShip(), nominal=nominal, settings=settings, x0=np.zeros(3), reference=ref,
                    steps=SHIP_STEPS, dt=SHIP_DT, B_n=torch.eye(3, dtype=torch.float64),
                    B_z=torch.eye(4, dtype=torch.float64),
                    train_x0=[np.array([-0.4, 0.05, 0.0]), np.array([0.9, -0.05, 0.1])],
                    test_x0=[np.array([0.3, 0.0, 0.0]), np.array([-0.2, 0.08, -0.1]), np.array([1.0, 0.0, 0.0])],
                    state_names=("heading", "yaw_rate", "rudder"), input_names=("rudder_cmd",),
                    state_range=[np.pi, 0.4, 1.2])
