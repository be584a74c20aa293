"""Fitting an ESN's readout: sufficient statistics over sequences, ridge (fixed or cross-validated),
SGD, and the RLS that continues a ridge fit (:class:`ReadoutFitting`, a part of :class:`~esn_torch.ESN`)."""
from __future__ import annotations

from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor

import torch
from threadpoolctl import threadpool_limits
from torch import nn

from .errors import ConfigError, ShapeError
from .ridge import GramAccumulator, Statistics, fit_selected, regularised, ridge_solve
from .rls import RLS
from .validate import Mode, check_int, check_positive, check_tensor

#: Ridge penalties :meth:`ESN.fit_cv` chooses from by default: 1e-6 to 1e3, two per decade.
DEFAULT_RIDGES = tuple(10.0 ** (e / 2) for e in range(-12, 7))

#: :meth:`ESN.statistics` runs the reservoir in chunks of this many steps, adding each chunk's
#: Gram matrix in a worker thread while the next one runs.
STATISTICS_CHUNK = 1024

#: A chunk's Gram matrix is split between two threads from this many rows a half (below, the
#: second thread's start costs more than it saves).
GRAM_SPLIT_ROWS = 64


class ReadoutFitting:
    """The readout's fits, for a network with a reservoir (``run_reservoir``, ``features``,
    ``initial_state``) and a readout buffer ``w_out``: the methods :class:`~esn_torch.ESN` offers
    for phase 2 and online learning."""

    def sequences(self, inputs, targets, starts=None) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """The ways of passing data as a list of ``(z (T_i, B_i, n_in), y (T_i, B_i, n_out), s0 (B_i, N_r))``.

        ``starts`` (with ``start="warm"``): per sequence the input ``(n_in,)`` or ``(B_i, n_in)``
        held before it; by default its first input.
        """
        if isinstance(inputs, torch.Tensor):
            inputs, targets = [inputs], [targets]
            starts = [starts] if isinstance(starts, torch.Tensor) else starts
        if not isinstance(inputs, Sequence) or not isinstance(targets, Sequence) or len(inputs) != len(targets):
            raise ShapeError("inputs and targets must be tensors or equally long sequences of tensors")
        if len(inputs) == 0:
            raise ShapeError("no training sequences given")
        if starts is not None and len(starts) != len(inputs):
            raise ShapeError(f"starts must give one input per sequence ({len(inputs)}), got {len(starts)}")
        out = []
        for i, (z, y) in enumerate(zip(inputs, targets)):
            zb, unbatched = self._as_batched(z, f"inputs[{i}]")
            check_tensor(f"targets[{i}]", y, last=self.output_size, ndims=(2,) if unbatched else (3,))
            yb = y.unsqueeze(1) if unbatched else y
            if yb.shape[:2] != zb.shape[:2]:
                raise ShapeError(
                    f"targets[{i}] has shape {tuple(y.shape)}, inputs[{i}] {tuple(z.shape)}: time and batch must match"
                )
            z0 = zb[0]
            if starts is not None and starts[i] is not None:
                z0 = check_tensor(f"starts[{i}]", starts[i], last=self.input_size, ndims=(1, 2)).to(zb.dtype)
            out.append((zb, yb.to(zb.dtype), self.initial_state(zb.shape[1], z=z0)))
        return out

    def _post_washout(self, seqs, washout: int, min_samples: int = 1):
        """For each ``(z, y, s0)`` of ``seqs`` (from :meth:`sequences`): the reservoir run over the
        whole sequence, ``states (T, B, N_r)``, and the features and targets after the washout,
        ``phi (T-w, B, F)``, ``y (T-w, B, O)``."""
        check_int("washout", washout, 0)
        for i, (zb, yb, s0) in enumerate(seqs):
            _check_length(i, zb.shape[0], washout, min_samples)
            states = self.run_reservoir(zb, s0)
            yield states, self.features(states[washout:], zb[washout:]), yb[washout:]

    @torch.no_grad()
    def statistics(self, inputs, targets, *, washout: int = 0, starts=None) -> Statistics:
        """Sufficient statistics ``G, C`` over sequences, dropping ``washout`` steps of each.

        Each sequence starts from :meth:`initial_state` (``starts``: see :meth:`fit`);
        ``inputs`` is a tensor ``(T, B, n_in)`` / ``(T, n_in)`` or a list of such, ``targets`` alike.
        """
        F, O = self.n_features, self.output_size
        check_int("washout", washout, 0)
        seqs = self.sequences(inputs, targets, starts)
        for i, (zb, _, _) in enumerate(seqs):
            _check_length(i, zb.shape[0], washout, 1)
        # The reservoir runs in chunks of STATISTICS_CHUNK steps in a worker thread (the compiled loop
        # and torch's kernels release the GIL), writing its states straight into one of two feature
        # buffers, while the last chunk's rows are added into G by BLAS syrk: one half here, the other
        # half in a second worker, each into its own sum. The loop and the Gram matrix, the fit's two
        # costs, overlap, and the Gram matrix takes both cores (BLAS on one thread each, so that
        # the two halves do not each start a pool of BLAS threads).
        like = dict(dtype=self.vals.dtype, device=self.vals.device)
        stats = Statistics(torch.empty(F, F, **like), torch.zeros(F, O, **like), target_sq=torch.zeros(O, **like))
        grams = [GramAccumulator(F, **like, out=stats.gram), GramAccumulator(F, **like)]
        B_max = max(zb.shape[1] for zb, _, _ in seqs)
        C = min(STATISTICS_CHUNK, max(zb.shape[0] for zb, _, _ in seqs))
        N = self.reservoir_size
        store = self.vals.new_empty(3, C * B_max * max(F, N))                  # input terms, two feature buffers

        with ThreadPoolExecutor(max_workers=2) as pool, threadpool_limits(1, user_api="blas"):
            half = None                                                        # the other half's future
            for zb, yb, s0 in seqs:
                T, B = zb.shape[:2]
                inp = store[0, :C * B * N].view(C, B, N)
                bufs = [store[i, :C * B * F].view(C, B, F) for i in (1, 2)]
                for buf in bufs:
                    buf[..., 0] = 1.0
                k = 0
                ahead = pool.submit(self._features_into, zb[:C], s0, bufs[0], inp)
                for a in range(0, T, C):
                    c = min(C, T - a)
                    phi_k = bufs[k][:c]
                    last = ahead.result()                                      # (B, N_r)
                    if half is not None:                                       # the other buffer is free
                        half.result()
                        half = None
                    if a + C < T:                                              # the next chunk, meanwhile
                        ahead = pool.submit(self._features_into, zb[a + C:a + 2 * C], last, bufs[1 - k], inp)
                    lo = max(washout - a, 0)
                    if lo < c:
                        phi = phi_k[lo:].reshape(-1, F)
                        y = yb[a + lo:a + c].reshape(-1, O)
                        m = phi.shape[0] // 2
                        if m >= GRAM_SPLIT_ROWS:
                            half = pool.submit(grams[1].add, phi[m:])
                            grams[0].add(phi[:m])
                        else:
                            grams[0].add(phi)
                        stats.cross.addmm_(phi.T, y)
                        stats.target_sq.add_((y * y).sum(0))
                        stats.count += phi.shape[0]
                    k = 1 - k
                if half is not None:
                    half.result()
                    half = None
                stats.last_states.append(last)
        grams[0].total()                                                       # stats.gram itself
        grams[1].add_into(stats.gram)
        return stats

    def _features_into(self, z: torch.Tensor, s: torch.Tensor, phi: torch.Tensor, inp: torch.Tensor) -> torch.Tensor:
        """The features ``[1; s; z~]`` of the states driven by ``z (c, B, n_in)`` from ``s (B, N_r)``
        into ``phi (>= c, B, F)`` (its bias column already set), the input terms through the buffer
        ``inp (>= c, B, N_r)``; returns the last state ``(B, N_r)`` (a new tensor)."""
        c, N = z.shape[0], self.reservoir_size
        zn = self.normalise(z)
        states = phi[:c, :, 1:1 + N]
        if N:
            self.input_term_into(zn, inp[:c])
            self.drive(inp[:c], s, states, acts=inp[:c])
        if self.input_to_readout:
            phi[:c, :, 1 + N:] = zn
        return states[-1].clone()

    @torch.no_grad()
    def fold_statistics(self, inputs, targets, *, washout: int = 0, folds: int | str = "auto",
                        starts=None) -> list[Statistics]:
        """Statistics of disjoint folds of the samples, for :func:`~esn_torch.ridge.cross_validate`.

        ``folds="sequences"``: one fold per sequence (held-out sequences test
        what a new start, or a new episode, will see). An int ``k``: the
        post-washout samples of each sequence are cut into ``k`` contiguous
        blocks in time and fold ``j`` gathers block ``j`` of every sequence
        (blocked, since neighbouring samples are correlated). ``"auto"``:
        ``"sequences"`` for 3 or more sequences, else 5 blocks. The reservoir
        runs over each whole sequence, so the folds add up to :meth:`statistics`.
        """
        seqs = self.sequences(inputs, targets, starts)
        by_sequence, k = fold_layout(len(seqs), folds)
        F, O = self.n_features, self.output_size
        out = [Statistics.zeros(F, O, dtype=self.vals.dtype, device=self.vals.device) for _ in range(k)]
        for i, (states, phi, y) in enumerate(self._post_washout(seqs, washout, 1 if by_sequence else k)):
            if by_sequence:
                out[i].add(phi.reshape(-1, F), y.reshape(-1, O))
                out[i].last_states.append(states[-1])
                continue
            for j, (pj, yj) in enumerate(zip(torch.tensor_split(phi, k), torch.tensor_split(y, k))):
                out[j].add(pj.reshape(-1, F), yj.reshape(-1, O))
            out[-1].last_states.append(states[-1])
        return out

    @torch.no_grad()
    def fit_cv(self, inputs, targets, *, washout: int = 0, ridges=DEFAULT_RIDGES,
               folds: int | str = "auto", starts=None) -> tuple[Statistics, dict]:
        """Ridge readout with ``beta`` chosen by cross-validation; sets ``self.ridge`` to it.

        Scores every penalty in ``ridges`` by the held-out mean squared
        error of :meth:`fold_statistics` folds (closed form, one eigendecomposition
        per fold), keeps the best, and fits on all samples with it. Returns the
        statistics of all samples (for :meth:`make_rls`, which then uses the
        chosen ``beta`` too) and ``{"ridge", "ridges", "cv_mse", "folds"}``.
        """
        parts = self.fold_statistics(inputs, targets, washout=washout, folds=folds, starts=starts)
        return fit_selected(self, parts, ridges)

    def penalty(self, ridge: float) -> float | torch.Tensor:
        """The readout's ridge penalty for ``ridge``: ``ridge`` on the bias and the reservoir's weights,
        ``ridge * input_ridge_factor`` on the direct input weights (the last ``n_in`` features), as a
        ``(F,)`` tensor; ``ridge`` itself where every feature takes it."""
        factor = getattr(self, "input_ridge_factor", 1.0)
        if factor == 1.0 or not self.input_to_readout:
            return ridge
        out = torch.full((self.n_features,), float(ridge), dtype=self.vals.dtype, device=self.vals.device)
        out[-self.input_size:] *= factor
        return out

    @torch.no_grad()
    def fit(self, inputs, targets, *, washout: int = 0, ridge: float | None = None, starts=None) -> Statistics:
        """Ridge readout in closed form; returns the statistics (for :meth:`make_rls`).

        ``starts``: with ``start="warm"``, the input held before each sequence
        (``(n_in,)`` or ``(B, n_in)`` per sequence; default: its first input).
        """
        ridge = self.ridge if ridge is None else check_positive("ridge", ridge)
        stats = self.statistics(inputs, targets, washout=washout, starts=starts)
        self.w_out.copy_(ridge_solve(stats, self.penalty(ridge)))
        return stats

    def fit_sgd(self, inputs, targets, *, washout: int = 0, ridge: float | None = None, epochs: int = 500,
                lr: float = 1e-2, batch_size: int = 256, seed: int = 0, starts=None) -> list[float]:
        """Readout by Adam on ``mean ||W phi - y||^2 + sum_f beta_f ||W[:, f]||^2 / M`` (``beta_f`` of
        :meth:`penalty`); returns the loss per epoch.

        Minimises the same objective as :meth:`fit` (scaled by ``1 / M``), so
        it converges to the ridge solution; useful when the features do not
        fit in memory as a Gram matrix or for a non-quadratic loss.
        """
        ridge = self.ridge if ridge is None else check_positive("ridge", ridge)
        check_int("epochs", epochs, 1)
        check_int("batch_size", batch_size, 1)
        check_positive("lr", lr)
        with torch.no_grad():
            phis, ys = [], []
            for _, phi, y in self._post_washout(self.sequences(inputs, targets, starts), washout):
                phis.append(phi.reshape(-1, self.n_features))
                ys.append(y.reshape(-1, self.output_size))
            phi, y = torch.cat(phis), torch.cat(ys)
        M = phi.shape[0]
        pen = torch.as_tensor(self.penalty(ridge), dtype=phi.dtype, device=phi.device)   # () or (F,)
        weight = nn.Parameter(self.w_out.clone())
        opt = torch.optim.Adam([weight], lr=lr)
        gen = torch.Generator().manual_seed(seed)
        losses = []
        for _ in range(epochs):
            perm = torch.randperm(M, generator=gen).to(phi.device)
            total = 0.0
            for i in range(0, M, batch_size):
                idx = perm[i:i + batch_size]
                loss = ((phi[idx] @ weight.T - y[idx]) ** 2).sum() / idx.numel() + (pen * weight ** 2).sum() / M
                opt.zero_grad()
                loss.backward()
                opt.step()
                total += float(loss.detach()) * idx.numel() / M
            losses.append(total)
        with torch.no_grad():
            self.w_out.copy_(weight)
        return losses

    def make_rls(self, stats: Statistics | None = None, *, forgetting: float = 1.0, ridge: float | None = None) -> RLS:
        """An :class:`RLS` updater for ``w_out``.

        With ``stats`` from :meth:`fit`, ``P0 = (G + diag(beta))^{-1}`` (``beta`` of :meth:`penalty`)
        so that the online updates continue the offline ridge fit exactly (for
        ``forgetting = 1``); without, ``P0 = diag(1 / beta)``.
        """
        ridge = self.ridge if ridge is None else ridge
        pen = self.penalty(ridge)
        bound = float((1.0 / pen).sum()) if isinstance(pen, torch.Tensor) else None   # the prior's own trace
        rls = RLS(self.n_features, forgetting=forgetting, ridge=ridge, dtype=self.vals.dtype, device=self.vals.device,
                  max_trace=bound)
        if stats is not None:
            chol = torch.linalg.cholesky(regularised(stats.gram, pen))
            rls.reset(torch.cholesky_inverse(chol))
        elif isinstance(pen, torch.Tensor):
            rls.reset(torch.diag(1.0 / pen))
        return rls


def _check_length(i: int, T: int, washout: int, min_samples: int) -> None:
    if T - washout < min_samples:
        raise ShapeError(f"sequence {i} of length {T} leaves fewer than {min_samples} sample(s) after washout {washout}")


class Folds(Mode):
    """Named fold layouts of :meth:`ESN.fold_statistics` (besides a number of time blocks): one
    fold per sequence, or that where there are at least 3 sequences and 5 time blocks otherwise."""

    AUTO = "auto"
    SEQUENCES = "sequences"


def fold_layout(n_sequences: int, folds: int | str) -> tuple[bool, int]:
    """``(by_sequence, k)`` for :meth:`ESN.fold_statistics`'s ``folds`` over ``n_sequences`` sequences."""
    if isinstance(folds, str):
        folds = Folds.parse("folds", folds)
    if folds == Folds.AUTO:
        folds = Folds.SEQUENCES if n_sequences >= 3 else 5
    if folds == Folds.SEQUENCES:
        if n_sequences < 2:
            raise ConfigError(f"folds='sequences' needs at least 2 sequences, got {n_sequences}", field="folds")
        return True, n_sequences
    if isinstance(folds, bool) or not isinstance(folds, int) or folds < 2:
        raise ConfigError(f"folds must be 'auto', 'sequences' or an int >= 2, got {folds!r}", field="folds")
    return False, folds
