r"""The ESN-compensated model ``x_next = f_nom(x, u) + B_n g(d_esn(z))``, ``z = B_z [x; u]``.

How it is linearised is given to it as two small objects:

- **shooting** (:class:`SingleShooting`, :class:`MultipleShooting`): where the stages
  are evaluated, along the model's own rollout from the measured state, or at the
  shifted previous plan (the QP closes the defects; the reservoir pass along those
  points needs no readout, so it can be prepared before the measurement);
- **Jacobians** (:class:`AutogradJacobians`, :class:`ClosedFormJacobians`,
  :class:`MemoryJacobians`, :class:`FusedFunctionJacobians`, :class:`GraphJacobians`): the
  reservoir's slopes by autograd before the measurement and the readout folded in after it
  (the default), the same with the sensitivities in closed form, that plus
  the exact sensitivities through the reservoir's memory, autograd through the fused stage
  written as a :class:`~mpc.models.fused.FusedStage` function with a closed-form backward, or
  autograd through the stage's plain torch graph (the reference the others are tested against).

Both passes along the horizon run the reservoir through :meth:`esn_torch.ESN.drive`
and record what the Jacobians need in a :class:`Stages`.
"""
from __future__ import annotations

import warnings
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import torch

from esn_torch import ESN, RLS, DataWarning, Start
from esn_torch import kernels as esn_kernels

from ..arrays import on_host
from ..errors import ConfigError, NonFiniteError, ShapeError, SolverFailure, UnknownNameError
from . import kernels
from .base import DynamicsModel, Linearization, check_xu, stage_jacobians
from .fused import stage_jacobian
from .learning import LearnsResidual, ModelStats
from .linear import LinearModel
from .trust import Trust


@dataclass
class Folded:
    r"""The model's affine parts folded together (:meth:`CompensatedModel.folded`). With
    ``xu = [x; u]``:

        pre    = W s + W_xu xu + b_pre                  W_xu (N_r, n_xu), b_pre (N_r,)
        s'     = lerp(s, f(pre), a)
        d_raw  = D xu + d0 + G s'                       D (n_d, n_xu), d0 (n_d,), G (n_d, N_r)
        x_next = M xu + m0 + B_n g(d_raw)               M = [A, B] (n_x, n_xu), m0 = c (n_x,)

    ``D, d0, G`` (the readout's part, which RLS changes) are ``None`` in what is prepared
    before the readout is known.
    """

    W_xu: torch.Tensor
    b_pre: torch.Tensor
    M: torch.Tensor
    m0: torch.Tensor
    D: torch.Tensor | None = None
    d0: torch.Tensor | None = None
    G: torch.Tensor | None = None


@dataclass
class Stages:
    """What a pass along the horizon records (``N`` stages, ``F`` features):

    ``X (N+1, n_x)``, ``U (N, n_u)``, ``xu (N, n_x + n_u)``; the reservoir: ``s0 (N_r,)`` the
    state the pass starts from, ``Phi (N, F)`` the features ``[1; s_{k+1}; z~_k]`` (the
    states ``s_1 .. s_N`` live in its columns ``1 .. N_r``; the ``z~`` columns are filled
    by the multiple-shooting pass, which reads out from them), ``R (N, N_r)`` the products
    ``W s_k``, ``T (N, N_r)`` the activations ``f(pre_k)``; once read out, ``h (N, n_d)``
    the guard's ``tanh(d_raw / b)`` (``d_raw`` itself without a guard) and ``fx (N, n_x)``
    the stage outputs; ``f`` the folded matrices used. What a multiple-shooting preparation
    can add, needing no readout: ``nom (N, n_x)`` the nominal part ``M xu + m0`` of the
    outputs, ``Q (N, N_r, n_xu)`` the reservoir's sensitivities ``d s_{k+1} / d xu_k`` and
    ``dphi (F - 1, N, n_xu)`` those of all features but the constant (``Q_k`` and, with the input
    in the readout, ``S B_z``; feature-major, so that the readout folds in by one 2-D product),
    and for :class:`FusedFunctionJacobians` ``S (N, N_r)`` the states ``s_k`` and ``P (N, N_r)``
    the pre-activations less their input terms, ``W s_k + b_pre``. ``ahead``: what a preparation
    with ``ahead=True`` formed with the readout before the measurement
    (:meth:`CompensatedModel.prepare_linearization`), and ``host`` the arrays its finishing reads
    (``nom``, the guard's bound, ``M``, ``xu``, the input-gain floor's sign and floor; numpy views);
    ``finishing`` what :meth:`CompensatedModel.finish_arrays` hands the compiled finishing, gathered then.
    """

    X: torch.Tensor
    U: torch.Tensor
    xu: torch.Tensor
    s0: torch.Tensor
    Phi: torch.Tensor
    R: torch.Tensor
    T: torch.Tensor
    f: Folded
    h: torch.Tensor | None = None
    fx: torch.Tensor | None = None
    nom: torch.Tensor | None = None
    Q: torch.Tensor | None = None
    dphi: torch.Tensor | None = None
    S: torch.Tensor | None = None
    P: torch.Tensor | None = None
    ahead: tuple | None = None
    host: tuple | None = None
    finishing: tuple | None = None

    def __getstate__(self) -> dict:
        return {**self.__dict__, "finishing": None}                         # views: a copy takes the other path

    @property
    def states(self) -> torch.Tensor:
        """``s_0 .. s_{N-1}`` ``(N, N_r)``, the state each stage starts from (a new tensor)."""
        nr = self.R.shape[1]
        return torch.cat([self.s0[None], self.Phi[:-1, 1:1 + nr]])


# ------------------------------------------------------------------ shooting
class Shooting(ABC):
    """Where the stages of a linearisation are evaluated. ``preparable``: whether :meth:`prepare`
    can do the reservoir's pass before the measurement (it needs no readout)."""

    name: str
    preparable: bool = False

    @abstractmethod
    def stages(self, model: CompensatedModel, x0, U, X_guess) -> Stages:
        """The read-out stages from ``x0 (n_x,)`` under ``U (N, n_u)`` (``X_guess (N+1, n_x)`` or ``None``)."""

    def prepare(self, model: CompensatedModel, x0, U, X_guess) -> Stages:
        """The stages' reservoir pass, before the readout is known (only where :attr:`preparable`)."""
        raise ConfigError(f"{self.name} shooting cannot be prepared before the measurement: its rollout depends "
                          "on the readout; use shooting='multiple'", field="shooting")


class SingleShooting(Shooting):
    """The stages along the model's own rollout from the measured state (the default).

    The rollout depends on the readout, so it cannot be prepared before the measurement.
    """

    name = "single"
    preparable = False

    def stages(self, model: CompensatedModel, x0, U, X_guess) -> Stages:
        return model.rollout_stages(x0, U)


class MultipleShooting(Shooting):
    """The stages at the shifted previous plan ``[x0, X_guess[1:]]`` (the QP closes the defects).

    The reservoir is driven along those points from the live state, which needs no
    readout: :meth:`Shooting.prepare` can run before the measurement, and reading out is a few
    batched products. Without a guess (the first step) the stages are the rollout's.
    """

    name = "multiple"
    preparable = True

    def prepare(self, model: CompensatedModel, x0, U, X_guess) -> Stages:
        if X_guess is None:
            raise ConfigError("multiple shooting prepares at a guess X_guess; got None", field="shooting")
        if X_guess.shape != (U.shape[0] + 1, model.n_x):
            raise ShapeError(f"X_guess must be ({U.shape[0] + 1}, {model.n_x}) for U {tuple(U.shape)}, "
                             f"got {tuple(X_guess.shape)}")
        rec = model.stages_along(torch.cat([x0[None], X_guess[1:].to(x0.dtype)]), U)
        model.jacobians.prepare(model, rec)
        return rec

    def stages(self, model: CompensatedModel, x0, U, X_guess) -> Stages:
        if X_guess is None or U.shape[0] == 0:
            return model.rollout_stages(x0, U)
        rec = self.prepare(model, x0, U, X_guess)
        return rec if model.jacobians.reads_out else model.read_out(rec)


SHOOTINGS = {"single": SingleShooting, "multiple": MultipleShooting}

#: :meth:`CompensatedModel.reset` warns where the network's input at a run's start lies more than this
#: many standard deviations of its training inputs from their mean (up to 17 at the registered
#: scenarios' unseen starts, whose records settle: their spreads are small; a ``z`` built in another
#: input order than for the fit lay 107 away).
FAR_INPUT = 25.0


# ------------------------------------------------------------------ Jacobians
class Jacobians(ABC):
    """How the stage Jacobians ``J_k = [A_k, B_k]`` of a pass are formed.

    Capabilities, as class attributes: ``reads_out`` (its call gives the stage outputs itself, so a
    prepared pass needs no separate :meth:`CompensatedModel.read_out`), ``memory`` (it returns
    the memory terms ``H`` too, for a QP built with ``memory=True``) and ``folds_readout`` (after
    :meth:`prepare` its Jacobians are :func:`fold_readout` of the pass's ``dphi``, which
    :mod:`mpc.models.kernels` computes with the read-out, floor and offsets in one call).
    """

    name: str
    reads_out: bool = False
    memory: bool = False
    folds_readout: bool = False

    def prepare(self, model: CompensatedModel, rec: Stages) -> None:
        """What of the Jacobians needs no readout, on a pass of :meth:`CompensatedModel.stages_along`
        (before the measurement); nothing by default."""

    @abstractmethod
    def __call__(self, model: CompensatedModel, rec: Stages) -> tuple:
        """``(J (N, n_x, n_xu), fx (N, n_x))`` of a read-out pass, and ``H`` where :attr:`memory`."""


class AutogradJacobians(Jacobians):
    r"""``J_k = [A_k, B_k]`` with the reservoir's slopes by autograd and the readout folded in at the
    measurement.

    Before the measurement (:meth:`prepare`, the preparation of a multiple-shooting step) one
    reverse pass of autograd through the activation at every stage's recorded pre-activation
    gives the slopes ``f'(pre_k)`` (the gradient of ``sum f(pre)``: the activation is elementwise),
    and the chain rule through the reservoir's affine parts the sensitivities
    ``Q_k = d s_{k+1} / d xu_k = a diag(f'(pre_k)) W_xu``. After it, the readout that RLS may have just
    changed enters through the linear readout and the guard, two 2-D products
    (:func:`fold_readout`):

        J_k = M + B_n diag(g'_k) (D + G Q_k).

    So the autograd engine never runs between the measurement and the input. The same Jacobians
    as :class:`GraphJacobians` to rounding (tested against it and finite differences).
    """

    name = "autograd"
    folds_readout = True

    @staticmethod
    def prepare(model: CompensatedModel, rec: Stages) -> None:
        """``rec.Q`` and ``rec.dphi`` from the slopes by autograd, before the readout is known."""
        esn, f = model.esn, rec.f
        with torch.enable_grad():
            pre = torch.addmm(rec.R + f.b_pre, rec.xu, f.W_xu.T).requires_grad_(True)   # (N, N_r)
            (slope,) = torch.autograd.grad(esn.act.f(pre).sum(), pre)
        rec.Q = (slope * esn.leak)[:, :, None] * f.W_xu[None]          # (N, N_r, n_xu)
        rec.dphi = feature_sensitivities(model, rec.Q)

    def __call__(self, model: CompensatedModel, rec: Stages):
        if rec.dphi is None:
            self.prepare(model, rec)
        return fold_readout(model, rec)


class FusedFunctionJacobians(Jacobians):
    """``J_k = [A_k, B_k]`` by autograd through :class:`~mpc.models.fused.FusedStage`, the fused stage
    as a ``torch.autograd.Function`` whose backward is the closed form from the activations
    (:func:`~mpc.models.fused.stage_jacobian`: one forward, ``n_x`` backward passes), at the
    recorded ``s_k`` and ``W s_k``, with the activations and next states the pass kept; the
    outputs come from that forward."""

    name = "fused"
    #: its forward gives the stage outputs, so a prepared pass needs no separate read-out
    reads_out = True

    @staticmethod
    def prepare(model: CompensatedModel, rec: Stages) -> None:
        """What of the Function's inputs needs no readout: ``s_k``, ``W s_k + b_pre`` and
        ``Q_k = a diag(f'(pre_k)) W_xu``."""
        rec.P = rec.R + rec.f.b_pre
        rec.S = rec.states
        ClosedFormJacobians.prepare(model, rec)

    def __call__(self, model: CompensatedModel, rec: Stages):
        if rec.Q is None:
            self.prepare(model, rec)
        f = model.with_readout(rec.f)
        nr = rec.R.shape[1]
        kept = (rec.T, rec.Phi[:, 1:1 + nr], rec.Q)
        return stage_jacobian(rec.xu, rec.S, rec.P, f, model.B_n, model.residual_bound,
                              model.esn.act, model.esn.leak, kept=kept)


class GraphJacobians(Jacobians):
    """``J_k`` by autograd through the plain torch graph of the fused stage (:func:`stage_jacobians`,
    ``n_x`` reverse passes), evaluated from the recorded ``s_k`` and ``W s_k``: the reference that
    the faster forms are tested against."""

    name = "graph"

    def __call__(self, model: CompensatedModel, rec: Stages):
        f = model.with_readout(rec.f)
        A, B, fx = stage_jacobians(model.context_stage(f), rec.X[:-1], rec.U, (rec.states, rec.R))
        return torch.cat([A, B], dim=-1), fx


class ClosedFormJacobians(Jacobians):
    r"""``J_k = [A_k, B_k]`` of the fused stage in closed form, the reservoir state ``s_k`` held fixed.

    With ``t_k = f(pre_k)`` (``Stages.T``) and ``h_k`` the guard's ``tanh(d_raw / b)``
    (``Stages.h``), the chain rule through :class:`Folded`'s equations gives

        J_k = d x_next / d xu = M + B_n diag(g'_k) (D + G Q_k),   Q_k = a diag(f'(pre_k)) W_xu,
        g'_k = 1 - h_k^2 (guard) or 1.

    ``Q (N, N_r, n_xu)`` needs no readout, so a multiple-shooting preparation computes it
    ahead (:meth:`prepare`); with the readout it is one batched product. The same Jacobians
    as :class:`GraphJacobians` to rounding (tested against it and finite differences).
    """

    name = "analytic"
    folds_readout = True

    @staticmethod
    def prepare(model: CompensatedModel, rec: Stages) -> None:
        """``rec.Q``, before the readout is known."""
        slopes = model.esn.act.slope(rec.T).mul_(model.esn.leak)      # a f'(pre_k) (N, N_r)
        rec.Q = slopes[:, :, None] * rec.f.W_xu[None]
        rec.dphi = feature_sensitivities(model, rec.Q)

    def __call__(self, model: CompensatedModel, rec: Stages):
        if rec.dphi is None:
            self.prepare(model, rec)
        return fold_readout(model, rec)


def feature_sensitivities(model: CompensatedModel, Q: torch.Tensor) -> torch.Tensor:
    """``d phi_k[1:] / d xu_k`` as ``(F - 1, N, n_xu)`` (feature-major): the reservoir's ``Q (N, N_r, n_xu)``
    and, with the input in the readout, the normalised input's ``diag(1 / z_scale) B_z`` below it
    (needs no readout)."""
    esn = model.esn
    Qf = Q.permute(1, 0, 2)                                                 # (N_r, N, n_xu)
    if not esn.input_to_readout:
        return Qf.contiguous()
    SB = (model.B_z / esn.z_scale[:, None])[:, None, :].expand(-1, Q.shape[0], -1)   # (n_in, N, n_xu)
    return torch.cat([Qf, SB], dim=0)


def fold_readout(model: CompensatedModel, rec: Stages):
    """``J (N, n_x, n_xu) = M + B_n diag(g'_k) W_out[:, 1:] dphi_k`` and ``fx`` from a read-out pass whose
    feature sensitivities ``rec.dphi`` are known (``W_out[:, 1:] dphi_k = D + G Q_k``): the readout's part
    of every stage in two 2-D products (numpy on float64 CPU tensors, else torch)."""
    W, B_n, dphi = model.esn.w_out, model.B_n, rec.dphi
    nf, N, nxu = dphi.shape
    if on_host(W, dphi, B_n, rec.h, rec.f.M):
        inner = (W.numpy()[:, 1:] @ dphi.numpy().reshape(nf, N * nxu)).reshape(-1, N, nxu)   # (n_d, N, n_xu)
        if model.residual_bound is not None:
            h = rec.h.numpy()
            inner *= (1.0 - h * h).T[:, :, None]
        J = (B_n.numpy() @ inner.reshape(-1, N * nxu)).reshape(-1, N, nxu).transpose(1, 0, 2)
        J = J + rec.f.M.numpy()                                             # (N, n_x, n_xu), contiguous
        return torch.from_numpy(J), rec.fx
    inner = (W[:, 1:] @ dphi.reshape(nf, N * nxu)).reshape(-1, N, nxu)
    if model.residual_bound is not None:
        inner = inner * (1 - rec.h * rec.h).T[:, :, None]
    J = (B_n @ inner.reshape(-1, N * nxu)).reshape(-1, N, nxu).transpose(0, 1)
    return J + rec.f.M, rec.fx


class MemoryJacobians(Jacobians):
    r"""The stage-wise closed form of :class:`ClosedFormJacobians` plus the exact sensitivities of
    every stage to the earlier ones through the reservoir's memory, which the stage-wise form drops.

    A stage ``x_{k+1}`` depends on ``[x_j; u_j]``, ``j < k``, through the reservoir state ``s_k``.
    With ``F_k = (1 - a) I + a diag(f'_k) W`` (``d s_{k+1} / d s_k``) and
    ``Gam_k = a diag(f'_k) W_xu`` (``d s_{k+1} / d xu_k``), forward tangents over the pass,

        T_0 = 0,   T_{k+1} = [F_k T_k, Gam_k]          (T_k = d s_k / d xu_{<k}, N_r x k n_xu)
        H_{k,<k} = B_n diag(g'_k) G F_k T_k            (d x_{k+1} / d xu_{<k}),

    give the lower-triangular terms of :class:`~mpc.models.Linearization` ``H``. With them the QP
    holds the exact first-order model of the rollout (one QP a step, same size in its
    variables, a denser constraint matrix). Cost: about eight operations a stage on
    ``(N_r, k n_xu)`` tangents.
    """

    name = "memory"
    memory = True

    prepare = staticmethod(ClosedFormJacobians.prepare)

    def __call__(self, model: CompensatedModel, rec: Stages):
        J, fx = ClosedFormJacobians()(model, rec)
        return J, fx, memory_terms(model, rec)


def memory_terms(model: CompensatedModel, rec: Stages) -> torch.Tensor:
    """``H (N, n_x, N n_xu)`` of :class:`MemoryJacobians` from a read-out pass ``rec``."""
    esn = model.esn
    f = model.with_readout(rec.f)
    N, nr = rec.T.shape
    nxu = f.W_xu.shape[1]
    a = esn.leak                                                            # a number, or one per unit:
    if isinstance(a, torch.Tensor):                                         # as a column, by the units' rows
        a = a[:, None]
    slopes = esn.act.slope(rec.T)                                           # f'(pre_k) (N, N_r)
    gp = torch.ones_like(rec.h) if model.residual_bound is None else 1 - rec.h * rec.h   # g'_k (N, n_d)
    H = rec.X.new_zeros(N, model.n_x, N * nxu)
    Tm = rec.X.new_zeros(nr, N * nxu)                                       # d s_k / d xu_j, block j
    cols, vals = esn.cols.flatten(), esn.vals[:, :, None]
    W_xu_a = f.W_xu * a
    for k in range(N):
        if k:
            T = Tm[:, :k * nxu]                                            # the nonzero blocks, j < k
            WT = (T.index_select(0, cols).view(*esn.cols.shape, -1) * vals).sum(0)   # W T (N_r, k n_xu)
            if isinstance(a, torch.Tensor):
                T.mul_(1 - a).addcmul_(WT, slopes[k][:, None] * a)          # F_k T_k
            else:
                T.mul_(1 - a).addcmul_(WT, slopes[k][:, None], value=a)
            H[k, :, :k * nxu] = (model.B_n * gp[k]) @ (f.G @ T)             # B_n diag(g'_k) G F_k T_k
        Tm[:, k * nxu:(k + 1) * nxu] = W_xu_a * slopes[k][:, None]          # Gam_k
    return H


JACOBIANS = {"autograd": AutogradJacobians, "analytic": ClosedFormJacobians, "memory": MemoryJacobians,
             "fused": FusedFunctionJacobians, "graph": GraphJacobians}


def affine_jacobian(X: torch.Tensor, U: torch.Tensor, xu: torch.Tensor, J: torch.Tensor, fx: torch.Tensor,
                    H: torch.Tensor | None = None) -> Linearization:
    """The :class:`Linearization` of stage Jacobians ``J (N, n_x, n_xu)`` at ``xu = [X[:-1], U]``:
    ``A, B`` the column blocks of ``J``, ``c_k = f_k - J_k xu_k [- sum_j H_{k,j} xu_j]``."""
    if H is None and on_host(J, xu, fx):
        Jn = J.numpy()
        c = torch.from_numpy(fx.numpy() - np.matmul(Jn, xu.numpy()[:, :, None])[:, :, 0])
    else:
        c = fx - torch.matmul(J, xu[:, :, None])[:, :, 0]
        if H is not None:
            c = c - H @ xu.reshape(-1)
    nx = X.shape[1]
    return Linearization(X, U, J[..., :nx], J[..., nx:], c, H)


def _resolve(value, table: dict, what: str, base: type):
    """A strategy by name from ``table``, or ``value`` itself when it is a ``base``."""
    if isinstance(value, str):
        if value not in table:
            raise UnknownNameError(f"{what} must be one of {sorted(table)}, got {value!r}")
        return table[value]()
    if not isinstance(value, base):
        raise ConfigError(f"{what} must be a name of {sorted(table)} or a {base.__module__}.{base.__name__}, got "
                          f"{type(value).__name__}", field=what)
    return value


# ------------------------------------------------------------------ the model
class CompensatedModel(LearnsResidual, DynamicsModel):
    r"""``x_next = f_nom(x, u) + B_n d_esn(z)``, ``z = B_z [x; u]``.

    ``d_esn`` is the ESN readout after the reservoir has taken ``z``: from
    reservoir state ``s`` (the context),

        s' = ESN.step(z, s),   d_raw = W_out [1; s'; z~],   d = g(d_raw),

    so along a prediction the reservoir state is carried from stage to stage,
    starting from the *live* state that real measurements have driven. The
    Jacobians ``A_k, B_k`` hold ``s_k`` fixed (the dependence of later
    reservoir states on earlier predicted states is dropped, a first-order
    approximation that keeps the QP at the plant's size).

    **Guard.** Far outside its training data a readout extrapolates without
    limit. With ``residual_bound = b`` (``(n_d,)``, > 0) the residual is
    softly saturated, ``g(d) = b * tanh(d / b)``: equal to ``d`` to first order
    for ``|d| << b``, smooth (so the Jacobians stay meaningful) and never
    beyond ``b``; so the compensated model stays within ``b`` of the nominal
    one whatever the ESN is asked. ``None`` disables it (``g`` = identity).

    **Learning.** The ESN learns ``pinv(B_n) mu`` with ``mu(k+1) = x(k+1) - f_nom(x(k), u(k))``
    (:meth:`target`). :meth:`expect` advances the live state with the applied input and,
    with a ``learner``, prepares its update; :meth:`observe` completes it with the
    measured target. A non-finite measurement never reaches the reservoir or the learner:
    the state is held or the update skipped, and counted in ``stats``.

    Args:
        nominal: the (affine) nominal model.
        esn: a network with ``input_size = n_z`` and ``output_size = n_d``.
        B_n: ``(n_x, n_d)``, where the residual acts.
        B_z: ``(n_z, n_x + n_u)``, what the ESN sees.
        residual_bound: ``(n_d,)`` soft bound on the residual, or ``None``.
        jacobians: ``"autograd"`` (:class:`AutogradJacobians`), ``"analytic"``
            (:class:`ClosedFormJacobians`), ``"memory"`` (:class:`MemoryJacobians`), ``"fused"``
            (:class:`FusedFunctionJacobians`), ``"graph"`` (:class:`GraphJacobians`) or such an object.
        shooting: ``"single"`` (:class:`SingleShooting`), ``"multiple"``
            (:class:`MultipleShooting`) or such an object.
        learner: an :class:`~esn_torch.RLS` that updates ``esn.w_out`` online, or ``None``.
        u_rest: ``(n_u,)`` the input a warm-started reservoir (``esn.start == "warm"``) takes
            as held before a run, with the initial state (default 0).
        trust: a :class:`~mpc.models.trust.Trust` rule weighing the residual in the model the QP
            plans with by what it has earned (see :class:`~mpc.models.learning.LearnsResidual`),
            or ``None`` (full weight always).
        input_gain_floor: keep every input gain of the linearisation at least this times the
            nominal model's, in its direction (``_sign_kept``), or ``None`` (as learned).
        floored_pairs: ``(n_x, n_u)`` bool, the (state, input) pairs the floor holds (``None``: every
            pair with a nominal gain); every other pair with a nominal gain keeps its sign (a floor of
            0). :func:`floored_pairs` chooses them from the gains along data.
    """

    memoryless = False
    one_pass_jacobians = False

    def __init__(self, nominal: LinearModel, esn: ESN, B_n: torch.Tensor, B_z: torch.Tensor,
                 residual_bound: torch.Tensor | None = None, *, jacobians="autograd", shooting="single",
                 learner: RLS | None = None, u_rest: torch.Tensor | None = None, trust: Trust | None = None,
                 input_gain_floor: float | None = None, floored_pairs: torch.Tensor | None = None) -> None:
        if not isinstance(esn, ESN):
            raise ConfigError(f"CompensatedModel takes an esn_torch.ESN (a reservoir, with memory), got "
                              f"{type(esn).__name__}; a memoryless residual of your own (features(z), w_out, ...) "
                              "goes into mpc.models.ResidualModel")
        self.esn = esn
        dt = esn.dtype
        self._set_residual(nominal, B_n, B_z, residual_bound, learner, n_in=esn.input_size, n_out=esn.output_size,
                           n_features=esn.n_features, dtype=dt, trust=trust)
        if input_gain_floor is not None and not (isinstance(input_gain_floor, (int, float))
                                                 and not isinstance(input_gain_floor, bool)
                                                 and 0.0 <= input_gain_floor < float("inf")):
            raise ConfigError(f"input_gain_floor must be a finite number >= 0 or None, got {input_gain_floor!r}",
                              field="input_gain_floor")
        self.input_gain_floor = None if input_gain_floor is None else float(input_gain_floor)
        B0 = self.nominal.B.to(dt)
        held = B0 != 0
        if floored_pairs is not None:
            floored_pairs = torch.as_tensor(floored_pairs)
            if floored_pairs.shape != B0.shape or floored_pairs.dtype != torch.bool:
                raise ShapeError(f"floored_pairs must be a bool ({self.n_x}, {self.n_u}) mask of (state, input) pairs, "
                                 f"got {floored_pairs.dtype} {tuple(floored_pairs.shape)}")
            held = held & floored_pairs.to(B0.device)
        self.floored_pairs = held
        floor = torch.where(held, B0.abs() * (self.input_gain_floor or 0.0), torch.zeros_like(B0))   # the rest: the sign
        self._gain_floor = (torch.sign(B0), torch.where(B0 != 0, floor, torch.full_like(B0, -float("inf"))))
        self.jacobians = _resolve(jacobians, JACOBIANS, "jacobians", Jacobians)
        self.shooting = _resolve(shooting, SHOOTINGS, "shooting", Shooting)
        self.u_rest = torch.zeros(self.n_u, dtype=dt) if u_rest is None else torch.as_tensor(u_rest, dtype=dt)
        if self.u_rest.shape != (self.n_u,):
            raise ShapeError(f"u_rest must be ({self.n_u},), got {tuple(self.u_rest.shape)}")
        self.state = esn.vals.new_zeros(esn.reservoir_size)             # until reset(x0) starts a run
        self._expected = None
        self.stats = ModelStats()
        if esn.start == Start.ZERO:
            self.reset()

    @property
    def dtype(self) -> torch.dtype:
        return self.esn.dtype

    @property
    def plans_as_nominal(self) -> bool:
        """Whether the residual is zero and stays so: a readout of zeros and no learner."""
        return self.learner is None and not bool(self.esn.w_out.any())

    def _set_tau(self, tau: torch.Tensor | None) -> None:
        super()._set_tau(tau)
        b = self.residual_bound
        self._B_n_b = self.B_n if b is None else self.B_n * b                # B_n diag(b), for read_out

    def _context(self) -> torch.Tensor:
        return self.state

    @property
    def preparable(self) -> bool:
        return self.shooting.preparable

    @property
    def memory(self) -> bool:
        """Whether the linearisation carries the memory terms ``H`` (the QP must take them)."""
        return self.jacobians.memory

    # ---------------------------------------------------------- folding
    def folded(self) -> Folded:
        """The model's affine parts folded together, from the ESN's current buffers (see
        :class:`Folded`); recomputed per pass (cheap), since RLS changes ``W_out`` between steps."""
        return self.with_readout(self.input_part())

    def input_part(self) -> Folded:
        """:meth:`folded` without the readout's ``D, d0, G``: what RLS does not change. Formed again
        only when one of the tensors it is made of was replaced or changed in place (their version
        counters), or where it must carry gradients; else the last one is returned (two matrix
        products and a concatenation saved at each of a step's two calls)."""
        esn, nom = self.esn, self.nominal
        parts = (esn.w_in, esn.bias, esn.z_scale, esn.z_center, self.B_z, nom.A, nom.B, nom.c)
        held = getattr(self, "_input_part", None)
        if held is not None and all(a is b and a._version == v for a, (b, v) in zip(parts, held[0])):
            return held[1]
        W_xu, b_pre = esn.affine_input(self.B_z)
        f = Folded(W_xu, b_pre, torch.cat([nom.A, nom.B], dim=1), nom.c)
        grad = torch.is_grad_enabled() and any(t.requires_grad for t in parts)
        self._input_part = None if grad else (tuple((t, t._version) for t in parts), f)
        return f

    def with_readout(self, f: Folded) -> Folded:
        """``f`` with ``D, d0, G`` from the readout as it is now."""
        G, D, d0 = self.esn.affine_readout(self.B_z)
        return replace(f, D=D, d0=d0, G=G)

    def fused_stage(self, f: Folded, xu, s, recur):
        """The stage on the folded matrices, from ``s`` and ``recur = W s``: ``(..., n_xu) -> (..., n_x)``."""
        pre = recur + f.b_pre + xu @ f.W_xu.T                             # (..., N_r)
        s_next = torch.lerp(s, self.esn.act.f(pre), self.esn.leak)
        d = self.guard(xu @ f.D.T + f.d0 + s_next @ f.G.T)                 # (..., n_d)
        return xu @ f.M.T + f.m0 + d @ self.B_n.T                          # (..., n_x)

    def context_stage(self, f: Folded):
        """The stage function ``(x, u, (s_k, W s_k)) -> x_next`` on the folded matrices ``f``
        (what :func:`stage_jacobians` differentiates)."""
        def stage(x, u, ctx):
            s, recur = ctx
            return self.fused_stage(f, torch.cat([x, u], dim=-1), s, recur)
        return stage

    def stage(self, x, u, ctx=None):
        """``ctx``: ``(s, W s)``, or ``None`` for the live state."""
        s, recur = (self.state, self.esn.recurrent(self.state)) if ctx is None else ctx
        return self.fused_stage(self.folded(), torch.cat([x, u], dim=-1), s, recur)

    # ---------------------------------------------------------- passes along the horizon
    def _record(self, X: torch.Tensor, U: torch.Tensor, f: Folded) -> Stages:
        N, nr = U.shape[0], self.esn.reservoir_size
        Phi = X.new_empty(N, self.esn.n_features)
        Phi[:, 0] = 1.0
        return Stages(X, U, torch.cat([X[:-1], U], dim=1), self.state, Phi, X.new_empty(N, nr), X.new_empty(N, nr), f)

    @torch.no_grad()
    def rollout_stages(self, x0: torch.Tensor, U: torch.Tensor) -> Stages:
        """The rollout from ``x0`` under ``U`` (single shooting), read out on the way.

        Per-call overhead, not flops, bounds this loop, so everything that does not depend on
        the stage's state is done before it: the input terms of all stages in one matmul, the
        guard's ``1 / b`` folded into the readout rows and its ``b`` into ``B_n``. With ``x``
        the state part and ``u`` the input part of each matrix:

            lin_k  = [W_x; D_x / b; M_x] x_k + [b_pre + W_u u_k; (d0 + D_u u_k) / b; m0 + M_u u_k]
            s_k+1  = ESN.drive step with input term lin_k^r
            x_k+1  = lin_k^x + (B_n diag(b)) tanh(lin_k^d + (G / b) s_k+1)
        """
        f = self.folded()
        N, nx, nr, nd = U.shape[0], self.n_x, self.esn.reservoir_size, self.esn.output_size
        X = x0.new_empty(N + 1, nx)
        X[0] = x0
        rec = self._record(X, U, f)
        b = self.residual_bound
        D, d0, G, B_n = f.D, f.d0, f.G, self.B_n
        if b is not None:
            D, d0, G, B_n = D / b[:, None], d0 / b, G / b[:, None], B_n * b
        Wx = torch.cat([f.W_xu[:, :nx], D[:, :nx], f.M[:, :nx]])            # (N_r + n_d + n_x, n_x)
        Wu = torch.cat([f.W_xu[:, nx:], D[:, nx:], f.M[:, nx:]])            # (N_r + n_d + n_x, n_u)
        lin = torch.addmm(torch.cat([f.b_pre, d0, f.m0]), U, Wu.T)         # (N, N_r + n_d + n_x)
        rec.h = x0.new_empty(N, nd)
        if N == 0:
            rec.fx = X[1:]
            return rec
        lin[0].addmv_(Wx, x0)
        lins, xs, ds = lin.unbind(0), X.unbind(0), rec.h.unbind(0)
        guarded = b is not None

        def feedback(k: int, s_next: torch.Tensor) -> None:
            torch.addmv(lins[k][nr:nr + nd], G, s_next, out=ds[k])
            if guarded:
                ds[k].tanh_()
            torch.addmv(lins[k][nr + nd:], B_n, ds[k], out=xs[k + 1])
            if k + 1 < N:
                lins[k + 1].addmv_(Wx, xs[k + 1])

        self.esn.drive(lin[:, :nr], self.state, out=rec.Phi[:, 1:1 + nr], acts=rec.T, recurs=rec.R,
                       feedback=feedback)
        rec.fx = X[1:]
        rec.xu = torch.cat([X[:-1], U], dim=1)                             # the states are known now
        return rec

    @torch.no_grad()
    def stages_along(self, X: torch.Tensor, U: torch.Tensor) -> Stages:
        """The reservoir driven from the live state by ``z_k = B_z [x_k; u_k]`` at given points
        ``X (N+1, n_x)`` (only ``X[:-1]`` used), ``U (N, n_u)``: no readout is needed, so this
        can run before the measurement; :meth:`read_out` then applies the readout."""
        f = self.input_part()
        rec = self._record(X, U, f)
        esn, nr = self.esn, self.esn.reservoir_size
        if esn.input_to_readout:
            rec.Phi[:, 1 + nr:] = esn.normalise(rec.xu @ self.B_z.T)
        torch.addmm(f.b_pre, rec.xu, f.W_xu.T, out=rec.T)                  # input terms, then f(pre)
        esn.drive(rec.T, self.state, out=rec.Phi[:, 1:1 + nr], acts=rec.T, recurs=rec.R)
        rec.nom = torch.addmm(f.m0, rec.xu, f.M.T)                         # M xu + m0
        return rec

    @torch.no_grad()
    def read_out(self, rec: Stages) -> Stages:
        """Apply the readout as it is now to a pass of :meth:`stages_along`: ``d_raw = Phi W_out^T``,
        the guard and the stage outputs ``fx = M xu + m0 + B_n g(d_raw)``."""
        b = self.residual_bound
        nom = torch.addmm(rec.f.m0, rec.xu, rec.f.M.T) if rec.nom is None else rec.nom
        Bnb = self.B_n if b is None else self._B_n_b
        if on_host(rec.Phi, self.esn.w_out, nom, Bnb, b):
            d = rec.Phi.numpy() @ self.esn.w_out.numpy().T                 # raw readouts (N, n_d)
            h = d if b is None else np.tanh(np.divide(d, b.numpy(), out=d), out=d)
            fx = h @ Bnb.numpy().T
            fx += nom.numpy()
            rec.h, rec.fx = torch.from_numpy(h), torch.from_numpy(fx)
            return rec
        d = rec.Phi @ self.esn.w_out.T
        rec.h = d if b is None else torch.tanh(d.div_(b))
        rec.fx = torch.addmm(nom, rec.h, Bnb.T)
        return rec

    def rollout(self, x0, U):
        """``X (N+1, n_x)`` and contexts ``(s_k, W s_k)`` (each ``(N, N_r)``); differentiable when
        ``x0``, ``U`` or the readout need gradients, else the buffered :meth:`rollout_stages`."""
        if not (torch.is_grad_enabled() and (x0.requires_grad or U.requires_grad or self.esn.w_out.requires_grad)):
            rec = self.rollout_stages(x0, U)
            return rec.X, (rec.states, rec.R)
        f = self.folded()
        xs, ss, rs, s = [x0], [], [], self.state
        for k in range(U.shape[0]):
            xu = torch.cat([xs[-1], U[k]])                                 # (nx+nu,)
            recur = self.esn.recurrent(s)                                  # (N_r,)
            ss.append(s)
            rs.append(recur)
            xs.append(self.fused_stage(f, xu, s, recur))
            s = torch.lerp(s, self.esn.act.f(recur + f.b_pre + xu @ f.W_xu.T), self.esn.leak)
        return torch.stack(xs), (torch.stack(ss), torch.stack(rs))

    @torch.no_grad()
    def predict(self, x0: torch.Tensor, U: torch.Tensor, s0: torch.Tensor, w_out: torch.Tensor | None = None,
                scale: torch.Tensor | None = None):
        """Open-loop predictions from many starts at once: ``x0 (B, n_x)``, reservoir states
        ``s0 (B, N_r)``, inputs ``U (B, N, n_u)`` -> ``X (B, N+1, n_x)``; with ``w_out (R, n_d, F)``
        the same for ``R`` readouts at once -> ``(R, B, N+1, n_x)``, and with ``scale (R, n_d)``
        for ``R`` weights of the residual (in place of the trust weights) -> the same.

        Without ``w_out`` one compiled call serves where it can (:func:`mpc.models.kernels.predict`:
        float64 on the CPU, batched starts; see ``_compiled_predict``); the reference,
        and the path elsewhere, is the definition stepped as is (``ESN.step``, ``features``, the
        guard), not the buffered rollout."""
        if w_out is None:
            X = self._compiled_predict(x0, U, s0, scale)
            if X is not None:
                return X
        esn = self.esn
        W = (esn.w_out if w_out is None else w_out)
        lead, scale = self._prediction_batch(x0, w_out, scale)
        x = x0.expand(*lead, *x0.shape)
        s = s0.expand(*lead, *s0.shape)
        xs = [x]
        for k in range(U.shape[-2]):
            u = U[..., k, :].expand(*lead, *U.shape[:-2], U.shape[-1])
            z = self.z(x, u)
            s = esn.step(z, s)
            phi = esn.features(s, z)
            d = phi @ W.transpose(-1, -2) if w_out is None else torch.einsum("rbf,rdf->rbd", phi, W)
            x = self.nominal.stage(x, u) + self._planned_residual(d, scale)
            xs.append(x)
        return torch.stack(xs, dim=-2)

    def _compiled_predict(self, x0, U, s0, scale) -> torch.Tensor | None:
        """:meth:`predict` (no ``w_out``) by :func:`mpc.models.kernels.predict`, or ``None`` where it does
        not serve (the torch loop then runs, and raises on what it cannot take): numba missing, an
        activation it lacks, anything not float64 on the CPU or needing gradients, starts not
        batched as exactly ``x0 (B, n_x)``, ``s0 (B, N_r)``, ``U (B, L, n_u)``, ``scale (R, n_d)``, or a
        step the kernel does not know: a nominal model that is not :class:`LinearModel`'s stage, or a
        model or network whose step, features or guard a subclass changed."""
        esn, b = self.esn, self.residual_bound
        B = x0.shape[0] if x0.dim() == 2 else -1
        if not (kernels.ENABLED and esn.act.name in esn_kernels.CODES
                and x0.shape == (B, self.n_x) and s0.shape == (B, esn.reservoir_size)
                and U.dim() == 3 and U.shape[0] == B and U.shape[2] == self.n_u
                and (scale is None or (scale.dim() == 2 and scale.shape[1] == esn.output_size))
                and self._steps_as_defined()
                and on_host(x0, U, s0, scale, b, esn.w_out, esn.vals, esn.w_in, esn.bias, esn.z_center,
                            esn.z_scale, self.B_n_full, self.B_n, self.B_z, self.nominal.A, self.nominal.B,
                            self.nominal.c)):
            return None
        if scale is None:
            S, B_n = np.ones((1, esn.output_size)), self.B_n.numpy()
        else:
            S, B_n = np.ascontiguousarray(scale.numpy()), self.B_n_full.numpy()
        nom = self.nominal
        X = kernels.predict(esn.cols.numpy(), esn.vals.numpy(), esn.w_in.numpy(), esn.bias.numpy(),
                            esn.z_center.numpy(), esn.z_scale.numpy(), self.B_z.numpy(), esn._leak_rates,
                            esn_kernels.CODES[esn.act.name], esn.w_out.numpy(), None if b is None else b.numpy(),
                            nom.A.numpy(), nom.B.numpy(), nom.c.numpy(), B_n, S, np.ascontiguousarray(x0.numpy()),
                            np.ascontiguousarray(s0.numpy()), np.ascontiguousarray(U.numpy()))
        return torch.from_numpy(X if scale is not None else X[0])

    def _steps_as_defined(self) -> bool:
        """Whether this model's step is the one the compiled rollout computes: no subclass changed the
        network's update, features or readout, this model's ``z``, guard or planned residual, or the
        nominal model's stage."""
        esn, me = type(self.esn), type(self)
        return (all(getattr(esn, n) is getattr(ESN, n) for n in ("step", "update", "input_term", "recurrent",
                                                                 "normalise", "features"))
                and all(getattr(me, n) is getattr(LearnsResidual, n) for n in ("z", "guard", "_planned_residual"))
                and type(self.nominal).stage is LinearModel.stage)

    # ---------------------------------------------------------- linearisation
    def linearize(self, x0, U, X_guess=None):
        """The stages where ``shooting`` puts them, their Jacobians by ``jacobians``."""
        check_xu(self, x0, U)
        return self._linearization(self.shooting.stages(self, x0, U, X_guess))

    def prepare_linearization(self, x0, U, X_guess, ahead: bool = False) -> Stages:
        """What of the linearisation needs no readout, before the measurement (multiple shooting only).

        With ``ahead`` (called before the model learns from the measurement, as the real-time loop
        order has it), also the readout's products over the ``F`` features, with the readout ``W``
        as it is and with the gain ``g`` of the RLS update that the measurement will complete,
        ``W <- W + s g'`` (``g = 0`` where none is pending): ``d = Phi W'``, ``W[:, 1:] dphi`` and the
        same of ``g`` (one compiled pass, :func:`mpc.models.kernels.ahead_products`).
        :meth:`finish_linearization` then forms the updated readout's from them and the update's
        ``s (n_d,)``: no product over the features after the measurement. It checks that the readout
        is ``W + s g'`` to the bit first, and folds it in whole where it is not (another change, or
        none of the compiled path)."""
        check_xu(self, x0, U)
        if not self.preparable:
            raise ConfigError(f"{self.shooting.name} shooting cannot be prepared before the measurement: its "
                              "rollout depends on the readout; use shooting='multiple'", field="shooting")
        rec = self.shooting.prepare(self, x0, U, X_guess)
        if ahead:
            self._products_ahead(rec)
        return rec

    def _products_ahead(self, rec: Stages) -> None:
        """``rec.ahead = (W0, g, d0, inner0)`` where the compiled finishing serves (see
        :meth:`prepare_linearization`); nothing elsewhere."""
        W = self.esn.w_out
        if not (kernels.ENABLED and self.jacobians.folds_readout and rec.nom is not None and rec.dphi is not None
                and on_host(rec.Phi, W, rec.dphi) and W.is_contiguous()):
            return
        step = self.learner.prepared_step if self._learns_live else None
        W0 = W.numpy().copy()
        g = np.zeros(W0.shape[1]) if step is None else np.array(step[0])  # the pending update's gain (0: none)
        d0, inner0 = kernels.ahead_products(rec.Phi.numpy(), W0, g, rec.dphi.numpy())
        rec.ahead = (W0, g, d0, inner0)
        rec.host = host = self._finishing_arrays(rec)                       # what the finishing reads, as it is now
        if host is not None:                                                # ... and finish_arrays hands it
            nom, bound, M, xu, sign, floor = host
            J, fx, h, c, args = kernels.finish_after_args(W0, g, d0, inner0, nom, self.B_n, bound, M, xu, sign, floor)
            nx = self.n_x
            rec.finishing = (W, W.numpy(), J[..., :nx], J[..., nx:], c, torch.from_numpy(fx), torch.from_numpy(h),
                             np.zeros(W0.shape[0]), args)

    def _finishing_arrays(self, rec: Stages) -> tuple | None:
        """``(nom, bound, M, xu, sign, floor)`` that the compiled finishing reads besides the readout and
        ``B_n``, as numpy views (``None`` for no guard, no floor), or ``None`` where one is not on the host."""
        sign, floor = self._gain_floor if self.input_gain_floor is not None else (None, None)
        parts = (rec.nom, self.residual_bound, rec.f.M, rec.xu, sign, floor)
        return tuple(None if t is None else t.numpy() for t in parts) if on_host(*parts) else None

    def _finish_ahead(self, rec: Stages, host: tuple, W: np.ndarray, B_n: np.ndarray) -> tuple | None:
        """``(J, c, kept)`` of the compiled finishing from the products formed ahead, where the readout
        ``W`` is their update to the bit (:meth:`_ahead_s`), with ``rec.h`` and ``rec.fx`` set and the
        kept input gains counted; ``None`` elsewhere. ``kept`` is -1 where ``J`` or ``c`` is not finite."""
        s = self._ahead_s(rec, W)
        if s is None:
            return None
        nom, bound, M, xu, sign, floor = host
        J, fx, h, c, kept = kernels.finish_after(rec.ahead[2], rec.ahead[3], s, nom, B_n, bound, M, xu, sign, floor)
        self.stats.input_gains_kept += max(kept, 0)
        rec.h, rec.fx = torch.from_numpy(h), torch.from_numpy(fx)
        return J, c, kept

    def finish_arrays(self, rec: Stages) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """:meth:`finish_linearization`'s ``A (N, n_x, n_x)``, ``B (N, n_x, n_u)`` and ``c (N, n_x)`` as
        float64 arrays, for a pass whose readout's products were formed ahead
        (:meth:`prepare_linearization` with ``ahead``) and a readout that is their update to the bit:
        the same compiled finishing, without the tensors around it, since it lies between a
        measurement and its input (what it reads but ``s``, ``B_n`` and the readout was gathered with
        the products, ``rec.finishing``, whose buffers the arrays are: a second call on the same pass
        gives ``None``). ``None`` where that does not hold (call :meth:`finish_linearization`);
        :class:`SolverFailure` where a Jacobian or an offset is not finite."""
        fin, rec.finishing = rec.finishing, None                            # its buffers serve one call
        if fin is None or not kernels.ENABLED:
            return None
        Wt, W, A, B, c, fx, h, no_update, args = fin
        B_n, s = self._host_view(self.B_n), self._update_s
        if B_n is None or self.esn.w_out is not Wt:
            return None
        kept = kernels.finish_after_from(W, no_update if s is None else s, B_n, args)
        if kept == kernels.NOT_THE_UPDATE:                                  # the readout changed otherwise
            return None
        self.stats.input_gains_kept += max(kept, 0)
        rec.h, rec.fx = h, fx                                               # views of what the kernel wrote
        if kept < 0:
            raise SolverFailure("the model's linearisation is not finite")
        return A, B, c

    def finish_linearization(self, prepared: Stages) -> Linearization:
        """The stages' readouts, Jacobians and offsets with the readout as it is now (compiled in one
        call where the strategy folds the readout into prepared sensitivities: :mod:`mpc.models.kernels`)."""
        return self._linearization(prepared, read_out=not self.jacobians.reads_out)

    def _compiled_linearization(self, rec: Stages) -> Linearization | None:
        """:meth:`finish_linearization` by :func:`mpc.models.kernels.finish`, or ``None`` where it does
        not serve (numba missing, tensors not float64 on the CPU or needing gradients)."""
        W = self.esn.w_out
        host = self._finishing_arrays(rec) if kernels.ENABLED else None
        if host is None or not on_host(rec.Phi, W, self.B_n, rec.dphi):
            return None
        Wn, B_n = W.numpy(), self.B_n.numpy()
        done = self._finish_ahead(rec, host, Wn, B_n)                       # W0 + s g': no product over F
        if done is not None:
            J, c, kept = done
        else:
            nom, bound, M, xu, sign, floor = host
            J, fx, h, c, kept = kernels.finish(rec.Phi.numpy(), Wn, nom, B_n, bound, rec.dphi.numpy(), M, xu, sign,
                                               floor)
            self.stats.input_gains_kept += max(kept, 0)
            rec.h, rec.fx = torch.from_numpy(h), torch.from_numpy(fx)
        J = torch.from_numpy(J)
        nx = self.n_x
        return Linearization(rec.X, rec.U, J[..., :nx], J[..., nx:], torch.from_numpy(c), None, finite=kept >= 0)

    def _ahead_s(self, rec: Stages, W: np.ndarray) -> np.ndarray | None:
        """The update's ``s (n_d,)`` where the readout ``W`` is the prepared ``W0 + s g'`` to the bit (zeros
        where no update came, and ``W`` is ``W0`` itself), else ``None`` (no products prepared, or the
        readout changed otherwise). One compiled path for both, so that a warm-up runs it."""
        if rec.ahead is None:
            return None
        W0, g, _, _ = rec.ahead
        s = self._update_s if self._update_s is not None else np.zeros(W.shape[0])   # no update: W0 itself
        return s if kernels.updated_by(W, W0, s, g) else None

    def fresh_offsets(self, rec: Stages, lin: Linearization) -> Callable[[], np.ndarray]:
        """For ``lin``, the stage Jacobians of the pass ``rec`` finished earlier
        (:meth:`finish_linearization`): a function that forms the offsets ``c (N, n_x)`` again from the
        readout and trust weights as they are when it is called, ``c_k = fx_k - [A_k B_k] xu_k``, so
        that each stage's prediction at its point is the current model's while its slopes stay those
        of the earlier readout. What does not change is gathered here, before the measurement; the
        call is one compiled pass where it serves (else :meth:`read_out`). :class:`SolverFailure` from
        the call where an offset is not finite."""
        if lin.H is not None:
            raise ConfigError("fresh offsets keep the Jacobians of one stage apart from the others'; the "
                              f"{self.jacobians.name} Jacobians couple the stages", field="jacobians")
        J = torch.cat([lin.A, lin.B], dim=-1)                               # (N, n_x, n_xu)
        if kernels.ENABLED and rec.nom is not None and on_host(rec.Phi, rec.nom, J, rec.xu, self.esn.w_out,
                                                               self.B_n_full, self.residual_bound):
            Phi, nom, Jn, xu = (np.ascontiguousarray(a.numpy()) for a in (rec.Phi, rec.nom, J, rec.xu))
            bound = None if self.residual_bound is None else self.residual_bound.numpy()

            def compiled() -> np.ndarray:
                c, finite = kernels.offsets(Phi, self.esn.w_out.numpy(), nom, self.B_n.numpy(), bound, Jn, xu)
                if not finite:
                    raise SolverFailure("the model's offsets are not finite")
                return c
            return compiled

        def reference() -> np.ndarray:
            c = self.read_out(rec).fx - torch.matmul(J, rec.xu[:, :, None])[:, :, 0]
            c = c.detach().cpu().double().numpy()
            if not np.isfinite(c.sum()):
                raise SolverFailure("the model's offsets are not finite")
            return c
        return reference

    def _linearization(self, rec: Stages, read_out: bool = False) -> Linearization:
        """The :class:`Linearization` of a pass (read out first where ``read_out``): its Jacobians, the
        input-gain floor, the offsets; in one compiled call where the strategy folds the readout,
        so that a prepared step and one linearised at once give the same bits (to rounding where the
        products were formed ahead, :meth:`prepare_linearization`)."""
        if self.jacobians.folds_readout and rec.nom is not None:
            if rec.dphi is None:
                self.jacobians.prepare(self, rec)
            lin = self._compiled_linearization(rec)
            if lin is not None:
                return lin
        if read_out:
            rec = self.read_out(rec)
        return affine_jacobian(rec.X, rec.U, rec.xu, *self._sign_kept(*self.jacobians(self, rec)))

    def _sign_kept(self, J: torch.Tensor, fx: torch.Tensor, *rest):
        """With ``input_gain_floor = f``: each input gain ``B_k[i, j]`` of the stage Jacobians ``J (N, n_x,
        n_xu)`` at least ``f`` times the nominal model's ``B[i, j]`` in its direction (where that is
        nonzero; 0 times, the sign alone, for a pair not in :attr:`floored_pairs`), so the plan never
        believes an input acts against the way the nominal model says it does; the offsets are then
        formed with the kept gains, so each stage's prediction at its linearisation point is unchanged."""
        if self.input_gain_floor is None:
            return (J, fx, *rest)
        sign, floor = self._gain_floor                                      # sign(B), f |B| (-inf where B = 0)
        Bk = J[..., self.n_x:]                                              # (N, n_x, n_u), a view
        low = Bk * sign < floor
        if bool(low.any()):
            J = J.clone()
            J[..., self.n_x:] = torch.where(low, sign * floor, Bk)
            self.stats.input_gains_kept += int(low.sum())
        return (J, fx, *rest)

    # ---------------------------------------------------------- the live state and learning
    def reset(self, x0: torch.Tensor | None = None) -> None:
        """Start a run at ``x0``: the reservoir at its start (zero, or warmed up on
        ``z = B_z [x0; u_rest]`` for ``esn.start == "warm"``, which needs ``x0``;
        :func:`~mpc.run_closed_loop` calls this with the first measurement)."""
        x0 = None if x0 is None else torch.as_tensor(x0, dtype=self.dtype)
        if x0 is not None and not bool(torch.isfinite(x0).all()):
            raise NonFiniteError(f"the initial state of a run must be finite, got {x0.tolist()}")
        z0 = None if x0 is None else self.z(x0, self.u_rest)
        if z0 is not None:
            self._warn_if_far(z0)
        if self.esn.start == Start.WARM and z0 is None:
            raise ConfigError("a warm-started reservoir needs the run's initial state: reset(x0)", field="start")
        self.state = self.esn.initial_state(z=z0)
        self._expected = None
        self.stats = ModelStats()
        self._start_run()
        if self.trust is not None and self.trust.rolls_out:                # its rollouts' compiled call loaded
            dt, n_d = self.dtype, self.esn.output_size                     # (or compiled) now, not at a step
            self._compiled_predict(self.state.new_zeros(1, self.n_x), self.state.new_zeros(1, 1, self.n_u),
                                   self.state[None], torch.ones(1, n_d, dtype=dt))   # mid-run: 0.3 s once

    def _warn_if_far(self, z0: torch.Tensor) -> None:
        """A :class:`~esn_torch.DataWarning` where the network's input at a run's start lies more than
        :data:`FAR_INPUT` standard deviations of its training inputs from their mean (the input
        normalisation's): the residual is extrapolated there, or ``z`` is not built as it was for
        the fit (another ``B_z``, an input order of its own). The registered scenarios' starts lie
        within 18 of them."""
        zn = self.esn.normalise(z0).abs()
        i = int(zn.argmax())
        if float(zn[i]) > FAR_INPUT:
            warnings.warn(f"the network's input {i} at the run's start ({float(z0[i]):.4g}) lies {float(zn[i]):.0f} "
                          "standard deviations of its training inputs from their mean: its residual is extrapolated "
                          "there (is z = B_z [x; u] built as it was for the fit?)", DataWarning, stacklevel=3)

    def advance(self, x, u) -> torch.Tensor:
        """The live reservoir state takes ``z = B_z [x; u]``; returns the features ``[1; s'; z~]``."""
        z = self.z(x, u)
        self.state = self.esn.step(z, self.state)
        return self.esn.features(self.state, z)

    def _readout(self) -> torch.Tensor:
        return self.esn.w_out


#: :func:`floored_pairs` holds a pair to the floor where its learned gain lies below it on more than
#: this share of the data's steps.
FLOOR_SHARE = 0.5


def floored_pairs(B: torch.Tensor, B0: torch.Tensor, floor: float, share: float = FLOOR_SHARE) -> torch.Tensor:
    """The ``(n_x, n_u)`` bool mask of the (state, input) pairs an input-gain floor should hold
    (:class:`CompensatedModel`'s ``floored_pairs``): those with a nominal gain ``B0[i, j] != 0`` whose
    learned gains ``B (T, n_x, n_u)`` along data (the linearisation's, one per step) lie below
    ``floor |B0[i, j]|`` in ``B0``'s direction on more than ``share`` of the steps.

    A learned gain that stays away from the nominal one along most of the data is a bias in the
    input's whole effect, which feedback-correlated data produce (a reactor whose coolant's effect
    the readout reverses) and which makes MPC push far harder than the nominal controller did (a
    car whose steering it learns weak); one that drops below the floor only on part of the data is
    the state-dependent gain the residual is there to learn (a reactor whose feed rate acts the
    other way far from its operating point), and flooring it costs what the residual had learned."""
    if B.dim() != 3 or B.shape[1:] != B0.shape:
        raise ShapeError(f"B must be (T, {B0.shape[0]}, {B0.shape[1]}) gains along the data, got {tuple(B.shape)}")
    if not 0.0 <= share < 1.0:
        raise ConfigError(f"share must be in [0, 1), got {share!r}", field="share")
    below = (B * torch.sign(B0) < floor * B0.abs()).to(torch.float64).mean(0)   # (n_x, n_u)
    return (B0 != 0) & (below > share)
