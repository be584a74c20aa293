"""The MPC problem's objective at a given plan: what the QP minimises, evaluated on any trajectory.

For states ``X (N+1, n_x)`` (``X[0]`` the measured state), inputs ``U (N, n_u)``, the reference
window ``r (N+1, n_x)``, the input reference ``u_ref (N, n_u)`` and the input applied last
``u_prev (n_u,)``::

    J = sum_{k<N} (x_k - r_k)' Q (x_k - r_k) + (u_k - u_ref_k)' R (u_k - u_ref_k)
                  + (u_k - u_{k-1})' R_delta (u_k - u_{k-1})
        + (x_N - r_N)' P_f (x_N - r_N) + slack_l1 sum(eps) + slack_l2 ||eps||^2

with ``u_{-1} = u_prev`` and ``eps_k = max(0, x_k - x_max, x_min - x_k)`` (``k = 1..N``), the
smallest slack that covers the soft state bounds: the QP's objective of :class:`~mpc.qp.settings.MPCSettings`
at its optimal slack. On the QP's own plan of a linear model it is the QP's optimal value (tested
against CVXPY's); on a model's rollout it is the cost the SQP's iterations are judged by
(:class:`~mpc.controller.MPCController`, ``line_search``).
"""
from __future__ import annotations

import numpy as np

from .settings import Weights


def plan_cost(w: Weights, X: np.ndarray, U: np.ndarray, r: np.ndarray, u_ref: np.ndarray, u_prev: np.ndarray,
              slack_l1: float, slack_l2: float) -> float:
    """``J`` of the module docstring (``inf`` where ``X`` is not finite)."""
    if not np.isfinite(X).all():
        return float("inf")
    e, du = X - r, U - u_ref                                               # (N+1, n_x), (N, n_u)
    J = (np.einsum("ki,ij,kj->", e[:-1], w.Q, e[:-1]) + e[-1] @ w.P_f @ e[-1]
         + np.einsum("ki,ij,kj->", du, w.R, du))
    if w.R_delta is not None:
        steps = np.diff(U, axis=0, prepend=u_prev[None])                  # (N, n_u)
        J += np.einsum("ki,ij,kj->", steps, w.R_delta, steps)
    if w.x_min is not None or w.x_max is not None:
        x = X[1:]
        eps = np.zeros_like(x)
        if w.x_max is not None:
            eps = np.maximum(eps, x - w.x_max)
        if w.x_min is not None:
            eps = np.maximum(eps, w.x_min - x)
        J += slack_l1 * eps.sum() + slack_l2 * (eps * eps).sum()
    return float(J)
