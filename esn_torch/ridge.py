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
import torch
from scipy.linalg import blas


@dataclass
class Statistics:
    """Running ``G = sum phi phi^T`` (F, F), ``C = sum phi y^T`` (F, O), the sample count, and
    the reservoir state at the end of each sequence (``(B, N_r)`` each), to carry on from."""

    gram: torch.Tensor
    cross: torch.Tensor
    count: int = 0
    last_states: list = field(default_factory=list)

    @classmethod
    def zeros(cls, n_features: int, n_outputs: int, *, dtype: torch.dtype, device: torch.device) -> Statistics:
        return cls(
            torch.zeros(n_features, n_features, dtype=dtype, device=device),
            torch.zeros(n_features, n_outputs, dtype=dtype, device=device),
        )

    def add(self, phi: torch.Tensor, y: torch.Tensor) -> None:
        """Accumulate samples ``phi (M, F)``, ``y (M, O)``."""
        self.gram.add_(gram(phi))
        self.cross.addmm_(phi.T, y)
        self.count += phi.shape[0]


def gram(phi: torch.Tensor) -> torch.Tensor:
    """``phi^T phi`` (F, F); on CPU float32/64 by BLAS ``syrk`` (half the flops of a matmul)."""
    if phi.device.type != "cpu" or phi.dtype not in (torch.float32, torch.float64) or phi.requires_grad:
        return phi.T @ phi
    syrk = blas.dsyrk if phi.dtype == torch.float64 else blas.ssyrk
    upper = torch.from_numpy(syrk(1.0, np.asfortranarray(phi.numpy()), trans=1))   # upper triangle filled
    return upper + torch.triu(upper, 1).T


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
