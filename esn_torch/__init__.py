"""esn_torch: echo state networks as PyTorch modules.

Public names: :class:`ESN` and its settings :class:`ESNConfig`, :class:`RLS`,
:class:`Statistics`, :func:`ridge_solve`, the activation table and the error types.
"""
from .activations import ACTIVATIONS, Activation
from .config import ESNConfig, Start
from .errors import CallOrderError, ConfigError, DataWarning, EsnMpcError, NonFiniteError, ShapeError
from .esn import ESN
from .mlp import MLPFeatures
from .residual import ResidualNet
from .ridge import Statistics, ridge_solve
from .rls import RLS

__version__ = "0.3.0"
__all__ = ["ACTIVATIONS", "ESN", "RLS", "Activation", "CallOrderError", "ConfigError", "DataWarning", "ESNConfig", "EsnMpcError",
           "MLPFeatures", "NonFiniteError", "ResidualNet", "ShapeError", "Start", "Statistics", "__version__", "ridge_solve"]
