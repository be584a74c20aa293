"""mpc: model predictive control with learned model compensation.

The control library (what a user bringing a plant needs, with :mod:`esn_torch`):

- models: :class:`DynamicsModel` (the protocol), :class:`LinearModel`,
  :func:`linearize_at` (the affine nominal model at an operating point),
  :class:`CompensatedModel` (nominal + ESN residual), :class:`OneStepTrust` (how far its plan
  leans on the residual, earned online) and :class:`CheckedTrust` (those weights checked against
  one weight for every output over the horizon);
- the QP: :class:`MPCSettings`, the :class:`QP` protocol and its backends
  :class:`CvxpyQP` and :class:`OsqpQP` (:func:`make_qp`);
- :class:`MPCController` and :func:`run_closed_loop` (a :class:`Trajectory`), and
  :func:`recovered_fraction`, which warns where it has no yardstick;
- the errors (one hierarchy, base :class:`EsnMpcError`).

The experiment harness (scenarios, the paper's three phases, run directories,
checkpoints, Monte Carlo, plots and TensorBoard logs) lives apart, in
:mod:`mpc.experiment`; nothing here imports it.
"""
from .controller import MPCController
from .errors import (
    CallOrderError,
    ConfigError,
    EsnMpcError,
    NonFiniteError,
    ShapeError,
    SolverFailure,
    UnknownNameError,
    UserCodeError,
)
from .loop import Trajectory, run_closed_loop
from .metrics import ResultWarning, recovered_fraction
from .models import (
    CheckedTrust,
    CompensatedModel,
    DynamicsModel,
    Linearization,
    LinearModel,
    OneStepTrust,
    ResidualModel,
    linearize_at,
    rk4,
)
from .qp import QP, CvxpyQP, MPCSettings, OsqpQP, QPSolution, make_qp

__all__ = [
    "QP",
    "CallOrderError",
    "CheckedTrust",
    "CompensatedModel",
    "ConfigError",
    "CvxpyQP",
    "DynamicsModel",
    "EsnMpcError",
    "LinearModel",
    "Linearization",
    "MPCController",
    "MPCSettings",
    "NonFiniteError",
    "OneStepTrust",
    "OsqpQP",
    "QPSolution",
    "ResultWarning",
    "ResidualModel",
    "ShapeError",
    "SolverFailure",
    "Trajectory",
    "UnknownNameError",
    "UserCodeError",
    "linearize_at",
    "make_qp",
    "recovered_fraction",
    "rk4",
    "run_closed_loop",
]
