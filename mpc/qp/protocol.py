"""What a QP backend offers the controller, and the checks every backend applies to its data."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from ..errors import ConfigError, NonFiniteError, ShapeError, SolverFailure
from . import kernels
from .settings import MPCSettings, Weights, bound

#: Slack on the input bounds when checking a returned plan (solver tolerance is ~1e-7).
BOUND_CHECK_TOL = 1e-5


@dataclass
class QPSolution:
    """``u (N, n_u)``, ``x (N+1, n_x)``, the largest slack, solver status and wall time (s). The arrays
    belong to the caller (the controller keeps them as its plan): new ones each solve, never a buffer
    that a later solve writes into."""

    u: np.ndarray
    x: np.ndarray
    status: str
    solve_time: float
    max_slack: float = 0.0


@runtime_checkable
class QP(Protocol):
    r"""The MPC QP for fixed sizes and weights, built once and re-solved (:mod:`mpc.qp`).

    Shape:
        ``load(A (N, n_x, n_x), B (N, n_x, n_u), c (N, n_x), r (N+1, n_x) | (n_x,), H)`` writes the
        stage models and the reference (``H (N, n_x, N (n_x + n_u))``, the memory terms of
        :class:`~mpc.models.Linearization`, for a QP built with ``memory=True``);
        ``solve_from(x0 (n_x,), u_prev (n_u,) | None)`` solves from the measured state
        (``u_prev``, the input applied last, matters only with ``R_delta``);
        ``solve(A, B, c, x0, r, u_prev, H)`` is both. Every failure to give a usable plan
        raises :class:`~mpc.SolverFailure`. A QP may also offer ``load_offsets(c (N, n_x))``, new
        offsets for the stage models loaded last (:class:`~mpc.qp.CondensedQP` does); a controller
        with ``jacobians_ahead`` uses it where it is there and loads the whole stage models elsewhere.
        ``load_input_reference(u_ref (N, n_u))`` sets the input each stage's ``R`` charges against
        for the following solves (``settings.u_ref`` at every stage until then); every backend here
        has it, and a controller given an input reference trajectory needs it.

    A backend of your own sets ``weights = checked_weights(n_x, n_u, settings)``
    (:func:`~mpc.qp.settings.checked_weights`: the checked ``Q``, ``R``, ``P_f``, ``R_delta``,
    ``u_ref`` and bounds), ``u_min``, ``u_max`` (``weights.u_min``, ``weights.u_max``: ``None`` or
    ``(n_u,)``), ``N = settings.horizon`` and ``memory`` (``False`` unless it takes ``H``), and is
    handed to ``MPCController(..., qp=...)``.
    """

    n_x: int
    n_u: int
    N: int
    settings: MPCSettings
    weights: Weights
    memory: bool
    u_min: np.ndarray | None
    u_max: np.ndarray | None

    def load(self, A: np.ndarray, B: np.ndarray, c: np.ndarray, r: np.ndarray,
             H: np.ndarray | None = None) -> None: ...

    def solve_from(self, x0: np.ndarray, u_prev: np.ndarray | None = None) -> QPSolution: ...

    def solve(self, A: np.ndarray, B: np.ndarray, c: np.ndarray, x0: np.ndarray, r: np.ndarray,
              u_prev: np.ndarray | None = None, H: np.ndarray | None = None) -> QPSolution: ...


def check_stage_data(A, B, c, r, N: int, nx: int, nu: int) -> np.ndarray:
    """Check the shapes of the stage data; return the reference broadcast to ``(N+1, n_x)``.

    Non-finite data raise :class:`SolverFailure` (no usable solution can come of them; the
    controller then falls back), wrong shapes :class:`ShapeError`.
    """
    if A.shape != (N, nx, nx) or B.shape != (N, nx, nu) or c.shape != (N, nx):
        raise ShapeError(
            f"expected A ({N}, {nx}, {nx}), B ({N}, {nx}, {nu}), c ({N}, {nx}); "
            f"got {A.shape}, {B.shape}, {c.shape}"
        )
    try:
        if not (isinstance(r, np.ndarray) and r.shape == (N + 1, nx)):  # broadcast only where needed
            r = np.broadcast_to(r, (N + 1, nx))
    except ValueError as err:
        raise ShapeError(f"reference must be ({nx},) or ({N + 1}, {nx}), got {np.shape(r)}") from err
    if kernels.ENABLED and A.dtype == B.dtype == c.dtype == r.dtype == np.float64:
        finite = kernels.all_finite(A, B, c, r)                             # one compiled pass in the hot path
    else:
        finite = np.isfinite(A.sum() + B.sum() + c.sum() + r.sum())
    if not finite:
        for name, v in (("A", A), ("B", B), ("c", c), ("reference", r)):
            if not np.all(np.isfinite(v)):
                raise SolverFailure(f"QP data {name} holds non-finite values")
        raise SolverFailure("QP data overflow: their sum is not finite")
    return r


def check_input_reference(u_ref, N: int, nu: int) -> np.ndarray:
    """``u_ref`` as a finite float64 ``(N, n_u)`` array (a :class:`~mpc.ShapeError` says what came)."""
    a = np.asarray(u_ref, dtype=np.float64)
    if a.shape != (N, nu):
        raise ShapeError(f"the input reference of the horizon must be ({N}, {nu}), got {a.shape}")
    if not np.isfinite(a).all():
        raise NonFiniteError(f"the input reference must be finite, got {a[~np.isfinite(a)][0]} in it")
    return a


def check_input_trajectory(u_ref, bounds: PlanBounds, nu: int) -> np.ndarray:
    """An input reference ``(n_u,)`` or ``(T, n_u)`` as a ``(T, n_u)`` float64 array, finite and inside
    ``bounds`` (:func:`plan_bounds`); a :class:`ShapeError` or :class:`ConfigError` says what came."""
    a = np.asarray(u_ref, dtype=float)
    if a.shape[-1:] != (nu,) or a.ndim not in (1, 2) or not len(a):
        raise ShapeError(f"input_reference must be ({nu},) or (T, {nu}), got {a.shape}")
    if not np.all(np.isfinite(a)):
        bad = tuple(np.argwhere(~np.isfinite(a))[0].tolist())
        raise NonFiniteError(f"input_reference must be finite, got {a[bad]} at index {bad}")
    outside = np.argwhere((a < bounds.lo) | (a > bounds.hi))
    if len(outside):
        i = tuple(outside[0].tolist())
        raise ConfigError(f"input_reference {a[i]} at index {i} lies outside the input bounds (u_min "
                          f"{bounds.lo.tolist()}, u_max {bounds.hi.tolist()}): R would pull the input to a bound",
                          field="input_reference")
    return a.reshape(-1, nu)


def check_memory(H, memory: bool, N: int, nx: int, nu: int):
    """The memory terms for a QP built with (``memory=True``) or without them: zeros when a memory QP
    gets none, :class:`ShapeError` for a plain QP that gets some or a wrong shape, and
    :class:`SolverFailure` for non-finite values."""
    if not memory:
        if H is not None:
            raise ShapeError("this QP was built without memory terms (memory=False) but was given H")
        return None
    if H is None:
        return np.zeros((N, nx, N * (nx + nu)))
    if H.shape != (N, nx, N * (nx + nu)):
        raise ShapeError(f"expected H ({N}, {nx}, {N * (nx + nu)}), got {H.shape}")
    if not np.isfinite(H.sum()):
        raise SolverFailure("QP data H holds non-finite values")
    return H


def check_vector(x, n: int, name: str) -> np.ndarray:
    """``x`` as a float64 ``(n,)`` array; wrong shape: :class:`ShapeError`, non-finite: :class:`SolverFailure`."""
    x = np.asarray(x, dtype=np.float64)
    if x.shape != (n,):
        raise ShapeError(f"expected {name} ({n},), got {x.shape}")
    if not np.isfinite(x.sum()):
        raise SolverFailure(f"QP data {name} holds non-finite values")
    return x


def check_plan(u: np.ndarray | None, bounds: PlanBounds, name: str) -> None:
    """Raise :class:`SolverFailure` unless ``u (N, n_u)`` is finite and within ``bounds`` (to
    :data:`BOUND_CHECK_TOL` of ``1 + max |u|``): one compiled pass where numba serves, else numpy."""
    if u is not None and kernels.ENABLED and u.dtype == np.float64 and u.ndim == 2:
        fault = kernels.plan_fault(u, bounds.lo, bounds.hi, BOUND_CHECK_TOL)
    elif u is None or not np.all(np.isfinite(u)):
        fault = 1
    else:
        scale = BOUND_CHECK_TOL * (1 + np.abs(u).max())
        fault = 2 if np.any(u < bounds.lo - scale) or np.any(u > bounds.hi + scale) else 0
    if fault == 1:
        raise SolverFailure(f"{name} returned no finite plan")
    if fault == 2:
        raise SolverFailure(f"{name} returned a plan outside the input bounds")


@dataclass(frozen=True)
class PlanBounds:
    """The input bounds as ``(n_u,)`` float64 arrays, ``-inf``/``inf`` where there is none."""

    lo: np.ndarray
    hi: np.ndarray


def plan_bounds(u_min, u_max, n_u: int) -> PlanBounds:
    """:class:`PlanBounds` of ``u_min``, ``u_max`` (``None``, scalars or ``(n_u,)``)."""
    lo = np.full(n_u, -np.inf) if u_min is None else bound(u_min, n_u, "u_min")
    hi = np.full(n_u, np.inf) if u_max is None else bound(u_max, n_u, "u_max")
    return PlanBounds(lo, hi)
