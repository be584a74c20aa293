"""Closed-form ridge regression from sufficient statistics.

For features ``Phi (M, F)`` and targets ``Y (M, O)`` the readout is

    W = argmin ||Phi W^T - Y||^2 + beta ||W||^2
      = ((Phi^T Phi + beta I)^{-1} Phi^T Y)^T,

obtained from the statistics ``G = Phi^T Phi`` and ``C = Phi^T Y`` by a
Cholesky solve of ``(G + beta I) W^T = C`` (no explicit inverse). Every
feature, the constant bias feature included, gets the same penalty ``beta``:
that is what recursive least squares with ``P0 = I / beta`` computes, so the
two agree exactly (see :mod:`esn_torch.rls`).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
import torch

from .errors import ConfigError, ShapeError


@dataclass
class Statistics:
    """Running ``G = sum phi phi^T`` (F, F), ``C = sum phi y^T`` (F, O), ``S = sum y * y`` (O,),
    the sample count, and the reservoir state at the end of each sequence (``(B, N_r)`` each),
    to carry on from. ``S`` is what a held-out error needs besides ``G`` and ``C``."""

    gram: torch.Tensor
    cross: torch.Tensor
    count: int = 0
    last_states: list = field(default_factory=list)
    target_sq: torch.Tensor | None = None

    @classmethod
    def zeros(cls, n_features: int, n_outputs: int, *, dtype: torch.dtype, device: torch.device) -> Statistics:
        """Empty sums for ``F = n_features`` features and ``O = n_outputs`` targets, to :meth:`add` samples
        to: ``gram (F, F)``, ``cross (F, O)``, ``target_sq (O,)`` zero, no samples counted."""
        return cls(
            torch.zeros(n_features, n_features, dtype=dtype, device=device),
            torch.zeros(n_features, n_outputs, dtype=dtype, device=device),
            target_sq=torch.zeros(n_outputs, dtype=dtype, device=device),
        )

    def add(self, phi: torch.Tensor, y: torch.Tensor) -> None:
        """Accumulate samples ``phi (M, F)``, ``y (M, O)``."""
        self.gram.add_(gram(phi))
        self.cross.addmm_(phi.T, y)
        if self.target_sq is None:
            self.target_sq = torch.zeros(y.shape[-1], dtype=y.dtype, device=y.device)
        self.target_sq.add_((y * y).sum(0))
        self.count += phi.shape[0]

    @classmethod
    def merged(cls, parts: list[Statistics]) -> Statistics:
        """The statistics of all samples of ``parts`` together (new tensors)."""
        if not parts:
            raise ShapeError("no statistics to merge")
        out = cls(sum(p.gram for p in parts), sum(p.cross for p in parts), sum(p.count for p in parts),
                  [s for p in parts for s in p.last_states])
        if all(p.target_sq is not None for p in parts):
            out.target_sq = sum(p.target_sq for p in parts)
        return out


def gram(phi: torch.Tensor) -> torch.Tensor:
    """``phi^T phi`` (F, F); on CPU float32/64 by numpy, whose matmul forms ``A^T A`` by BLAS ``syrk``
    (half the flops of a general product) without holding the GIL."""
    if phi.device.type != "cpu" or phi.dtype not in (torch.float32, torch.float64) or phi.requires_grad:
        return phi.T @ phi
    a = phi.contiguous().numpy()
    return torch.from_numpy(a.T @ a)


class GramAccumulator:
    """``sum_chunks phi^T phi`` accumulated in place, into ``out (F, F)`` when given. On the CPU
    (float32/64) each chunk's product is numpy's ``A^T A`` (BLAS ``syrk``, the GIL released, so other
    threads run meanwhile), written straight into the sum for the first chunk and into one reused
    buffer after: no ``(F, F)`` array is allocated or zeroed per chunk (fresh memory costs here as
    much as arithmetic). One accumulator serves one thread at a time."""

    def __init__(self, n_features: int, *, dtype: torch.dtype, device, out: torch.Tensor | None = None) -> None:
        self._acc = torch.empty(n_features, n_features, dtype=dtype, device=device) if out is None else out
        self._empty, self._tmp = True, None

    def add(self, phi: torch.Tensor) -> None:
        """Add ``phi^T phi`` of ``phi (M, F)``."""
        phi = phi.detach()
        if self._acc.device.type != "cpu" or self._acc.dtype not in (torch.float32, torch.float64):
            if self._empty:
                torch.matmul(phi.T, phi, out=self._acc)
            else:
                self._acc.add_(phi.T @ phi)
            self._empty = False
            return
        a = phi.contiguous().numpy()
        if self._empty:
            np.matmul(a.T, a, out=self._acc.numpy())
            self._empty = False
            return
        if self._tmp is None:
            self._tmp = np.empty_like(self._acc.numpy())
        np.matmul(a.T, a, out=self._tmp)
        np.add(self._acc.numpy(), self._tmp, out=self._acc.numpy())

    def total(self) -> torch.Tensor:
        """The full symmetric sum ``(F, F)``: the accumulator itself (zero before any chunk)."""
        if self._empty:
            self._acc.zero_()
            self._empty = False
        return self._acc

    def add_into(self, out: torch.Tensor) -> None:
        """Add the sum into ``out`` in place (nothing before any chunk)."""
        if not self._empty:
            out.add_(self._acc)


def regularised(gram: torch.Tensor, ridge: float | torch.Tensor) -> torch.Tensor:
    """``G + beta I`` as a new tensor (``G + diag(beta)`` for a penalty per feature ``beta (F,)``)."""
    out = gram.clone()
    out.diagonal().add_(ridge)
    return out


def ridge_solve(stats: Statistics, ridge: float | torch.Tensor) -> torch.Tensor:
    """Readout ``W (O, F)`` solving ``(G + beta I) W^T = C`` (``diag(beta)`` for a penalty per
    feature ``beta (F,)``: :meth:`~esn_torch.fitting.ReadoutFitting.penalty`) by Cholesky (both read ``G``'s lower
    triangle), on the CPU by SciPy's LAPACK in place on one copy (faster here than torch's for this
    size), else, and where that factor fails, by torch's; least squares where both fail."""
    lhs = regularised(stats.gram, ridge)
    if lhs.device.type == "cpu" and lhs.dtype in (torch.float32, torch.float64) and not lhs.requires_grad:
        try:
            factor = scipy.linalg.cho_factor(lhs.numpy(), lower=True, overwrite_a=True, check_finite=False)
        except np.linalg.LinAlgError:
            lhs = regularised(stats.gram, ridge)                             # the factor overwrote it
        else:
            w = scipy.linalg.cho_solve(factor, stats.cross.numpy(), check_finite=False)
            return torch.from_numpy(np.ascontiguousarray(w.T))
    chol, info = torch.linalg.cholesky_ex(lhs)
    if int(info) == 0:
        return torch.cholesky_solve(stats.cross, chol).T.contiguous()
    # Not numerically positive definite (ridge ~ 0 with collinear features):
    # fall back to a least-squares solve, which returns the minimum-norm answer.
    return torch.linalg.lstsq(lhs, stats.cross).solution.T.contiguous()


def scaled(stats: Statistics, d: torch.Tensor) -> Statistics:
    """The statistics of the features scaled by ``d (F,)``, ``phi' = d * phi``: ``G' = D G D``,
    ``C' = D C`` (``D = diag(d)``). A penalty ``beta s_i`` per feature is the isotropic ``beta`` on
    ``phi'`` with ``d = s^{-1/2}``, and ``W = W' D``: so one eigendecomposition still serves
    every ``beta``."""
    return Statistics(stats.gram * d[:, None] * d[None, :], stats.cross * d[:, None], stats.count,
                      list(stats.last_states), stats.target_sq)


#: Penalties the evidence is evaluated at: 1e-3 to 1e5, four a decade.
EVIDENCE_RIDGES = tuple(10.0 ** (e / 4) for e in range(-12, 21))


def log_evidence(stats: Statistics, ridges=EVIDENCE_RIDGES, shape: torch.Tensor | None = None, *,
                 per_output: bool = False) -> torch.Tensor:
    r"""The log marginal likelihood (the evidence) of the data behind ``stats`` for each penalty
    ``beta`` of ``ridges``, ``(len(ridges),)`` (``(len(ridges), O)``, each output's own, with
    ``per_output``), up to a constant: each output ``y (T,)`` a Gaussian
    prior ``w ~ N(0, s^2 / beta I)`` on its readout and noise ``N(0, s^2)``, ``s^2`` the one that
    maximises it (per output), so that ``beta`` is the noise's variance over the prior's:

        log p(y | beta) = -T/2 log(y'y - sum_i c_i^2 / (l_i + beta)) - 1/2 sum_i log(1 + l_i / beta)

    with ``G = V diag(l) V'`` and ``c = V' C`` (one eigendecomposition serves every ``beta``);
    summed over the outputs unless ``per_output``. ``shape (F,)``: the penalty is ``beta * shape`` per feature. Needs
    ``stats.target_sq``. Noisier targets move its maximum to larger penalties."""
    if stats.target_sq is None:
        raise ShapeError("the evidence needs the targets' sum of squares (Statistics.target_sq)")
    if shape is not None:
        stats = scaled(stats, shape.rsqrt())
    lam, V = torch.linalg.eigh(stats.gram)
    lam = lam.clamp_min(0.0)
    c2 = (V.T @ stats.cross) ** 2                                          # (F, O)
    b = torch.as_tensor(list(ridges), dtype=lam.dtype, device=lam.device)
    resid = stats.target_sq[None, :] - (c2[None] / (lam[None, :, None] + b[:, None, None])).sum(1)   # (R, O)
    fit = -0.5 * stats.count * torch.log(resid.clamp_min(torch.finfo(lam.dtype).tiny))      # (R, O)
    out = fit - 0.5 * torch.log1p(lam[None, :] / b[:, None]).sum(1, keepdim=True)
    return out if per_output else out.sum(1)


def cross_validate(folds: list[Statistics], ridges, shape: torch.Tensor | None = None) -> torch.Tensor:
    """Held-out mean squared error ``(len(ridges),)`` of the ridge readout, per sample and output.
    ``shape (F,)``: the penalty is ``beta * shape`` per feature (default: ``beta`` on every one).

    For each fold ``j`` the readout is fitted on the other folds,
    ``W_j(beta)^T = (G_{-j} + beta I)^{-1} C_{-j}``, and scored on fold ``j``
    from its statistics alone:

        ||Y_j - Phi_j W^T||^2 = S_j - 2 tr(W C_j) + tr(W G_j W^T).

    One eigendecomposition ``G_{-j} = V diag(lam) V^T`` per fold serves every
    ``beta``: with ``D = diag(1 / (lam + beta))``, ``A = V^T C_{-j}`` and
    ``H = V^T G_j V``, the error is ``S_j - 2 d^T r + d^T (H * A A^T) d``, where
    ``r_i = (A * V^T C_j)_i`` summed over outputs and ``d`` the diagonal of ``D``.
    Returns the sum over folds divided by the total count and the outputs.
    """
    if len(folds) < 2:
        raise ConfigError(f"cross-validation needs at least 2 folds, got {len(folds)}", field="folds")
    if any(f.target_sq is None for f in folds):
        raise ShapeError("every fold needs target_sq (statistics gathered with Statistics.add)")
    betas = torch.as_tensor(list(ridges), dtype=folds[0].gram.dtype, device=folds[0].gram.device)
    if betas.ndim != 1 or betas.numel() == 0 or not bool((betas > 0).all()) or not bool(betas.isfinite().all()):
        raise ConfigError(f"ridges must be a non-empty list of finite numbers > 0, got {list(ridges)!r}", field="ridges")
    if shape is not None:
        folds = [scaled(f, shape.rsqrt()) for f in folds]
    total = Statistics.merged(folds)
    err = torch.zeros_like(betas)
    for f in folds:
        lam, V = torch.linalg.eigh(total.gram - f.gram)
        lam = lam.clamp_min(0.0)
        A = V.T @ (total.cross - f.cross)                             # (F, O)
        r = (A * (V.T @ f.cross)).sum(1)                               # (F,)
        M = (V.T @ f.gram @ V) * (A @ A.T)                             # (F, F)
        D = 1.0 / (lam[None, :] + betas[:, None])                      # (n_beta, F)
        err += f.target_sq.sum() - 2 * D @ r + ((D @ M) * D).sum(1)
    return err / (total.count * total.cross.shape[1])


def fit_selected(readout, parts: list[Statistics], ridges) -> tuple[Statistics, dict]:
    """The ridge of ``ridges`` with the least held-out error over the folds ``parts``
    (:func:`cross_validate`), set as ``readout.ridge``, and ``readout.w_out`` fitted with it on all
    samples; returns the merged statistics and ``{"ridge", "ridges", "cv_mse", "folds"}``."""
    from .validate import check_positive
    ridges = [check_positive("ridges[i]", b) for b in ridges]
    penalty = getattr(readout, "penalty", lambda beta: beta)             # a readout of one's own may have none
    shape = penalty(1.0)
    mse = cross_validate(parts, ridges, shape if isinstance(shape, torch.Tensor) else None)
    best = ridges[int(torch.argmin(mse))]
    stats = Statistics.merged(parts)
    readout.ridge = best
    readout.w_out.copy_(ridge_solve(stats, penalty(best)))
    return stats, {"ridge": best, "ridges": ridges, "cv_mse": mse.tolist(), "folds": len(parts)}
