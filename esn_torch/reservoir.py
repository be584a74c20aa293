"""Sparse reservoir matrices with a fixed in-degree, and their spectral radius.

A reservoir of ``n`` units with in-degree ``d`` is stored as two ``(d, n)``
tensors: ``cols[j, i]`` is the index of the ``j``-th unit feeding unit ``i`` and
``vals[j, i]`` its weight, so

    (W s)_i = sum_j vals[j, i] * s[cols[j, i]].

Memory is ``O(n d)``, and the product is one ``index_select``, one multiply
and a reduction over the short leading axis (about 4x faster than reducing
over a trailing axis of size ``d``), all of which autograd and ``torch.func``
handle like any dense op.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse
import scipy.sparse.linalg
import torch

from ._validate import ESNConfigError

#: Below this many units the spectral radius comes from a dense eigensolve
#: (exact, O(n^3) but cheap); above it from ARPACK on the sparse matrix.
DENSE_EIG_MAX_UNITS = 600

#: ARPACK settings for the spectral radius: eigenvalues asked for, Krylov basis size.
ARPACK_K, ARPACK_NCV = 6, 40

#: A reservoir whose unscaled radius is below this is (numerically) nilpotent
#: and cannot be rescaled to a requested radius.
MIN_RAW_RADIUS = 1e-10


def sample_fixed_indegree(n: int, degree: int, generator: torch.Generator) -> torch.Tensor:
    """Distinct source indices for each of ``n`` rows: ``(n, degree)`` int64.

    Self-connections are allowed (as in most ESN libraries); within a row no
    source repeats, so each unit has exactly ``degree`` incoming weights.
    """
    if degree * 4 >= n:  # dense enough that a per-row permutation is cheap
        return torch.rand(n, n, generator=generator).argsort(dim=1)[:, :degree].contiguous()
    cols = torch.randint(0, n, (n, degree), generator=generator)
    for _ in range(100):  # resample rows with a repeated source; few and shrinking
        srt = cols.sort(dim=1).values
        bad = (srt[:, 1:] == srt[:, :-1]).any(dim=1).nonzero().flatten()
        if bad.numel() == 0:
            return cols
        cols[bad] = torch.randint(0, n, (bad.numel(), degree), generator=generator)
    raise RuntimeError("could not draw distinct reservoir connections")  # pragma: no cover


def to_scipy(cols: torch.Tensor, vals: torch.Tensor, n: int) -> scipy.sparse.csr_matrix:
    """The reservoir ``(d, n)`` buffers as an ``(n, n)`` scipy CSR matrix (row i = inputs of unit i)."""
    rows = np.tile(np.arange(n), cols.shape[0])
    return scipy.sparse.csr_matrix(
        (vals.detach().cpu().double().numpy().ravel(), (rows, cols.cpu().numpy().ravel())), shape=(n, n)
    )


def spectral_radius(cols: torch.Tensor, vals: torch.Tensor, n: int) -> float:
    """Largest eigenvalue modulus of the reservoir matrix, computed, not assumed."""
    mat = to_scipy(cols, vals, n)
    if n <= DENSE_EIG_MAX_UNITS:
        return float(np.abs(np.linalg.eigvals(mat.toarray())).max())
    # The outer eigenvalues of a random sparse matrix crowd near one circle, so
    # ARPACK needs a wide Krylov basis (ARPACK_NCV, not its default 2k+1) and a
    # few eigenvalues to be sure of the largest; a fixed start vector makes it
    # deterministic. Checked against dense eigvals to ~1e-13 up to 2000 units.
    v0 = np.random.default_rng(0).standard_normal(n)
    try:
        ev = scipy.sparse.linalg.eigs(mat, k=ARPACK_K, which="LM", return_eigenvectors=False, tol=1e-12,
                                      ncv=min(n - 1, ARPACK_NCV), v0=v0, maxiter=100 * n)
        return float(np.abs(ev).max())
    except scipy.sparse.linalg.ArpackNoConvergence as err:  # pragma: no cover - rare
        if err.eigenvalues.size:
            return float(np.abs(err.eigenvalues).max())
        if n <= 5000:
            return float(np.abs(np.linalg.eigvals(mat.toarray())).max())
        raise


def make_reservoir(
    n: int, degree: int, radius: float, generator: torch.Generator, dtype: torch.dtype
) -> tuple[torch.Tensor, torch.Tensor]:
    """Draw ``(cols, vals)``, each ``(degree, n)``: uniform(-1, 1) weights rescaled to spectral radius ``radius``."""
    cols = sample_fixed_indegree(n, degree, generator).T.contiguous()
    vals = (torch.rand(n, degree, generator=generator, dtype=torch.float64) * 2 - 1).T.contiguous()
    raw = spectral_radius(cols, vals, n)
    if raw < MIN_RAW_RADIUS:
        raise ESNConfigError(
            f"the drawn reservoir (n={n}, degree={degree}) has spectral radius {raw:.3g}, "
            "too small to rescale; use another seed or a larger degree"
        )
    return cols, (vals * (radius / raw)).to(dtype)
