"""The spectral radius of sparse reservoirs above the dense-eigensolve size.

Reference: ``np.linalg.eigvals`` on the dense matrix (one BLAS thread, so that a
busy machine does not oversubscribe). The outer eigenvalues of these matrices
crowd near one circle, so a method that returns *an* outer eigenvalue rather
than *the* largest one fails these checks by 1e-4 to 1e-2, far outside ``REL``.
"""
from __future__ import annotations

import functools

import numpy as np
import pytest
import scipy.sparse.linalg
import torch
from threadpoolctl import threadpool_limits

from esn_torch import reservoir
from esn_torch.reservoir import sample_fixed_indegree, spectral_radius, to_scipy

#: Agreement asked of the sparse path with float64 products (below
#: ``FLOAT32_MIN_UNITS``; the worst seen against dense eigvals over 175 draws of
#: 601 to 4000 units was 1.2e-12) ...
REL = 1e-10

#: ... and with the float32 products of large reservoirs (worst seen 4e-8 at 601
#: units, 8e-9 at 800-4000; 3e-9 at 2e4 and 1e-9 at 1e5 against wide-basis runs).
REL_FLOAT32 = 1e-7

ABOVE_DENSE = reservoir.DENSE_EIG_MAX_UNITS + 1


@functools.lru_cache(maxsize=None)
def draw(n: int, seed: int, degree: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    """The unscaled ``(cols, vals)`` that ``make_reservoir`` draws for ``seed`` (``ESN(seed=...)``)."""
    gen = torch.Generator().manual_seed(seed)
    cols = sample_fixed_indegree(n, degree, gen).T.contiguous()
    vals = (torch.rand(n, degree, generator=gen, dtype=torch.float64) * 2 - 1).T.contiguous()
    return cols, vals


@functools.lru_cache(maxsize=None)
def dense_radius(n: int, seed: int, degree: int = 3) -> float:
    cols, vals = draw(n, seed, degree)
    with threadpool_limits(1, user_api="blas"):
        return float(np.abs(np.linalg.eigvals(to_scipy(cols, vals, n).toarray())).max())


@pytest.mark.parametrize("n,seed", [(ABOVE_DENSE, 0), (ABOVE_DENSE, 1), (ABOVE_DENSE, 2),
                                    (800, 0), (800, 1), (1000, 2)])
def test_matches_dense_eigvals(n, seed):
    assert spectral_radius(*draw(n, seed), n) == pytest.approx(dense_radius(n, seed), rel=REL)


@pytest.mark.parametrize("degree", [1, 2, 10])
def test_matches_dense_eigvals_other_degrees(degree):
    n = ABOVE_DENSE
    assert spectral_radius(*draw(n, 5, degree), n) == pytest.approx(dense_radius(n, 5, degree), rel=REL)


@pytest.mark.parametrize("seed", [0, 1])
def test_float32_products_match_dense_eigvals(monkeypatch, seed):
    """The float32 products that large reservoirs use, here at a size where dense eigvals is cheap."""
    monkeypatch.setattr(reservoir, "FLOAT32_MIN_UNITS", 0)
    assert spectral_radius(*draw(800, seed), 800) == pytest.approx(dense_radius(800, seed), rel=REL_FLOAT32)


@pytest.mark.parametrize("n,seed,radius", [
    # Larger than the value that the former ARPACK settings (k=6, ncv=40, tol=1e-12)
    # returned for these draws (1.0100375 and 1.0026263): eigenvalues they missed,
    # confirmed by eigenpair residuals of 1e-15 and by two wide-basis runs.
    (10_000, 4, 1.0121368958597263),
    (10_000, 29, 1.0081782231714884),
])
def test_finds_the_largest_of_crowded_outer_eigenvalues(n, seed, radius):
    assert spectral_radius(*draw(n, seed), n) == pytest.approx(radius, rel=REL)


@pytest.mark.parametrize("n", [3000, reservoir.FLOAT32_MIN_UNITS])
def test_deterministic(n):
    cols, vals = draw(n, 7)
    first = spectral_radius(cols, vals, n)
    assert spectral_radius(cols.clone(), vals.clone(), n) == first
    assert spectral_radius(cols, vals, n) == first


def test_no_convergence_falls_back_to_dense(monkeypatch):
    monkeypatch.setattr(reservoir, "KRYLOV_MAX_OPS", 2)
    calls = []
    dense = reservoir._dense_radius
    monkeypatch.setattr(reservoir, "_dense_radius", lambda mat: calls.append(mat.shape) or dense(mat))
    n = ABOVE_DENSE
    assert spectral_radius(*draw(n, 0), n) == pytest.approx(dense_radius(n, 0), rel=1e-12)
    assert calls == [(n, n)]


def test_no_convergence_above_dense_fallback_uses_arpack(monkeypatch):
    monkeypatch.setattr(reservoir, "KRYLOV_MAX_OPS", 2)
    monkeypatch.setattr(reservoir, "DENSE_FALLBACK_MAX_UNITS", 0)
    calls = []
    eigs = scipy.sparse.linalg.eigs
    monkeypatch.setattr(scipy.sparse.linalg, "eigs", lambda *a, **kw: calls.append(kw) or eigs(*a, **kw))
    assert spectral_radius(*draw(800, 0), 800) == pytest.approx(dense_radius(800, 0), rel=REL)
    assert len(calls) == 1


def test_make_reservoir_rescales_to_the_radius():
    n, radius = 800, 0.9
    cols, vals = reservoir.make_reservoir(n, 3, radius, torch.Generator().manual_seed(1), torch.float64)
    with threadpool_limits(1, user_api="blas"):
        dense = np.abs(np.linalg.eigvals(to_scipy(cols, vals, n).toarray())).max()
    assert dense == pytest.approx(radius, rel=REL)


def test_empty_and_zero_matrices():
    assert spectral_radius(torch.zeros(3, 0, dtype=torch.long), torch.zeros(3, 0, dtype=torch.float64), 0) == 0.0
    cols, vals = draw(ABOVE_DENSE, 0)
    assert spectral_radius(cols, torch.zeros_like(vals), ABOVE_DENSE) == 0.0
