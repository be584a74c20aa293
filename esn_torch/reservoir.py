"""Sparse reservoir matrices with a fixed in-degree, and their spectral radius.

A reservoir of ``n`` units with in-degree ``d`` is stored as two ``(d, n)``
tensors: ``cols[j, i]`` is the index of the ``j``-th unit feeding unit ``i`` and
``vals[j, i]`` its weight, so

    (W s)_i = sum_j vals[j, i] * s[cols[j, i]].

Memory is ``O(n d)``, and the product is one ``index_select``, one multiply
and a reduction over the short leading axis (contiguous rows, cheaper than
reducing over a trailing axis of size ``d``), all of which autograd and
``torch.func`` handle like any dense op.

The spectral radius is computed, not assumed: densely for small reservoirs,
otherwise as the largest eigenvalue of a power of ``W`` by a thick-restart
(Krylov-Schur) Arnoldi iteration; see :func:`spectral_radius`.
"""
from __future__ import annotations

import math

import numpy as np
import scipy.linalg
import scipy.linalg.lapack
import scipy.sparse
import scipy.sparse.linalg
import torch
from threadpoolctl import threadpool_limits

from .errors import ConfigError

#: Below this many units the spectral radius comes from a dense eigensolve
#: (exact, O(n^3) but cheap, and blind to the crowding described below).
DENSE_EIG_MAX_UNITS = 600

#: Above it, the radius is ``s * |mu|^(1/m)`` for ``mu`` the largest eigenvalue of
#: ``(W / s)^RADIUS_POWER``: the outer eigenvalues of a random sparse matrix crowd
#: near one circle (moduli 1e-4 apart at 1e5 units), and the power keeps their
#: order while turning ratios into ratios**m, so that a short basis resolves them;
#: m cheap sparse products replace m costly basis vectors. 20-30 need the fewest
#: sparse products (at tol 1e-6 ~4200 at 1e5 units, ~1500 at 1e4); 50 needs ~10%
#: more, 100 ~30%.
RADIUS_POWER = 30

#: Krylov basis size, and Ritz vectors kept at a restart (the largest half): keeping
#: many is what keeps the largest eigenvalue from being filtered out while it is
#: still unresolved. ARPACK keeps about k: on W with k=6, ncv=40, tol=1e-12 it
#: returned a smaller eigenvalue for 8 of 30 draws at 1e4 units and 5 of 10 at 2e4
#: (by up to 0.8%), and on the power with k=2, ncv=20 for 1 of 4 at 1e5.
KRYLOV_BASIS, KRYLOV_KEEP = 40, 20

#: Converged when the largest Ritz pair's residual is below this, relative to it
#: (on the power, so the radius, an m-th root, is better still): with float64
#: products 1e-10, which gives the radius to ~1e-12 of dense eigvals for ~1.4x
#: the products of 1e-6 (~5e-9), still well under a second below 2e4 units ...
KRYLOV_TOL = 1e-10

#: ... and with float32 products (below) 1e-6, above their rounding floor: ~1e-8
#: (1e-5 gives 5e-8 for 15% fewer products).
KRYLOV_TOL_FLOAT32 = 1e-6

#: Ritz residuals are only trusted from this basis size on (a cheap guard, under
#: the ~20 products that the smallest reservoirs above the dense limit need).
KRYLOV_MIN_BASIS = 8

#: Give up after this many products with the power (the most seen: 161 at 1e5
#: units, 128 at 1e4; 1000 is some 15-30 s at 1e5) and use the fallbacks below.
KRYLOV_MAX_OPS = 1000

#: Classical Gram-Schmidt, repeated only if the first pass left less than this
#: fraction of the vector's norm (the Daniels-Gragg-Kaufman-Stewart test): with
#: the power, the new vector is nearly orthogonal already (~0.99 of it is left).
REORTH_RATIO = 1 / math.sqrt(2)

#: From this many units on, the products with the power run in float32 (half the
#: memory traffic of these memory-bound products: 4.7 s against 8.8 s at 1e5 units)
#: and the radius is then a Rayleigh-Ritz value of the float64 power on the span
#: of the converged Ritz vector. The float32 error shrinks with the size (the
#: rounding averages out over delocalised eigenvectors): 4e-8 at 600 units, 3e-9
#: at 2e4, 1e-9 at 1e5; below 2e4 float64 costs under a second.
FLOAT32_MIN_UNITS = 20_000

#: If the iteration does not converge: a dense eigensolve up to this many units
#: (O(n^3): some 5 s at 2000 units on 2 cores, 45 s at 4000; not further) ...
DENSE_FALLBACK_MAX_UNITS = 4000

#: ... and above it ARPACK on the float64 power: an independent method, wide basis,
#: slower; it raises ``ArpackNoConvergence`` if it fails too.
ARPACK_FALLBACK_K, ARPACK_FALLBACK_NCV, ARPACK_FALLBACK_MAXITER = 6, 40, 1000

#: Rounds of resampling the rows of a sparse draw that repeat a source, before the rows
#: left are drawn as permutations (the usual draw needs one or two rounds).
RESAMPLE_ROUNDS = 100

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
    for _ in range(RESAMPLE_ROUNDS):  # resample rows with a repeated source; few and shrinking
        srt = cols.sort(dim=1).values
        bad = (srt[:, 1:] == srt[:, :-1]).any(dim=1).nonzero().flatten()
        if bad.numel() == 0:
            return cols
        cols[bad] = torch.randint(0, n, (bad.numel(), degree), generator=generator)
    # Rows still repeating (a degree near sqrt(n) or above makes repeats likely in every row):
    # a permutation for each of them alone, so that the rows drawn above are kept.
    srt = cols.sort(dim=1).values
    bad = (srt[:, 1:] == srt[:, :-1]).any(dim=1).nonzero().flatten()
    if bad.numel():
        cols[bad] = torch.rand(bad.numel(), n, generator=generator).argsort(dim=1)[:, :degree]
    return cols


def to_scipy(cols: torch.Tensor, vals: torch.Tensor, n: int) -> scipy.sparse.csr_matrix:
    """The reservoir ``(d, n)`` buffers as an ``(n, n)`` scipy CSR matrix (row i = inputs of unit i)."""
    rows = np.tile(np.arange(n), cols.shape[0])
    return scipy.sparse.csr_matrix(
        (vals.detach().cpu().double().numpy().ravel(), (rows, cols.cpu().numpy().ravel())), shape=(n, n)
    )


def spectral_radius(cols: torch.Tensor, vals: torch.Tensor, n: int) -> float:
    """Largest eigenvalue modulus of the reservoir matrix, computed, not assumed.

    Deterministic: the same buffers give the same value (fixed start vector).
    """
    if n == 0:
        return 0.0
    mat = to_scipy(cols, vals, n)
    if n <= DENSE_EIG_MAX_UNITS:
        return _dense_radius(mat)
    m = RADIUS_POWER
    # m normalised power steps from a fixed random vector: their mean log growth
    # is the scale s that keeps (W/s)^m near 1 (no overflow, no underflow), and
    # the end vector, already tilted towards the outer eigenvectors, starts the
    # Krylov basis.
    x = np.random.default_rng(0).standard_normal(n)
    log_growth = 0.0
    for _ in range(m):
        x = mat @ x
        norm = float(np.linalg.norm(x))
        if norm == 0.0:  # W^m x = 0 for a random x: W is nilpotent
            return 0.0
        log_growth += math.log(norm)
        x /= norm
    scale = math.exp(log_growth / m)
    exact = mat * (1.0 / scale)
    single = n >= FLOAT32_MIN_UNITS
    fast = exact.astype(np.float32) if single else exact

    def power(matrix: scipy.sparse.csr_matrix, v: np.ndarray) -> np.ndarray:
        v = v.astype(matrix.dtype)
        for _ in range(m):
            v = matrix @ v
        return v.astype(np.float64, copy=False)

    # One BLAS thread: the basis products are small and memory-bound, and with two
    # threads on a busy 2-core machine the whole took 2.7x as long (1e5 units).
    with threadpool_limits(1, user_api="blas"):
        try:
            span = _krylov_schur_top(lambda v: power(fast, v), x, KRYLOV_TOL_FLOAT32 if single else KRYLOV_TOL)
        except _NoConvergence:
            if n <= DENSE_FALLBACK_MAX_UNITS:
                return _dense_radius(mat)
            op = scipy.sparse.linalg.LinearOperator((n, n), matvec=lambda v: power(exact, v), dtype=np.float64)
            ev = scipy.sparse.linalg.eigs(op, k=ARPACK_FALLBACK_K, which="LM", return_eigenvectors=False,
                                          tol=KRYLOV_TOL, ncv=ARPACK_FALLBACK_NCV, v0=x,
                                          maxiter=ARPACK_FALLBACK_MAXITER)
            return scale * float(np.abs(ev).max()) ** (1.0 / m)
        # Rayleigh-Ritz with the float64 power on the span of the top Ritz vector
        # (one column for a real eigenvalue, two for a complex pair): m products a
        # column; it cuts the float32 error about 3x (2e-8 to 7e-9 at 1e4 units).
        image = np.column_stack([power(exact, q) for q in span.T])
        top = float(np.abs(np.linalg.eigvals(span.T @ image)).max())
    return scale * top ** (1.0 / m)


def _dense_radius(mat: scipy.sparse.csr_matrix) -> float:
    return float(np.abs(np.linalg.eigvals(mat.toarray())).max())


class _NoConvergence(RuntimeError):
    pass


def _krylov_schur_top(op, v0: np.ndarray, tol: float) -> np.ndarray:
    """Orthonormal ``(n, 1 or 2)`` basis of the Ritz vector of ``op``'s largest-modulus eigenvalue.

    Krylov-Schur (Stewart 2001) in real arithmetic: Arnoldi up to ``KRYLOV_BASIS``
    vectors, then a restart that keeps the Schur vectors of the ``KRYLOV_KEEP``
    largest Ritz values; done when the largest Ritz value's residual is below
    ``tol`` relative to it, or when the basis spans an invariant subspace.
    """
    n = v0.shape[0]
    size = min(KRYLOV_BASIS, n - 1)
    keep = max(1, min(KRYLOV_KEEP, size // 2))
    basis = np.empty((size + 1, n))  # rows are the basis vectors
    hess = np.zeros((size + 1, size))
    basis[0] = v0 / np.linalg.norm(v0)
    k = 0
    for _ in range(KRYLOV_MAX_OPS):
        j = k
        w = op(basis[j])
        w_norm = np.linalg.norm(w)
        h = basis[: j + 1] @ w
        w -= h @ basis[: j + 1]
        beta = np.linalg.norm(w)
        if beta < REORTH_RATIO * w_norm:
            h2 = basis[: j + 1] @ w
            w -= h2 @ basis[: j + 1]
            h += h2
            beta = np.linalg.norm(w)
        hess[: j + 1, j], hess[j + 1, j] = h, beta
        ritz, vecs = np.linalg.eig(hess[: j + 1, : j + 1])
        i = int(np.argmax(np.abs(ritz)))
        invariant = beta <= 1e-12 * max(w_norm, np.finfo(float).tiny)
        if invariant or (j + 1 >= KRYLOV_MIN_BASIS and beta * abs(vecs[j, i]) <= tol * abs(ritz[i])):
            u = vecs[:, i] @ basis[: j + 1]
            cols = [u.real, u.imag] if ritz[i].imag != 0 else [u.real]
            return np.linalg.qr(np.column_stack(cols))[0]
        basis[j + 1] = w / beta
        k = j + 1
        if k == size:
            k = _restart(basis, hess, keep)
    raise _NoConvergence(f"no convergence in {KRYLOV_MAX_OPS} products")


def _restart(basis: np.ndarray, hess: np.ndarray, keep: int) -> int:
    """Thick restart in place: keep the Schur vectors of the ``keep`` largest Ritz values; return their number."""
    size = hess.shape[1]
    t, z = scipy.linalg.schur(hess[:size], output="real")
    # moduli per diagonal position (a 2x2 block is a complex pair: modulus sqrt(det))
    blocks, i = [], 0
    while i < size:
        b = 2 if i + 1 < size and t[i + 1, i] != 0.0 else 1
        mod = math.sqrt(abs(np.linalg.det(t[i:i + 2, i:i + 2]))) if b == 2 else abs(t[i, i])
        blocks.append((mod, i, b))
        i += b
    select = np.zeros(size, dtype=np.int32)
    chosen = 0
    for _, i, b in sorted(blocks, key=lambda blk: -blk[0]):  # largest first, pairs never split
        if chosen >= keep:
            break
        select[i:i + b] = 1
        chosen += b
    t, z, *_, k, _s, _sep, info = scipy.linalg.lapack.dtrsen(select, t, z, job="N")
    if info != 0:  # pragma: no cover - LAPACK could not reorder (eigenvalues too close)
        raise _NoConvergence("Schur reordering failed")
    residual = hess[size, size - 1] * z[size - 1, :k]
    basis[:k] = z[:, :k].T @ basis[:size]
    basis[k] = basis[size]
    hess[:] = 0.0
    hess[:k, :k] = t[:k, :k]
    hess[k, :k] = residual
    return k


def make_reservoir(
    n: int, degree: int, radius: float, generator: torch.Generator, dtype: torch.dtype
) -> tuple[torch.Tensor, torch.Tensor]:
    """Draw ``(cols, vals)``, each ``(degree, n)``: uniform(-1, 1) weights rescaled to spectral radius ``radius``."""
    cols = sample_fixed_indegree(n, degree, generator).T.contiguous()
    vals = (torch.rand(n, degree, generator=generator, dtype=torch.float64) * 2 - 1).T.contiguous()
    raw = spectral_radius(cols, vals, n)
    if raw < MIN_RAW_RADIUS:
        raise ConfigError(
            f"the drawn reservoir (n={n}, degree={degree}) has spectral radius {raw:.3g}, "
            "too small to rescale; use another seed or a larger degree"
        )
    return cols, (vals * (radius / raw)).to(dtype)
