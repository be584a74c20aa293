"""Recursive least squares for a linear readout, updated in place.

With forgetting factor ``lam`` the readout ``W (O, F)`` and the inverse
correlation ``P (F, F)`` follow, for each sample ``(phi, y)``:

    g = P phi                    # (F,)
    k = g / (lam + phi^T g)      # gain (F,)
    W <- W + (y - W phi) k^T     # rank-one (O, F)
    P <- (P - g g^T / (lam + phi^T g)) / lam

With forgetting, ``P`` is stored as ``P = c * P_s`` with a scalar ``c``
(the ``scale`` buffer): the division by ``lam`` then scales ``c`` only, and
the update is ``g_s = P_s phi``, ``g = c g_s``, ``P_s <- P_s - (c / denom)
g_s g_s^T``, ``c <- c / lam`` -- no pass over the whole matrix per step. ``c``
is folded back into ``P_s`` only when it leaves ``[1e-100, 1e100]``.

``P`` is symmetric, so only its lower triangle (row >= column) is kept up to
date: on CPU in float32/float64 the update is BLAS ``symv`` (reads one
triangle) and ``syr`` (a symmetric rank-one update of that triangle, in place,
no allocation), about half the memory traffic of a full update. Elsewhere
the full matrix is updated from ``h h^T``, ``h = g / sqrt(lam + phi^T g)``,
through a preallocated workspace. :meth:`RLS.covariance` returns the full
symmetric matrix, which is therefore exactly symmetric by construction.

With ``lam = 1`` and ``P0 = I / beta``, RLS over samples equals the ridge
solution on the same samples (the Woodbury identity); starting instead from
``P0 = (G + beta I)^{-1}`` and the ridge readout of earlier data, it continues
that ridge fit exactly.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from scipy.linalg import blas

from ._validate import ESNConfigError

_BLAS = {torch.float64: (blas.dsymv, blas.dsyr), torch.float32: (blas.ssymv, blas.ssyr)}


class RLS(torch.nn.Module):
    """Online least-squares updater of a readout owned by someone else.

    Args:
        n_features: feature dimension ``F``.
        forgetting: ``lam`` in (0, 1]; 1 keeps all data, smaller forgets
            geometrically (memory of about ``1 / (1 - lam)`` samples).
        ridge: ``beta`` for the default ``P0 = I / beta``.
        max_trace: with forgetting, ``P`` grows as ``1 / lam^k`` in directions
            the data do not excite (estimator wind-up); whenever its trace
            exceeds ``max_trace`` (default ``F / beta``, the trace of
            ``I / beta``) it is scaled back to it (counted in ``rescales``).
            Without forgetting ``P`` only shrinks and this never acts.

    Shape:
        ``update(weight (O, F), phi (F,), y (O,))`` -> prediction error ``(O,)``.
    """

    def __init__(self, n_features: int, *, forgetting: float = 1.0, ridge: float = 1e-4,
                 max_trace: float | None = None,
                 dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> None:
        super().__init__()
        if not (0.0 < forgetting <= 1.0) or not math.isfinite(forgetting):
            raise ESNConfigError(f"forgetting must be in (0, 1], got {forgetting!r}")
        if not (ridge > 0 and math.isfinite(ridge)):
            raise ESNConfigError(f"ridge must be a finite number > 0, got {ridge!r}")
        if isinstance(n_features, bool) or not isinstance(n_features, int) or n_features < 1:
            raise ESNConfigError(f"n_features must be an int >= 1, got {n_features!r}")
        self.n_features = n_features
        self.forgetting = float(forgetting)
        self.ridge = float(ridge)
        self.max_trace = float(n_features / ridge if max_trace is None else max_trace)
        if not (self.max_trace > 0 and math.isfinite(self.max_trace)):
            raise ESNConfigError(f"max_trace must be a finite number > 0, got {max_trace!r}")
        self.rescales = 0
        self.scale_folds = 0
        self.register_buffer("P", torch.eye(n_features, dtype=dtype, device=device) / ridge)
        self.register_buffer("scale", torch.ones((), dtype=torch.float64, device=device))
        self._work: torch.Tensor | None = None
        self.updates = 0
        self.skipped = 0

    def extra_repr(self) -> str:
        return f"n_features={self.n_features}, forgetting={self.forgetting}, ridge={self.ridge}"

    @torch.no_grad()
    def reset(self, P0: torch.Tensor | None = None) -> None:
        """Set ``P`` to ``P0`` (symmetrised copy) or to ``I / beta``."""
        self.scale.fill_(1.0)
        if P0 is None:
            self.P.copy_(torch.eye(self.n_features, dtype=self.P.dtype, device=self.P.device) / self.ridge)
        else:
            if P0.shape != self.P.shape:
                raise ESNConfigError(f"P0 must have shape {tuple(self.P.shape)}, got {tuple(P0.shape)}")
            self.P.copy_((P0 + P0.T) / 2)

    def covariance(self) -> torch.Tensor:
        """The full symmetric ``P = c P_s`` (from the maintained lower triangle of ``P_s``)."""
        low = torch.tril(self.P)
        return (low + torch.tril(self.P, -1).T) * float(self.scale)

    def _blas(self):
        P = self.P
        if P.device.type == "cpu" and P.dtype in _BLAS and P.is_contiguous():
            return _BLAS[P.dtype]
        return None

    @torch.no_grad()
    def update(self, weight: torch.Tensor, phi: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """One RLS step on ``weight`` in place; returns the a-priori error ``y - W phi``.

        A non-finite ``phi`` or ``y`` leaves ``weight`` and ``P`` untouched: the
        step is skipped, counted in ``self.skipped``, and a NaN error returned.
        """
        F = self.n_features
        if phi.shape != (F,) or y.dim() != 1 or weight.shape != (y.shape[0], F):
            raise ESNConfigError(
                f"expected weight (O, {F}), phi ({F},), y (O,); got {tuple(weight.shape)}, "
                f"{tuple(phi.shape)}, {tuple(y.shape)}"
            )
        if not (bool(torch.isfinite(phi).all()) and bool(torch.isfinite(y).all())):
            self.skipped += 1
            return torch.full_like(y, float("nan"))
        err = y - weight @ phi                                            # (O,)
        c = float(self.scale)
        kernels = self._blas()
        if kernels is not None:
            symv, syr = kernels
            Pt = self.P.numpy().T                                          # F-order view; its upper = P's lower
            g_np = symv(c, Pt, phi.detach().numpy(), lower=0)             # (F,) = c P_s phi = P phi
            g = torch.from_numpy(g_np)
            denom = self.forgetting + float(torch.dot(phi, g))
            out = syr(-1.0 / (c * denom), g_np, lower=0, a=Pt, overwrite_a=1)   # P_s -= g g^T / (c denom)
            if not np.shares_memory(out, Pt):                              # pragma: no cover - BLAS copied
                Pt[...] = out
        else:
            g = (self.P @ phi) * c                                         # (F,)
            denom = self.forgetting + float(torch.dot(phi, g))
            if self._work is None or self._work.shape != self.P.shape:
                self._work = torch.empty_like(self.P)
            h = g / math.sqrt(c * denom)
            torch.outer(h, h, out=self._work)                              # (F, F), in the workspace
            self.P.sub_(self._work)                                        # P_s -= g g^T / (c denom)
        weight.addr_(err, g, alpha=1.0 / denom)                            # W += err k^T
        if self.forgetting != 1.0:
            c /= self.forgetting                                           # P <- P / lam, lazily
            # (numpy on the BLAS path: see the note below on threads)
            trace = c * float(np.trace(Pt) if kernels is not None else self.P.diagonal().sum())
            if trace > self.max_trace:                                     # no wind-up in unexcited directions
                c *= self.max_trace / trace
                self.rescales += 1
            if not 1e-100 <= c <= 1e100:                                   # fold c into P_s (rare)
                # On the BLAS path this stays in numpy (single-threaded): a
                # multi-threaded torch op right after an OpenBLAS call fights its
                # spinning threads for the cores (measured: 6 ms instead of 40 us).
                P = self.P.numpy() if kernels is not None else self.P
                P *= c
                c = 1.0
                self.scale_folds += 1
            self.scale.fill_(c)
        self.updates += 1
        return err
