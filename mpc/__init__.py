"""mpc: dynamics models, plants, the MPC QP and controller, the closed loop, scenarios."""
from .controller import MPCController
from .errors import MPCConfigError, MPCShapeError, SolverFailure, UnknownScenarioError
from .loop import Trajectory, run_closed_loop
from .models import CompensatedModel, DynamicsModel, Linearization, LinearModel
from .qp import MPCQP, MPCSettings
from .scenarios import Scenario, get_scenario, register_scenario, scenario_names

__all__ = [
    "MPCQP",
    "CompensatedModel",
    "DynamicsModel",
    "LinearModel",
    "Linearization",
    "MPCConfigError",
    "MPCController",
    "MPCSettings",
    "MPCShapeError",
    "Scenario",
    "SolverFailure",
    "Trajectory",
    "UnknownScenarioError",
    "get_scenario",
    "register_scenario",
    "run_closed_loop",
    "scenario_names",
]
