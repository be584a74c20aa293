"""Online learning of a residual model's readout from measured transitions, shared by the residual models."""
from __future__ import annotations

import torch


class LearnsResidual:
    """``expect`` / ``observe`` for a model ``x_next = f_nom(x, u) + B_n d(...)`` whose readout ``w_out``
    a ``learner`` (an :class:`~esn_torch.RLS`, or ``None``) updates from measured transitions.

    A subclass sets ``nominal``, ``B_n_pinv``, ``learner`` and ``stats`` and defines
    :meth:`advance`, which takes the applied input into the live context and returns the
    features the readout sees for this transition. A non-finite measurement never reaches the
    live context or the learner: the context is held (``stats["held_states"]``) or the update
    skipped (``stats["skipped_observations"]``).
    """

    def advance(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    @property
    def learns(self) -> bool:
        return self.learner is not None

    def _readout(self) -> torch.Tensor:
        raise NotImplementedError

    def target(self, x, u, x_next) -> torch.Tensor:
        """What the residual should output: ``pinv(B_n) (x_next - f_nom(x, u))``."""
        return (x_next - self.nominal.stage(x, u)) @ self.B_n_pinv.T

    @torch.no_grad()
    def expect(self, x, u) -> None:
        """Take the applied input into the live context and prepare the learner's update with the
        features (no measurement needed). A non-finite ``x`` or ``u`` holds the context."""
        ok = bool(torch.isfinite(x).all()) and bool(torch.isfinite(u).all())
        self._expected = (x, u, ok, self.nominal.stage(x, u) if ok else None)   # f_nom(x, u), for the target
        if not ok:
            self.stats["held_states"] += 1
            return
        phi = self.advance(x, u)
        if self.learner is not None:
            self.learner.prepare(phi, self._readout())

    @torch.no_grad()
    def observe(self, x, u, x_next) -> None:
        """Complete the learner's update with the measured target (:meth:`expect` first, unless
        done for this ``x, u``). A transition with a non-finite part is not learned from."""
        e = self._expected
        if e is None or not (e[0] is x or torch.equal(e[0], x)) or not (e[1] is u or torch.equal(e[1], u)):
            self.expect(x, u)
        (_, _, ok, nominal_next), self._expected = self._expected, None
        y = (x_next - nominal_next) @ self.B_n_pinv.T if ok else None          # = self.target(x, u, x_next)
        if not ok or not bool(torch.isfinite(y).all()):
            self.stats["skipped_observations"] += 1
            if self.learner is not None and ok:
                self.learner.correct(self._readout(), y)                  # counted as skipped there, no change
            return
        if self.learner is not None:
            self.learner.correct(self._readout(), y)
