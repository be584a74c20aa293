"""RLS under forgetting on a long run whose data stop exciting most directions: no wind-up."""
import torch

from esn_torch import RLS


def test_ten_thousand_steps_with_forgetting_stay_finite_and_bounded():
    """10,000 updates at forgetting 0.95 whose features excite one direction only after the first
    100 steps: unbounded, ``P`` would grow as ``0.95^-k`` (1e222 at the end) in the other directions;
    with the trace bound it stays at most ``max_trace`` and positive definite, and the readout finite."""
    f64, F = torch.float64, 8
    g = torch.Generator().manual_seed(0)
    rls = RLS(F, forgetting=0.95, ridge=1.0, dtype=f64)
    W = torch.zeros(1, F, dtype=f64)
    w_true = torch.randn(F, generator=g, dtype=f64)
    for k in range(10_000):
        phi = torch.randn(F, generator=g, dtype=f64) if k < 100 else torch.eye(F, dtype=f64)[0] * (1 + (k % 3))
        target = (w_true @ phi).reshape(1)
        rls.update(W, phi, target)
        if k % 1000 == 999:
            P = rls.covariance()
            assert bool(torch.isfinite(P).all()) and float(P.trace()) <= rls.max_trace * (1 + 1e-9)
            assert float(torch.linalg.eigvalsh(P).min()) > 0
    assert rls.rescales > 9000 and bool(torch.isfinite(W).all())                      # the bound acted throughout
    assert abs(float(W[0, 0]) - float(w_true[0])) < 1.0


def test_float32_with_forgetting_tracks_float64_over_a_long_run():
    """With forgetting ``P = c P_s`` grows ``c`` as ``lam^-k`` under steady excitation while ``P_s``
    shrinks; a float32 ``P_s`` must be folded long before it underflows (float32's smallest normal
    is 1.2e-38): 6,000 well-conditioned updates at 0.98, then the target's sign flipped."""
    import numpy as np

    rng = np.random.default_rng(0)
    F, T = 4, 6000
    Phi = rng.standard_normal((T, F))
    w = rng.standard_normal(F)
    rs = {dt: RLS(F, forgetting=0.98, ridge=1.0, dtype=dt) for dt in (torch.float32, torch.float64)}
    Ws = {dt: torch.zeros(1, F, dtype=dt) for dt in rs}
    for sign, steps in ((1.0, T), (-1.0, 300)):
        Y = sign * Phi @ w
        for t in range(steps):
            for dt, r in rs.items():
                r.update(Ws[dt], torch.tensor(Phi[t], dtype=dt), torch.tensor(Y[t:t + 1], dtype=dt))
        W32, W64 = Ws[torch.float32].double(), Ws[torch.float64]
        assert bool(torch.isfinite(W32).all()) and rs[torch.float32].skipped == 0
        assert float((W32 - W64).abs().max()) < 1e-3 and float((W64[0] - sign * torch.tensor(w)).abs().max()) < 1e-2
    assert rs[torch.float32].scale_folds > 0


def test_a_step_whose_covariance_lost_its_definiteness_is_skipped_whole():
    """``lam + phi' P phi <= 0`` (``P`` indefinite, as float32 rounding on collinear features can make
    it): the step is skipped, the readout and ``P`` left as they were, on the BLAS path and the generic one."""
    f64, F = torch.float64, 3
    for blas in (True, False):
        rls = RLS(F, ridge=1.0, dtype=f64)
        rls.reset(-torch.eye(F, dtype=f64))
        if not blas:
            rls._blas = lambda: None
        W = torch.zeros(1, F, dtype=f64)
        P = rls.P.clone()
        err = rls.update(W, torch.ones(F, dtype=f64), torch.ones(1, dtype=f64))
        assert torch.isnan(err).all() and rls.skipped == 1 and rls.updates == 0
        assert torch.equal(W, torch.zeros(1, F, dtype=f64)) and torch.equal(rls.P, P)
        rls.prepare(torch.ones(F, dtype=f64))
        assert rls.gain is None
