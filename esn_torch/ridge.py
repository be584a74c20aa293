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

import ctypes
from dataclasses import dataclass, field

import numpy as np
import torch
from scipy.linalg import blas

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
    """``phi^T phi`` (F, F); on CPU float32/64 by BLAS ``syrk`` (half the flops of a matmul)."""
    if phi.device.type != "cpu" or phi.dtype not in (torch.float32, torch.float64) or phi.requires_grad:
        return phi.T @ phi
    syrk = blas.dsyrk if phi.dtype == torch.float64 else blas.ssyrk
    # A C-ordered (M, F) phi is the Fortran-ordered (F, M) phi^T: syrk forms A A^T from it
    # without the copy into Fortran order that trans=1 on phi would need (0.1 s of 0.5 s
    # for 6,900 x 1,501).
    upper = torch.from_numpy(syrk(1.0, phi.contiguous().numpy().T, trans=0))   # upper triangle filled
    return upper + torch.triu(upper, 1).T


def _nogil_syrk(kind: str):
    """SciPy's BLAS ``dsyrk``/``ssyrk`` (its Cython table) called through ctypes, which releases
    the GIL for the call (SciPy's Python wrappers hold it), so that a worker thread can form a
    Gram matrix while Python goes on; ``None`` where that table cannot be read."""
    try:
        from scipy.linalg import cython_blas
        capsule = cython_blas.__pyx_capi__[kind + "syrk"]
        get_name = ctypes.pythonapi.PyCapsule_GetName
        get_name.restype, get_name.argtypes = ctypes.c_char_p, [ctypes.py_object]
        get_pointer = ctypes.pythonapi.PyCapsule_GetPointer
        get_pointer.restype, get_pointer.argtypes = ctypes.c_void_p, [ctypes.py_object, ctypes.c_char_p]
        pointer = get_pointer(capsule, get_name(capsule))
    except (ImportError, KeyError, AttributeError, ValueError):           # pragma: no cover - another SciPy
        return None
    real = ctypes.c_double if kind == "d" else ctypes.c_float
    i, r = ctypes.POINTER(ctypes.c_int), ctypes.POINTER(real)
    fn = ctypes.CFUNCTYPE(None, ctypes.c_char_p, ctypes.c_char_p, i, i, r, ctypes.c_void_p, i, r, ctypes.c_void_p,
                          i)(pointer)

    def syrk(a: np.ndarray, c: np.ndarray) -> None:
        """``c += a^T a`` (upper triangle of the Fortran-ordered ``c (F, F)``) for C-ordered ``a (M, F)``."""
        m, f = a.shape
        n_, k_, one = ctypes.c_int(f), ctypes.c_int(m), real(1.0)
        fn(b"U", b"N", ctypes.byref(n_), ctypes.byref(k_), ctypes.byref(one), a.ctypes.data, ctypes.byref(n_),
           ctypes.byref(one), c.ctypes.data, ctypes.byref(n_))

    return syrk


_SYRK = {torch.float64: _nogil_syrk("d"), torch.float32: _nogil_syrk("s")}


class GramAccumulator:
    """``sum_chunks phi^T phi`` accumulated in place: BLAS ``syrk`` into one triangle (CPU
    float32/64, without the GIL where :func:`_nogil_syrk` works), made symmetric once in
    :meth:`total`; elsewhere plain matmuls."""

    def __init__(self, n_features: int, *, dtype: torch.dtype, device) -> None:
        self.blas = torch.device(device).type == "cpu" and dtype in (torch.float32, torch.float64)
        if self.blas:
            self._acc = np.zeros((n_features, n_features), dtype=np.float64 if dtype == torch.float64 else
                                 np.float32, order="F")
            self._nogil = _SYRK[dtype]
            self._syrk = blas.dsyrk if dtype == torch.float64 else blas.ssyrk
        else:
            self._acc = torch.zeros(n_features, n_features, dtype=dtype, device=device)

    def add(self, phi: torch.Tensor) -> None:
        """Add ``phi^T phi`` of ``phi (M, F)``."""
        if not self.blas:
            self._acc.addmm_(phi.T, phi)
            return
        a = np.ascontiguousarray(phi.detach().numpy())
        if self._nogil is not None:
            self._nogil(a, self._acc)
            return
        out = self._syrk(1.0, a.T, beta=1.0, c=self._acc, trans=0, overwrite_c=1)  # pragma: no cover
        if out is not self._acc:                                           # pragma: no cover - BLAS copied
            self._acc[...] = out

    def total(self) -> torch.Tensor:
        """The full symmetric sum ``(F, F)`` (a new tensor)."""
        if not self.blas:
            return self._acc.clone()
        upper = torch.from_numpy(np.ascontiguousarray(self._acc))
        return upper.triu() + upper.triu(1).T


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


def cross_validate(folds: list[Statistics], ridges) -> torch.Tensor:
    """Held-out mean squared error ``(len(ridges),)`` of the ridge readout, per sample and output.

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
    from ._validate import check_positive
    ridges = [check_positive("ridges[i]", b) for b in ridges]
    mse = cross_validate(parts, ridges)
    best = ridges[int(torch.argmin(mse))]
    stats = Statistics.merged(parts)
    readout.ridge = best
    readout.w_out.copy_(ridge_solve(stats, best))
    return stats, {"ridge": best, "ridges": ridges, "cv_mse": mse.tolist(), "folds": len(parts)}
