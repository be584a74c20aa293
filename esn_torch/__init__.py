"""esn_torch: echo state networks as PyTorch modules.

Public names: :class:`ESN`, :class:`RLS`, :class:`Statistics`,
:func:`ridge_solve` and the error types.
"""
from ._validate import ESNConfigError, ESNShapeError, ESNValueError
from .esn import ESN
from .ridge import Statistics, ridge_solve
from .rls import RLS

__version__ = "0.2.0"
__all__ = ["ESN", "RLS", "ESNConfigError", "ESNShapeError", "ESNValueError", "Statistics", "__version__", "ridge_solve"]
