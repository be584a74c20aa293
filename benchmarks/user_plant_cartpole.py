"""A plant written from the README alone by a first-time user, with nothing of the library
changed for it (``docs/benchmarks.md``): a cart-pole held upright while the cart moves to 1 m.

    python benchmarks/never_worse.py --scenarios benchmarks.user_plant_cartpole:cartpole --seeds 0 1

State x = [cart position (m), cart velocity (m/s), pole angle from upright (rad), pole rate
(rad/s)]; input u = the force on the cart (N), |u| <= 10. dt = 0.05 s, horizon 30, 120 steps.
True plant: Florian's cart-pole (cart 1 kg, pole 0.3 kg as a rod of half-length 0.5 m), cart
friction 2 v + tanh(v / 0.05), pole friction 0.02, the motor saturating as 12 tanh(u / 12); RK4
with 5 substeps. Nominal: the forward-Euler linearisation upright of the frictionless model with
the pole's mass 15 % high and its length 15 % short. An unstable plant: the pole falls within a
second without control.
"""
from __future__ import annotations

import numpy as np
import torch

from mpc import DynamicsModel, MPCSettings, linearize_at, rk4
from mpc.experiment import Scenario

G, DT = 9.81, 0.05
M_CART, M_POLE, L_HALF = 1.0, 0.3, 0.5
B_CART, F_COULOMB, V_WIDTH, B_POLE, F_MAX = 2.0, 1.0, 0.05, 0.02, 12.0
DEG = np.pi / 180


def cartpole_rhs(x, u, m_pole=M_POLE, l=L_HALF, b_cart=0.0, f_coulomb=0.0, b_pole=0.0, f_max=None):
    """``dx/dt (..., 4)`` of a cart-pole, the pole's angle positive leaning towards +x."""
    v, th, w = x[..., 1], x[..., 2], x[..., 3]
    f = u[..., 0]
    if f_max is not None:
        f = f_max * torch.tanh(f / f_max)
    mt = M_CART + m_pole
    friction = b_cart * v + f_coulomb * torch.tanh(v / V_WIDTH)
    sin, cos = torch.sin(th), torch.cos(th)
    temp = (f - friction + m_pole * l * w ** 2 * sin) / mt
    th_acc = (G * sin - cos * temp - b_pole * w / (m_pole * l)) / (l * (4.0 / 3.0 - m_pole * cos ** 2 / mt))
    x_acc = temp - m_pole * l * th_acc * cos / mt
    return torch.stack([v, x_acc, w, th_acc], dim=-1)


class CartPole(DynamicsModel):
    """The true plant: friction on the cart and the pole, a saturating motor."""
    n_x, n_u = 4, 1

    def rhs(self, x, u):
        return cartpole_rhs(x, u, b_cart=B_CART, f_coulomb=F_COULOMB, b_pole=B_POLE, f_max=F_MAX)

    def stage(self, x, u, ctx=None):
        return rk4(self.rhs, x, u, DT, 5)


def cartpole() -> Scenario:
    nominal = linearize_at(lambda x, u: cartpole_rhs(x, u, m_pole=1.15 * M_POLE, l=0.85 * L_HALF),
                           np.zeros(4), np.zeros(1), dt=DT, method="euler")
    settings = MPCSettings(horizon=30, Q=np.diag([10.0, 1.0, 30.0, 1.0]), R=np.array([[0.01]]),
                           u_min=-10.0, u_max=10.0, u_ref=0.0,
                           x_min=[-3.0, -np.inf, -np.inf, -np.inf], x_max=[3.0, np.inf, np.inf, np.inf])
    return Scenario(
        name="cartpole", description="cart-pole upright, the cart to 1 m, against a mis-sized Euler linearisation",
        plant=CartPole(), nominal=nominal, settings=settings,
        x0=np.array([0.0, 0.0, 8 * DEG, 0.0]), reference=np.array([1.0, 0.0, 0.0, 0.0]), steps=120, dt=DT,
        B_n=torch.eye(4, dtype=torch.float64), B_z=torch.eye(5, dtype=torch.float64),
        train_x0=[np.array([0.0, 0.0, -15 * DEG, 0.0]), np.array([0.5, 0.0, 12 * DEG, 0.5]),
                  np.array([-0.5, 0.3, 4 * DEG, -0.3])],
        test_x0=[np.array([0.0, 0.0, 3 * DEG, 0.0]), np.array([0.0, 0.0, -10 * DEG, 0.0]),
                 np.array([0.3, 0.0, 18 * DEG, 0.0]), np.array([-0.2, -0.2, -20 * DEG, 0.2])],
        state_names=("cart position", "cart velocity", "angle", "rate"), input_names=("force",),
    )

