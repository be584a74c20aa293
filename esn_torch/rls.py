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
is folded back into ``P_s`` only when it leaves ``[1 / b, b]``, ``b`` of :data:`FOLD_AT` for
``P``'s dtype (``P_s`` shrinks as ``c`` grows, and a float32 ``P_s`` would underflow long before
``c`` reached a float64's bound).

A step whose features are not finite, or whose ``lam + phi^T g`` is not a finite number > 0
(``P`` no longer positive definite: rounding in float32 on collinear features can do it), is
skipped: the readout and ``P`` are left as they were, and it is counted in ``skipped``.

**In three parts, for a real-time loop.** Only the weight update needs the
target ``y``; the gain and the covariance update need only ``phi``, which a
closed loop knows once the input is applied, before the next measurement. So
:meth:`RLS.update` is :meth:`RLS.prepare` (``g = P phi``, ``W phi``; before the
measurement), :meth:`RLS.correct` (``W += (y - W phi) k^T``, two small vector
operations; after it) and :meth:`RLS.commit` (the covariance update, the costly
rank-one pass over ``P``; any time before the next ``prepare``, which runs it
itself). Used so, the same arithmetic in the same order as :meth:`RLS.update`.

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
from dataclasses import dataclass

import numpy as np
import torch
from scipy.linalg import blas

from .errors import CallOrderError, ShapeError
from .validate import check_int, check_number, check_positive

_BLAS = {torch.float64: (blas.dsymv, blas.dsyr), torch.float32: (blas.ssymv, blas.ssyr)}

#: ``P = c P_s``: ``c`` is folded into ``P_s`` when it leaves ``[1 / b, b]``, ``b`` by ``P``'s dtype (a
#: dtype not listed: :data:`FOLD_OTHER`), far inside the range where ``P_s`` could under- or overflow.
FOLD_AT = {torch.float64: 1e100, torch.float32: 1e10, torch.bfloat16: 1e10}
#: The fold bound of a dtype not in :data:`FOLD_AT` (float16).
FOLD_OTHER = 1e2


@dataclass
class _Step:
    """A step of :meth:`RLS.prepare`: the features ``phi``, ``g = P phi`` (a tensor, and its numpy array
    on the BLAS path), ``denom = lam + phi' g`` and ``W phi`` (``None`` without a weight); ``g`` is
    ``None`` for non-finite features (the step is then skipped)."""

    phi: torch.Tensor
    g: torch.Tensor | None = None
    g_np: np.ndarray | None = None
    denom: float | None = None
    w_phi: torch.Tensor | None = None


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
        ``update(weight (O, F), phi (F,), y (O,))`` -> prediction error ``(O,)``;
        ``prepare(phi (F,))``, then ``correct(weight (O, F), y (O,))`` -> the same error.
    """

    def __init__(self, n_features: int, *, forgetting: float = 1.0, ridge: float = 1e-4,
                 max_trace: float | None = None,
                 dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> None:
        super().__init__()
        check_int("n_features", n_features, 1)
        forgetting = check_number("forgetting", forgetting, low=0.0, high=1.0, low_open=True)
        ridge = check_positive("ridge", ridge)
        self.n_features = n_features
        self.forgetting = forgetting
        self.ridge = ridge
        self.max_trace = check_positive("max_trace", float(n_features / ridge if max_trace is None else max_trace))
        self.rescales = 0
        self.scale_folds = 0
        self.register_buffer("P", torch.eye(n_features, dtype=dtype, device=device) / ridge)
        self.register_buffer("scale", torch.ones((), dtype=torch.float64, device=device))
        self._work: torch.Tensor | None = None
        self._prepared: _Step | None = None
        self._pending: _Step | None = None                               # corrected, P not updated yet
        self.updates = 0
        self.skipped = 0

    #: Plain attributes written every step: set without ``nn.Module``'s registry checks (several
    #: microseconds a write); none of them is ever a parameter, buffer or module.
    _PLAIN = frozenset({"_prepared", "_pending", "_work", "updates", "skipped", "rescales", "scale_folds"})

    def __setattr__(self, name: str, value) -> None:
        if name in RLS._PLAIN:
            object.__setattr__(self, name, value)
        else:
            super().__setattr__(name, value)

    def extra_repr(self) -> str:
        return f"n_features={self.n_features}, forgetting={self.forgetting}, ridge={self.ridge}"

    @torch.no_grad()
    def reset(self, P0: torch.Tensor | None = None) -> None:
        """Set ``P`` to ``P0`` (symmetrised copy) or to ``I / beta``; drop any prepared step."""
        self._prepared = self._pending = None
        self.scale.fill_(1.0)
        if P0 is None:
            self.P.copy_(torch.eye(self.n_features, dtype=self.P.dtype, device=self.P.device) / self.ridge)
        else:
            if P0.shape != self.P.shape:
                raise ShapeError(f"P0 must have shape {tuple(self.P.shape)}, got {tuple(P0.shape)}")
            self.P.copy_((P0 + P0.T) / 2)

    def covariance(self) -> torch.Tensor:
        """The full symmetric ``P = c P_s`` (from the maintained lower triangle of ``P_s``)."""
        self.commit()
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
        self.prepare(phi, weight)
        err = self.correct(weight, y)
        self.commit()
        return err

    @torch.no_grad()
    def prepare(self, phi: torch.Tensor, weight: torch.Tensor | None = None) -> None:
        """The part of a step that needs only the features: commit the previous step, then
        ``g = P phi`` and ``denom = lam + phi^T g`` (and ``W phi`` when ``weight`` is given, which
        :meth:`correct` then needs unchanged)."""
        self.commit()
        F = self.n_features
        if phi.shape != (F,):
            raise ShapeError(f"expected phi ({F},), got {tuple(phi.shape)}")
        if not bool(torch.isfinite(phi).all()):
            self._prepared = _Step(phi)
            return
        c = float(self.scale)
        kernels = self._blas()
        if kernels is not None:
            Pt = self.P.numpy().T                                          # F-order view; its upper = P's lower
            g_np = kernels[0](c, Pt, phi.detach().numpy(), lower=0)        # (F,) = c P_s phi = P phi
            g = torch.from_numpy(g_np)
        else:
            g_np, g = None, (self.P @ phi) * c                             # (F,)
        denom = self.forgetting + float(torch.dot(phi, g))
        if not (denom > 0.0 and math.isfinite(denom)):                    # P lost its definiteness
            self._prepared = _Step(phi)
            return
        self._prepared = _Step(phi, g, g_np, denom, None if weight is None else weight @ phi)

    @property
    def gain(self) -> tuple[torch.Tensor, float] | None:
        """``(g, denom)`` of the prepared step (the gain is ``k = g / denom``), or ``None``."""
        p = self._prepared
        return None if p is None or p.g is None else (p.g, p.denom)

    @property
    def prepared_step(self) -> tuple[np.ndarray, float, np.ndarray] | None:
        """``(g, denom, W phi)`` of the prepared step as numpy arrays (views), where it was prepared on
        the BLAS path with a weight and finite features; else ``None``. For a caller that applies the
        correction ``W += (y - W phi) g' / denom`` itself, fused with other work, and then calls
        :meth:`corrected`."""
        p = self._prepared
        if p is None or p.g_np is None or p.w_phi is None or p.w_phi.dtype != torch.float64:
            return None
        return p.g_np, p.denom, p.w_phi.numpy()

    def corrected(self) -> None:
        """Take the prepared step (:attr:`prepared_step`) as corrected by the caller; its covariance
        update waits for :meth:`commit`, as after :meth:`correct`."""
        d = self.__dict__                                                  # plain attributes (_PLAIN), set
        p = d["_prepared"]                                                 # as object.__setattr__ would: this
        if p is None or p.g_np is None:                                    # lies between a measurement and
            raise CallOrderError("corrected() needs a step prepared on the BLAS path first")   # its input
        d["_pending"], d["_prepared"], d["updates"] = p, None, d["updates"] + 1

    def correct(self, weight: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """The part that needs the target: ``W += (y - W phi) k^T`` in place with the prepared
        gain; returns the a-priori error. The covariance update waits for :meth:`commit`."""
        if self._prepared is None:
            raise CallOrderError("correct() needs a prepare(phi) first")
        p, self._prepared = self._prepared, None
        F = self.n_features
        if y.dim() != 1 or weight.shape != (y.shape[0], F):
            raise ShapeError(f"expected weight (O, {F}), y (O,); got {tuple(weight.shape)}, {tuple(y.shape)}")
        if p.g_np is not None and weight.dtype == y.dtype == torch.float64 and not weight.requires_grad \
                and weight.is_contiguous():                                # small products in numpy
            yn = y.detach().numpy()
            if not np.isfinite(yn.sum()):
                self.skipped += 1
                return torch.full_like(y, float("nan"))
            err = yn - (weight.numpy() @ p.phi.numpy() if p.w_phi is None else p.w_phi.numpy())
            W = weight.numpy()
            W += np.multiply.outer(err / p.denom, p.g_np)                   # W += err k^T
            err = torch.from_numpy(err)
        else:
            if p.g is None or not bool(torch.isfinite(y).all()):
                self.skipped += 1
                return torch.full_like(y, float("nan"))
            with torch.no_grad():
                err = y - (weight @ p.phi if p.w_phi is None else p.w_phi)  # (O,)
                weight.addr_(err, p.g, alpha=1.0 / p.denom)                 # W += err k^T
        self._pending = p
        self.updates += 1
        return err

    @torch.no_grad()
    def commit(self) -> None:
        """Apply the covariance update of the last :meth:`correct` (no-op when there is none)."""
        if self._pending is None:
            return
        q, self._pending = self._pending, None
        g, g_np, denom = q.g, q.g_np, q.denom
        c = float(self.scale)                                              # as at the correction: only commit,
        # reset (which drops the pending step) and a loaded state change it
        kernels = self._blas()
        if g_np is not None and kernels is not None:
            Pt = self.P.numpy().T
            out = kernels[1](-1.0 / (c * denom), g_np, lower=0, a=Pt, overwrite_a=1)   # P_s -= g g^T / (c denom)
            if not np.shares_memory(out, Pt):                              # pragma: no cover - BLAS copied
                Pt[...] = out
        else:
            if self._work is None or self._work.shape != self.P.shape:
                self._work = torch.empty_like(self.P)
            h = g / math.sqrt(c * denom)
            torch.outer(h, h, out=self._work)                              # (F, F), in the workspace
            self.P.sub_(self._work)                                        # P_s -= g g^T / (c denom)
        if self.forgetting != 1.0:
            c /= self.forgetting                                           # P <- P / lam, lazily
            # (numpy on the BLAS path: see the note below on threads)
            trace = c * float(np.trace(self.P.numpy()) if kernels is not None else self.P.diagonal().sum())
            if trace > self.max_trace:                                     # no wind-up in unexcited directions
                c *= self.max_trace / trace
                self.rescales += 1
            b = FOLD_AT.get(self.P.dtype, FOLD_OTHER)
            if not 1.0 / b <= c <= b:                                      # fold c into P_s (rare)
                # On the BLAS path this stays in numpy (single-threaded): a
                # multi-threaded torch op right after an OpenBLAS call competes with
                # OpenBLAS's still-spinning threads for the cores.
                P = self.P.numpy() if kernels is not None else self.P
                P *= c
                c = 1.0
                self.scale_folds += 1
            self.scale.fill_(c)
