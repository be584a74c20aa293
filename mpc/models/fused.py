r"""The fused compensated stage as a :class:`torch.autograd.Function` with a closed-form backward.

On the folded matrices of :class:`~mpc.models.compensated.Folded` (``xu = [x; u]``; the
reservoir state ``s`` and its input-free pre-activation ``p = W s + b_pre`` given):

    pre    = p + W_xu xu                            t = f(pre)
    s'     = (1 - a) s + a t
    d_raw  = D xu + d0 + G s'                       h = tanh(d_raw / b)   (or d_raw without a guard)
    x_next = M xu + m0 + B_n (b h)                  (or B_n d_raw)

and, for an output cotangent ``y_bar``, the backward from the ``t`` and ``h`` the forward keeps:

    d_bar   = (y_bar B_n) * (1 - h^2)               (or y_bar B_n)
    s'_bar  = d_bar G
    pre_bar = s'_bar * a f'(pre)                    f'(pre) from t (the activation table's slope)
    xu_bar  = y_bar M + d_bar D + pre_bar W_xu,     s_bar = (1 - a) s'_bar,   p_bar = pre_bar

It is autograd (``torch.autograd.grad`` and ``gradcheck`` treat it as any torch function),
differentiable in ``xu``, ``s`` and ``p``; the folded matrices are constants of the stage.

**Kept activations.** A pass along the horizon has computed ``t`` and ``s'`` at these very
inputs already (:class:`~mpc.models.compensated.Stages` keeps them); given as ``kept = (t, s')``
(or ``(t, s', Q)`` with the products ``Q = a diag(f'(pre)) W_xu`` ``(..., N_r, n_xu)`` of the
backward too), the forward takes them instead of
recomputing the reservoir part, the ``(N, N_r)`` work, so that only the readout's small
products remain. They are trusted, not checked: pass them only
for the inputs they were computed at (tested to give the recomputed forward's values).
For ``xu_bar`` the products ``d_bar (D + G diag(a f') W_xu)`` are formed from the matrix in
parentheses, which is the same for every cotangent of one forward: it is computed once per
graph and kept, so the ``n_x`` backward passes of :func:`stage_jacobian` cost it once.
"""
from __future__ import annotations

import functools

import torch


class FusedStage(torch.autograd.Function):
    """``FusedStage.apply(xu (..., n_xu), s (..., N_r), p (..., N_r), f, B_n, bound, act, a, kept=None)``
    ``-> (..., n_x)``: ``f`` a :class:`~mpc.models.compensated.Folded` with its readout parts,
    ``bound`` ``(n_d,)`` or ``None``, ``act`` an :class:`esn_torch.activations.Activation`, ``a``
    the leak rate, ``kept`` ``(t, s')`` of a pass at these inputs or ``None``."""

    @staticmethod
    def forward(ctx, xu, s, p, f, B_n, bound, act, a, kept=None):
        if kept is None:
            t = act.f_(torch.matmul(xu, f.W_xu.T).add_(p))                 # f(pre)
            s_next = torch.lerp(s, t, a)
        else:
            t, s_next = kept[:2]
        d = torch.matmul(xu, f.D.T).add_(torch.matmul(s_next, f.G.T)).add_(f.d0)
        if bound is not None:
            h = torch.tanh(d.div_(bound))
            d = h * bound
        else:
            h = None
        ctx.save_for_backward(t, h, kept[2] if kept is not None and len(kept) > 2 else None)
        ctx.parts = (f, B_n, act, a, s.shape, p.shape)
        ctx.DGQ = None
        return torch.matmul(xu, f.M.T).add_(f.m0).add_(torch.matmul(d, B_n.T))

    @staticmethod
    def backward(ctx, y_bar):
        t, h, q = ctx.saved_tensors
        f, B_n, act, a, s_shape, p_shape = ctx.parts
        d_bar = torch.matmul(y_bar, B_n)
        if h is not None:
            d_bar = d_bar * (1 - h * h)
        xu_bar = s_bar = p_bar = None
        if ctx.needs_input_grad[0]:
            if ctx.DGQ is None:                                            # D + G diag(a f') W_xu (..., n_d, n_xu)
                if q is None:
                    nd, nxu = f.D.shape
                    GW = (f.G[:, None, :] * f.W_xu.T[None]).reshape(nd * nxu, -1)      # (n_d n_xu, N_r)
                    ctx.DGQ = torch.matmul(act.slope(t) * a, GW.T).unflatten(-1, (nd, nxu)).add_(f.D)
                else:
                    ctx.DGQ = torch.matmul(f.G, q).add_(f.D)
            xu_bar = torch.matmul(y_bar, f.M).add_(torch.matmul(d_bar[..., None, :], ctx.DGQ)[..., 0, :])
        if ctx.needs_input_grad[1] or ctx.needs_input_grad[2]:
            sn_bar = torch.matmul(d_bar, f.G)
            if ctx.needs_input_grad[1]:
                s_bar = (sn_bar * (1 - a)).sum_to_size(s_shape)
            if ctx.needs_input_grad[2]:
                p_bar = (sn_bar * act.slope(t) * a).sum_to_size(p_shape)
        return xu_bar, s_bar, p_bar, None, None, None, None, None, None


@functools.lru_cache(maxsize=32)
def _pick(n: int, N: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """The cotangent ``(n, N, n)`` that picks output ``i`` in copy ``i`` (read only, cached)."""
    return torch.eye(n, dtype=dtype, device=device)[:, None, :].expand(n, N, n)


def stage_jacobian(xu: torch.Tensor, s: torch.Tensor, p: torch.Tensor, f, B_n: torch.Tensor, bound, act,
                   a: float, kept=None) -> tuple[torch.Tensor, torch.Tensor]:
    r"""``J_k = d x_next / d xu_k`` ``(N, n_x, n_xu)`` and the outputs ``(N, n_x)`` at ``N`` stages
    ``xu (N, n_xu)``, ``s, p (N, N_r)``, by autograd through :class:`FusedStage` in one forward and one
    backward: the inputs as ``n_x`` copies (a broadcast view ``(n_x, N, n_xu)``), and the cotangent
    that picks output ``i`` of copy ``i``, so copy ``i`` of the gradient holds row ``i`` of every
    ``J_k`` (the stages are independent). With ``kept`` (see :class:`FusedStage`) the reservoir
    part is not repeated: it broadcasts over the copies, and only small products are."""
    n, N = B_n.shape[0], xu.shape[0]
    with torch.enable_grad():
        x = xu.detach().expand(n, *xu.shape).requires_grad_(True)          # a leaf view, no copy
        y = FusedStage.apply(x, s, p, f, B_n, bound, act, a, kept)          # (n_x, N, n_x)
        (g,) = torch.autograd.grad(y, x, grad_outputs=_pick(n, N, y.dtype, y.device))
    return g.transpose(0, 1), y[0].detach()
