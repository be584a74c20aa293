"""The scenarios' true plants: the systems the controllers act on (and the oracle knows).

Each is a :class:`~mpc.models.DynamicsModel`, so the oracle controller can
linearise it with the same machinery as any model.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from ..arrays import on_host
from ..models import DynamicsModel, LinearModel, rk4
from . import plant_kernels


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
        return rk4(self.derivative, x, u, self.dt, self.substeps)

    def stage_jacobians(self, X, U, ctx):
        """The RK4 stage's Jacobians by its tangents, compiled (:mod:`mpc.experiment.plant_kernels`),
        for float64 CPU tensors without gradients; by autograd through :meth:`stage` otherwise."""
        if not (plant_kernels.ENABLED and on_host(X, U)):
            return super().stage_jacobians(X, U, ctx)
        params = (self.m, self.k, self.b, self.k3, self.fc, self.v_c)
        A, B, f = plant_kernels.spring_damper_jacobians(X.numpy(), U.numpy(), params, self.dt, self.substeps)
        return torch.from_numpy(A), torch.from_numpy(B), torch.from_numpy(f)


class Switching(DynamicsModel):
    """A plant that changes during a run: ``before`` until step ``at``, ``after`` from then on (the
    closed loop says the step through :meth:`at_step`; a controller that plans with this very
    object, the oracle, knows the plant as it is now)."""

    def __init__(self, before: DynamicsModel, after: DynamicsModel, at: int) -> None:
        if (before.n_x, before.n_u) != (after.n_x, after.n_u):
            raise ValueError(f"the two plants differ in size: {(before.n_x, before.n_u)} and {(after.n_x, after.n_u)}")
        steps = [getattr(p, "dt", None) for p in (before, after)]
        if None not in steps and not np.isclose(steps[0], steps[1], rtol=1e-6, atol=0.0):
            raise ValueError(f"the two plants step different times: {steps[0]} s and {steps[1]} s")
        self.before, self.after, self.at = before, after, at
        self.n_x, self.n_u = before.n_x, before.n_u
        self.now = before

    @property
    def dt(self):
        """The step of the wrapped plants, in seconds (``None`` when neither says one)."""
        steps = [getattr(p, "dt", None) for p in (self.before, self.after)]
        return next((dt for dt in steps if dt is not None), None)

    def at_step(self, k: int) -> None:
        self.now = self.before if k < self.at else self.after

    def stage(self, x, u, ctx=None):
        return self.now.stage(x, u)

    def stage_jacobians(self, X, U, ctx):
        return self.now.stage_jacobians(X, U, ctx)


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


class Pendulum(DynamicsModel):
    r"""Damped pendulum with Coulomb friction, torque input.

        m l^2 th'' = u - m g l sin(th) - c th' - fc tanh(th' / w_c),

    state ``[th, th']``, input ``[u]``, RK4 with ``substeps`` per ``dt``.
    """

    n_x, n_u = 2, 1

    def __init__(self, m=1.0, l=1.0, g=9.81, c=0.5, fc=0.5, w_c=0.05, dt=0.05, substeps=5) -> None:
        self.m, self.l, self.g, self.c, self.fc, self.w_c, self.dt, self.substeps = m, l, g, c, fc, w_c, dt, substeps

    def derivative(self, x, u):
        th, om = x[..., 0], x[..., 1]
        torque = u[..., 0] - self.m * self.g * self.l * torch.sin(th) - self.c * om - self.fc * torch.tanh(om / self.w_c)
        return torch.stack([om, torque / (self.m * self.l ** 2)], dim=-1)

    def stage(self, x, u, ctx=None):
        return rk4(self.derivative, x, u, self.dt, self.substeps)


def pendulum_linearised(th_ref: float, m: float, l: float, g: float, dt: float, dtype=torch.float64) -> LinearModel:
    """Forward Euler of the frictionless pendulum linearised at ``th_ref`` (affine: gravity's offset)."""
    a = g / l * torch.cos(torch.tensor(th_ref, dtype=dtype))
    off = g / l * (torch.sin(torch.tensor(th_ref, dtype=dtype)) - torch.cos(torch.tensor(th_ref, dtype=dtype)) * th_ref)
    A = torch.tensor([[1.0, dt], [float(-dt * a), 1.0]], dtype=dtype)
    B = torch.tensor([[0.0], [dt / (m * l ** 2)]], dtype=dtype)
    return LinearModel(A, B, torch.tensor([0.0, float(-dt * off)], dtype=dtype))


class TwoMass(DynamicsModel):
    r"""Two masses, a wall spring on the first, a nonlinear coupling spring between them.

    State ``[p1, d, v1, v2]`` with the stretch ``d = p2 - p1`` (so a bound on it is a state
    bound), inputs ``[F1, F2]``:

        m1 v1' = F1 - k1 p1 - b1 v1 + kc d + kc3 d^3 + bc (v2 - v1) - fc1 tanh(v1 / v_c)
        m2 v2' = F2 - kc d - kc3 d^3 - bc (v2 - v1) - fc2 tanh(v2 / v_c)

    (smooth Coulomb friction ``fc_i`` on each mass).
    """

    n_x, n_u = 4, 2

    def __init__(self, m1=1.0, m2=0.5, k1=4.0, kc=2.0, kc3=3.0, b1=0.2, bc=0.1, fc1=0.0, fc2=0.0, v_c=0.1,
                 dt=0.05, substeps=5) -> None:
        self.m1, self.m2, self.k1, self.kc, self.kc3, self.b1, self.bc = m1, m2, k1, kc, kc3, b1, bc
        self.fc1, self.fc2, self.v_c = fc1, fc2, v_c
        self.dt, self.substeps = dt, substeps

    def derivative(self, x, u):
        p1, d, v1, v2 = x.unbind(-1)
        coupling = self.kc * d + self.kc3 * d ** 3 + self.bc * (v2 - v1)
        a1 = (u[..., 0] - self.k1 * p1 - self.b1 * v1 + coupling - self.fc1 * torch.tanh(v1 / self.v_c)) / self.m1
        a2 = (u[..., 1] - coupling - self.fc2 * torch.tanh(v2 / self.v_c)) / self.m2
        return torch.stack([v1, v2 - v1, a1, a2], dim=-1)

    def stage(self, x, u, ctx=None):
        return rk4(self.derivative, x, u, self.dt, self.substeps)

    def euler_linear(self, dtype=torch.float64) -> LinearModel:
        """Forward Euler of the linear part (``kc3 = 0``): the practitioner's model."""
        m1, m2, dt = self.m1, self.m2, self.dt
        Ac = torch.tensor([
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, -1.0, 1.0],
            [-self.k1 / m1, self.kc / m1, -(self.b1 + self.bc) / m1, self.bc / m1],
            [0.0, -self.kc / m2, self.bc / m2, -self.bc / m2],
        ], dtype=dtype)
        Bc = torch.tensor([[0.0, 0.0], [0.0, 0.0], [1 / m1, 0.0], [0.0, 1 / m2]], dtype=dtype)
        return LinearModel(torch.eye(4, dtype=dtype) + dt * Ac, dt * Bc)


class Actuated(DynamicsModel):
    r"""A plant behind an actuator with a dead zone and saturation (both smooth, so differentiable):

        dz(u) = (softplus(beta (u - delta)) - softplus(beta (-u - delta))) / beta
        a(u)  = u_sat tanh(dz(u) / u_sat)
    """

    def __init__(self, base: DynamicsModel, delta: float = 2.0, u_sat: float = 25.0, beta: float = 5.0) -> None:
        self.base, self.delta, self.u_sat, self.beta = base, delta, u_sat, beta
        self.n_x, self.n_u = base.n_x, base.n_u

    @property
    def dt(self):
        """The step of the plant behind the actuator, in seconds (``None`` when it says none)."""
        return getattr(self.base, "dt", None)

    def actuator(self, u: torch.Tensor) -> torch.Tensor:
        sp = torch.nn.functional.softplus
        dz = (sp(self.beta * (u - self.delta)) - sp(self.beta * (-u - self.delta))) / self.beta
        return self.u_sat * torch.tanh(dz / self.u_sat)

    def stage(self, x, u, ctx=None):
        return self.base.stage(x, self.actuator(u))


class CSTR(DynamicsModel):
    r"""An exothermic continuous stirred-tank reactor (first-order reaction A -> B, Arrhenius rate),
    cooled through a jacket whose temperature ``T_c`` is the input:

        C_A' = q/V (C_A0 - C_A) - k0 exp(-E/(R T)) C_A
        T'   = q/V (T_0 - T) + (-dH)/(rho c_p) k0 exp(-E/(R T)) C_A + UA/(V rho c_p) (T_c - T)

    state ``[C_A (mol/L), T (K)]``, input ``[T_c (K)]``, time in minutes. Through ignition the
    reaction rate grows by three orders of magnitude and the equations turn stiff, so the RK4
    substeps adapt (:meth:`substep`): each is at most ``dt / substeps``, and short against the
    Jacobian's spectral radius and the Arrhenius factor's rate of change at its start (the least
    over a batch, so that every element takes the same substeps); the substep lengths are
    constants of the step for autograd, so Jacobians are those of the integrator. The constants
    are the textbook ones (q/V = 1 /min, C_A0 = 1 mol/L, T_0 = 350 K,
    k0 = 7.2e10 /min, E/R = 8750 K, -dH/(rho c_p) = 209.2 K L/mol, UA/(V rho c_p) = 2.092 /min),
    with a steady state at ``C_A = 0.5, T = 350, T_c = 300`` that is open-loop unstable.
    """

    n_x, n_u = 2, 1

    def __init__(self, dt: float = 0.05, substeps: int = 5, q_v: float = 1.0, ca0: float = 1.0, t0: float = 350.0,
                 k0: float = 7.2e10, e_r: float = 8750.0, heat: float = 209.2, ua: float = 2.092) -> None:
        self.dt, self.substeps = dt, substeps
        self.q_v, self.ca0, self.t0, self.k0, self.e_r, self.heat, self.ua = q_v, ca0, t0, k0, e_r, heat, ua

    def derivative(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        ca, T = x[..., 0], x[..., 1]
        rate = self.k0 * torch.exp(-self.e_r / T) * ca
        dca = self.q_v * (self.ca0 - ca) - rate
        dT = self.q_v * (self.t0 - T) + self.heat * rate + self.ua * (u[..., 0] - T)
        return torch.stack([dca, dT], dim=-1)

    def substep(self, x: torch.Tensor, u: torch.Tensor, h_max: float) -> float:
        """The longest RK4 substep (at most ``h_max``) that every element of the batch ``x (..., 2)``
        allows: :data:`CSTR_STEP_SCALE` over the spectral radius of the Jacobian of ``derivative``
        (a 2 x 2 matrix: from its trace and determinant), and short enough that the Arrhenius
        factor ``exp(-E / (R T))`` changes by at most :data:`CSTR_STEP_SCALE` in it."""
        with torch.no_grad():
            ca, T = x[..., 0], x[..., 1]
            k = self.k0 * torch.exp(-self.e_r / T)
            dk = k * ca * self.e_r / T ** 2                                # d rate / d T
            a, b = -(self.q_v + k), -dk                                    # the Jacobian [[a, b], [c, d]]
            c, d = self.heat * k, -(self.q_v + self.ua) + self.heat * dk
            half, det = (a + d) / 2, a * d - b * c
            disc = half * half - det
            radius = torch.where(disc >= 0, half.abs() + disc.abs().sqrt(), det.abs().sqrt())
            dT = self.derivative(x, u)[..., 1].abs()                       # K / min
            rate = torch.maximum(radius, dT * self.e_r / T ** 2)          # 1 / min
            worst = float(rate.max()) if rate.numel() else 0.0
        if not math.isfinite(worst):
            return float("nan")
        return h_max if worst * h_max <= CSTR_STEP_SCALE else CSTR_STEP_SCALE / worst

    def stage(self, x, u, ctx=None):
        left, h_max = self.dt, self.dt / self.substeps
        while left > 1e-12 * self.dt:
            h = self.substep(x, u, min(left, h_max))
            if not math.isfinite(h):                                      # a state already blown up
                return x + float("nan")
            x = rk4(self.derivative, x, u, h, 1)
            left -= h
        return x


#: A CSTR substep times the fastest rate (RK4 is stable to 2.78 in it; this keeps the plant
#: within 1e-3 K of a tight-tolerance stiff reference through ignition, tested).
CSTR_STEP_SCALE = 0.25


class VanDeVusse(DynamicsModel):
    r"""The van de Vusse reactor (A -> B -> C, 2 A -> D) in a jacketed CSTR, after Klatt and Engell (1998)::

        C_A' = F (C_A0 - C_A) - k1 C_A - k3 C_A^2
        C_B' = -F C_B + k1 C_A - k2 C_B
        T_R' = -(k1 C_A dH_ab + k2 C_B dH_bc + k3 C_A^2 dH_ad) / (rho c_p) + F (T_in - T_R)
                  + k_w A_R (T_K - T_R) / (rho c_p V_R)
        T_K' = (1000 Q + k_w A_R (T_R - T_K)) / (m_K c_pK)

    with ``k_i = k0_i exp(-E_i / (T_R + 273.15))`` (``E_3 = 8560``, ``E_1 = E_2 = 9758.3`` K). State
    ``[C_A, C_B (mol/L), T_R, T_K (deg C)]``, inputs ``[F (1/h), Q (MJ/h)]`` (the feed rate per volume
    and the jacket's heat flow), time in hours; RK4 with ``substeps`` per ``dt``. The defaults are
    the published constants; a practitioner's model is the same class with some of them off.
    """

    n_x, n_u = 4, 2

    def __init__(self, dt: float = 0.005, substeps: int = 4, k0_ab: float = 1.287e12, k0_bc: float = 1.287e12,
                 k0_ad: float = 9.043e9, k_w: float = 4032.0, ca0: float = 5.1) -> None:
        self.dt, self.substeps = dt, substeps
        self.k0_ab, self.k0_bc, self.k0_ad, self.k_w, self.ca0 = k0_ab, k0_bc, k0_ad, k_w, ca0

    def derivative(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        ca, cb, T, TK = x.unbind(-1)
        F, Q = u[..., 0], 1000.0 * u[..., 1]
        rho_cp, A_R, V_R, mk_cpk, T_in = 0.9342 * 3.01, 0.215, 10.01, 5.0 * 2.0, 130.0
        kelvin = T + 273.15
        k1 = self.k0_ab * torch.exp(-9758.3 / kelvin)
        k2 = self.k0_bc * torch.exp(-9758.3 / kelvin)
        k3 = self.k0_ad * torch.exp(-8560.0 / kelvin)
        dca = F * (self.ca0 - ca) - k1 * ca - k3 * ca ** 2
        dcb = -F * cb + k1 * ca - k2 * cb
        heat = k1 * ca * 4.2 + k2 * cb * (-11.0) + k3 * ca ** 2 * (-41.85)            # kJ/L/h
        dT = -heat / rho_cp + F * (T_in - T) + self.k_w * A_R * (TK - T) / (rho_cp * V_R)
        dTK = (Q + self.k_w * A_R * (T - TK)) / mk_cpk
        return torch.stack([dca, dcb, dT, dTK], dim=-1)

    def stage(self, x, u, ctx=None):
        return rk4(self.derivative, x, u, self.dt, self.substeps)
