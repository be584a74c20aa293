"""Dynamics models: the protocol and generic linearisation, the affine model, the compensated model."""
from .base import DynamicsModel, Linearization, affine_stages, rk4, stage_jacobians
from .compensated import (
    JACOBIANS,
    SHOOTINGS,
    AutogradJacobians,
    ClosedFormJacobians,
    CompensatedModel,
    Folded,
    FusedFunctionJacobians,
    GraphJacobians,
    Jacobians,
    MemoryJacobians,
    MultipleShooting,
    Shooting,
    SingleShooting,
    Stages,
    affine_jacobian,
    floored_pairs,
)
from .fused import FusedStage, stage_jacobian
from .linear import LinearModel, linearize_at
from .residual import ResidualModel
from .trust import CheckedTrust, HorizonTrust, OneStepTrust, Trust

__all__ = ["JACOBIANS", "SHOOTINGS", "AutogradJacobians", "CheckedTrust", "ClosedFormJacobians", "CompensatedModel",
           "DynamicsModel", "Folded", "FusedFunctionJacobians", "FusedStage", "GraphJacobians", "HorizonTrust",
           "Jacobians", "LinearModel", "Linearization", "MemoryJacobians", "MultipleShooting", "OneStepTrust",
           "ResidualModel", "Shooting", "SingleShooting", "Stages", "Trust", "affine_jacobian", "affine_stages",
           "floored_pairs", "linearize_at", "rk4", "stage_jacobian", "stage_jacobians"]
