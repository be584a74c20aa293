"""The error types of the control library (one hierarchy with :mod:`esn_torch.errors`)."""
from esn_torch.errors import CallOrderError, ConfigError, EsnMpcError, NonFiniteError, ShapeError


class SolverFailure(EsnMpcError, RuntimeError):
    """The QP solver returned no usable solution (status or exception), or its data were not finite."""


class UnknownNameError(EsnMpcError, LookupError):
    """A name (scenario, backend, method) that is not registered."""


class UserCodeError(EsnMpcError, RuntimeError):
    """A user's own code that the library runs by name (a scenario's module or factory) raised: the
    message names the exception and where in that code it was raised."""


__all__ = ["CallOrderError", "ConfigError", "EsnMpcError", "NonFiniteError", "ShapeError", "SolverFailure",
           "UnknownNameError", "UserCodeError"]
