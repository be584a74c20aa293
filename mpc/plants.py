"""True plants: the systems the controllers act on (and the oracle knows).

Each is a :class:`~mpc.models.DynamicsModel`, so the oracle controller can
linearise it with the same machinery as any model.
"""
from __future__ import annotations

import torch

from .models import DynamicsModel, LinearModel


class SpringDamper(DynamicsModel):
    r"""Continuous spring-damper with a hardening spring and smooth Coulomb friction.

        s' = v,
        m v' = F - k s - k3 s^3 - b v - fc tanh(v / v_c),

    state ``x = [s, v]``, input ``u = [F]``, integrated over ``dt`` by classical
    RK4 with ``substeps`` equal substeps (dt/substeps = 0.01 s by default, far
    below the 0.2 s oscillation period's RK4 stability limit).
    """

    n_x, n_u = 2, 1

    def __init__(self, m=1.0, k=10.0, b=0.5, k3=0.05, fc=2.0, v_c=0.1, dt=0.1, substeps=10) -> None:
        self.m, self.k, self.b, self.k3, self.fc, self.v_c, self.dt, self.substeps = m, k, b, k3, fc, v_c, dt, substeps

    def derivative(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        s, v = x[..., 0], x[..., 1]
        force = u[..., 0] - self.k * s - self.k3 * s**3 - self.b * v - self.fc * torch.tanh(v / self.v_c)
        return torch.stack([v, force / self.m], dim=-1)

    def stage(self, x, u, ctx=None):
        h = self.dt / self.substeps
        for _ in range(self.substeps):
            k1 = self.derivative(x, u)
            k2 = self.derivative(x + 0.5 * h * k1, u)
            k3 = self.derivative(x + 0.5 * h * k2, u)
            k4 = self.derivative(x + h * k3, u)
            x = x + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
        return x


class AffineResidualPlant(DynamicsModel):
    r"""``x_next = A x + B u + g(x)``: a discrete linear model plus an unmodelled term.

    ``g`` is a callable ``(..., n_x) -> (..., n_x)`` on batched tensors.
    """

    def __init__(self, base: LinearModel, residual) -> None:
        self.base, self.residual = base, residual
        self.n_x, self.n_u = base.n_x, base.n_u

    def stage(self, x, u, ctx=None):
        return self.base.stage(x, u) + self.residual(x)


def euler_spring_damper(m: float, k: float, b: float, dt: float, *, paper_erratum: bool = False,
                        dtype=torch.float64) -> LinearModel:
    """Forward-Euler discretisation of ``m s'' + b s' + k s = F``.

    ``A = [[1, dt], [-k/m dt, 1 - b/m dt]]``, ``B = [0, dt/m]^T``. With
    ``paper_erratum=True`` the (2,1) entry is the paper's printed
    ``1 - k/m dt`` instead (0 for k=10, m=1, dt=0.1: no spring at all).
    """
    a21 = 1 - k / m * dt if paper_erratum else -k / m * dt
    A = torch.tensor([[1.0, dt], [a21, 1 - b / m * dt]], dtype=dtype)
    B = torch.tensor([[0.0], [dt / m]], dtype=dtype)
    return LinearModel(A, B)
