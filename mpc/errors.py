"""Typed errors of the mpc package."""


class MPCConfigError(ValueError):
    """An MPC, model or scenario setting is out of its documented range."""


class MPCShapeError(ValueError):
    """An array has the wrong shape for the model or the QP."""


class SolverFailure(RuntimeError):
    """The QP solver returned no usable solution (status or exception)."""


class UnknownScenarioError(KeyError):
    """A scenario name that is not in the registry."""
