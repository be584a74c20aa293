"""Model predictive controller: linearise the model, solve the QP, apply the first input.

Each call ``u = controller(x)``:

1. takes the previous plan shifted by one stage (its last input repeated) as
   the linearisation inputs ``Ū`` (real-time iteration),
2. linearises the model along the rollout from ``x`` under ``Ū`` (a
   memoryless model: at the shifted predicted states, multiple shooting),
3. solves the QP, and repeats 2-3 ``sqp_iters`` times (or until the plan
   moves less than ``sqp_tol``, or less than ``sqp_rel_tol`` of each input's range),
4. returns the first input of the plan.

**The iterations' line search** (``line_search=True``, the default): the QP's plan is the
minimiser of the problem on the model's linearisation, which a far-moving plan can leave; a
full step can then cost more on the model than the plan it came from (a magnetic levitation's
oracle lost the ball that way, its 30 iterations taking every step). So every iteration after
the first whose step does not contract (it moves the plan further, relative to each input's
range, than the iteration before moved it: a Newton-type iteration that converges contracts), by
more than :data:`LINE_SEARCH_MOVE` of the range, is
judged by the problem's cost (:func:`mpc.qp.cost.plan_cost`) along the model's own rollout
from the measured state: the step is taken whole where it does not raise that cost, else
halved up to :data:`LINE_SEARCH_HALVINGS` times, and where no part of it lowers the cost the
iterations stop at the plan before it. The rollout is sequential (``N`` calls of the model), so
only such steps pay for it, and they pay once: the whole step and its halvings are rolled out
together (a memoryless model's stages batched over them). A step taken whole gives the plan it gave without
the search (the iterations of a step whose plans keep lowering the cost are unchanged; a whole
step within :data:`LINE_SEARCH_RTOL` of the cost, rounding, is taken too).

**Preparing ahead** (``prepare_ahead=True``, the real-time iteration's split
into a preparation and a feedback phase): between two measurements,
:meth:`MPCController.prepare` does what of the *next* step does not need its
measurement, at the points of the shifted plan from the state the plan
predicts (or a given guess): a model that does not learn is linearised there
and loaded into the QP; the compensated model (multiple shooting) drives its
reservoir along the points, the sequential part. The next call then applies
what the measurement brought (the compensated model's readout, which an RLS
update may have changed: a few batched products), loads the QP and solves it
from the measured state. The linearisation is taken at the predicted state
instead of the measured one; the QP's affine model absorbs the difference to
first order. Without a prepared step (the first, or after the plan was lost)
a call does the whole step. Further SQP iterations linearise at the measured
state as usual. With ``learn_after_input`` the preparation folds the readout in
and loads the QP as well, so the feedback is the QP solve alone (in a step's
first SQP iteration), and the model learns from the measurement once the input
is out: each plan then uses the readout of one transition before. With
``jacobians_ahead`` the preparation folds the readout into the stage Jacobians and
loads the QP too, but the model learns from the measurement before the call as usual,
and the call forms the stages' offsets again from the readout as it is now
(:meth:`~mpc.models.CompensatedModel.fresh_offsets`) and hands the QP only those
(``load_offsets``, where the QP has it): each plan predicts with the new readout
along slopes of the one before. With ``fold_ahead`` the preparation also forms the readout's
products over the features, with the readout before the measurement and the gain of the RLS
update the measurement completes (``W <- W + s g'``), and the call the updated readout's from
them and ``s``: the same plan as without it, to rounding, with no product over the reservoir's
features after the measurement (:meth:`~mpc.models.CompensatedModel.prepare_linearization`).
Both ``jacobians_ahead`` and ``fold_ahead`` prepare before the model learns from the
measurement, as a real-time loop runs (:attr:`MPCController.prepares_before_learning`).

The torch/numpy crossing happens once per iteration, in ``_solve_qp`` (and
``_load`` for a prepared step).

Nothing stops the loop: when a step yields no plan (the QP is infeasible,
inaccurate or fails, the linearisation is not finite, or the measurement is
not finite) the controller applies the shifted previous plan while it lasts
(``N - 1`` steps), then the ``fallback`` controller (for the compensated
controller: the nominal one), then the step's input reference (``u_ref``, zero
without one) clipped into the bounds. The events are counted in ``stats``
(``solver_failures``, ``fallbacks``, ``fallback_controller``,
``nonfinite_measurements``); the first :data:`WARNINGS_PER_RUN` of a run are
logged as warnings, the rest at DEBUG level (a failing QP would otherwise
write a line every step).
A failure in a later SQP iteration keeps the earlier iteration's plan.
"""
from __future__ import annotations

import copy
import logging
import math
import warnings
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from esn_torch import DataWarning

from .arrays import as_array
from .errors import ConfigError, NonFiniteError, ShapeError, SolverFailure
from .models import DynamicsModel, Linearization, LinearModel
from .qp import QP, MPCSettings, make_qp, terminal_weight
from .qp.cost import plan_cost
from .qp.kernels import plan_change
from .qp.protocol import check_input_trajectory, plan_bounds
from .qp.settings import Weights

log = logging.getLogger(__name__)

#: Warnings a controller logs per run (from :meth:`MPCController.reset`); later events go to DEBUG.
WARNINGS_PER_RUN = 5

#: Halvings of an SQP iteration's step that the line search tries after the whole step (1/2, 1/4,
#: 1/8 of it) before it stops the iterations: each costs one rollout of the model.
LINE_SEARCH_HALVINGS = 3

#: Steps that move the plan by less than this share of each input's range are taken whole: they
#: cannot throw the plan far, and near a converged plan the steps stop contracting at rounding's scale.
LINE_SEARCH_MOVE = 0.01

#: A whole step is taken where it raises the cost by no more than this fraction of it: near a
#: converged plan the steps move the cost by rounding alone, which must not stop the iterations.
LINE_SEARCH_RTOL = 1e-9


def stage_arrays(lin: Linearization) -> tuple:
    """``A, B, c`` (and ``H`` or ``None``) of ``lin`` as float64 arrays; :class:`SolverFailure` unless
    they are finite (checked here, before any QP sees them, so the log names the model, unless
    ``lin.finite`` says its maker has checked)."""
    if lin.finite and lin.H is None:
        return lin.A.numpy(), lin.B.numpy(), lin.c.numpy(), None
    A, B, c = as_array(lin.A), as_array(lin.B), as_array(lin.c)
    H = None if lin.H is None else as_array(lin.H)
    if not np.isfinite(A.sum() + B.sum() + c.sum() + (0.0 if H is None else H.sum())):   # one check in the hot path
        raise SolverFailure("the model's linearisation is not finite")
    return A, B, c, H


@dataclass
class ControllerStats:
    """A controller's counters since its last reset: failed QP solves, steps that fell back on the
    previous plan (``fallbacks``) or on the fallback controller (``fallback_controller``),
    non-finite measurements, QP solves, the QP solves of each step (``sqp_iterations``), steps
    prepared before their measurement and preparations that failed."""

    solver_failures: int = 0
    fallbacks: int = 0
    fallback_controller: int = 0
    nonfinite_measurements: int = 0
    qp_solves: int = 0
    sqp_iterations: list[int] = field(default_factory=list)
    prepared_steps: int = 0
    preparation_failures: int = 0


@dataclass
class Prepared:
    """What :meth:`MPCController.prepare` left for the step ``step``: ``rest`` the model's part that
    needs the readout (:meth:`~mpc.models.CompensatedModel.finish_linearization`), or ``None``
    when the QP holds the stage models already; with ``jacobians_ahead``, the linearisation loaded
    (``lin``) and ``offsets() -> c (N, n_x)``, which forms its offsets again from the readout as it is
    then (:meth:`~mpc.models.CompensatedModel.fresh_offsets`)."""

    step: int
    rest: object = None
    lin: Linearization | None = None
    offsets: object = None


class MPCController:
    """Linearising MPC around any :class:`~mpc.models.DynamicsModel`.

    Args:
        model: the prediction model (nominal, compensated or the true plant).
        settings: QP settings (horizon, weights, bounds, solver).
        reference: ``(n_x,)`` setpoint or ``(T, n_x)`` trajectory (row ``k + j`` is the target of the
            plan's stage ``j`` at step ``k``; past its last row the last row is held;
            :func:`mpc.loop.run_closed_loop` warns where a run outlasts it).
        sqp_iters: most QP solves per step (1 = real-time iteration); a :class:`~mpc.models.LinearModel`
            plans with one, since its linearisation does not depend on the point.
        sqp_tol: stop iterating once ``max |U_new - U_old|`` falls below this (0: no such test).
        sqp_rel_tol: stop iterating once ``max_i |U_new - U_old|_i / (u_max_i - u_min_i)`` falls below
            this: the same test in units of each input's range (1 for an input without both
            bounds), so that one value serves plants whose inputs differ in scale (0: no such test).
        terminal_model: linear model for ``terminal='dare'`` (default: ``model`` if linear).
        qp: a :class:`~mpc.qp.QP` to use (default: :func:`~mpc.qp.make_qp` of ``settings``).
        fallback: controller ``x -> u`` used when no plan is left (see below).
        prepare_ahead: let :meth:`MPCController.prepare` do the linearisation before the measurement
            (see the module docstring); ``prepare`` is then called between steps (the
            closed loop of :func:`mpc.run_closed_loop` does).
        dither: ``dither(k) -> (n_u,)`` an excitation added to the planned input of step ``k``
            (then clipped into the input bounds), for identification experiments; ``None``: none.
        learn_after_input: with ``prepare_ahead``, let the preparation also fold the learning
            model's readout in and load the QP, so that the feedback after a measurement is the QP
            solve alone (further SQP iterations, where the plan still moves, linearise at the
            measurement as usual); the model then learns from the measurement once the input is out
            (:func:`mpc.run_closed_loop` calls ``model.observe`` after the controller), so each
            plan uses the readout and trust weights of one transition before.
        jacobians_ahead: with ``prepare_ahead``, let the preparation fold the readout into the stage
            Jacobians and load the QP, and the call (after the model has learned from the
            measurement) form only the offsets again, from the readout as it is then, so that the
            feedback is the offsets, the QP's linear term and its solve; needs a model with
            ``fresh_offsets`` (:class:`~mpc.models.CompensatedModel`), not with ``learn_after_input``.
        fold_ahead: with ``prepare_ahead``, let the preparation, which then runs before the model
            learns from the measurement, form the readout's products over the features for the readout
            as the measurement will update it (see above); needs a model whose preparation takes
            ``ahead`` (:class:`~mpc.models.CompensatedModel`), not with ``learn_after_input`` or
            ``jacobians_ahead``.
        line_search: judge every SQP iteration after the first by the problem's cost along the
            model's rollout, halving a step that raises it (see the module docstring); ``False``
            takes every step whole.
        name: what the controller's log messages call it (default: its model's class name).
        input_reference: ``(n_u,)`` or ``(T, n_u)`` trajectory of the inputs ``R`` charges against (row
            ``k + j`` for the plan's stage ``j`` at step ``k``; past its last row the last row is held),
            in place of ``settings.u_ref`` at every stage: for a set point that moves, the input that
            holds each (default ``None``: ``settings.u_ref``). Needs a QP with
            ``load_input_reference`` (every backend here).

    Shape:
        ``controller(x (n_x,))`` -> ``u (n_u,)``: ``x`` a tensor of any dtype (planned in the model's; an
        array or a list as the model's dtype), ``u`` a tensor of ``x``'s.
    """

    def __init__(self, model: DynamicsModel, settings: MPCSettings, reference, *, sqp_iters: int = 1,
                 sqp_tol: float = 0.0, sqp_rel_tol: float = 0.0, terminal_model: LinearModel | None = None,
                 qp: QP | None = None, fallback=None, prepare_ahead: bool = False, dither=None,
                 learn_after_input: bool = False, jacobians_ahead: bool = False, fold_ahead: bool = False,
                 name: str | None = None, input_reference=None, line_search: bool = True) -> None:
        if isinstance(sqp_iters, bool) or not isinstance(sqp_iters, int) or sqp_iters < 1:
            raise ConfigError(f"sqp_iters must be an int >= 1, got {sqp_iters!r}", field="sqp_iters")
        for what, tol in (("sqp_tol", sqp_tol), ("sqp_rel_tol", sqp_rel_tol)):
            if isinstance(tol, bool) or not (isinstance(tol, (int, float)) and np.isfinite(tol) and tol >= 0):
                raise ConfigError(f"{what} must be a finite number >= 0, got {tol!r}", field=what)
        if not isinstance(model, DynamicsModel):
            raise ConfigError(f"model must be a mpc.models.DynamicsModel (LinearModel(A, B, c) for matrices, as tensors), "
                              f"got {type(model).__name__}", field="model")
        if isinstance(model, LinearModel) and model.A.dtype != torch.float64:
            raise ConfigError(f"the controller plans in float64; the model's A, B and c are {model.A.dtype}: "
                              "LinearModel(A.double(), B.double(), c.double())", field="model")
        if not isinstance(settings, MPCSettings):
            raise ConfigError(f"settings must be a mpc.MPCSettings, got {type(settings).__name__}", field="settings")
        if getattr(model, "plans_as_nominal", False):
            warnings.warn(f"{type(model).__name__}: the ESN's readout is zero (not fitted, or fitted to zero residuals) "
                          "and no learner updates it, so this controller plans with the nominal model (esn.fit fits "
                          "it; learner=esn.make_rls(stats) learns online)", DataWarning, stacklevel=2)
        self.model, self.settings, self.sqp_tol = model, settings, float(sqp_tol)
        self.name = type(model).__name__ if name is None else str(name)
        self.sqp_iters = 1 if isinstance(model, LinearModel) else sqp_iters
        self.sqp_rel_tol = float(sqp_rel_tol)
        if not isinstance(line_search, bool):
            raise ConfigError(f"line_search must be a bool, got {line_search!r}", field="line_search")
        self.line_search = line_search
        self.fallback = fallback
        self.dither = dither
        if not isinstance(prepare_ahead, bool):
            raise ConfigError(f"prepare_ahead must be a bool, got {prepare_ahead!r}", field="prepare_ahead")
        self.prepare_ahead = prepare_ahead
        if not isinstance(learn_after_input, bool):
            raise ConfigError(f"learn_after_input must be a bool, got {learn_after_input!r}", field="learn_after_input")
        if learn_after_input and not prepare_ahead:
            raise ConfigError("learn_after_input moves the readout's part of a step into its preparation, so it "
                              "needs prepare_ahead=True", field="learn_after_input")
        self.learn_after_input = learn_after_input
        if not isinstance(jacobians_ahead, bool):
            raise ConfigError(f"jacobians_ahead must be a bool, got {jacobians_ahead!r}", field="jacobians_ahead")
        why = None
        if jacobians_ahead and learn_after_input:
            why = "jacobians_ahead and learn_after_input exclude each other (the model learns before the call or after it)"
        elif jacobians_ahead and not prepare_ahead:
            why = "jacobians_ahead folds the readout into the Jacobians in the preparation, so it needs prepare_ahead=True"
        elif jacobians_ahead and not hasattr(model, "fresh_offsets"):
            why = (f"jacobians_ahead needs a model that forms the offsets again (a CompensatedModel); "
                   f"{type(model).__name__} does not")
        elif jacobians_ahead and model.memory:
            why = ("jacobians_ahead forms each stage's offset apart from the others'; a model linearised through "
                   "its memory couples the stages")
        if why:
            raise ConfigError(why, field="jacobians_ahead")
        self.jacobians_ahead = jacobians_ahead
        if not isinstance(fold_ahead, bool):
            raise ConfigError(f"fold_ahead must be a bool, got {fold_ahead!r}", field="fold_ahead")
        if fold_ahead and (learn_after_input or jacobians_ahead):
            why = (f"fold_ahead and {'learn_after_input' if learn_after_input else 'jacobians_ahead'} exclude each "
                   "other (each folds the readout in its own way)")
        elif fold_ahead and not prepare_ahead:
            why = "fold_ahead forms the readout's products in the preparation, so it needs prepare_ahead=True"
        elif fold_ahead and not hasattr(model, "_products_ahead"):
            why = (f"fold_ahead needs a model whose preparation forms the readout's products (a CompensatedModel); "
                   f"{type(model).__name__} does not")
        elif fold_ahead and not model.jacobians.folds_readout:
            why = (f"fold_ahead forms the products that Jacobians folding the readout into prepared sensitivities "
                   f"use ('autograd' or 'analytic'); the {model.jacobians.name!r} Jacobians read out at the measurement")
        if why:
            raise ConfigError(why, field="fold_ahead")
        self.fold_ahead = fold_ahead
        if qp is None:
            lin = terminal_model or (model if isinstance(model, LinearModel) else None)
            P_f = terminal_weight(settings, *(() if lin is None else (lin.A.numpy(), lin.B.numpy())))
            qp = make_qp(model.n_x, model.n_u, settings, P_f, memory=model.memory)
        missing = [a for a in ("n_x", "n_u", "N", "settings", "weights", "memory", "u_min", "u_max", "load",
                               "solve_from", "solve") if not hasattr(qp, a)]
        if missing or not isinstance(getattr(qp, "weights", None), Weights):
            what = (f"has no {', '.join(missing)}" if missing else
                    f"has weights of {type(qp.weights).__name__}, not mpc.qp.settings.Weights")
            raise ConfigError(f"qp must implement mpc.qp.QP (its attributes set as its docstring says: weights = "
                              f"checked_weights(n_x, n_u, settings), u_min, u_max, ...); {type(qp).__name__} {what}",
                              field="qp")
        if model.memory and not qp.memory:
            raise ConfigError(f"{type(model).__name__} is linearised through its memory, so its QP must be built "
                              "with memory=True", field="qp")
        if prepare_ahead and not model.preparable:
            raise ConfigError(f"prepare_ahead needs a model that can be linearised before the measurement; "
                              f"{type(model).__name__} cannot as configured (a CompensatedModel needs "
                              "shooting='multiple': its single-shooting rollout depends on the readout)",
                              field="prepare_ahead")
        self.qp = qp
        self.N = settings.horizon
        self.bounds = plan_bounds(qp.u_min, qp.u_max, model.n_u)            # -inf / inf where none
        span = self.bounds.hi - self.bounds.lo                              # inf where a bound is missing
        #: each input's range, the unit of ``sqp_rel_tol`` (1 where an input lacks a bound)
        self.input_range = np.where(np.isfinite(span) & (span > 0), span, 1.0)
        ref = np.asarray(reference, dtype=float)
        if ref.ndim not in (1, 2) or ref.shape[-1] != model.n_x or (ref.ndim == 2 and len(ref) == 0):
            raise ShapeError(f"reference must be ({model.n_x},) or (T, {model.n_x}) with T >= 1, got {ref.shape}")
        if not np.all(np.isfinite(ref)):
            bad = np.argwhere(~np.isfinite(ref))[0].tolist()
            raise NonFiniteError(f"reference must be finite, got {ref[tuple(bad)]} at index {tuple(bad)}")
        self.reference = ref
        self._warn_if_outside_bounds(ref, qp.weights)
        self._held_ref = None                                               # (reference, its (N+1, n_x) view)
        self.input_reference = None if input_reference is None else self._input_reference(input_reference)
        self.dtype = getattr(model, "dtype", torch.float64)
        self.reset()

    def _warn_if_outside_bounds(self, ref: np.ndarray, w: Weights) -> None:
        """A :class:`~esn_torch.DataWarning` where the reference leaves the (soft) state bounds: the
        tracking cost and the bounds' penalty then pull each plan apart, and it settles between them
        (said from one place, so that the nominal, compensated and oracle controllers of one
        reference say it once)."""
        if w.x_min is None and w.x_max is None:
            return
        rows = np.atleast_2d(ref)
        lo = np.full(rows.shape[1], -np.inf) if w.x_min is None else w.x_min
        hi = np.full(rows.shape[1], np.inf) if w.x_max is None else w.x_max
        out = np.argwhere((rows < lo) | (rows > hi))
        if len(out):
            k, i = out[0].tolist()
            where = f"its row {k}" if ref.ndim == 2 else "it"
            warnings.warn(f"the reference leaves the state bounds ({where} has state {i} = {rows[k, i]:.4g}, "
                          f"bounds [{lo[i]:.4g}, {hi[i]:.4g}]): the tracking cost and the soft bounds' penalty pull "
                          "each plan apart, and it settles between them", DataWarning,
                          stacklevel=2)                                    # one place: said once, not per controller

    def _input_reference(self, input_reference) -> np.ndarray:
        a = check_input_trajectory(input_reference, self.bounds, self.model.n_u)
        if not callable(getattr(self.qp, "load_input_reference", None)):
            raise ConfigError(f"an input_reference needs a QP with load_input_reference(u_ref (N, n_u)); "
                              f"{type(self.qp).__name__} has none", field="input_reference")
        return a

    def input_reference_at(self, k) -> np.ndarray:
        """The input ``R`` charges against at step ``k`` (an int, or an array of them: ``(len(k), n_u)``)."""
        if self.input_reference is None:
            u_ref = self.qp.weights.u_ref
            return u_ref.copy() if np.ndim(k) == 0 else np.tile(u_ref, (len(k), 1))
        return self.input_reference[np.minimum(k, len(self.input_reference) - 1)].copy()

    def _load_input_reference(self) -> None:
        """Hand the QP the input reference over the horizon of step ``k``, where it has one that moves."""
        if self.input_reference is not None and self._u_ref_loaded != self.k:
            self.qp.load_input_reference(self.input_reference_at(np.arange(self.k, self.k + self.N)))
            self._u_ref_loaded = self.k

    def reset(self) -> None:
        """Forget the previous plan and the counters."""
        self.plan = torch.zeros(self.N, self.model.n_u, dtype=torch.float64)
        self.states: torch.Tensor | None = None                            # predicted (N+1, n_x)
        self.k = 0
        self.streak = self.N                                               # steps since the last good plan
        self.prepared: Prepared | None = None
        self.u_last = self.input_reference_at(0)                            # the input applied last
        self._u_ref_loaded: int | None = None                               # the step whose window the QP holds
        self.stats = ControllerStats()
        self._warnings = 0
        if self.fallback is not None and hasattr(self.fallback, "reset"):
            self.fallback.reset()

    def _ref_window(self) -> np.ndarray:
        """The reference over the horizon ``(N+1, n_x)`` (for a constant one, a broadcast view made once)."""
        if self.reference.ndim == 1:
            held = self._held_ref
            if held is None or held[0] is not self.reference:              # made again if it was replaced
                held = self._held_ref = (self.reference, np.broadcast_to(self.reference, (self.N + 1, self.model.n_x)))
            return held[1]
        idx = np.minimum(np.arange(self.k, self.k + self.N + 1), len(self.reference) - 1)
        return self.reference[idx]

    def _solve_qp(self, x0: np.ndarray, lin: Linearization | None) -> tuple[np.ndarray, np.ndarray]:
        """The numpy boundary: the measured ``x0 (n_x,)`` and tensors in, the plan ``U (N, n_u)``,
        ``X (N+1, n_x)`` out (float64 arrays; :meth:`_plan` makes them tensors once the step's iterations
        are done). ``lin=None``: the QP holds its stage models already (loaded by a preparation)."""
        if lin is not None:
            self._load(lin)
        sol = self.qp.solve_from(x0, self.u_last)
        self.stats.qp_solves += 1
        return np.asarray(sol.u, dtype=np.float64), np.asarray(sol.x, dtype=np.float64)   # views where float64

    def _shifted(self) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The previous plan and its predicted states shifted by one stage (last one repeated)."""
        U = torch.cat([self.plan[1:], self.plan[-1:]])                    # (N, nu)
        X = None if self.states is None else torch.cat([self.states[1:], self.states[-1:]])
        return U, X

    def _load(self, lin: Linearization) -> None:
        A, B, c, H = stage_arrays(lin)
        self._load_input_reference()
        if H is None:
            self.qp.load(A, B, c, self._ref_window())
        else:
            self.qp.load(A, B, c, self._ref_window(), H)

    def _finish(self, rest) -> None:
        """Load the prepared linearisation finished with the readout as it is now: as arrays where the
        model gives them (:meth:`~mpc.models.CompensatedModel.finish_arrays`: no tensors between the
        measurement and the QP), else as its :class:`Linearization`."""
        arrays = getattr(self.model, "finish_arrays", None)
        arrays = None if arrays is None else arrays(rest)
        if arrays is None:
            return self._load(self.model.finish_linearization(rest))
        self._load_input_reference()
        self.qp.load(*arrays, self._ref_window())

    def _load_offsets(self, prepared: Prepared) -> None:
        """Hand the QP the offsets formed again for the prepared linearisation, whose Jacobians it holds
        already (the whole linearisation, with them, where the QP cannot take offsets alone)."""
        c = prepared.offsets()
        load = getattr(self.qp, "load_offsets", None)
        if load is None:
            return self._load(replace(prepared.lin, c=torch.from_numpy(c), finite=False))
        load(c)

    def warm_up(self, x) -> None:
        """Run a step's whole path once from ``x (n_x,)`` and forget it, so that the first step of a
        real-time loop does not also load the compiled kernels (or compile them) and set up the QP:
        tens of milliseconds on a 2-core machine, seconds where numba compiles. The plain step, a
        preparation and a prepared step run on this controller (the dither left out); the model's
        learning (``expect``, ``observe``) on a deep copy of it (skipped, with a warning, for a model
        that cannot be copied). Afterwards the controller is as :meth:`reset` leaves it and the model
        as it was (its counters too); only the QP's warm start and solve count remember the step."""
        x = torch.as_tensor(x, dtype=self.dtype)
        if x.shape != (self.model.n_x,):
            raise ShapeError(f"warm_up needs a finite state of shape ({self.model.n_x},), got {tuple(x.shape)}")
        if not bool(torch.isfinite(x).all()):
            raise NonFiniteError(f"warm_up needs a finite state of shape ({self.model.n_x},), got {x.tolist()}")
        model, dither = self.model, self.dither
        counters = copy.deepcopy(getattr(model, "stats", None))
        self.dither = None                                                  # a stateful dither is not advanced
        try:
            u = self(x)
            if getattr(model, "learns", False):
                try:
                    twin = copy.deepcopy(model)
                except Exception as err:                                   # noqa: BLE001 - any model of a user's
                    log.warning("%s, warm_up: the model cannot be copied (%s); its learning is not warmed up", self.name, err)
                    twin = None
                if twin is not None:
                    with torch.no_grad():
                        twin.expect(x, u)
                        twin.observe(x, u, twin(x, u))
            with torch.no_grad():                                          # as run_closed_loop prepares
                prepared = self.prepare()
            if prepared:
                self(x)
        finally:
            self.dither = dither
            self.reset()
            if counters is not None:
                model.stats = counters

    @property
    def prepares_before_learning(self) -> bool:
        """Whether :meth:`prepare` must run before the model learns from the next measurement
        (``jacobians_ahead``, ``fold_ahead``: it uses the readout), as :func:`mpc.run_closed_loop` then
        orders the step."""
        return self.jacobians_ahead or self.fold_ahead

    def prepare(self, x_guess: torch.Tensor | None = None) -> bool:
        """Do ahead of the next measurement what of the next step does not need it.

        The points are the shifted plan from ``x_guess (n_x,)``, by default the state the
        last plan predicts for the next step. A model that does not learn is linearised
        there and its stage models loaded into the QP; the compensated model drives its
        reservoir along the points, and the next call applies the readout as it is then
        (after an RLS update that needed the measurement) before it loads the QP. So call
        it once the model has taken the last transition (``model.observe``), as
        :func:`mpc.run_closed_loop` does.

        With ``learn_after_input`` the readout is folded in here too and the QP loaded, so call it
        before the model learns from the next measurement (:func:`mpc.run_closed_loop` does). With
        ``jacobians_ahead`` the same, and the model learns before the call, whose offsets then take
        the readout as it is (call it after ``model.expect`` and before ``model.observe``, as
        :func:`mpc.run_closed_loop` does). With ``fold_ahead`` likewise after ``model.expect`` and
        before ``model.observe``: the readout's products are formed for the update that the
        measurement completes (called after ``observe`` instead, it gives the same step, but the
        readout's products then wait for the measurement).

        Returns whether a step is prepared: not without ``prepare_ahead``, a plan or a
        finite guess, nor when the linearisation or the QP data fail (counted in
        ``stats.preparation_failures``; the next call then does the whole step).
        """
        self.prepared = None
        if not self.prepare_ahead or self.states is None or self.streak >= self.N:
            return False
        U, X = self._shifted()
        x = X[0] if x_guess is None else torch.as_tensor(x_guess, dtype=self.dtype)
        if x.shape != (self.model.n_x,):
            raise ShapeError(f"x_guess must have shape ({self.model.n_x},), got {tuple(x.shape)}")
        if not bool(torch.isfinite(x).all()):
            self.stats.preparation_failures += 1
            return False
        lin = offsets = None
        try:
            part = self.model.prepare_linearization(x, U.to(x.dtype), X, **({"ahead": True} if self.fold_ahead else {}))
            if (self.learn_after_input or self.jacobians_ahead) and not isinstance(part, Linearization):
                stages, part = part, self.model.finish_linearization(part)  # the readout as it is now
                if self.jacobians_ahead:
                    lin, offsets = part, self.model.fresh_offsets(stages, part)
            if isinstance(part, Linearization):                            # complete: load it now
                self._load(part)
                part = None
        except SolverFailure as err:
            self.stats.preparation_failures += 1
            self._warn("%s, step %d: preparation failed (%s); the step will linearise at its measurement", self.name, self.k, err)
            return False
        self.prepared = Prepared(self.k, part, lin, offsets)
        return True

    def _warn(self, fmt: str, *args) -> None:
        """Log a step's event: a warning for the first :data:`WARNINGS_PER_RUN` of the run, then DEBUG."""
        self._warnings += 1
        if self._warnings < WARNINGS_PER_RUN:
            log.warning(fmt, *args)
        elif self._warnings == WARNINGS_PER_RUN:
            log.warning(fmt + " (further events of this run are logged at DEBUG level; counted in its stats)", *args)
        else:
            log.debug(fmt, *args)

    def _safe_input(self, x: torch.Tensor) -> torch.Tensor:
        """The input reference of this step (zero by default), clipped into the input bounds."""
        return self._clip(torch.as_tensor(self.input_reference_at(self.k), dtype=torch.float64))

    def _fall_back(self, x: torch.Tensor, why: str) -> torch.Tensor:
        """No new plan this step: the shifted previous plan while it lasts, then the fallback
        controller (if it can use ``x``), then the step's input reference clipped into the bounds."""
        self.stats.fallbacks += 1
        self.streak += 1
        if self.streak < self.N:
            self._warn("%s, step %d: %s; applying the shifted previous plan", self.name, self.k, why)
            self.plan, self.states = self._shifted()
            return self.plan[0].clone()
        self.plan.zero_()
        self.states = None
        if self.fallback is not None and bool(torch.isfinite(x).all()):
            self._warn("%s, step %d: %s; no plan left, applying the fallback controller", self.name, self.k, why)
            self.stats.fallback_controller += 1
            return torch.as_tensor(self.fallback(x), dtype=torch.float64).reshape(self.model.n_u)
        self._warn("%s, step %d: %s; no plan left, applying the safe input", self.name, self.k, why)
        return self._safe_input(x)

    def __call__(self, x) -> torch.Tensor:
        """The input for the measured state ``x (n_x,)`` (a tensor, or anything ``numpy.asarray`` takes;
        see the module docstring)."""
        a, dtype = self._step(x)                                           # a fresh float64 (n_u,) array
        if self.dither is not None:
            a += np.asarray(self.dither(self.k - 1), dtype=float).reshape(a.shape)
        lo, hi = self.bounds.lo, self.bounds.hi                             # the dither, or a solver's rounding:
        np.minimum(np.maximum(a, lo, out=a), hi, out=a)                    # np.clip's value, without its wrappers
        self.u_last = a
        u = torch.from_numpy(a.copy())
        return u if dtype is torch.float64 else u.to(dtype)

    def _clip(self, u: torch.Tensor) -> torch.Tensor:
        """``u`` clipped into the input bounds (a non-finite bound does not bind)."""
        lo, hi = (torch.as_tensor(np.where(np.isfinite(b), b, edge), dtype=u.dtype)
                  for b, edge in ((self.bounds.lo, -np.inf), (self.bounds.hi, np.inf)))
        return torch.minimum(torch.maximum(u, lo), hi)

    def _step(self, x) -> tuple[np.ndarray, torch.dtype]:
        """The step's input as a fresh float64 ``(n_u,)`` array (its values in ``x``'s dtype) and that dtype."""
        if not isinstance(x, torch.Tensor):                                 # a list or an array, as run_closed_loop takes
            try:
                x = torch.as_tensor(np.asarray(x, dtype=float), dtype=self.dtype)
            except (TypeError, ValueError):
                raise ShapeError(f"x must be a state of shape ({self.model.n_x},), got {type(x).__name__}") from None
        if x.shape != (self.model.n_x,):
            raise ShapeError(f"x must be a state of shape ({self.model.n_x},), got shape {tuple(x.shape)}")
        dtype = x.dtype                                                     # the input comes back in it
        if dtype is not self.dtype:                                         # torch's float32 default, say:
            x = x.to(self.dtype)                                            # planned in the model's
        prepared, self.prepared = self.prepared, None
        u, iters = self._plan(x, prepared if prepared is not None and prepared.step == self.k else None)
        self.stats.sqp_iterations.append(iters)
        self.k += 1
        if isinstance(u, torch.Tensor):                                     # a fallback's
            return as_array(u if u.dtype is dtype else u.to(dtype)).copy(), dtype
        if dtype is not torch.float64:                                      # the plan's, in x's dtype
            u = as_array(torch.from_numpy(u).to(dtype)).copy()
        return u, dtype

    def _moved(self, U_new: np.ndarray, U: np.ndarray | None) -> tuple[float, float]:
        """How far the plan ``U_new (N, n_u)`` moved from ``U`` (the previous iteration's plan; ``None``:
        this step's first iteration, whose points were the previous plan shifted): ``max |U_new - U|``
        and the same in units of each input's range. One compiled call
        (:func:`mpc.qp.kernels.plan_change`): it runs between the solve and the input on every step
        that may iterate."""
        shifted = U is None                                                 # the shifted plan, unbuilt
        return plan_change(U_new, self.plan.numpy() if shifted else U, shifted, self.input_range)

    def _settled(self, moved: tuple[float, float]) -> bool:
        """Whether a plan that moved by ``moved`` (:meth:`_moved`) moved less than a tolerance."""
        big, rel = moved
        return (self.sqp_tol > 0 and big < self.sqp_tol) or (self.sqp_rel_tol > 0 and rel < self.sqp_rel_tol)

    def _rollout_costs(self, x: torch.Tensor, plans: np.ndarray) -> tuple[list[float], np.ndarray]:
        """The problem's cost (:func:`~mpc.qp.cost.plan_cost`) of each plan of ``plans (P, N, n_u)``
        along the model's rollout from ``x``, and the rollouts' states ``(P, N+1, n_x)``. A model
        that rolls out by :meth:`DynamicsModel.rollout` (a memoryless plant) is rolled out once
        for all of them, its stages batched over the plans; another, plan by plan."""
        Ut = torch.from_numpy(plans).to(x.dtype)
        with torch.no_grad():
            if type(self.model).rollout is DynamicsModel.rollout:
                xs = [x.expand(len(plans), -1)]
                for k in range(Ut.shape[1]):
                    xs.append(self.model.stage(xs[-1], Ut[:, k], None))
                X = torch.stack(xs, dim=1)
            else:
                X = torch.stack([self.model.rollout(x, U)[0] for U in Ut])
        X = np.asarray(as_array(X), dtype=np.float64)
        u_ref = self.input_reference_at(np.arange(self.k, self.k + self.N))
        r, s, w = self._ref_window(), self.settings, self.qp.weights
        return [plan_cost(w, Xp, Up, r, u_ref, self.u_last, s.slack_l1, s.slack_l2) for Xp, Up in zip(X, plans)], X

    def _searched(self, x: torch.Tensor, U: np.ndarray, U_new: np.ndarray, X_new: np.ndarray,
                  cost: float | None) -> tuple[np.ndarray, np.ndarray, float] | None:
        """The line search of the module docstring from the plan ``U`` (its cost ``cost``, or ``None``:
        not judged yet) toward the QP's ``U_new, X_new``: the step's plan, the states to linearise at
        next (the QP's for a whole step, the rollout's for a part) and its cost; ``None`` where no
        part of the step lowers the cost. Every candidate (``U`` where not judged yet, the
        whole step and its halvings) is rolled out in one call."""
        dU = U_new - U
        parts = [U + dU / 2 ** (h + 1) for h in range(LINE_SEARCH_HALVINGS)]   # between two plans within the bounds
        plans = ([U] if cost is None else []) + [U_new] + parts
        costs, X = self._rollout_costs(x, np.stack(plans))
        if cost is None:
            cost, costs, X = costs[0], costs[1:], X[1:]
        if costs[0] <= cost + LINE_SEARCH_RTOL * abs(cost):
            return U_new, X_new, costs[0]
        for new, U_a, X_a in zip(costs[1:], parts, X[1:]):
            if new < cost:
                return U_a, X_a, new
        return None

    def _plan(self, x: torch.Tensor, prepared: Prepared | None) -> tuple[np.ndarray | torch.Tensor, int]:
        """The input of this step (the plan's as a fresh array, a fallback's as a tensor) and the SQP
        iterations it took (see the module docstring)."""
        x0 = as_array(x)
        if not math.isfinite(x0.sum()):
            self.stats.nonfinite_measurements += 1
            return self._fall_back(x, "non-finite measurement"), 0
        U = X = None
        cost = None                                                         # U's along the rollout, once judged
        last_move = math.inf                                                # the last iteration's, relative
        iters = 0
        for iters in range(1, self.sqp_iters + 1):
            try:
                if iters == 1 and prepared is not None:                    # see prepare()
                    if prepared.rest is not None:
                        self._finish(prepared.rest)
                    elif prepared.offsets is not None:                     # the offsets of the new readout
                        self._load_offsets(prepared)
                    U_new, X_new = self._solve_qp(x0, None)
                    self.stats.prepared_steps += 1
                else:
                    if U is None:                                           # the first iteration's points
                        Ut, Xt = self._shifted()
                        U = Ut.numpy()                                      # (a copy) for the stopping test
                    else:                                                   # the last iteration's plan
                        Ut, Xt = torch.from_numpy(U), torch.from_numpy(X)
                    U_new, X_new = self._solve_qp(x0, self.model.linearize(x, Ut.to(x.dtype), Xt))
            except SolverFailure as err:
                self.stats.solver_failures += 1
                if iters == 1:
                    return self._fall_back(x, str(err)), iters
                self._warn("%s, step %d: %s in SQP iteration %d; keeping iteration %d", self.name, self.k, err, iters, iters - 1)
                break
            moved = self._moved(U_new, U) if self.sqp_iters > 1 else None
            if iters > 1 and self.line_search and moved[1] > max(last_move, LINE_SEARCH_MOVE):   # does not contract
                step = self._searched(x, U, U_new, X_new, cost)
                if step is None:                                            # no part of the step lowers the cost
                    break
                if step[0] is not U_new:                                    # a part of it
                    moved = self._moved(step[0], U)
                U_new, X_new, cost = step
            else:
                cost = None                                                 # the new plan's, not judged
            if moved is not None:
                last_move = moved[1]
            done = iters == self.sqp_iters or ((self.sqp_tol > 0 or self.sqp_rel_tol > 0) and self._settled(moved))
            U, X = U_new, X_new
            if done:
                break
        self.plan, self.states, self.streak = torch.from_numpy(U), torch.from_numpy(X), 0
        return U[0].copy(), iters
