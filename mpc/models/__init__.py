"""Dynamics models: the protocol and generic linearisation, the affine model, the compensated model."""
from .base import DynamicsModel, Linearization, affine_stages, rk4, stage_jacobians
from .compensated import (
    JACOBIANS,
    SHOOTINGS,
    ClosedFormJacobians,
    CompensatedModel,
    Folded,
    GraphJacobians,
    MemoryJacobians,
    MultipleShooting,
    SingleShooting,
    Stages,
)
from .linear import LinearModel, linearize_at
from .residual import ResidualModel

__all__ = ["JACOBIANS", "SHOOTINGS", "ClosedFormJacobians", "CompensatedModel", "DynamicsModel", "Folded",
           "GraphJacobians", "LinearModel", "MemoryJacobians", "Linearization", "MultipleShooting", "ResidualModel", "SingleShooting", "Stages",
           "affine_stages", "linearize_at", "rk4", "stage_jacobians"]
