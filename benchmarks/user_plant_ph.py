"""A plant written from the README alone by a first-time user, with nothing of the library
changed for it (``docs/benchmarks.md``): a pH neutralisation CSTR, a strong acid stream (HNO3)
neutralised by a strong base stream (NaOH).

Reaction invariant w = [Na+] - [NO3-] = [OH-] - [H+] (charge balance), so
    V dw/dt = q_b c_b - q_a c_a - (q_a + q_b) w,       pH = -log10(h),  h^2 + w h - Kw = 0.
State x = [pH, q_b] (pH of the tank, base flow actually delivered through a valve with a
first-order lag), input u = [q_b command] (mL/s), bounded. dt = 5 s.
Numbers after Hall & Seborg's bench-scale neutraliser; both feeds carry a weak-acid buffer
(pKa 6.35, bicarbonate-like) at the same total concentration C_T, so the tank's C_T is constant and
    w = Kw/h - h + C_T Ka / (Ka + h)
(without the buffer the titration curve at pH 7 is so steep that even MPC on the true plant
chattered between the input bounds).

    python benchmarks/never_worse.py --scenarios benchmarks.user_plant_ph:ph_neutralisation [--measurement-noise 0.01]
"""
from __future__ import annotations

import numpy as np
import torch

from mpc import DynamicsModel, MPCSettings, linearize_at, rk4
from mpc.experiment import Scenario

KW = 1e-14
LN10 = float(np.log(10.0))
KA = 10.0 ** -6.35
C_T = 2.0e-4         # buffer, mol/L
DT = 5.0
TAU_V = 8.0          # valve lag, s


def w_of_ph(ph, c_t=C_T):
    """charge-balance invariant w = [OH-] - [H+] from pH (mol/L); pH outside [-1, 15] (which no
    solution here reaches, but a plan may) is held at the edge, so 10**pH cannot overflow"""
    ph = ph.clamp(-1.0, 15.0)
    h = torch.pow(10.0, -ph)
    return KW / h - h + c_t * KA / (KA + h)


def dw_dph(ph, c_t=C_T):
    """the buffer capacity: dw/dpH"""
    ph = ph.clamp(-1.0, 15.0)
    h = torch.pow(10.0, -ph)
    return LN10 * (KW / h + h + c_t * KA * h / (KA + h) ** 2)


def ph_of_w(w):
    """pH from w: bisection on the monotone w_of_ph over [-1, 15], then one Newton step from the
    (detached) bisection point, which gives the implicit-function gradient dpH/dw = 1 / (dw/dpH)"""
    lo = torch.full_like(w, -1.0)
    hi = torch.full_like(w, 15.0)
    wd = w.detach()
    for _ in range(55):
        mid = 0.5 * (lo + hi)
        up = w_of_ph(mid) < wd
        lo = torch.where(up, mid, lo)
        hi = torch.where(up, hi, mid)
    p = (0.5 * (lo + hi)).detach()
    return p - (w_of_ph(p) - w) / dw_dph(p)


class PHReactor(DynamicsModel):
    """the true plant"""
    n_x, n_u = 2, 1

    def __init__(self, V=2900.0, q_a=16.6, c_a=3.0e-3, c_b=3.1e-3):
        super().__init__()
        self.V, self.q_a, self.c_a, self.c_b = V, q_a, c_a, c_b
        self.dt = DT

    def rhs_w(self, s, u):                       # s = [w, q_b]
        w, qb = s[..., 0], s[..., 1]
        dw = (qb * self.c_b - self.q_a * self.c_a - (self.q_a + qb) * w) / self.V
        dq = (u[..., 0] - qb) / TAU_V
        return torch.stack([dw, dq], dim=-1)

    def stage(self, x, u, ctx=None):
        s = torch.stack([w_of_ph(x[..., 0]), x[..., 1]], dim=-1)
        s = rk4(self.rhs_w, s, u, DT, 4)
        return torch.stack([ph_of_w(s[..., 0]), s[..., 1]], dim=-1)

    def steady_qb(self, ph):
        w = float(w_of_ph(torch.tensor(float(ph), dtype=torch.float64)))
        return self.q_a * (self.c_a + w) / (self.c_b - w)


def practitioner_rhs(V, q_a, c_a, c_b, c_t):
    """the engineer's model in pH coordinates: dpH/dt = (dw/dt) / (dw/dpH)"""
    def f(x, u):
        ph, qb = x[0], x[1]
        w = w_of_ph(ph, c_t)
        dwdph = dw_dph(ph, c_t)
        dw = (qb * c_b - q_a * c_a - (q_a + qb) * w) / V
        return torch.stack([dw / dwdph, (u[0] - qb) / TAU_V])
    return f


def ph_neutralisation() -> Scenario:
    plant = PHReactor()
    # the engineer's parameters: volume 15 % high, base concentration 3 % low, buffer 20 % low
    V_n, c_a_n, c_b_n, c_t_n = 2900.0 * 1.15, 3.0e-3, 3.1e-3 * 0.97, C_T * 0.8
    w_op = float(w_of_ph(torch.tensor(7.0, dtype=torch.float64), c_t_n))
    q_op = plant.q_a * (c_a_n + w_op) / (c_b_n - w_op)   # the engineer's base flow that holds pH 7
    x_op, u_op = np.array([7.0, q_op]), np.array([q_op])
    nominal = linearize_at(practitioner_rhs(V_n, plant.q_a, c_a_n, c_b_n, c_t_n), x_op, u_op, dt=DT)

    steps, N = 160, 20
    ref = np.tile(x_op, (steps + N + 1, 1))
    ref[80:, 0] = 9.0                                   # set point 7, then 9 after 400 s
    w_9 = float(w_of_ph(torch.tensor(9.0, dtype=torch.float64), c_t_n))
    ref[80:, 1] = plant.q_a * (c_a_n + w_9) / (c_b_n - w_9)   # (the q_b row has no weight)
    settings = MPCSettings(horizon=N, Q=np.diag([1.0, 0.0]), R=np.array([[0.01]]), u_min=8.0, u_max=26.0,
                           u_ref=q_op, R_delta=np.array([[0.05]]))

    def start(ph):
        return np.array([ph, plant.steady_qb(ph)])

    return Scenario(name="ph_neutralisation",
                    description="strong acid/strong base CSTR, pH against a linearisation at pH 7 (V +15 %, c_b -3 %, buffer -20 %)",
                    plant=plant, nominal=nominal, settings=settings,
                    x0=start(4.0), reference=ref, steps=steps, dt=DT,
                    B_n=torch.tensor([[1.0], [0.0]], dtype=torch.float64),   # only the pH equation is doubted
                    B_z=torch.eye(3, dtype=torch.float64),
                    train_x0=[start(10.0), start(5.5), start(8.0)],
                    test_x0=[start(3.5), start(4.5), start(6.0), start(9.5), start(10.5)],
                    state_range=np.array([10.0, 0.0]),   # pH sensor noise in pH units; the flow measured exactly
                    state_names=("pH", "q_b"), input_names=("q_b_cmd",))
