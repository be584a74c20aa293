"""Settings of the MPC problem, checked once when made."""
from __future__ import annotations

import math
from dataclasses import MISSING, dataclass, field, fields

import numpy as np
import scipy.linalg

from esn_torch.validate import Mode

from ..errors import ConfigError, ShapeError


class Backend(Mode):
    """``"cvxpy"``: the CVXPY-parameterised QP (any CVXPY solver); ``"osqp"``: the same QP
    assembled once and solved through OSQP's own interface (a fraction of the overhead);
    ``"daqp"``: the same QP condensed in the inputs and solved by DAQP's dense active-set method."""

    CVXPY = "cvxpy"
    OSQP = "osqp"
    DAQP = "daqp"


class Terminal(Mode):
    """A named terminal weight: ``"Q"`` (``P_f = Q``) or ``"dare"`` (the infinite-horizon LQR cost
    of the nominal model)."""

    Q = "Q"
    DARE = "dare"


#: The backends' names.
BACKENDS = Backend.names()
#: The CVXPY solver the other backends' settings leave as it is.
DEFAULT_SOLVER = "OSQP"

#: Eigenvalue tolerance when checking that weights are PSD (relative to their norm).
PSD_TOL = 1e-10


@dataclass(frozen=True)
class MPCSettings:
    r"""The MPC problem of :mod:`mpc.qp`, less the model::

        min  sum_{k<N} (x_k - r_k)' Q (x_k - r_k) + (u_k - u_ref)' R (u_k - u_ref)
                       + (u_k - u_{k-1})' R_delta (u_k - u_{k-1})
             + (x_N - r_N)' P_f (x_N - r_N) + slack_l1 sum(eps) + slack_l2 ||eps||^2

    with ``u_{-1}`` the input applied last (``u_ref`` before the first step).
    ``terminal``: ``"Q"`` (``P_f = Q``), ``"dare"`` (the infinite-horizon LQR cost
    of the nominal model) or a matrix. Bounds are arrays of size ``n_u`` / ``n_x``
    or scalars; ``None`` or infinite entries mean no bound; input bounds are hard,
    state bounds soft (the QP is then feasible from every state), or hard with
    ``hard_state_bounds`` (a safety limit: a state from which the plan cannot keep them is a
    failed solve, which says so, and the controller falls back). ``backend`` picks the QP implementation (:class:`Backend`; the default,
    ``"daqp"``, is the fastest here, ``"cvxpy"`` the problem as CVXPY states it, the reference the
    others are tested against), ``solver`` the CVXPY solver of the ``"cvxpy"`` one and
    ``solver_options`` that solver's options (DAQP's or OSQP's for those backends). ``time_limit`` (seconds,
    OSQP or DAQP): a solve cut short counts as failed. A solution the solver calls
    inaccurate counts as a failure unless ``accept_inaccurate``.

    Sizes are checked against the model when a QP is built (:func:`mpc.qp.make_qp`).
    """

    horizon: int = 20
    Q: np.ndarray = field(default_factory=lambda: np.diag([1.0, 0.1]))
    R: np.ndarray = field(default_factory=lambda: np.array([[0.1]]))
    terminal: object = "Q"
    u_min: object = None
    u_max: object = None
    x_min: object = None
    x_max: object = None
    u_ref: object = None
    R_delta: object = None
    slack_l1: float = 1e4
    slack_l2: float = 1e2
    solver: str = DEFAULT_SOLVER
    solver_options: dict = field(default_factory=dict)
    backend: Backend = Backend.DAQP
    time_limit: float | None = None
    accept_inaccurate: bool = False
    hard_state_bounds: bool = False

    def __post_init__(self) -> None:
        N = self.horizon
        if isinstance(N, bool) or not isinstance(N, int) or N < 1:
            raise ConfigError(f"horizon must be an int >= 1, got {N!r}", field="horizon")
        Backend.parse("backend", self.backend)
        if self.solver != DEFAULT_SOLVER and self.backend != Backend.CVXPY:
            raise ConfigError(f"solver names the CVXPY solver, so solver={self.solver!r} needs backend='cvxpy' "
                              f"(got backend={self.backend!r})", field="solver")
        for name in ("slack_l1", "slack_l2"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be a finite number > 0, got {v!r}", field=name)
        if self.time_limit is not None:
            t = self.time_limit
            if isinstance(t, bool) or not isinstance(t, (int, float)) or not (math.isfinite(t) and t > 0):
                raise ConfigError(f"time_limit must be a finite number of seconds > 0 or None, got {t!r}",
                                  field="qp_time_limit")
            if self.solver != DEFAULT_SOLVER and self.backend != Backend.DAQP:
                raise ConfigError(f"time_limit needs the OSQP solver or the daqp backend, got solver {self.solver!r}",
                                  field="qp_time_limit")
        if not isinstance(self.terminal, str):
            np.asarray(self.terminal, dtype=float)
        elif self.terminal not in Terminal.names():
            raise ConfigError(f"terminal must be 'Q', 'dare' or a matrix, got {self.terminal!r}", field="terminal")
        if not isinstance(self.solver_options, dict):
            raise ConfigError(f"solver_options must be a dict, got {type(self.solver_options).__name__}",
                              field="solver_options")
        if not isinstance(self.hard_state_bounds, bool):
            raise ConfigError(f"hard_state_bounds must be a bool, got {self.hard_state_bounds!r}",
                              field="hard_state_bounds")
        if not isinstance(self.accept_inaccurate, bool):
            raise ConfigError(f"accept_inaccurate must be a bool, got {self.accept_inaccurate!r}",
                              field="accept_inaccurate")
        for group in (("R", "R_delta", "u_min", "u_max", "u_ref"), ("Q", "x_min", "x_max")):   # one per input, or state
            sizes = {}
            for name in group:
                try:
                    v = np.asarray(getattr(self, name), dtype=float)
                except (TypeError, ValueError):                            # checked against the sizes later
                    continue
                if v.ndim == 2 or (v.ndim == 1 and v.shape[0] != 1):      # a number, or one of them, fits any size
                    sizes[name] = v.shape[0]
            if len(set(sizes.values())) > 1:
                defaults = {f.name: f.default_factory() for f in fields(self) if f.default_factory is not MISSING}
                given = lambda n: n not in defaults or not np.array_equal(np.asarray(getattr(self, n)), defaults[n])
                what = ", ".join(f"{n} {sizes[n]}" + ("" if given(n) else " (the default value)") for n in sizes)
                names = list(sizes)
                raise ConfigError(f"{', '.join(names[:-1])} and {names[-1]} disagree on the number of "
                                  f"{'inputs' if group[0] == 'R' else 'states'} ({what})", field=next(iter(sizes)))
        for lo, hi in (("u_min", "u_max"), ("x_min", "x_max")):             # the sizes come with the model
            a, b = getattr(self, lo), getattr(self, hi)
            try:
                crossed = a is not None and b is not None and bool(np.any(np.asarray(a, float) > np.asarray(b, float)))
            except (TypeError, ValueError):                                # checked against the sizes later
                crossed = False
            if crossed:
                raise ConfigError(f"{lo} {np.asarray(a, float)} exceeds {hi} {np.asarray(b, float)}", field=lo)
        if self.u_ref is not None:                                          # the sizes come with the model
            try:
                ref = np.asarray(self.u_ref, float)
                below = self.u_min is not None and bool(np.any(ref < np.asarray(self.u_min, float)))
                above = self.u_max is not None and bool(np.any(ref > np.asarray(self.u_max, float)))
            except (TypeError, ValueError):                                # checked against the sizes later
                below = above = False
            if below or above:
                side = lambda b, edge: [edge] if b is None else np.atleast_1d(np.asarray(b, float)).tolist()   # noqa: E731
                raise ConfigError(f"u_ref {np.atleast_1d(ref).tolist()} lies outside the input bounds (u_min "
                                  f"{side(self.u_min, -np.inf)}, u_max {side(self.u_max, np.inf)}): R charges u - u_ref, so it would "
                                  "pull every input to a bound; give the input that holds the reference, inside them",
                                  field="u_ref")

    def options(self) -> dict:
        """The solver options: for OSQP its accurate defaults, the time limit, then ``solver_options``."""
        if self.solver != DEFAULT_SOLVER:
            return dict(self.solver_options)
        limit = {} if self.time_limit is None else {"time_limit": float(self.time_limit)}
        return {**OSQP_DEFAULTS, "verbose": False, **limit, **self.solver_options}


def _osqp_defaults() -> dict:
    """Settings that make OSQP accurate enough to match a Riccati solution to ~1e-6
    (polishing solves the active-set KKT system exactly)."""
    try:
        import osqp
        major = int(osqp.__version__.split(".")[0])
    except (ImportError, ValueError, AttributeError):  # pragma: no cover
        major = 1
    return {"eps_abs": 1e-7, "eps_rel": 1e-7, "max_iter": 20000, ("polishing" if major >= 1 else "polish"): True}


OSQP_DEFAULTS = _osqp_defaults()


def sym_sqrt(M: np.ndarray, name: str, *, definite: bool) -> np.ndarray:
    """Symmetric square root of a PSD (or PD) matrix, with a clear error otherwise."""
    if M.ndim != 2 or M.shape[0] != M.shape[1]:
        raise ShapeError(f"{name} must be square, got shape {M.shape}")
    if not np.all(np.isfinite(M)):
        raise ConfigError(f"{name} holds non-finite values", field=name)
    if not np.allclose(M, M.T, atol=1e-12 * max(1.0, np.abs(M).max())):
        raise ConfigError(f"{name} must be symmetric", field=name)
    w, V = np.linalg.eigh(M)
    lo = PSD_TOL * max(1.0, np.abs(w).max())
    if (definite and w.min() <= lo) or w.min() < -lo:
        kind = "positive definite" if definite else "positive semidefinite"
        raise ConfigError(f"{name} must be {kind}; its smallest eigenvalue is {w.min():.3g}", field=name)
    return (V * np.sqrt(np.clip(w, 0, None))) @ V.T


def bound(b, n: int, name: str) -> np.ndarray | None:
    """A bound as an ``(n,)`` float array (``None`` stays ``None``)."""
    if b is None:
        return None
    try:
        arr = np.broadcast_to(np.asarray(b, dtype=float), (n,)).copy()
    except ValueError as err:
        raise ShapeError(f"{name} must be a scalar or of size {n}, got {np.shape(b)}") from err
    if np.isnan(arr).any():
        raise ConfigError(f"{name} holds NaN", field=name)
    return arr


def state_box(settings: MPCSettings, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The state bounds ``(lo, hi)`` as ``(n,)`` arrays, -inf / inf where a side is unbounded (:func:`bound`)."""
    lo, hi = bound(settings.x_min, n, "x_min"), bound(settings.x_max, n, "x_max")
    return np.full(n, -np.inf) if lo is None else lo, np.full(n, np.inf) if hi is None else hi


def terminal_weight(settings: MPCSettings, A: np.ndarray | None = None, B: np.ndarray | None = None) -> np.ndarray:
    """``P_f`` from ``settings.terminal``; ``"dare"`` needs the nominal ``A, B``."""
    term = settings.terminal
    if isinstance(term, str):
        if term == Terminal.Q:
            return np.asarray(settings.Q, dtype=float)
        if A is None or B is None:
            raise ConfigError("terminal='dare' needs the nominal A and B", field="terminal")
        return scipy.linalg.solve_discrete_are(A, B, np.asarray(settings.Q, float), np.asarray(settings.R, float))
    return np.asarray(term, dtype=float)


@dataclass(frozen=True)
class Weights:
    """The checked weights and bounds of one QP, as arrays (what both backends build from)."""

    Q: np.ndarray
    R: np.ndarray
    P_f: np.ndarray
    R_delta: np.ndarray | None
    u_ref: np.ndarray
    u_min: np.ndarray | None
    u_max: np.ndarray | None
    x_min: np.ndarray | None
    x_max: np.ndarray | None


def checked_weights(n_x: int, n_u: int, settings: MPCSettings, P_f=None) -> Weights:
    """Check ``Q`` (PSD), ``R`` (PD), ``P_f`` and ``R_delta`` (PSD), bounds and ``u_ref`` against the sizes."""
    Q, R = np.asarray(settings.Q, float), np.asarray(settings.R, float)
    if Q.shape != (n_x, n_x) or R.shape != (n_u, n_u):
        number = " (a weight is a matrix, np.diag([...]) for one per state or input, not a number)" \
            if 0 in (Q.ndim, R.ndim) else ""
        raise ShapeError(f"Q must be ({n_x}, {n_x}) and R ({n_u}, {n_u}), got {Q.shape}, {R.shape}{number}")
    P_f = terminal_weight(settings) if P_f is None else np.asarray(P_f, float)
    if P_f.shape != (n_x, n_x):
        raise ShapeError(f"terminal weight must be ({n_x}, {n_x}), got {P_f.shape}")
    sym_sqrt(Q, "Q", definite=False)
    sym_sqrt(P_f, "P_f", definite=False)
    R_delta = None
    if settings.R_delta is not None:
        R_delta = np.asarray(settings.R_delta, float)
        if R_delta.shape != (n_u, n_u):
            raise ShapeError(f"R_delta must be ({n_u}, {n_u}), got {R_delta.shape}"
                             + (" (a matrix, np.diag([...]), not a number)" if R_delta.ndim == 0 else ""))
        sym_sqrt(R_delta, "R_delta", definite=False)
    # The input penalty sum u_k' R u_k + (u_k - u_{k-1})' R_delta (u_k - u_{k-1}) is positive definite
    # in U when R is, or when R is PSD and R_delta PD (the differences are an invertible map of U).
    rate_definite = R_delta is not None and np.linalg.eigvalsh(R_delta).min() > PSD_TOL * max(
        1.0, np.abs(R_delta).max())
    try:
        sym_sqrt(R, "R", definite=not rate_definite)
    except ConfigError as err:
        raise ConfigError(f"{err}; R may be singular only with a positive definite R_delta, which then keeps "
                          "the QP strictly convex in the inputs", field="R") from err
    u_ref = np.zeros(n_u) if settings.u_ref is None else bound(settings.u_ref, n_u, "u_ref")
    if not np.all(np.isfinite(u_ref)):
        raise ConfigError(f"u_ref must be finite, got {u_ref.tolist()}", field="u_ref")
    # crossed bounds, and a u_ref outside them, are refused when the MPCSettings is made
    u_min, u_max = bound(settings.u_min, n_u, "u_min"), bound(settings.u_max, n_u, "u_max")
    x_min, x_max = bound(settings.x_min, n_x, "x_min"), bound(settings.x_max, n_x, "x_max")
    return Weights(Q, R, P_f, R_delta, u_ref, u_min, u_max, x_min, x_max)
