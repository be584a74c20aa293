"""The dynamics-model protocol and the generic linearisation along a horizon.

A model exposes a *stage function* ``stage(x, u, ctx) -> x_next`` on batched
tensors ``x (..., n_x)``, ``u (..., n_u)``; ``ctx`` is per-stage context that
the model carries along a predicted trajectory (the reservoir state of the
compensated model), ``None`` for memoryless models.

``linearize(x0, U)`` rolls the model out from ``x0`` under ``U (N, n_u)`` and
returns, for every stage ``k``, the affine model

    x_{k+1} ~= A_k x_k + B_k u_k + c_k,   c_k = f(x̄_k, ū_k) - A_k x̄_k - B_k ū_k,

all ``N`` Jacobians from one batched autograd pass (:func:`stage_jacobians`).

A model that learns takes the real transitions: :meth:`DynamicsModel.expect` once
the input is applied (what needs no measurement), :meth:`DynamicsModel.observe`
once the next state is measured; the closed loop calls both for every model.
"""
from __future__ import annotations

import numbers
from dataclasses import dataclass

import torch

from ..errors import ConfigError, ShapeError


@dataclass
class Linearization:
    """Affine stage models along a rolled-out trajectory,

        x_{k+1} ~= A_k x_k + B_k u_k + c_k [+ sum_{j<k} H_{k,j} [x_j; u_j]],

    the last term only for a model with memory linearised through it (``H`` is ``None``
    otherwise: each stage depends on its own ``x_k, u_k`` alone).

    Shapes: ``x (N+1, n_x)``, ``u (N, n_u)``, ``A (N, n_x, n_x)``,
    ``B (N, n_x, n_u)``, ``c (N, n_x)``, ``H (N, n_x, N (n_x + n_u))`` (stage ``k``'s row block;
    columns ``j (n_x + n_u) .. (j + 1)(n_x + n_u)`` hold ``H_{k,j}``, zero for ``j >= k``).

    ``finite``: true where whoever made it has checked that ``A``, ``B`` and ``c`` are finite
    float64 CPU tensors without ``H`` (the compiled finishing does, in its own pass), so the
    controller need not check again; false (the default) makes it check.
    """

    x: torch.Tensor
    u: torch.Tensor
    A: torch.Tensor
    B: torch.Tensor
    c: torch.Tensor
    H: torch.Tensor | None = None
    finite: bool = False


def checked_stage(model: DynamicsModel, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """``model.stage(x, u)`` for a model whose code may be a user's (the plant): its result must be
    the next state, a tensor shaped like ``x``, or a :class:`~mpc.errors.ShapeError` names the model."""
    out = model.stage(x, u)
    if not isinstance(out, torch.Tensor) or out.shape != x.shape or out.dtype != x.dtype:
        got = (f"shape {tuple(out.shape)}, {out.dtype}" if isinstance(out, torch.Tensor) else type(out).__name__)
        raise ShapeError(f"{type(model).__name__}.stage(x, u) must return the next state, a tensor of shape "
                         f"{tuple(x.shape)} and dtype {x.dtype} (that of x), got {got}")
    return out


def check_differentiable(model: DynamicsModel, x: torch.Tensor, u: torch.Tensor) -> None:
    """That autograd can differentiate ``model.stage`` at ``x (n_x,)``, ``u (n_u,)``: a step through
    numpy or ``math`` (``x.numpy()``, ``float(x)``) breaks the graph, and the linearisation of a
    model (an oracle on a plant of a user's own) is by autograd; this names it."""
    xg, ug = x.detach().clone().requires_grad_(True), u.detach().clone().requires_grad_(True)
    why = None
    with torch.enable_grad():
        try:
            out = model.stage(xg, ug)
        except (RuntimeError, TypeError) as err:
            why = f"it raised {type(err).__name__}: {str(err).splitlines()[0].rstrip('.') if str(err) else ''}"
        else:
            if isinstance(out, torch.Tensor) and not out.requires_grad:
                why = "its result does not depend on x or u in autograd's graph"
    if why is not None:
        raise ShapeError(f"{type(model).__name__}.stage(x, u) must be written in torch, so that autograd gives the "
                         f"Jacobians its linearisation needs (as the oracle's MPC linearises the plant), but on inputs "
                         f"that require grad {why}; write the step in torch operations (no .numpy(), float() or math)")


def check_batched(model: DynamicsModel, x: torch.Tensor, u: torch.Tensor, what: str) -> None:
    """That ``model.stage`` steps a batch of states ``(..., n_x)`` as it steps each alone: two states
    near ``x (n_x,)`` (``u (n_u,)`` for both) stepped together must give ``(2, n_x)``, each row the
    single step's. A step that indexes the first axis (``x[0]`` for ``x[..., 0]``) passes a single
    step and fails later, where the library steps whole records at once; this names it first."""
    sign = torch.ones_like(x)
    sign[1::2] = -1.0
    X = torch.stack([x, x + 1e-3 * (1.0 + x.abs()) * sign])
    U = torch.stack([u, u])
    singles = [model.stage(X[i], U[i]) for i in range(2)]
    fix = (f"{what} must step a batch of states (..., {x.shape[0]}) -> (..., {x.shape[0]}), indexing the last axis "
           "(x[..., i], u[..., j], torch.stack(..., dim=-1))")
    try:
        out = model.stage(X, U)
    except (RuntimeError, IndexError, ValueError) as err:
        raise ShapeError(f"{fix}; on a batch of 2 states it raised {type(err).__name__}: "
                         f"{str(err).splitlines()[0] if str(err) else ''}") from None
    if not isinstance(out, torch.Tensor) or out.shape != X.shape:
        got = f"shape {tuple(out.shape)}" if isinstance(out, torch.Tensor) else type(out).__name__
        raise ShapeError(f"{fix}; on a batch of 2 states it gave {got}, not {tuple(X.shape)}")
    for i, single in enumerate(singles):
        if not bool(torch.isfinite(single).all()):                         # nothing to compare (a step that
            continue                                                        # overflows: the caller names it)
        scale = 1e-9 * (1.0 + float(single.abs().max()))
        if not torch.allclose(out[i], single, rtol=1e-6, atol=scale):
            raise ShapeError(f"{fix}; on a batch of 2 states its row {i} is {out[i].tolist()}, but stepped "
                             f"alone that state gives {single.tolist()}")


def undifferentiated(f, x: torch.Tensor, u: torch.Tensor, jacobians=None) -> list[tuple[str, int, float]]:
    """The columns of ``d f(x, u) / d [x; u]`` that autograd gives as exactly zero where ``f`` does
    change with that variable: both one-sided finite differences (step ``1e-6 (1 + |v|)``) nonzero,
    of one sign and within a factor of two of each other, so a kink or a flat stretch is not one.
    Such a column is what a numpy call or a ``.detach()`` inside ``f`` gives: MPC linearises by
    autograd and would plan as if that variable did nothing. Returns ``[("x" | "u", index, the
    finite difference's largest entry), ...]``; ``x (n_x,)``, ``u (n_u,)`` float64; ``jacobians``: the
    autograd Jacobians ``(d f / d x, d f / d u)`` where the caller has them already."""
    Jx, Ju = torch.autograd.functional.jacobian(f, (x, u)) if jacobians is None else jacobians
    gaps = []
    with torch.no_grad():
        f0 = f(x, u)
        scale = 1.0 + float(f0.abs().max())
        for kind, v, J in (("x", x, Jx), ("u", u, Ju)):
            for i in range(v.shape[0]):
                if bool(J[:, i].any()):
                    continue
                h = 1e-6 * (1.0 + abs(float(v[i])))
                e = torch.zeros_like(v)
                e[i] = h
                args = (lambda d: (x + d, u)) if kind == "x" else (lambda d: (x, u + d))
                up, down = (f(*args(e)) - f0) / h, (f0 - f(*args(-e))) / h
                k = int(torch.argmax(up.abs()))
                a, b = float(up[k]), float(down[k])
                if abs(a) > 1e-7 * scale and a * b > 0 and 0.5 <= a / b <= 2.0:
                    gaps.append((kind, i, (a + b) / 2))
    return gaps


def check_xu(model: DynamicsModel, x: torch.Tensor, u: torch.Tensor) -> None:
    if x.shape[-1] != model.n_x or u.shape[-1] != model.n_u:
        raise ShapeError(
            f"{type(model).__name__} expects x (..., {model.n_x}) and u (..., {model.n_u}), "
            f"got {tuple(x.shape)} and {tuple(u.shape)}"
        )


class DynamicsModel:
    """Base class of dynamics models: subclasses define ``n_x``, ``n_u`` and ``stage``.

    Shape:
        ``stage(x (..., n_x), u (..., n_u), ctx)`` -> ``x_next (..., n_x)``;
        ``linearize(x0 (n_x,), U (N, n_u), X_guess (N+1, n_x) | None)`` -> :class:`Linearization`.
    """

    n_x: int
    n_u: int

    #: A memoryless model can be linearised at a guessed state trajectory
    #: (multiple shooting: no sequential rollout); one with context cannot.
    memoryless = True

    #: :func:`stage_jacobians` in one reverse pass over a repeated batch (see there): right
    #: for plants integrated in many small steps; models with costly forwards set it False.
    one_pass_jacobians = True

    #: Whether :meth:`prepare_linearization` can work before the measurement (see there).
    preparable = True

    #: Whether :meth:`observe` changes the model (the closed loop then times it as an update).
    learns = False

    #: Whether the linearisation has memory terms ``H`` (see :class:`Linearization`).
    memory = False

    #: The weights ``tau (n_d,)`` a learned residual is planned with (:mod:`mpc.models.trust`);
    #: ``None`` for a model without one.
    trust_weights = None

    def stage(self, x: torch.Tensor, u: torch.Tensor, ctx=None) -> torch.Tensor:
        raise NotImplementedError

    def at_step(self, k: int) -> None:
        """The closed loop is at step ``k`` (called before each step of the plant, ``k = 0`` at the
        start of a run): a plant that changes over a run sets its parameters here."""

    def __call__(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """One step from the model's live context: ``(..., n_x), (..., n_u) -> (..., n_x)``."""
        check_xu(self, x, u)
        return self.stage(x, u, None)

    # The live context and learning: nothing for a memoryless model that does not learn.
    def reset(self, x0: torch.Tensor | None = None) -> None:
        """Reset the live context for a run that starts at ``x0``."""

    def expect(self, x: torch.Tensor, u: torch.Tensor) -> None:
        """The input ``u`` was applied at ``x``: advance the live context and do what of learning
        needs no measurement (before the next state is measured)."""

    def observe(self, x: torch.Tensor, u: torch.Tensor, x_next: torch.Tensor) -> None:
        """The transition ``x -> x_next`` under ``u`` was measured: learn from it (calls
        :meth:`expect` first unless that was done for this ``x, u``)."""

    def rollout(self, x0: torch.Tensor, U: torch.Tensor) -> tuple[torch.Tensor, object]:
        """States ``X (N+1, n_x)`` under ``U (N, n_u)`` and per-stage contexts (or ``None``)."""
        xs = [x0]
        for k in range(U.shape[0]):
            xs.append(self.stage(xs[-1], U[k], None))
        return torch.stack(xs), None

    def linearize(self, x0: torch.Tensor, U: torch.Tensor, X_guess: torch.Tensor | None = None) -> Linearization:
        """Linearise every stage in one batched Jacobian call.

        The points are the rollout from ``x0`` under ``U``, or, for a
        memoryless model given ``X_guess (N+1, n_x)``, ``[x0, X_guess[1:]]``
        (multiple shooting: the defects ``f(x̄_k, ū_k) - x̄_{k+1}`` go into
        ``c_k`` and the QP closes them).
        """
        check_xu(self, x0, U)
        try:
            if X_guess is not None and self.memoryless:
                X, ctx = torch.cat([x0[None], X_guess[1:].to(x0.dtype)]), None
            else:
                X, ctx = self.rollout(x0, U)
            return affine_stages(X, U, *self.stage_jacobians(X[:-1], U, ctx))
        except (IndexError, RuntimeError, TypeError, AttributeError) as err:   # a user's stage of the wrong shape
            with torch.no_grad():                                              # or type?
                checked_stage(self, x0, U[0])                              # names it, if so
                check_batched(self, x0, U[0], f"{type(self).__name__}.stage")
            if type(self).stage_jacobians is DynamicsModel.stage_jacobians:   # autograd's Jacobians
                try:
                    check_differentiable(self, x0, U[0])
                except ShapeError as named:
                    raise named from err
            raise

    def stage_jacobians(self, X: torch.Tensor, U: torch.Tensor, ctx) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``A (N, n_x, n_x)``, ``B (N, n_x, n_u)`` and ``f (N, n_x)`` of :meth:`stage` at ``X (N, n_x)``,
        ``U (N, n_u)``: by autograd (:func:`stage_jacobians`); a model with a cheaper exact form
        overrides this."""
        return stage_jacobians(self.stage, X, U, ctx, one_pass=self.one_pass_jacobians)

    def prepare_linearization(self, x0: torch.Tensor, U: torch.Tensor, X_guess: torch.Tensor | None):
        """The part of ``linearize(x0, U, X_guess)`` that nothing learned from the coming
        measurement changes, computed ahead of it; :meth:`finish_linearization` of the result
        is then the linearisation. A model that does not learn prepares all of it: its
        :class:`Linearization`."""
        return self.linearize(x0, U, X_guess)

    def finish_linearization(self, prepared) -> Linearization:
        """The :class:`Linearization` from what :meth:`prepare_linearization` returned."""
        return prepared


def affine_stages(X: torch.Tensor, U: torch.Tensor, A: torch.Tensor, B: torch.Tensor, fx: torch.Tensor,
                  H: torch.Tensor | None = None) -> Linearization:
    """The :class:`Linearization` with offsets ``c_k = f_k - A_k x̄_k - B_k ū_k [- sum_j H_{k,j} x̄u_j]``."""
    c = fx - torch.einsum("kij,kj->ki", A, X[:-1]) - torch.einsum("kij,kj->ki", B, U)
    if H is not None:
        c = c - H @ torch.cat([X[:-1], U], dim=1).reshape(-1)
    return Linearization(X, U, A, B, c, H)


def _repeat_ctx(ctx, n: int):
    if ctx is None:
        return None
    if isinstance(ctx, tuple):
        return tuple(c.repeat(n, 1) for c in ctx)
    return ctx.repeat(n, 1)


def stage_jacobians(stage, X: torch.Tensor, U: torch.Tensor, ctx, *, one_pass: bool = False):
    """``A_k = df/dx``, ``B_k = df/du`` and ``f`` at all ``N`` stages from one batched forward.

    ``stage`` acts on each leading index separately (the batching contract of
    a stage function), so the gradient of ``sum_k f_i(x_k, u_k)`` with
    respect to ``x_k`` is exactly row ``i`` of ``df/dx`` at stage ``k``: one
    forward over the ``(N, ...)`` batch and ``n_x`` reverse passes through it,
    instead of ``N`` separate Jacobians (``torch.func.jacrev`` of the same sum,
    ``vmap(jacrev)`` per stage and ``jacfwd`` are slower here).

    ``one_pass=True``: the forward runs over the batch repeated ``n_x`` times
    (copy ``i`` of every stage contributes output ``i`` to the sum), and a
    single reverse pass gives all rows. Cheaper where the stage is a long
    graph of small operations, such as an RK4 integrator; dearer where its
    forward is costly, such as the reservoir's ``(N, N_r)`` tensors.

    Shapes: ``X (N, n_x)``, ``U (N, n_u)`` -> ``A (N, n_x, n_x)``, ``B (N, n_x, n_u)``, ``f (N, n_x)``.
    """
    N, n = X.shape
    with torch.enable_grad():
        if one_pass:
            x = X.detach().repeat(n, 1).requires_grad_(True)                # (n_x N, nx): copy i, then stage k
            u = U.detach().repeat(n, 1).requires_grad_(True)
            y = stage(x, u, _repeat_ctx(ctx, n))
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


def rk4(derivative, x: torch.Tensor, u: torch.Tensor, dt: float, substeps: int) -> torch.Tensor:
    """``substeps`` (an int >= 1) classical RK4 steps of ``x' = derivative(x, u)`` over ``dt`` (``u`` held)."""
    if isinstance(substeps, bool) or not isinstance(substeps, numbers.Integral) or substeps < 1:
        raise ConfigError(f"rk4's substeps must be an int >= 1, got {substeps!r}", field="substeps")
    h = dt / substeps
    for _ in range(substeps):
        k1 = derivative(x, u)
        k2 = derivative(x + 0.5 * h * k1, u)
        k3 = derivative(x + 0.5 * h * k2, u)
        k4 = derivative(x + h * k3, u)
        x = x + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
    return x
