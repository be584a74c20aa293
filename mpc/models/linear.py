"""Affine models ``x_next = A x + B u + c``, and the nominal model a practitioner derives at an operating point."""
from __future__ import annotations

from collections.abc import Callable

import numpy as np
import scipy.linalg
import torch

from esn_torch.validate import Mode

from ..errors import ConfigError, NonFiniteError, ShapeError
from .base import DynamicsModel, Linearization, check_xu, undifferentiated

#: How :func:`linearize_at` discretises a continuous-time linearisation over ``dt``.


class Discretisation(Mode):
    """How :func:`linearize_at` discretises: exactly (the matrix exponential, the input held) or
    by one forward-Euler step."""

    EXACT = "exact"
    EULER = "euler"


DISCRETISATIONS = Discretisation.names()


class LinearModel(DynamicsModel):
    """``x_next = A x + B u + c``, with ``A (n_x, n_x)``, ``B (n_x, n_u)`` and offset ``c (n_x,)``.

    The offset (default 0) makes it affine: a linearisation about an
    operating point, ``f(x̄, ū) + A (x - x̄) + B (u - ū)``, has one.
    """

    def __init__(self, A: torch.Tensor, B: torch.Tensor, c: torch.Tensor | None = None) -> None:
        for name, t in (("A", A), ("B", B), ("c", c)):
            if t is not None and not isinstance(t, torch.Tensor):
                raise ShapeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
        if A.dim() != 2 or A.shape[0] != A.shape[1] or B.dim() != 2 or B.shape[0] != A.shape[0]:
            raise ShapeError(f"A must be (n_x, n_x) and B (n_x, n_u), got {tuple(A.shape)}, {tuple(B.shape)}")
        c = A.new_zeros(A.shape[0]) if c is None else c
        if c.shape != (A.shape[0],):
            raise ShapeError(f"c must be ({A.shape[0]},), got {tuple(c.shape)}")
        for name, t in (("A", A), ("B", B), ("c", c)):
            if not t.is_floating_point() or t.dtype != A.dtype:
                raise ShapeError(f"A, B and c must share one floating dtype, got {A.dtype}, {B.dtype}, {c.dtype}")
            if not bool(torch.isfinite(t).all()):
                raise NonFiniteError(f"{name} holds non-finite values")
        self.A, self.B, self.c = A, B, c
        self.n_x, self.n_u = B.shape

    def stage(self, x, u, ctx=None):
        try:
            return x @ self.A.T + u @ self.B.T + self.c
        except (RuntimeError, TypeError):                                   # said in the model's terms, off the
            raise ShapeError(self._bad_stage(x, u)) from None              # hot path (it costs nothing there)

    def _bad_stage(self, x, u) -> str:
        """What of ``stage(x, u)``'s arguments does not fit this model."""
        def what(t):
            if not isinstance(t, torch.Tensor):
                return f"a {type(t).__name__}"
            return f"{t.dtype} of shape {tuple(t.shape)}"
        return (f"LinearModel.stage takes tensors x (..., {self.n_x}) and u (..., {self.n_u}) of the model's dtype "
                f"{self.A.dtype}, got x {what(x)} and u {what(u)}")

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
        check_xu(self, x0, U)
        X, _ = self.rollout(x0, U)
        N = U.shape[0]
        return Linearization(X, U, self.A.expand(N, -1, -1), self.B.expand(N, -1, -1), self.c.expand(N, -1))


def linearize_at(f: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], x_op, u_op, *,
                 dt: float | None = None, method: str = "exact") -> LinearModel:
    r"""The affine nominal model of ``f`` at the operating point ``(x_op, u_op)``.

    ``f(x (n_x,), u (n_u,))`` is written in torch, and its Jacobians come from autograd:

    - with ``dt`` (continuous time, ``x' = f(x, u)``): ``x' ~= f0 + A_c (x - x_op) + B_c (u - u_op)``,
      discretised over ``dt`` with the input held, either exactly (``method="exact"``: the
      matrix exponential of ``[[A_c, B_c, e], [0, 0, 0]] dt`` with ``e = f0 - A_c x_op - B_c u_op``,
      which gives ``A = exp(A_c dt)``, ``B = int_0^dt exp(A_c t) dt B_c`` and ``c`` likewise) or by
      forward Euler (``"euler"``: ``A = I + A_c dt``, ``B = B_c dt``, ``c = e dt``);
    - without ``dt`` (``f`` is already a discrete step ``x_next = f(x, u)``, such as a
      model's ``stage``): ``A = df/dx``, ``B = df/du``, ``c = f0 - A x_op - B u_op``.

    Returns a float64 :class:`LinearModel`.
    """
    method = Discretisation.parse("method", method)
    x0 = torch.as_tensor(np.asarray(x_op, dtype=float), dtype=torch.float64)
    u0 = torch.as_tensor(np.asarray(u_op, dtype=float), dtype=torch.float64)
    if x0.dim() != 1 or u0.dim() != 1:
        raise ShapeError(f"x_op and u_op must be vectors, got shapes {tuple(x0.shape)} and {tuple(u0.shape)}")
    if not (bool(torch.isfinite(x0).all()) and bool(torch.isfinite(u0).all())):
        raise NonFiniteError("x_op and u_op must be finite")
    try:
        f0 = f(x0, u0)
    except (IndexError, RuntimeError, ValueError) as err:                  # the wrong number of states or inputs
        raise ShapeError(f"f(x_op, u_op) failed with x_op of {x0.shape[0]} states and u_op of {u0.shape[0]} "
                         f"inputs (do they match f?): {type(err).__name__}: {err}") from err
    if not isinstance(f0, torch.Tensor):
        raise ShapeError(f"f(x, u) must return a torch tensor (written in torch, so autograd gives its Jacobians), "
                         f"got {type(f0).__name__}")
    f0 = f0.detach()
    if f0.shape != x0.shape:
        raise ShapeError(f"f(x_op, u_op) must have the shape of x_op {tuple(x0.shape)}, got {tuple(f0.shape)}")
    Ac, Bc = torch.autograd.functional.jacobian(f, (x0, u0))
    gaps = undifferentiated(f, x0, u0, (Ac, Bc))
    if gaps:
        kind, i, fd = gaps[0]
        raise ConfigError(f"f does not pass gradients in {'x_op' if kind == 'x' else 'u_op'}[{i}]: autograd gives it "
                          f"no effect where a finite difference gives {fd:.3g}; write f in torch (no numpy, no "
                          ".detach()), since its Jacobians come from autograd")
    e = f0 - Ac @ x0 - Bc @ u0
    if dt is None:
        return LinearModel(Ac, Bc, e)
    if not (isinstance(dt, (int, float)) and np.isfinite(dt) and dt > 0):
        raise ConfigError(f"dt must be a finite number > 0, got {dt!r}", field="dt")
    n, m = Bc.shape
    if method == Discretisation.EULER:
        return LinearModel(torch.eye(n, dtype=torch.float64) + dt * Ac, dt * Bc, dt * e)
    big = np.zeros((n + m + 1, n + m + 1))
    big[:n, :n], big[:n, n:n + m], big[:n, n + m] = Ac.numpy(), Bc.numpy(), e.numpy()
    ex = torch.as_tensor(scipy.linalg.expm(big * dt))
    return LinearModel(ex[:n, :n].contiguous(), ex[:n, n:n + m].contiguous(), ex[:n, n + m].contiguous())
