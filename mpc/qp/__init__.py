"""The MPC quadratic program: settings, the :class:`QP` protocol and its backends.

:class:`CvxpyQP` builds the problem once with CVXPY parameters (any CVXPY solver);
:class:`OsqpQP` assembles the same problem once as sparse matrices for OSQP's own
interface; :class:`CondensedQP` eliminates the states and solves the dense problem in the
inputs with DAQP. :func:`make_qp` builds the one ``settings.backend`` names.
"""
from __future__ import annotations

import numpy as np

from .condensed import CondensedQP
from .cvxpy_qp import CvxpyQP
from .osqp_qp import OsqpQP
from .protocol import QP, QPSolution
from .settings import BACKENDS, Backend, MPCSettings, Terminal, Weights, terminal_weight

#: Backend name -> QP class (see :class:`~mpc.qp.settings.Backend`).
QP_BACKENDS = {"cvxpy": CvxpyQP, "osqp": OsqpQP, "daqp": CondensedQP}


def make_qp(n_x: int, n_u: int, settings: MPCSettings, P_f: np.ndarray | None = None, *,
            memory: bool = False) -> QP:
    """The QP of ``settings.backend`` for a model with ``n_x`` states and ``n_u`` inputs (with the
    memory terms of a model linearised through its memory when ``memory``)."""
    return QP_BACKENDS[settings.backend](n_x, n_u, settings, P_f, memory=memory)


__all__ = ["BACKENDS", "QP", "Backend", "Terminal", "QP_BACKENDS", "CondensedQP", "CvxpyQP", "MPCSettings", "OsqpQP", "QPSolution", "Weights", "make_qp",
           "terminal_weight"]
