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

from dataclasses import dataclass

import torch


@dataclass
class Statistics:
    """Running ``G = sum phi phi^T`` (F, F), ``C = sum phi y^T`` (F, O) and sample count."""

    gram: torch.Tensor
    cross: torch.Tensor
    count: int = 0

    @classmethod
    def zeros(cls, n_features: int, n_outputs: int, *, dtype: torch.dtype, device: torch.device) -> "Statistics":
        return cls(
            torch.zeros(n_features, n_features, dtype=dtype, device=device),
            torch.zeros(n_features, n_outputs, dtype=dtype, device=device),
        )

    def add(self, phi: torch.Tensor, y: torch.Tensor) -> None:
        """Accumulate samples ``phi (M, F)``, ``y (M, O)``."""
        self.gram.addmm_(phi.T, phi)
        self.cross.addmm_(phi.T, y)
        self.count += phi.shape[0]


def regularised(gram: torch.Tensor, ridge: float) -> torch.Tensor:
    """``G + beta I`` as a new tensor."""
    return gram + ridge * torch.eye(gram.shape[0], dtype=gram.dtype, device=gram.device)


def ridge_solve(stats: Statistics, ridge: float) -> torch.Tensor:
    """Readout ``W (O, F)`` solving ``(G + beta I) W^T = C``."""
    lhs = regularised(stats.gram, ridge)
    chol, info = torch.linalg.cholesky_ex(lhs)
    if int(info) == 0:
        return torch.cholesky_solve(stats.cross, chol).T.contiguous()
    # Not numerically positive definite (ridge ~ 0 with collinear features):
    # fall back to a least-squares solve, which returns the minimum-norm answer.
    return torch.linalg.lstsq(lhs, stats.cross).solution.T.contiguous()
