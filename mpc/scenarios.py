"""Scenario registry: a name -> a factory of :class:`Scenario`.

A scenario fixes everything about a control problem except the learner: the
true plant, the nominal model, where the residual acts (``B_n``) and what
the ESN sees (``B_z``), the MPC weights and bounds, the initial state, the
reference and the number of steps. Add one with :func:`register_scenario`::

    @register_scenario("my_plant")
    def my_plant() -> Scenario:
        return Scenario(name="my_plant", ...)
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from .errors import UnknownScenarioError
from .models import DynamicsModel, LinearModel
from .plants import AffineResidualPlant, SpringDamper, euler_spring_damper
from .qp import MPCSettings


@dataclass
class Scenario:
    """One control problem. ``B_n (n_x, n_d)``, ``B_z (n_z, n_x + n_u)``."""

    name: str
    description: str
    plant: DynamicsModel
    nominal: LinearModel
    settings: MPCSettings
    x0: np.ndarray
    reference: np.ndarray
    steps: int
    B_n: torch.Tensor
    B_z: torch.Tensor
    dt: float = 0.1
    esn_overrides: dict = field(default_factory=dict)

    @property
    def n_d(self) -> int:
        return self.B_n.shape[1]

    @property
    def n_z(self) -> int:
        return self.B_z.shape[0]


_REGISTRY: dict[str, Callable[[], Scenario]] = {}


def register_scenario(name: str):
    """Decorator adding a scenario factory under ``name``."""
    def deco(fn: Callable[[], Scenario]) -> Callable[[], Scenario]:
        if name in _REGISTRY:
            raise ValueError(f"scenario {name!r} is registered already")
        _REGISTRY[name] = fn
        return fn
    return deco


def scenario_names() -> list[str]:
    return sorted(_REGISTRY)


def get_scenario(name: str, *, horizon: int | None = None, steps: int | None = None) -> Scenario:
    """Build the scenario ``name`` (optionally overriding horizon and steps)."""
    if name not in _REGISTRY:
        raise UnknownScenarioError(f"unknown scenario {name!r}; registered: {', '.join(scenario_names())}")
    sc = _REGISTRY[name]()
    if horizon is not None:
        sc.settings.horizon = horizon
    if steps is not None:
        sc.steps = steps
    return sc


# The paper's example: m=1, k=10, b=0.5, dt=0.1, N=20, Q=diag(1, 0.1), R=0.1,
# x0=[10, 0], r=[0, 0], 100 steps.
M, K, B, DT = 1.0, 10.0, 0.5, 0.1
PAPER_MPC = dict(horizon=20, Q=np.diag([1.0, 0.1]), R=np.array([[0.1]]))
#: Force bound of the spring-damper scenarios: wide enough not to bind from
#: x0 = [10, 0] (peak |F| is about 41), so the paper's unconstrained numbers hold.
FORCE_BOUND = 50.0


@register_scenario("physical")
def physical() -> Scenario:
    """Continuous nonlinear spring-damper vs. the forward-Euler model of its linear part."""
    return Scenario(
        name="physical",
        description=(
            "true plant: m s'' + b s' + k s + k3 s^3 + fc tanh(v/0.1) = F (m=1, k=10, b=0.5, k3=0.05, fc=2), "
            "RK4 with 10 substeps per dt=0.1; nominal: forward Euler of the linear part"
        ),
        plant=SpringDamper(M, K, B, k3=0.05, fc=2.0, v_c=0.1, dt=DT, substeps=10),
        nominal=euler_spring_damper(M, K, B, DT),
        settings=MPCSettings(**PAPER_MPC, u_min=-FORCE_BOUND, u_max=FORCE_BOUND),
        x0=np.array([10.0, 0.0]),
        reference=np.zeros(2),
        steps=100,
        B_n=torch.eye(2, dtype=torch.float64),
        B_z=torch.eye(3, dtype=torch.float64),
    )


def _missing_spring(x: torch.Tensor) -> torch.Tensor:
    """The term the printed A lacks: ``[0, -k/m dt s]`` (the spring force's velocity change)."""
    s = x[..., 0]
    return torch.stack([torch.zeros_like(s), -K / M * DT * s], dim=-1)


@register_scenario("paper")
def paper() -> Scenario:
    """The paper's matrices as printed (erratum kept) as the nominal model.

    The true plant is that model plus the spring the printed ``A`` lost,
    ``[0, -k/m dt s]``: i.e. the correct forward-Euler spring-damper. The
    paper calls its simulated system underdamped; the printed model (no
    spring, eigenvalues 1 and 0.95) cannot oscillate, so the spring must be
    in the true plant, and it is what the nominal model leaves unmodelled.
    """
    nominal = euler_spring_damper(M, K, B, DT, paper_erratum=True)
    return Scenario(
        name="paper",
        description="nominal: the paper's printed A (no spring); true: that plus the missing spring -k/m dt s",
        plant=AffineResidualPlant(nominal, _missing_spring),
        nominal=nominal,
        settings=MPCSettings(**PAPER_MPC, u_min=-FORCE_BOUND, u_max=FORCE_BOUND),
        x0=np.array([10.0, 0.0]),
        reference=np.zeros(2),
        steps=100,
        B_n=torch.eye(2, dtype=torch.float64),
        B_z=torch.eye(3, dtype=torch.float64),
    )
