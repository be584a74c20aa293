"""The reservoir loop of an ESN, in place into given buffers (:class:`ReservoirLoop`, a part of
:class:`~esn_torch.ESN`): the compiled loop of :mod:`esn_torch.kernels` on the CPU, torch's elsewhere."""
from __future__ import annotations

from collections.abc import Callable

import torch

from . import kernels


class ReservoirLoop:
    """``drive`` and ``cell`` for a network with ``cols``, ``vals``, ``act``, ``leak`` (and ``_leak_rates``,
    its float64 array for the compiled loops) and
    ``reservoir_size`` (see :class:`~esn_torch.ESN`)."""

    def recurrent_kernel(self, like: torch.Tensor) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
        """``kernel(state, out)``: ``W state`` into ``out``, for states shaped like ``like (..., N_r)``.

        The arithmetic of :meth:`recurrent` with the index views and the scratch
        made once here, so that a call allocates nothing and costs three torch
        operations (in the loops the per-call overhead, not the flops, is the cost).
        """
        cols, vals = self.cols.flatten(), self.vals
        work = like.new_empty(*like.shape[:-1], cols.numel())
        w3 = work.view(*like.shape[:-1], *self.cols.shape)                   # (..., d, N_r)
        dim = like.dim() - 1

        def kernel(state: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
            torch.index_select(state, dim, cols, out=work)
            w3.mul_(vals)
            return torch.sum(w3, dim, out=out)

        return kernel

    def cell(self, like: torch.Tensor):
        """The update of :meth:`~esn_torch.ESN.update` in place, for states shaped like ``like (..., N_r)``:

            ``cell(s, inp, act, out, recur=None)``:  ``recur <- W s``,
            ``act <- f(inp + recur)``, ``out <- lerp(s, act, a)``

        ``act`` may be ``inp`` itself (its input terms are then replaced by the
        activations), ``recur`` a buffer that keeps ``W s`` (else a scratch), and
        ``out`` must not be ``s``. No autograd; nothing is allocated per call. A single
        state on the CPU takes the whole step in one compiled call (:func:`esn_torch.kernels.cell`).
        """
        f_, a = self.act.f_, self.leak
        if like.dim() == 1 and self._compiled(like):
            cols, vals, code = self.cols.numpy(), self.vals.numpy(), kernels.CODES[self.act.name]
            rates = self._leak_rates

            def compiled(s, inp, act, out, recur=None):
                kernels.cell(cols, vals, s, inp, rates, code, act, out, recur)

            return compiled
        recurrent = self.recurrent_kernel(like)                               # the torch loop's buffers
        scratch = torch.empty_like(like)

        def cell(s, inp, act, out, recur=None):
            r = scratch if recur is None else recur
            recurrent(s, r)                                                   # W s
            if act is inp:
                act.add_(r)
            else:
                torch.add(inp, r, out=act)
            f_(act)                                                           # f(pre)
            torch.lerp(s, act, a, out=out)

        return cell

    def _compiled(self, like: torch.Tensor) -> bool:
        """Whether the compiled loops of :mod:`esn_torch.kernels` serve states like ``like``."""
        return (self.reservoir_size > 0 and like.dtype == self.vals.dtype and self.vals.device.type == "cpu"
                and kernels.usable(like, self.act.name))

    @torch.no_grad()
    def drive(self, inp: torch.Tensor, state: torch.Tensor, out: torch.Tensor | None = None, *,
              acts: torch.Tensor | None = None, recurs: torch.Tensor | None = None,
              feedback: Callable[[int, torch.Tensor], None] | None = None) -> torch.Tensor:
        """The reservoir driven by input terms: ``s_{k+1} = lerp(s_k, f(W s_k + inp[k]), a)``, in place.

        Args:
            inp: ``(T, ..., N_r)`` input terms ``i(z_k)`` (read, and overwritten by the
                activations when ``acts`` is ``inp``).
            state: ``(..., N_r)`` the start ``s_0``.
            out: ``(T, ..., N_r)`` for ``s_1 .. s_T`` (default: a new tensor); may be a strided view.
            acts: ``(T, ..., N_r)`` to keep the activations ``f(pre_k)``, or ``inp`` to keep them there.
            recurs: ``(T, ..., N_r)`` to keep ``W s_k``.
            feedback: ``feedback(k, s_{k+1})``, called after step ``k``; it may write into
                ``inp[k+1]`` (a closed-loop rollout, where the next input depends on the state).

        Returns ``out``. Every loop over the reservoir runs through here.
        """
        T = inp.shape[0]
        out = inp.new_empty(T, *state.shape) if out is None else out
        if T == 0:
            return out
        if feedback is None and state.dim() in (1, 2) and self._compiled(state):   # one compiled call
            as3 = (lambda t: t.detach().unsqueeze(1)) if state.dim() == 1 else (lambda t: t.detach())
            kernels.drive(self.cols.numpy(), self.vals.numpy(), as3(state[None])[0], as3(inp), self._leak_rates,
                          self.act.name, as3(out), None if acts is None else as3(acts),
                          None if recurs is None else as3(recurs))
            return out
        cell = self.cell(state)
        scratch = torch.empty_like(state) if acts is None else None
        ins, outs = inp.unbind(0), out.unbind(0)                           # views from two C calls
        act_k = (scratch,) * T if acts is None else ins if acts is inp else acts.unbind(0)
        rec_k = (None,) * T if recurs is None else recurs.unbind(0)
        prev = state
        for k in range(T):
            cell(prev, ins[k], act_k[k], outs[k], rec_k[k])
            if feedback is not None:
                feedback(k, outs[k])
            prev = outs[k]
        return out
