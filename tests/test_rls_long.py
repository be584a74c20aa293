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
