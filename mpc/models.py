"""Dynamics models ``x_next = f(x, u)`` and their linearisation along a horizon.

A model exposes a *stage function* ``stage(x, u, ctx) -> x_next`` on batched
tensors ``x (..., n_x)``, ``u (..., n_u)``; ``ctx`` is per-stage context that
the model carries along a predicted trajectory (the reservoir state of the
compensated model), ``None`` for memoryless models.

``linearize(x0, U)`` rolls the model out from ``x0`` under ``U (N, n_u)`` and
returns, for every stage ``k``, the affine model

    x_{k+1} ~= A_k x_k + B_k u_k + c_k,   c_k = f(x̄_k, ū_k) - A_k x̄_k - B_k ū_k,

all ``N`` Jacobians from one batched autograd pass (:func:`stage_jacobians`).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import torch

from esn_torch import ESN
from esn_torch.esn import ACTIVATIONS

from .errors import MPCConfigError, MPCShapeError


@dataclass
class Linearization:
    """Affine stage models along a rolled-out trajectory.

    Shapes: ``x (N+1, n_x)``, ``u (N, n_u)``, ``A (N, n_x, n_x)``,
    ``B (N, n_x, n_u)``, ``c (N, n_x)``.
    """

    x: torch.Tensor
    u: torch.Tensor
    A: torch.Tensor
    B: torch.Tensor
    c: torch.Tensor


def _check_xu(model: DynamicsModel, x: torch.Tensor, u: torch.Tensor) -> None:
    if x.shape[-1] != model.n_x or u.shape[-1] != model.n_u:
        raise MPCShapeError(
            f"{type(model).__name__} expects x (..., {model.n_x}) and u (..., {model.n_u}), "
            f"got {tuple(x.shape)} and {tuple(u.shape)}"
        )


class DynamicsModel:
    """Base class: subclasses define ``n_x``, ``n_u`` and ``stage``."""

    n_x: int
    n_u: int

    def stage(self, x: torch.Tensor, u: torch.Tensor, ctx: torch.Tensor | None = None) -> torch.Tensor:
        raise NotImplementedError

    def __call__(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """One step from the model's live context: ``(..., n_x), (..., n_u) -> (..., n_x)``."""
        _check_xu(self, x, u)
        return self.stage(x, u, None)

    # Memoryless by default; the compensated model overrides these two.
    def observe(self, x: torch.Tensor, u: torch.Tensor, x_next: torch.Tensor):
        """Advance the live context after a real transition; returns learning data or ``None``."""
        return

    def reset(self) -> None:
        """Reset the live context to its initial value."""

    def rollout(self, x0: torch.Tensor, U: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """States ``X (N+1, n_x)`` under ``U (N, n_u)`` and per-stage contexts (or ``None``)."""
        xs = [x0]
        for k in range(U.shape[0]):
            xs.append(self.stage(xs[-1], U[k], None))
        return torch.stack(xs), None

    #: A memoryless model can be linearised at a guessed state trajectory
    #: (multiple shooting: no sequential rollout); one with context cannot.
    memoryless = True

    def linearize(self, x0: torch.Tensor, U: torch.Tensor, X_guess: torch.Tensor | None = None) -> Linearization:
        """Linearise every stage in one batched Jacobian call.

        The points are the rollout from ``x0`` under ``U``, or, for a
        memoryless model given ``X_guess (N+1, n_x)``, ``[x0, X_guess[1:]]``
        (multiple shooting: the defects ``f(x̄_k, ū_k) - x̄_{k+1}`` go into
        ``c_k`` and the QP closes them).
        """
        _check_xu(self, x0, U)
        if X_guess is not None and self.memoryless:
            X, ctx = torch.cat([x0[None], X_guess[1:].to(x0.dtype)]), None
        else:
            X, ctx = self.rollout(x0, U)
        return affine_stages(X, U, *stage_jacobians(self.stage, X[:-1], U, ctx, one_pass=self.one_pass_jacobians))

    #: :func:`stage_jacobians` in one reverse pass over a repeated batch (see there): right
    #: for plants integrated in many small steps; models with costly forwards set it False.
    one_pass_jacobians = True

    #: Whether :meth:`prepare_linearization` can work before the measurement (see there).
    preparable = True

    def prepare_linearization(self, x0: torch.Tensor, U: torch.Tensor, X_guess: torch.Tensor | None):
        """The part of ``linearize(x0, U, X_guess)`` that nothing learned from the coming
        measurement changes, computed ahead of it; :meth:`finish_linearization` of the result
        is then the linearisation. A model that does not learn prepares all of it: its
        :class:`Linearization`."""
        return self.linearize(x0, U, X_guess)

    def finish_linearization(self, prepared) -> Linearization:
        """The :class:`Linearization` from what :meth:`prepare_linearization` returned."""
        return prepared


def affine_stages(X: torch.Tensor, U: torch.Tensor, A: torch.Tensor, B: torch.Tensor, fx: torch.Tensor) -> Linearization:
    """The :class:`Linearization` with offsets ``c_k = f(x̄_k, ū_k) - A_k x̄_k - B_k ū_k``."""
    c = fx - torch.einsum("kij,kj->ki", A, X[:-1]) - torch.einsum("kij,kj->ki", B, U)
    return Linearization(X, U, A, B, c)


def stage_jacobians(stage, X: torch.Tensor, U: torch.Tensor, ctx: torch.Tensor | None, *, one_pass: bool = False):
    """``A_k = df/dx``, ``B_k = df/du`` and ``f`` at all ``N`` stages from one batched forward.

    ``stage`` acts on each leading index separately (the batching contract of
    a stage function), so the gradient of ``sum_k f_i(x_k, u_k)`` with
    respect to ``x_k`` is exactly row ``i`` of ``df/dx`` at stage ``k``: one
    forward over the ``(N, ...)`` batch and ``n_x`` reverse passes through it,
    instead of ``N`` separate Jacobians. (Measured at 1500 units, N = 20: this
    plain-autograd form takes 1.2 ms; ``torch.func.jacrev`` of the same sum
    1.8 ms, ``vmap(jacrev)`` per stage 8 ms, ``jacfwd`` 15 ms.)

    ``one_pass=True``: the forward runs over the batch repeated ``n_x`` times
    (copy ``i`` of every stage contributes output ``i`` to the sum), and a
    single reverse pass gives all rows. Cheaper where the stage is a long
    graph of small operations, such as an RK4 integrator (the spring-damper
    plant at N = 20: 13 ms against 20 ms); dearer where its forward is costly,
    such as the reservoir's ``(N, N_r)`` tensors (1.7 ms against 1.4 ms).

    Shapes: ``X (N, n_x)``, ``U (N, n_u)`` -> ``A (N, n_x, n_x)``, ``B (N, n_x, n_u)``, ``f (N, n_x)``.
    """
    N, n = X.shape
    with torch.enable_grad():
        if one_pass:
            x = X.detach().repeat(n, 1).requires_grad_(True)                # (n_x N, nx): copy i, then stage k
            u = U.detach().repeat(n, 1).requires_grad_(True)
            y = stage(x, u, None if ctx is None else ctx.repeat(n, 1))
            pick = torch.eye(n, dtype=y.dtype, device=y.device).repeat_interleave(N, 0)
            gx, gu = torch.autograd.grad((y * pick).sum(), (x, u))
            return gx.view(n, N, -1).transpose(0, 1), gu.view(n, N, -1).transpose(0, 1), y[:N].detach()
        x = X.detach().requires_grad_(True)
        u = U.detach().requires_grad_(True)
        y = stage(x, u, ctx)                                               # (N, nx)
        rows = [torch.autograd.grad(y[:, i].sum(), (x, u), retain_graph=i < n - 1) for i in range(n)]
    A = torch.stack([r[0] for r in rows], dim=1)                           # (N, nx, nx)
    B = torch.stack([r[1] for r in rows], dim=1)                           # (N, nx, nu)
    return A, B, y.detach()


class LinearModel(DynamicsModel):
    """``x_next = A x + B u + c``, with ``A (n_x, n_x)``, ``B (n_x, n_u)`` and offset ``c (n_x,)``.

    The offset (default 0) makes it affine: a linearisation about an
    operating point, ``f(x̄, ū) + A (x - x̄) + B (u - ū)``, has one.
    """

    def __init__(self, A: torch.Tensor, B: torch.Tensor, c: torch.Tensor | None = None) -> None:
        if A.dim() != 2 or A.shape[0] != A.shape[1] or B.dim() != 2 or B.shape[0] != A.shape[0]:
            raise MPCShapeError(f"A must be (n_x, n_x) and B (n_x, n_u), got {tuple(A.shape)}, {tuple(B.shape)}")
        c = A.new_zeros(A.shape[0]) if c is None else c
        if c.shape != (A.shape[0],):
            raise MPCShapeError(f"c must be ({A.shape[0]},), got {tuple(c.shape)}")
        for name, t in (("A", A), ("B", B), ("c", c)):
            if not bool(torch.isfinite(t).all()):
                raise MPCConfigError(f"{name} holds non-finite values")
        self.A, self.B, self.c = A, B, c
        self.n_x, self.n_u = B.shape

    def stage(self, x, u, ctx=None):
        return x @ self.A.T + u @ self.B.T + self.c

    def rollout(self, x0, U):
        """``X (N+1, n_x)`` under ``U (N, n_u)``: the input terms ``B u_k + c`` of all stages in
        one matmul, then one matrix-vector product a stage into the output (no autograd needed:
        the generic loop otherwise, which keeps gradients)."""
        if torch.is_grad_enabled() and any(t.requires_grad for t in (x0, U, self.A, self.B, self.c)):
            return super().rollout(x0, U)
        X = x0.new_empty(U.shape[0] + 1, self.n_x)
        X[0] = x0
        xs = X.unbind(0)
        for k, off in enumerate(torch.addmm(self.c, U, self.B.T).unbind(0)):
            torch.addmv(off, self.A, xs[k], out=xs[k + 1])
        return X, None

    def linearize(self, x0, U, X_guess=None):
        """Exact and cheap: the same ``(A, B, c)`` at every stage."""
        _check_xu(self, x0, U)
        X, _ = self.rollout(x0, U)
        N = U.shape[0]
        return Linearization(X, U, self.A.expand(N, -1, -1), self.B.expand(N, -1, -1), self.c.expand(N, -1))


@dataclass
class _Fused:
    """Folded matrices of :meth:`CompensatedModel.fused` (shapes in its docstring)."""

    W_xu: torch.Tensor   # (N_r, n_x + n_u)
    b_pre: torch.Tensor  # (N_r,)
    M: torch.Tensor      # (n_x, n_x + n_u)   nominal [A, B]
    m0: torch.Tensor     # (n_x,)             nominal offset c
    D: torch.Tensor | None   # (n_d, n_x + n_u)   readout of the input part
    d0: torch.Tensor | None  # (n_d,)
    G: torch.Tensor | None   # (n_d, N_r)         readout of the reservoir part


@dataclass
class PreparedStages:
    """What :meth:`CompensatedModel.prepare_linearization` computes ahead, none of which the
    readout touches: the points ``X (N+1, n_x)``, ``U (N, n_u)``, ``xu (N, n_x + n_u)``, the
    activations ``f(pre_k)`` ``(N, N_r)`` and the folded matrices but the readout's (``f``,
    see :meth:`CompensatedModel.fused`). For autograd Jacobians the contexts ``ctx =
    [s_k, W s_k]`` ``(N, 2 N_r)``; for analytic ones (see
    :meth:`CompensatedModel._finish_analytic`) the features ``Phi (N, F)``, the slopes
    ``H = f'(pre_k)`` ``(N, N_r)`` (in the activations' buffer, which then holds them),
    ``WTa = a W_xu^T (n_xu, N_r)``, ``SBz = diag(1 / scale) B_z (n_z, n_xu)`` and the nominal
    part ``xu M^T + m0 (N, n_x)``."""

    X: torch.Tensor
    U: torch.Tensor
    xu: torch.Tensor
    ctx: torch.Tensor | None
    acts: torch.Tensor
    f: _Fused
    Phi: torch.Tensor | None = None
    H: torch.Tensor | None = None
    WTa: torch.Tensor | None = None
    SBz: torch.Tensor | None = None
    fx_nom: torch.Tensor | None = None


#: Ways :class:`CompensatedModel` can linearise its stages, and where it evaluates them.
JACOBIANS = ("autograd", "analytic")
SHOOTINGS = ("single", "multiple")

#: ``f'(pre)`` of each activation, from its value ``t = f(pre)``.
ACTIVATION_SLOPES = {
    "tanh": lambda t: 1 - t * t,
    "sigmoid": lambda t: t - t * t,
    "identity": torch.ones_like,
}


class CompensatedModel(DynamicsModel):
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
    one whatever the ESN is asked. :func:`mpc.pipeline` sets ``b`` to
    ``GUARD_FACTOR`` times the largest residual seen in training. ``None``
    disables it (``g`` = identity).

    The ESN learns ``pinv(B_n) mu`` with ``mu(k+1) = x(k+1) - f_nom(x(k), u(k))``
    (:meth:`observe` returns the features and this target). A non-finite
    measurement never reaches the reservoir: :meth:`observe` then holds the
    live state, counts it in ``stats["skipped_observations"]`` and returns
    ``None``.

    Args:
        nominal: the linear nominal model.
        esn: a network with ``input_size = n_z`` and ``output_size = n_d``.
        B_n: ``(n_x, n_d)``, where the residual acts.
        B_z: ``(n_z, n_x + n_u)``, what the ESN sees.
        residual_bound: ``(n_d,)`` soft bound on the residual, or ``None``.
        jacobians: how :meth:`linearize` gets ``A_k, B_k``: ``"autograd"``
            (:func:`stage_jacobians` on the fused stage, the design's way) or
            ``"analytic"`` (the closed form of :meth:`analytic_jacobians`, from
            the activations the rollout computed anyway; the same Jacobians to
            rounding, tested against autograd and finite differences, and about
            five times cheaper at 1500 units).
        shooting: where :meth:`linearize` evaluates the stages when the
            controller passes a guess ``X_guess`` (the shifted previous plan):
            ``"single"`` ignores it and rolls the model out from ``x0``;
            ``"multiple"`` drives the reservoir with the guessed states
            ``[x0, X_guess[1:]]`` and leaves the defects
            ``f(x̄_k, ū_k) - x̄_{k+1}`` in ``c_k`` for the QP to close, as for a
            memoryless model. Then only the reservoir update is sequential and
            the readouts of all stages are one batched product (1.3 ms against
            1.8 ms at 1500 units, N = 20).
    """

    def __init__(self, nominal: LinearModel, esn: ESN, B_n: torch.Tensor, B_z: torch.Tensor,
                 residual_bound: torch.Tensor | None = None, jacobians: str = "autograd",
                 shooting: str = "single") -> None:
        self.nominal, self.esn = nominal, esn
        self.n_x, self.n_u = nominal.n_x, nominal.n_u
        if B_n.shape != (self.n_x, esn.output_size):
            raise MPCShapeError(f"B_n must be ({self.n_x}, {esn.output_size}), got {tuple(B_n.shape)}")
        if B_z.shape != (esn.input_size, self.n_x + self.n_u):
            raise MPCShapeError(f"B_z must be ({esn.input_size}, {self.n_x + self.n_u}), got {tuple(B_z.shape)}")
        if residual_bound is not None:
            residual_bound = torch.as_tensor(residual_bound, dtype=B_n.dtype)
            if residual_bound.shape != (esn.output_size,) or not bool(
                    (torch.isfinite(residual_bound) & (residual_bound > 0)).all()):
                raise MPCConfigError(f"residual_bound must be ({esn.output_size},) finite and > 0, "
                                     f"got {residual_bound.tolist()}")
        if jacobians not in JACOBIANS:
            raise MPCConfigError(f"jacobians must be one of {JACOBIANS}, got {jacobians!r}")
        if shooting not in SHOOTINGS:
            raise MPCConfigError(f"shooting must be one of {SHOOTINGS}, got {shooting!r}")
        self.B_n, self.B_z, self.residual_bound = B_n, B_z, residual_bound
        self.jacobians, self.shooting = jacobians, shooting
        self.B_n_pinv = torch.linalg.pinv(B_n)
        self.memoryless = False
        self.state = esn.initial_state()
        self.stats = {"skipped_observations": 0}

    def z(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return torch.cat([x, u], dim=-1) @ self.B_z.T                     # (..., n_z)

    def fused(self) -> _Fused:
        """The model's affine parts folded together, from the ESN's current buffers.

        With ``xu = [x; u]``, ``z~ = S (B_z xu - c)`` (``S = diag(1/scale)``) and
        ``W_out = [b_o, W_s, W_z]``:

            pre    = W s + (W_in S B_z) xu + (b - W_in S c)
            s'     = s + a (f(pre) - s)
            d_raw  = (W_z S B_z) xu + (b_o - W_z S c) + W_s s'
            x_next = [A, B] xu + c + B_n g(d_raw)

        Recomputed per rollout (cheap), since RLS changes ``W_out`` between steps.
        """
        return self._with_readout(self._input_part())

    def _input_part(self) -> _Fused:
        """:meth:`fused` without the readout's ``D, d0, G`` (``None``): what RLS does not change."""
        esn = self.esn
        w_in = esn.w_in * (1.0 / esn.z_scale)                             # (N_r, n_z)
        M = torch.cat([self.nominal.A, self.nominal.B], dim=1)            # (nx, nx+nu)
        return _Fused(w_in @ self.B_z, esn.bias - w_in @ esn.z_center, M, self.nominal.c, None, None, None)

    def _with_readout(self, f: _Fused) -> _Fused:
        """``f`` with ``D, d0, G`` from the readout as it is now."""
        esn, nr = self.esn, self.esn.reservoir_size
        w_out = esn.w_out
        d0 = w_out[:, 0]
        if esn.input_to_readout:
            w_z = w_out[:, 1 + nr:] * (1.0 / esn.z_scale)               # (n_d, n_z)
            D = w_z @ self.B_z
            d0 = d0 - w_z @ esn.z_center
        else:
            D = f.M.new_zeros(esn.output_size, self.n_x + self.n_u)
        return replace(f, D=D, d0=d0, G=w_out[:, 1:1 + nr])

    def guard(self, d: torch.Tensor) -> torch.Tensor:
        """``b * tanh(d / b)``, or ``d`` when there is no bound."""
        b = self.residual_bound
        return d if b is None else b * torch.tanh(d / b)

    def _fused_stage(self, f: _Fused, xu, s, recur):
        pre = recur + f.b_pre + xu @ f.W_xu.T                             # (..., N_r)
        s_next = torch.lerp(s, ACTIVATIONS[self.esn.activation](pre), self.esn.leak_rate)
        d = self.guard(xu @ f.D.T + f.d0 + s_next @ f.G.T)                 # (..., n_d)
        return xu @ f.M.T + f.m0 + d @ self.B_n.T                          # (..., n_x)

    def stage(self, x, u, ctx=None):
        """``ctx``: ``[s, W s]`` (..., 2 N_r) from :meth:`rollout`, or ``None`` for the live state."""
        if ctx is None:
            s = self.state
            recur = self.esn.recurrent(s)
        else:
            s, recur = ctx.chunk(2, dim=-1)
        return self._fused_stage(self.fused(), torch.cat([x, u], dim=-1), s, recur)

    def reset(self):
        self.state = self.esn.initial_state()
        self.stats = {"skipped_observations": 0}

    def linearize(self, x0, U, X_guess=None):
        """The stages along the rollout from ``x0`` (single shooting) or, with
        ``shooting="multiple"`` and a guess, at ``[x0, X_guess[1:]]``; their Jacobians by
        :func:`stage_jacobians` on the fused stage, or by :meth:`analytic_jacobians` with
        ``jacobians="analytic"``."""
        _check_xu(self, x0, U)
        if self.shooting == "multiple" and X_guess is not None and U.shape[0]:
            return self.finish_linearization(self.prepare_linearization(x0, U, X_guess))
        f = self.fused()
        if self.jacobians == "analytic":
            with torch.no_grad():
                X, ctx, acts, guarded = self._rollout_in_place(x0, U, f)
                A, B = self.analytic_jacobians(f, acts, guarded)
            return affine_stages(X, U, A, B, X[1:])
        X, ctx = self.rollout(x0, U, f)
        return affine_stages(X, U, *stage_jacobians(self.context_stage(f), X[:-1], U, ctx))

    @property
    def preparable(self) -> bool:
        """Multiple shooting only: a rollout from the guess would depend on the readout."""
        return self.shooting == "multiple"

    def prepare_linearization(self, x0, U, X_guess) -> PreparedStages:
        """Multiple shooting's readout-independent part: the reservoir driven from the live state
        along ``[x0, X_guess[1:]]`` under ``U`` (the sequential part, six operations a stage).

        Nothing here depends on ``W_out``, so it can run before an RLS update that needs the
        coming measurement; :meth:`finish_linearization` then applies the readout as it is by
        then (a few batched products). Needs ``shooting="multiple"`` and a guess ``X_guess``.
        """
        _check_xu(self, x0, U)
        if self.shooting != "multiple" or X_guess is None:
            raise MPCConfigError("prepare_linearization needs shooting='multiple' and a guess X_guess; "
                                 f"got shooting={self.shooting!r}, X_guess {'None' if X_guess is None else 'given'}")
        if X_guess.shape != (U.shape[0] + 1, self.n_x):
            raise MPCShapeError(f"X_guess must be ({U.shape[0] + 1}, {self.n_x}) for U {tuple(U.shape)}, "
                                f"got {tuple(X_guess.shape)}")
        with torch.no_grad():
            X = torch.cat([x0[None], X_guess[1:].to(x0.dtype)])
            return self._reservoir_along(X, U, self._input_part())

    def finish_linearization(self, p: PreparedStages) -> Linearization:
        """The stages' readouts, Jacobians and offsets from ``p`` with the readout as it is now."""
        if self.jacobians == "analytic":
            with torch.no_grad():
                return self._finish_analytic(p)
        f = self._with_readout(p.f)
        return affine_stages(p.X, p.U, *stage_jacobians(self.context_stage(f), p.X[:-1], p.U, p.ctx))

    def _finish_analytic(self, p: PreparedStages) -> Linearization:
        r"""The closed form of :meth:`analytic_jacobians` on prepared stages, with the readout
        ``W_out = [b_o, G, W_z]`` as it is now: the raw readouts are ``Phi W_out^T``, their
        Jacobians ``W_z S B_z + H_k GW`` with ``GW[r, (i, j)] = a G[i, r] W_xu[r, j]`` (one
        matmul over the stages), then the guard, ``B_n``, the nominal part and the offsets
        ``c_k = f_k - J_k [x_k; u_k]``: about fifteen operations, none over ``(N, N_r)``
        but the two matmuls."""
        esn, nx, nr = self.esn, self.n_x, self.esn.reservoir_size
        w = esn.w_out
        d = p.Phi @ w.T                                                    # raw readouts (N, n_d)
        D = w[:, 1 + nr:] @ p.SBz if esn.input_to_readout else 0.0        # (n_d, n_xu): W_z S B_z
        b = self.residual_bound
        h = d if b is None else torch.tanh(d / b)
        J = self._closed_form(p.f.M, D, w[:, 1:1 + nr], p.WTa, p.H, h)    # (N, n_x, n_x + n_u)
        fx = torch.addmm(p.fx_nom, d if b is None else h * b, self.B_n.T)  # f(x_k, u_k) (N, n_x)
        c = torch.baddbmm(fx[:, :, None], J, p.xu[:, :, None], alpha=-1).squeeze(-1)
        return Linearization(p.X, p.U, J[..., :nx], J[..., nx:], c)

    def context_stage(self, f: _Fused):
        """The stage function ``(x, u, ctx) -> x_next`` on the folded matrices ``f``, with ``ctx``
        the ``[s_k, W s_k]`` of :meth:`rollout` (what :func:`stage_jacobians` differentiates)."""
        def stage(x, u, c):
            s, recur = c.chunk(2, dim=-1)
            return self._fused_stage(f, torch.cat([x, u], dim=-1), s, recur)
        return stage

    def analytic_jacobians(self, f: _Fused, acts: torch.Tensor, guarded: torch.Tensor):
        r"""``A_k, B_k`` of the fused stage in closed form, the reservoir state ``s_k`` held fixed.

        With ``t_k = f(pre_k)`` (``acts (N, N_r)``) and ``h_k`` the guard's
        ``tanh(d_raw / b)`` (``guarded (N, n_d)``; ``d_raw`` itself without a
        guard), the chain rule through :meth:`fused`'s equations gives

            d x_next / d xu = M + B_n diag(g'_k) (D + a G diag(f'(pre_k)) W_xu),
            g'_k = 1 - h_k^2 (guard) or 1,

        and ``G diag(v) W_xu`` for all stages is one matmul ``v (N, N_r)`` by
        ``GW (N_r, n_d (n_x + n_u))``, ``GW[r, (i, j)] = a G[i, r] W_xu[r, j]``.

        Shapes: -> ``A (N, n_x, n_x)``, ``B (N, n_x, n_u)``.
        """
        WTa = (f.W_xu.T * self.esn.leak_rate).contiguous()
        J = self._closed_form(f.M, f.D, f.G, WTa, ACTIVATION_SLOPES[self.esn.activation](acts), guarded)
        return J[..., :self.n_x], J[..., self.n_x:]

    def _closed_form(self, M, D, G, WTa, slopes, guarded) -> torch.Tensor:
        """``J_k = M + B_n diag(g'_k) (D + G diag(slopes_k) W_xu a)`` ``(N, n_x, n_x + n_u)``
        (see :meth:`analytic_jacobians`), with ``WTa = a W_xu^T (n_xu, N_r)``: the reservoir
        part of all stages is one matmul of ``slopes (N, N_r)`` with
        ``GW[(i, j), r] = a G[i, r] W_xu[r, j]``."""
        nr, nxu = WTa.shape[1], WTa.shape[0]
        GWT = (G[:, None, :] * WTa[None]).view(-1, nr)                    # (n_d n_xu, N_r)
        inner = (slopes @ GWT.T).view(slopes.shape[0], -1, nxu) + D        # (N, n_d, n_xu)
        if self.residual_bound is not None:
            inner = inner * (1 - guarded * guarded)[:, :, None]
        return torch.matmul(self.B_n, inner).add_(M)

    def _reservoir_along(self, X: torch.Tensor, U: torch.Tensor, f: _Fused) -> PreparedStages:
        """The reservoir driven from the live state by ``z_k = B_z [x_k; u_k]`` at given points
        ``X (N+1, n_x)`` (only ``X[:-1]`` used), ``U (N, n_u)``: the input terms of all stages in
        one matmul before the loop, then six operations a stage, in place in few buffers (what
        is left in cache matters to the QP solve that follows).

        Autograd Jacobians get the contexts ``[s_k, W s_k]`` that :func:`stage_jacobians` takes;
        analytic ones the features ``[1; s_k+1; z~_k]`` of every stage and the slopes
        ``f'(pre_k)``, written straight into their own buffers (see :meth:`_finish_analytic`).
        """
        N, nr, esn = U.shape[0], self.esn.reservoir_size, self.esn
        analytic = self.jacobians == "analytic"
        xu = torch.cat([X[:-1], U], dim=1)                                 # (N, nx+nu)
        acts = torch.addmm(f.b_pre, xu, f.W_xu.T)                          # input terms, then f(pre) (N, N_r)
        scratch = X.new_empty(nr)
        ctx = Phi = None
        if analytic:
            Phi = X.new_empty(N, esn.n_features)                          # [1; s_k+1; z~_k] per stage
            Phi[:, 0] = 1.0
            if esn.input_to_readout:
                Phi[:, 1 + nr:] = esn.normalise(xu @ self.B_z.T)
            nexts, recurs = Phi[:, 1:1 + nr].unbind(0), (scratch,) * N
        else:
            ctx = X.new_empty(N, 2 * nr)                                   # [s_k, W s_k]
            ctx[0, :nr] = self.state
            nexts, recurs = ctx[1:, :nr].unbind(0) + (scratch,), ctx[:, nr:].unbind(0)
        states = (self.state,) + nexts[:-1]
        recurrent = esn.recurrent_kernel(scratch)
        act, tanh, a = ACTIVATIONS[esn.activation], esn.activation == "tanh", esn.leak_rate
        ts = acts.unbind(0)
        for k in range(N):
            recurrent(states[k], recurs[k])                                 # W s_k
            ts[k].add_(recurs[k])                                           # pre_k
            if tanh:
                ts[k].tanh_()
            else:
                ts[k].copy_(act(ts[k]))
            torch.lerp(states[k], ts[k], a, out=nexts[k])
        p = PreparedStages(X, U, xu, ctx, acts, f)
        if analytic:
            p.Phi = Phi
            p.H = acts.mul_(acts).neg_().add_(1) if tanh else ACTIVATION_SLOPES[esn.activation](acts)
            p.WTa = (f.W_xu.T * a).contiguous()
            p.SBz = self.B_z / esn.z_scale[:, None]
            p.fx_nom = torch.addmm(f.m0, xu, f.M.T)
        return p

    def rollout(self, x0, U, f: _Fused | None = None):
        """``X (N+1, n_x)`` and contexts ``[s_k, W s_k]`` ``(N, 2 N_r)`` (kept so that the
        batched Jacobian pass need not recompute the recurrent product)."""
        f = self.fused() if f is None else f
        if not (torch.is_grad_enabled() and (x0.requires_grad or U.requires_grad or f.G.requires_grad)):
            return self._rollout_in_place(x0, U, f)[:2]
        act, a = ACTIVATIONS[self.esn.activation], self.esn.leak_rate
        xs, ctx, s = [x0], [], self.state
        for k in range(U.shape[0]):
            xu = torch.cat([xs[-1], U[k]])                                 # (nx+nu,)
            recur = self.esn.recurrent(s)                                  # (N_r,)
            ctx.append(torch.cat([s, recur]))
            s = torch.lerp(s, act(torch.addmv(f.b_pre, f.W_xu, xu).add_(recur)), a)
            d = self.guard(torch.addmv(torch.addmv(f.d0, f.D, xu), f.G, s))
            xs.append(torch.addmv(torch.addmv(f.m0, f.M, xu), self.B_n, d))
        return torch.stack(xs), torch.stack(ctx)

    def _rollout_in_place(self, x0, U, f: _Fused):
        """:meth:`rollout` without autograd, in ten operations a stage, each writing into a buffer.

        Per-call overhead, not flops, bounds this loop (about 9 us an operation
        here), so everything that does not depend on the stage's state is done
        before it: the input terms of all stages in one matmul, the guard's
        ``1 / b`` folded into the readout rows and its ``b`` into ``B_n``. With
        ``x`` the state part and ``u`` the input part of each matrix:

            lin_k  = [W_x; D_x / b; M_x] x_k + [b_pre + W_u u_k; (d0 + D_u u_k) / b; m0 + M_u u_k]
            s_k+1  = lerp(s_k, f(lin_k^r + W s_k), a)
            x_k+1  = lin_k^x + (B_n diag(b)) tanh(lin_k^d + (G / b) s_k+1)

        The same model as :meth:`stage`, up to rounding. Returns ``X``, ``ctx`` and, for
        :meth:`analytic_jacobians`, the activations ``f(lin_k^r + W s_k)`` ``(N, N_r)``
        and the guard outputs ``tanh(.)`` (the raw readout without a guard) ``(N, n_d)``.
        """
        N, nx, nr, nd = U.shape[0], self.n_x, self.esn.reservoir_size, self.esn.output_size
        b = self.residual_bound
        D, d0, G, B_n = f.D, f.d0, f.G, self.B_n
        if b is not None:
            D, d0, G, B_n = D / b[:, None], d0 / b, G / b[:, None], B_n * b
        Wx = torch.cat([f.W_xu[:, :nx], D[:, :nx], f.M[:, :nx]])            # (N_r + n_d + n_x, n_x)
        Wu = torch.cat([f.W_xu[:, nx:], D[:, nx:], f.M[:, nx:]])            # (N_r + n_d + n_x, n_u)
        offsets = torch.addmm(torch.cat([f.b_pre, d0, f.m0]), U, Wu.T)     # (N, N_r + n_d + n_x)
        X = x0.new_empty(N + 1, nx)
        X[0] = x0
        ctx = x0.new_empty(N, 2 * nr)                                       # [s_k, W s_k]
        recurrent = self.esn.recurrent_kernel(x0.new_empty(nr))            # W s into a buffer
        acts, guarded = x0.new_empty(N, nr), x0.new_empty(N, nd)
        lin, pre, last = (x0.new_empty(n) for n in (nr + nd + nx, nr, nr))
        lin_r, lin_d, lin_x = lin[:nr], lin[nr:nr + nd], lin[nr + nd:]
        act, tanh, a = ACTIVATIONS[self.esn.activation], self.esn.activation == "tanh", self.esn.leak_rate
        if N:
            ctx[0, :nr] = self.state
        # Views made in a few C calls (unbind), not ~6 Python indexings a stage.
        states, recurs = ctx[:, :nr].unbind(0), ctx[:, nr:].unbind(0)
        xs, offs, ts, ds = X.unbind(0), offsets.unbind(0), acts.unbind(0), guarded.unbind(0)
        nexts = states[1:] + (last,)
        for k in range(N):
            s_k, t_k, d = states[k], ts[k], ds[k]
            torch.addmv(offs[k], Wx, xs[k], out=lin)
            recurrent(s_k, recurs[k])                                       # W s_k
            torch.add(lin_r, recurs[k], out=pre)
            if tanh:
                torch.tanh(pre, out=t_k)
            else:
                t_k.copy_(act(pre))
            torch.lerp(s_k, t_k, a, out=nexts[k])
            torch.addmv(lin_d, G, nexts[k], out=d)
            if b is not None:
                d.tanh_()
            torch.addmv(lin_x, B_n, d, out=xs[k + 1])
        return X, ctx, acts, guarded

    def target(self, x, u, x_next) -> torch.Tensor:
        """What the ESN should output: ``pinv(B_n) (x_next - f_nom(x, u))``."""
        return (x_next - self.nominal.stage(x, u)) @ self.B_n_pinv.T

    def observe(self, x, u, x_next):
        """Advance the live reservoir state with the real ``z``; return ``(phi, target)`` for RLS.

        Non-finite ``x``, ``u`` or ``x_next``: the state is held and ``None`` returned.
        """
        if not (bool(torch.isfinite(x).all()) and bool(torch.isfinite(u).all())
                and bool(torch.isfinite(x_next).all())):
            self.stats["skipped_observations"] += 1
            return None
        z = self.z(x, u)
        self.state = self.esn.step(z, self.state)
        return self.esn.features(self.state, z), self.target(x, u, x_next)
