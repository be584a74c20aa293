r"""How much of the nominal controller's gap to the oracle a compensated controller closes.

    recovered = (J_nom - J_comp) / (J_nom - J_oracle)

1 is the whole gap closed, 0 none, below 0 worse than the nominal controller. Above 1 the
compensated loop beat the oracle, which is the same MPC on the true plant over the same horizon,
not the best controller of it. The fraction measures something only where the oracle beats the
nominal controller by more than :data:`MIN_RELATIVE_GAP` of its cost (:func:`missing_yardstick`).
"""
from __future__ import annotations

import warnings

import numpy as np

#: A nominal controller within this fraction of the oracle's cost leaves no gap worth
#: closing: the recovered fraction is then mostly noise, and a warning says so.
MIN_RELATIVE_GAP = 0.01

#: Two costs within this fraction of each other are the same cost: the sum of a run's stage costs
#: in float64, which the same inputs reached through other rounding (a loop whose controllers all
#: hold an input at its bound) give to about 1e-12 apart. Neither "worse" nor a gap is read into less.
COST_RTOL = 1e-9

#: A loop "leaves the state bounds more" than another when some state's largest violation exceeds
#: the other loop's violation of that state by more than this share of it, and by more than
#: :data:`VIOLATION_FLOOR` of that state's scale: each state is compared in its own units.
MORE_VIOLATION = 0.1

#: The share of a bounded state's scale below which a violation counts as none (a crane's swing
#: 2e-4 rad past a soft bound of 0.3 rad).
VIOLATION_FLOOR = 0.01

#: A recovered fraction above this says more of the oracle than of the model: the compensated loop
#: closed half as much again as the whole gap, so the oracle (MPC on the true plant, its SQP started
#: from its last plan) is far from the best controller from that start, and a warning says so.
FAR_ABOVE_ORACLE = 1.5

#: What is said where the oracle costs more than the nominal controller from a start ("from there ...").
ORACLE_LOST = ("MPC on the true plant does not work (its QPs fail or its SQP lands elsewhere, which --oracle-sqp-iters "
               "changes, or the MPC's design, horizon, weights and bounds, fails there), so a model closer to it can "
               "cost more")

#: What is said of a recovered fraction above :data:`FAR_ABOVE_ORACLE`.
ABOVE_ORACLE = ("far above 1: the oracle (MPC on the true plant, its SQP started from its last plan) is far from the "
                "best controller from here (its SQP iterations, horizon or weights: evaluate.py --gap, "
                "--oracle-sqp-iters), so the fraction says little of the model; compare the costs")


class ResultWarning(UserWarning):
    """A result that means less than it seems (a tiny gap, a yardstick that lost, a penalty at the edge
    of its grid)."""


def missing_yardstick(nominal: float | None, oracle: float | None) -> str | None:
    """Why the recovered fraction of these baseline costs measures nothing, or ``None`` where it
    does (the oracle beats the nominal controller by more than :data:`MIN_RELATIVE_GAP` of its
    cost): ``"close"``, the nominal controller within that of the oracle (the fraction is mostly
    noise); ``"lost"``, the oracle costs more (MPC on the true plant did not work); ``"missing"``,
    a baseline that did not finish (``None`` or not finite)."""
    if nominal is None or oracle is None or not (np.isfinite(nominal) and np.isfinite(oracle)):
        return "missing"
    if nominal - oracle > MIN_RELATIVE_GAP * abs(oracle):
        return None
    return "close" if abs(nominal - oracle) <= MIN_RELATIVE_GAP * abs(oracle) else "lost"


def costs_more(a: float, b: float) -> bool:
    """Whether the cost ``a`` is more than ``b`` by more than :data:`COST_RTOL` of the larger (rounding)."""
    return a - b > COST_RTOL * max(abs(a), abs(b))


def same_cost(a: float, b: float) -> bool:
    """Whether the costs ``a`` and ``b`` are the same to :data:`COST_RTOL` (both finite)."""
    return bool(np.isfinite(a) and np.isfinite(b)) and abs(a - b) <= COST_RTOL * max(abs(a), abs(b))


def _cost(v) -> float:
    return float(v.cost if hasattr(v, "cost") else v)


def recovered_fraction(nominal, compensated, oracle, *, warn: bool = True) -> float | None:
    """``(J_nom - J_comp) / (J_nom - J_oracle)`` of three closed loops: their
    :class:`~mpc.Trajectory` s, or their costs.

    ``None`` where a loop diverged (an infinite cost), where there is no gap (the two costs the same
    to :data:`COST_RTOL`, rounding), and where the oracle
    costs more than the nominal controller (its sign would make a loop worse than the nominal
    one look like a gain). With ``warn``, a :class:`ResultWarning` says why a fraction is ``None``
    or means little: the oracle lost, or the nominal controller is within
    :data:`MIN_RELATIVE_GAP` of it (the fraction is then mostly noise); and, given trajectories,
    where a fraction above 1 was bought by leaving the state bounds farther than the oracle (soft
    bounds are not in the cost)."""
    J_nom, J_comp, J_orc = _cost(nominal), _cost(compensated), _cost(oracle)
    why = missing_yardstick(J_nom, J_orc)
    if why == "close" and J_orc > J_nom:                                  # lost, by however little
        why = "lost"
    if why == "missing" or not np.isfinite(J_comp) or same_cost(J_nom, J_orc):
        if warn and why != "missing" and np.isfinite(J_comp):
            warnings.warn("the nominal controller and the oracle cost the same: there is no gap to close",
                          ResultWarning, stacklevel=2)
        return None
    if why == "lost":
        if warn:
            warnings.warn(f"the oracle (MPC on the true plant) costs more than the nominal controller ({J_orc:.4g} "
                          f"against {J_nom:.4g}): the recovered fraction has no yardstick (look for the oracle's QP "
                          "failures, or an SQP that did not settle)", ResultWarning, stacklevel=2)
        return None
    fraction = (J_nom - J_comp) / (J_nom - J_orc)
    if warn and why == "close":
        warnings.warn(f"the nominal controller is within {100 * MIN_RELATIVE_GAP:g} % of the oracle ({J_nom:.4g} "
                      f"against {J_orc:.4g}): there is no gap to close, and the recovered fraction is mostly noise",
                      ResultWarning, stacklevel=2)
    if warn and fraction > 1.0:
        out = _left_bounds_farther(compensated, oracle)
        if out is not None:
            i, a, b = out
            warnings.warn(f"the compensated loop recovered {fraction:.3f}, more than the oracle, and left the state "
                          f"bounds farther than it (state {i}: {a:.4g} against {b:.4g}), which the cost does not "
                          "count", ResultWarning, stacklevel=2)
        elif fraction > FAR_ABOVE_ORACLE:
            warnings.warn(f"the compensated loop recovered {fraction:.3f} of the gap, {ABOVE_ORACLE}", ResultWarning,
                          stacklevel=2)
    return fraction


def farther_states(a, b, floor) -> np.ndarray:
    """The states whose violation of their bounds in ``a`` exceeds that in ``b`` by more than
    :data:`MORE_VIOLATION` of it and by ``floor`` (each one per state, or a single number each: the
    largest violations, for records without the states'); none where either is ``None`` or they
    are one per state against a number."""
    if a is None or b is None:
        return np.zeros(0, dtype=int)
    a, b, floor = (np.asarray(v, dtype=float) for v in (a, b, floor))
    if a.shape != b.shape:                                                 # one per state against a number
        return np.zeros(0, dtype=int)
    return np.flatnonzero(np.atleast_1d(a > (1 + MORE_VIOLATION) * b + floor))


def farther_out(a, b, floor) -> bool:
    """Whether a loop left the state bounds farther than another (:func:`farther_states`; ``floor``
    per state is :func:`mpc.experiment.montecarlo.violation_floors` in the harness)."""
    return bool(farther_states(a, b, floor).size)


def _left_bounds_farther(compensated, oracle) -> tuple[int, float, float] | None:
    """``(state, violation, oracle's violation)`` of the state whose bound ``compensated`` left farther
    than ``oracle`` (:func:`farther_states`, each state's floor :data:`VIOLATION_FLOOR` of its span
    over both loops), or ``None``: also where they are costs, not trajectories, or have no bounds."""
    a = getattr(compensated, "bound_violation_by_state", None)
    b = getattr(oracle, "bound_violation_by_state", None)
    if a is None or b is None:
        return None
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    X = np.concatenate([np.asarray(compensated.x, dtype=float), np.asarray(oracle.x, dtype=float)])
    floor = VIOLATION_FLOOR * np.maximum(np.ptp(X, axis=0), 1e-6)
    worse = farther_states(a, b, floor)
    if not worse.size:
        return None
    i = int(worse[np.argmax((a - b)[worse] / floor[worse])])
    return i, float(a[i]), float(b[i])
