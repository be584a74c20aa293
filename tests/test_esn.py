"""ESN against independent references: lstsq ridge, dense eigenvalues, the Woodbury identity."""
import warnings

import numpy as np
import pytest
import torch
from conftest import lti_data

from esn_torch import ESN, RLS, ConfigError, NonFiniteError, ShapeError, Statistics, kernels, ridge_solve
from esn_torch.reservoir import to_scipy

f64 = torch.float64


# The paper's reservoir settings, pinned so that these tests do not move with the library's defaults.
PAPER = dict(degree=3, spectral_radius=1.0, leak_rate=0.4, input_scaling=1.0, ridge=1e-4, start="zero")


def make(n=80, **kw):
    kw.setdefault("dtype", f64)
    return ESN(2, 2, n, **{**PAPER, **kw})


def features_after_washout(esn, z, washout):
    return esn.features(esn.run_reservoir(z), z)[washout:]


def test_ridge_matches_lstsq_on_augmented_system():
    esn = make(60, ridge=1e-2)
    z, y = lti_data()
    esn.fit(z, y, washout=10)
    phi = features_after_washout(esn, z, 10)
    F = phi.shape[1]
    # min ||phi W^T - y||^2 + beta ||W||^2  ==  lstsq on [phi; sqrt(beta) I] vs [y; 0]
    A = torch.cat([phi, (1e-2) ** 0.5 * torch.eye(F, dtype=f64)])
    b = torch.cat([y[10:], torch.zeros(F, 2, dtype=f64)])
    ref = torch.linalg.lstsq(A, b, driver="gelsd").solution.T
    torch.testing.assert_close(esn.w_out, ref, rtol=1e-8, atol=1e-10)


def test_several_sequences_equal_concatenation_with_washouts():
    esn = make(50)
    seqs = [lti_data(T, seed=s) for s, T in ((1, 60), (2, 90), (3, 45))]
    stats = esn.statistics([z for z, _ in seqs], [y for _, y in seqs], washout=7)
    phi = torch.cat([features_after_washout(esn, z, 7) for z, _ in seqs])
    y = torch.cat([y[7:] for _, y in seqs])
    torch.testing.assert_close(stats.gram, phi.T @ phi)
    torch.testing.assert_close(stats.cross, phi.T @ y)
    assert stats.count == 60 + 90 + 45 - 3 * 7


def _explicit_cv_mse(esn, seqs, washout, ridges, blocks=None, shape=None):
    """Leave-one-fold-out error from explicit feature matrices and lstsq on the augmented system
    (the penalty ``beta * shape`` per feature, default ``beta`` on each)."""
    phis = [features_after_washout(esn, z, washout) for z, _ in seqs]
    ys = [y[washout:] for _, y in seqs]
    if blocks:                                           # fold j = time block j of every sequence
        phis = [torch.cat(p) for p in zip(*[torch.tensor_split(p, blocks) for p in phis])]
        ys = [torch.cat(y) for y in zip(*[torch.tensor_split(y, blocks) for y in ys])]
    out = []
    for beta in ridges:
        err = 0.0
        for j in range(len(phis)):
            P = torch.cat([p for i, p in enumerate(phis) if i != j])
            Y = torch.cat([y for i, y in enumerate(ys) if i != j])
            F = P.shape[1]
            pen = beta * (torch.ones(F, dtype=f64) if shape is None else shape)
            A = torch.cat([P, torch.diag(pen.sqrt())])
            W = torch.linalg.lstsq(A, torch.cat([Y, torch.zeros(F, Y.shape[1], dtype=f64)]), driver="gelsd").solution
            err += float(((phis[j] @ W - ys[j]) ** 2).sum())
        out.append(err / (sum(p.shape[0] for p in phis) * ys[0].shape[1]))
    return out


@pytest.mark.parametrize("folds", ["sequences", 4])
def test_cross_validation_matches_explicit_refits(folds):
    from esn_torch.ridge import cross_validate
    esn = make(30)
    seqs = [lti_data(T, seed=s) for s, T in ((1, 60), (2, 70), (3, 50))]
    parts = esn.fold_statistics([z for z, _ in seqs], [y for _, y in seqs], washout=5, folds=folds)
    assert len(parts) == (3 if folds == "sequences" else 4)
    ridges = [1e-6, 1e-3, 1e-1, 10.0]
    got = cross_validate(parts, ridges)
    ref = _explicit_cv_mse(esn, seqs, 5, ridges, blocks=None if folds == "sequences" else 4)
    torch.testing.assert_close(got, torch.tensor(ref, dtype=f64), rtol=1e-6, atol=1e-10)
    whole = esn.statistics([z for z, _ in seqs], [y for _, y in seqs], washout=5)
    merged = Statistics.merged(parts)
    torch.testing.assert_close(merged.gram, whole.gram)
    assert merged.count == whole.count


def test_an_input_ridge_factor_penalises_the_direct_input_weights_alone():
    """Against lstsq on the system augmented by ``diag(sqrt(beta_f))``: the fit, the held-out errors,
    and the RLS that continues the fit; the bias and the reservoir keep the ridge itself."""
    from esn_torch.ridge import cross_validate
    esn, plain = make(30, input_ridge_factor=0.01), make(30)
    pen = esn.penalty(2.0)
    assert plain.penalty(2.0) == 2.0 and pen.shape == (esn.n_features,)
    assert torch.equal(pen[:-2], torch.full((esn.n_features - 2,), 2.0, dtype=f64)) and torch.allclose(pen[-2:], torch.tensor(0.02, dtype=f64))
    z, y = lti_data(200)
    stats = esn.fit(z[:120], y[:120], washout=10, ridge=2.0)
    phi = features_after_washout(esn, z, 0)
    A = torch.cat([phi[10:120], torch.diag(pen.sqrt())])
    ref = torch.linalg.lstsq(A, torch.cat([y[10:120], torch.zeros(esn.n_features, 2, dtype=f64)])).solution.T
    torch.testing.assert_close(esn.w_out, ref, rtol=1e-7, atol=1e-9)
    plain.fit(z[:120], y[:120], washout=10, ridge=2.0)
    assert not torch.allclose(plain.w_out, esn.w_out, atol=1e-3)       # the factor changes the fit
    esn.ridge = 2.0
    rls = esn.make_rls(stats)
    for k in range(120, 200):
        rls.update(esn.w_out, phi[k], y[k])
    A = torch.cat([phi[10:], torch.diag(pen.sqrt())])
    ref = torch.linalg.lstsq(A, torch.cat([y[10:], torch.zeros(esn.n_features, 2, dtype=f64)])).solution.T
    torch.testing.assert_close(esn.w_out, ref, rtol=1e-5, atol=1e-7)
    fresh = esn.make_rls()                                              # no data yet: P0 = diag(1 / beta_f)
    torch.testing.assert_close(fresh.P, torch.diag(1.0 / pen))
    seqs = [lti_data(T, seed=s) for s, T in ((1, 60), (2, 70), (3, 50))]
    parts = esn.fold_statistics([z for z, _ in seqs], [y for _, y in seqs], washout=5)
    ridges = [1e-3, 1e-1, 10.0]
    got = cross_validate(parts, ridges, esn.penalty(1.0))
    ref = _explicit_cv_mse(esn, seqs, 5, ridges, shape=esn.penalty(1.0))
    torch.testing.assert_close(got, torch.tensor(ref, dtype=f64), rtol=1e-6, atol=1e-10)
    stats, info = esn.fit_cv([z for z, _ in seqs], [y for _, y in seqs], washout=5, ridges=ridges)
    torch.testing.assert_close(esn.w_out, ridge_solve(stats, esn.penalty(info["ridge"])))
    with pytest.raises(ConfigError, match="input_ridge_factor"):
        make(10, input_ridge_factor=0.0)


def test_fit_cv_picks_a_larger_ridge_for_noisier_targets_and_fits_with_it():
    esn = make(60)
    seqs = [lti_data(120, seed=s) for s in range(4)]
    gen = torch.Generator().manual_seed(0)
    noisy = [(z, y + 0.5 * torch.randn(y.shape, generator=gen, dtype=f64)) for z, y in seqs]
    _, clean = esn.fit_cv([z for z, _ in seqs], [y for _, y in seqs], washout=10)
    stats, info = esn.fit_cv([z for z, _ in noisy], [y for _, y in noisy], washout=10)
    assert info["folds"] == 4 and info["ridge"] == esn.ridge
    assert info["ridge"] > clean["ridge"]
    assert info["cv_mse"][info["ridges"].index(info["ridge"])] == min(info["cv_mse"])
    torch.testing.assert_close(esn.w_out, ridge_solve(stats, info["ridge"]))


def test_fold_and_cv_errors_name_the_problem():
    from esn_torch.ridge import cross_validate
    esn = make(20)
    z, y = lti_data(40)
    with pytest.raises(ConfigError, match="folds"):
        esn.fold_statistics(z, y, folds=1)
    with pytest.raises(ConfigError, match="2 sequences"):
        esn.fold_statistics(z, y, folds="sequences")
    with pytest.raises(ShapeError, match="fewer than 5"):
        esn.fold_statistics(z[:12], y[:12], washout=10, folds=5)
    with pytest.raises(ConfigError, match="ridges"):
        esn.fit_cv(z, y, ridges=[1e-3, -1.0])
    with pytest.raises(ConfigError, match="ridges"):
        cross_validate(esn.fold_statistics(z, y, folds=2), [])


def test_batched_sequences_equal_separate_runs():
    esn = make(40)
    (z1, y1), (z2, y2) = lti_data(50, seed=1), lti_data(50, seed=2)
    zb, yb = torch.stack([z1, z2], 1), torch.stack([y1, y2], 1)          # (T, B, n)
    a = esn.statistics(zb, yb, washout=5)
    b = esn.statistics([z1, z2], [y1, y2], washout=5)
    torch.testing.assert_close(a.gram, b.gram)
    yhat, last = esn(zb)
    assert yhat.shape == (50, 2, 2) and last.shape == (2, 40)


@pytest.mark.parametrize("degree, fast", [(3, 0.0), (5, 0.0), (3, 0.3)])
@pytest.mark.parametrize("compiled", [True, False])
@pytest.mark.parametrize("activation", ["tanh", "sigmoid", "identity"])
def test_buffered_reservoir_loop_equals_the_update(activation, compiled, degree, fast, monkeypatch):
    """``drive`` (the in-place loop every pass uses) is ``update``: the torch loop bit for bit batched,
    to rounding for a single state and for the compiled loop (``W s`` summed in another order, its
    tanh through exp; degree 3 unrolled, any other one connection at a time); ``run_reservoir`` with
    and without autograd, and ``step``, agree with it."""
    monkeypatch.setattr(kernels, "ENABLED", compiled)
    esn = make(40, activation=activation, spectral_radius=0.9, degree=degree, fast_units=fast)
    z = torch.randn(30, 3, 2, dtype=f64)
    s0 = 0.2 * torch.randn(3, 40, dtype=f64)
    inp = esn.input_term(z)
    for batch in (slice(None), 0):
        states = esn.drive(inp[:, batch].clone(), s0[batch])
        s = s0[batch]
        for t in range(30):
            s = esn.update(s, inp[t, batch])
            if batch == 0 or compiled:
                torch.testing.assert_close(states[t], s, rtol=1e-13, atol=1e-14)
            else:
                assert torch.equal(states[t], s), t
    states = esn.run_reservoir(z, s0)                  # no autograd: the buffered loop
    s = s0
    for t in range(30):
        s = esn.step(z[t], s)
        torch.testing.assert_close(states[t], s, rtol=1e-13, atol=1e-14)
    with_grad = esn.run_reservoir(z.clone().requires_grad_(), s0)
    torch.testing.assert_close(with_grad.detach(), states, rtol=1e-13, atol=1e-14)
    recur = torch.empty(30, 3, 40, dtype=f64)
    acts = torch.empty(30, 3, 40, dtype=f64)
    esn.drive(inp.clone(), s0, acts=acts, recurs=recur)
    tol = 1e-14 if compiled else 0
    torch.testing.assert_close(recur[0], esn.recurrent(s0), rtol=tol, atol=tol)
    torch.testing.assert_close(acts[0], esn.act.f(esn.recurrent(s0) + inp[0]), rtol=tol, atol=tol)
    if compiled:                                       # the compiled loop ran, and is not the torch one
        assert kernels.usable(s0, activation)


def test_compiled_loop_into_strided_buffers_and_one_step_cells():
    """The compiled drive writes into strided views (the feature matrix's state columns) and keeps
    activations in the input buffer; the compiled single-state cell (the closed-loop rollout) matches
    the torch update, with and without keeping ``W s``."""
    esn = make(50, activation="tanh", spectral_radius=0.9)
    z = torch.randn(12, 2, dtype=f64)
    inp = esn.input_term(z)
    s0 = 0.1 * torch.randn(50, dtype=f64)
    Phi = torch.zeros(12, 60, dtype=f64)
    buf = inp.clone()
    esn.drive(buf, s0, out=Phi[:, 3:53], acts=buf)
    s = s0
    for t in range(12):
        s_next = esn.update(s, inp[t])
        torch.testing.assert_close(Phi[t, 3:53], s_next, rtol=1e-13, atol=1e-14)
        torch.testing.assert_close(buf[t], esn.act.f(esn.recurrent(s) + inp[t]), rtol=1e-13, atol=1e-14)
        s = s_next
    assert Phi[:, :3].abs().max() == 0 and Phi[:, 53:].abs().max() == 0
    cell = esn.cell(s0)
    act, out, recur = torch.empty(50, dtype=f64), torch.empty(50, dtype=f64), torch.empty(50, dtype=f64)
    cell(s0, inp[0], act, out, recur)
    torch.testing.assert_close(out, esn.update(s0, inp[0]), rtol=1e-13, atol=1e-14)
    torch.testing.assert_close(recur, esn.recurrent(s0), rtol=1e-14, atol=1e-14)
    cell(s0, inp[0], act, out)
    torch.testing.assert_close(out, esn.update(s0, inp[0]), rtol=1e-13, atol=1e-14)


@pytest.mark.parametrize("dtype", [f64, torch.float32])
@pytest.mark.parametrize("input_to_readout", [False, True])
@pytest.mark.parametrize("degree, activation", [(3, "tanh"), (4, "tanh"), (3, "sigmoid"), (4, "identity")])
def test_forward_without_autograd_equals_the_features_read_out(input_to_readout, dtype, degree, activation,
                                                                monkeypatch):
    """Without autograd ``forward`` reads out on the way in one compiled call: the explicit
    ``[1; s; z~] W_out^T`` of every state, batched and unbatched (42 units: the readout's four partial
    sums and their tail), and the same as the torch loop's forward and the autograd path."""
    tol = dict(rtol=1e-12, atol=1e-13) if dtype == f64 else dict(rtol=1e-5, atol=1e-5)
    esn = make(42, input_to_readout=input_to_readout, spectral_radius=0.9, dtype=dtype, degree=degree,
               activation=activation)
    esn.set_input_normalisation(torch.tensor([0.3, -0.2], dtype=dtype), torch.tensor([2.0, 0.5], dtype=dtype))
    esn.w_out.copy_(torch.randn_like(esn.w_out))
    z = torch.randn(30, 3, 2, dtype=dtype)
    s0 = 0.2 * torch.randn(3, 42, dtype=dtype)
    with torch.no_grad():
        y, last = esn(z, s0)
        states = esn.run_reservoir(z, s0)
        torch.testing.assert_close(y, esn.features(states, z) @ esn.w_out.T, **tol)
        torch.testing.assert_close(last, states[-1], **tol)
        y1, last1 = esn(z[:, 1], s0[1])
        torch.testing.assert_close(y1, y[:, 1], **tol)
        assert last1.shape == (42,) and y.dtype == dtype
        monkeypatch.setattr(kernels, "ENABLED", False)
        y_torch, _ = esn(z, s0)                       # the torch loop's forward
    torch.testing.assert_close(y, y_torch, **tol)
    y_grad, _ = esn(z.clone().requires_grad_(), s0)    # with autograd: the reference path
    torch.testing.assert_close(y_grad.detach(), y, **tol)


def test_state_carried_across_calls_equals_one_call():
    esn = make(30)
    z, _ = lti_data(40)
    full = esn.run_reservoir(z)
    first = esn.run_reservoir(z[:17])
    second = esn.run_reservoir(z[17:], first[-1])
    torch.testing.assert_close(torch.cat([first, second]), full)


def test_rls_forgetting_one_reproduces_ridge():
    ridge = 1e-3
    esn = make(40, ridge=ridge)
    z, y = lti_data(150)
    esn.fit(z, y, washout=10)
    w_ridge = esn.w_out.clone()
    phi = features_after_washout(esn, z, 10)
    esn.w_out.zero_()
    rls = esn.make_rls(forgetting=1.0, ridge=ridge)                      # P0 = I / ridge
    for k in range(phi.shape[0]):
        rls.update(esn.w_out, phi[k], y[10 + k])
    torch.testing.assert_close(esn.w_out, w_ridge, rtol=1e-6, atol=1e-8)
    cov = rls.covariance()
    assert torch.equal(cov, cov.T)
    # the maintained triangle equals the explicit inverse of the regularised Gram matrix
    phi_all = phi
    ref = torch.linalg.inv(phi_all.T @ phi_all + ridge * torch.eye(esn.n_features, dtype=f64))
    torch.testing.assert_close(cov, ref, rtol=1e-6, atol=1e-6)


def test_rls_continues_offline_ridge_fit():
    esn = make(40)
    z, y = lti_data(200)
    stats = esn.fit(z[:120], y[:120], washout=10)
    rls = esn.make_rls(stats)
    # continue on the next 80 samples with the reservoir state carried over
    states = esn.run_reservoir(z)
    phi = esn.features(states, z)
    for k in range(120, 200):
        rls.update(esn.w_out, phi[k], y[k])
    all_stats = Statistics.zeros(esn.n_features, 2, dtype=f64, device="cpu")
    all_stats.add(phi[10:], y[10:])
    torch.testing.assert_close(esn.w_out, ridge_solve(all_stats, esn.ridge), rtol=1e-5, atol=1e-7)


def test_rls_with_forgetting_tracks_a_changed_target():
    esn = make(30)
    z, y = lti_data(400)
    phi = esn.features(esn.run_reservoir(z), z)
    w_true = torch.randn(2, esn.n_features, dtype=f64)
    rls = esn.make_rls(forgetting=0.9)
    for k in range(400):
        target = phi[k] @ (w_true if k < 200 else -w_true).T
        rls.update(esn.w_out, phi[k], target)
    err = (phi[350:] @ esn.w_out.T - phi[350:] @ (-w_true).T).abs().max()
    assert err < 1e-3


def test_rls_skips_non_finite_samples():
    esn = make(20)
    rls = esn.make_rls()
    w, P = esn.w_out.clone(), rls.P.clone()
    phi = torch.ones(esn.n_features, dtype=f64)
    err = rls.update(esn.w_out, phi, torch.tensor([float("nan"), 1.0], dtype=f64))
    assert torch.isnan(err).all() and rls.skipped == 1 and rls.updates == 0
    assert torch.equal(esn.w_out, w) and torch.equal(rls.P, P)


def test_rls_blas_and_generic_paths_agree(monkeypatch):
    esn = make(30)
    z, y = lti_data(80)
    phi = esn.features(esn.run_reservoir(z), z)
    results = {}
    for which in ("blas", "generic"):
        rls = esn.make_rls(forgetting=0.98)
        if which == "generic":
            monkeypatch.setattr(rls, "_blas", lambda: None)
        w = torch.zeros_like(esn.w_out)
        for k in range(80):
            rls.update(w, phi[k], y[k])
        results[which] = (w, rls.covariance())
    torch.testing.assert_close(results["blas"][0], results["generic"][0], rtol=1e-8, atol=1e-10)
    torch.testing.assert_close(results["blas"][1], results["generic"][1], rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("n,degree,radius", [(200, 3, 1.0), (150, 10, 0.7), (601, 150, 1.25)])
def test_spectral_radius_as_asked(n, degree, radius):
    esn = ESN(1, 1, n, degree=degree, spectral_radius=radius, dtype=f64)
    W = to_scipy(esn.cols, esn.vals, n).toarray()
    assert np.abs(np.linalg.eigvals(W)).max() == pytest.approx(radius, rel=1e-7)


def test_fixed_in_degree_and_linear_memory():
    esn = ESN(3, 2, 500, degree=4)
    assert esn.cols.shape == (4, 500) and esn.vals.shape == (4, 500)
    assert all(len(set(row)) == 4 for row in esn.cols.T.tolist())
    reservoir_numel = sum(b.numel() for n, b in esn.named_buffers() if n in ("cols", "vals"))
    assert reservoir_numel == 2 * 500 * 4


def test_seed_reproducibility():
    a, b, c = make(60, seed=3), make(60, seed=3), make(60, seed=4)
    for name in ("cols", "vals", "w_in", "bias"):
        assert torch.equal(getattr(a, name), getattr(b, name))
    assert not torch.equal(a.vals, c.vals)


def test_buffers_not_parameters_and_repr():
    esn = make(25, leak_rate=0.3)
    assert list(esn.parameters()) == []
    assert {"cols", "vals", "w_in", "bias", "w_out", "z_center", "z_scale"} <= set(esn.state_dict())
    text = repr(esn)
    assert "reservoir_size=25" in text and "leak_rate=0.3" in text


def test_saved_whole_or_by_state_dict_and_checked_when_loaded():
    """``torch.save`` / ``pickle`` of the whole network give the same outputs; a state dict keeps the
    settings its buffers do not carry: loading it into a network that steps otherwise is refused in
    one line, the ridge a fit chose is taken over, and one saved without them still loads."""
    import io
    import pickle
    z, y = lti_data(120)
    esn = make(30, leak_rate=0.3, ridge=2.0)
    esn.fit(z, y, washout=5)
    want = esn(z)[0]
    for back in (pickle.loads(pickle.dumps(esn)), _torch_roundtrip(esn, io)):
        assert torch.equal(back(z)[0], want) and back.act is esn.act
    sd = esn.state_dict()
    with pytest.raises(ConfigError, match=r"^the state dict is of a network with other settings \(leak_rate 0.3 "
                                          r"saved, 0.5 here\): build the network with the saved ones"):
        make(30, leak_rate=0.5).load_state_dict(sd)
    with pytest.raises(ConfigError, match=r"\(fast_units 0.0 saved, 0.2 here\)"):
        make(30, leak_rate=0.3, fast_units=0.2).load_state_dict(sd)
    fast = make(30, leak_rate=0.3, fast_units=0.2).state_dict()
    with pytest.raises(ConfigError, match=r"\(seed 0 saved, 1 here\)"):        # where the fast units lie
        make(30, leak_rate=0.3, fast_units=0.2, seed=1).load_state_dict(fast)
    other = make(30, leak_rate=0.3, seed=1, input_scaling=9.0)          # without fast units the buffers hold the draw
    other.load_state_dict(sd)
    assert torch.equal(other(z)[0], want) and other.config() == esn.config()   # ... and its settings are taken over
    same = make(30, leak_rate=0.3, ridge=8.0)
    same.load_state_dict(sd)
    assert same.ridge == 2.0 and torch.equal(same(z)[0], want)
    older = make(30, leak_rate=0.3)
    older.load_state_dict({k: v for k, v in sd.items() if k != "_extra_state"})   # no settings: as before
    assert torch.equal(older(z)[0], want)


def _torch_roundtrip(esn, io):
    buf = io.BytesIO()
    torch.save(esn, buf)
    buf.seek(0)
    return torch.load(buf, weights_only=False)


def test_sgd_fit_approaches_ridge():
    esn = make(20, ridge=1e-2)
    z, y = lti_data(200)
    esn.fit(z, y, washout=10)
    ref = esn.w_out.clone()
    ref_loss = float(((features_after_washout(esn, z, 10) @ ref.T - y[10:]) ** 2).mean())
    esn.w_out.zero_()
    losses = esn.fit_sgd(z, y, washout=10, epochs=400, lr=2e-2, batch_size=64)
    sgd_loss = float(((features_after_washout(esn, z, 10) @ esn.w_out.T - y[10:]) ** 2).mean())
    assert losses[-1] < losses[0]
    assert sgd_loss < 1.1 * ref_loss + 1e-4


def test_float32_and_unbatched_shapes():
    esn = ESN(2, 3, 30, dtype=torch.float32)
    z = torch.randn(12, 2)
    y, last = esn(z)
    assert y.shape == (12, 3) and last.shape == (30,) and y.dtype == torch.float32


@pytest.mark.parametrize("kw,match", [
    (dict(leak_rate=-0.1), "leak_rate"), (dict(leak_rate=1.5), "leak_rate"),
    (dict(spectral_radius=0.0), "spectral_radius"), (dict(degree=31), "degree"),
    (dict(ridge=-1.0), "ridge"), (dict(activation="relu6"), "activation"), (dict(reservoir_size=-1), "reservoir_size"),
    (dict(start="cold"), "start"), (dict(reservoir_size=0, input_to_readout=False), "input_to_readout"),
])
def test_bad_settings_raise(kw, match):
    args = dict(reservoir_size=30)
    args.update(kw)
    with pytest.raises(ConfigError, match=match):
        ESN(2, 2, **args)


def test_bad_inputs_raise():
    esn = make(20)
    with pytest.raises(ShapeError, match="last dimension 2"):
        esn(torch.randn(10, 3, dtype=f64))
    with pytest.raises(NonFiniteError, match="non-finite"):
        esn(torch.tensor([[float("nan"), 0.0]], dtype=f64))
    with pytest.raises(ShapeError, match=r"dtype.*convert it with .to\(dtype=torch.float64"):
        esn(torch.randn(10, 2, dtype=torch.float32))
    with pytest.raises(ShapeError, match="washout"):
        esn.fit(torch.randn(10, 2, dtype=f64), torch.randn(10, 2, dtype=f64), washout=10)
    with pytest.raises(ShapeError, match="time and batch"):
        esn.fit(torch.randn(10, 2, dtype=f64), torch.randn(9, 2, dtype=f64))
    with pytest.raises(ShapeError, match="state must have shape"):
        esn(torch.randn(10, 2, dtype=f64), torch.zeros(19, dtype=f64))


def test_step_matches_dense_reference_formula():
    esn = make(70, leak_rate=0.3, bias_scaling=0.5)
    esn.set_input_normalisation(torch.tensor([0.5, -1.0], dtype=f64), torch.tensor([2.0, 0.5], dtype=f64))
    W = torch.as_tensor(to_scipy(esn.cols, esn.vals, 70).toarray())
    s = torch.randn(4, 70, dtype=f64)
    z = torch.randn(4, 2, dtype=f64)
    zn = (z - torch.tensor([0.5, -1.0], dtype=f64)) / torch.tensor([2.0, 0.5], dtype=f64)
    ref = (1 - 0.3) * s + 0.3 * torch.tanh(s @ W.T + zn @ esn.w_in.T + esn.bias)
    torch.testing.assert_close(esn.step(z, s), ref)


def test_run_reservoir_equals_repeated_steps():
    esn = make(50, leak_rate=0.7)
    z = torch.randn(30, 3, 2, dtype=f64)
    s = esn.initial_state(3)
    ref = []
    for t in range(30):
        s = esn.step(z[t], s)
        ref.append(s)
    torch.testing.assert_close(esn.run_reservoir(z), torch.stack(ref))


def test_warm_start_is_the_fixed_point_of_the_held_input_and_fits_without_washout():
    esn = make(50, start="warm", leak_rate=0.5)
    z, y = lti_data(60)
    s = esn.warm_state(z[0])
    torch.testing.assert_close(esn.step(z[0], s), s, rtol=0, atol=1e-9)     # settled: a step does not move it
    assert float(s.abs().max()) > 0.05
    # a sequence starts there by default (first input held) or from the input given in ``starts``
    states = esn.run_reservoir(z)
    torch.testing.assert_close(states[0], esn.step(z[0], s), rtol=1e-13, atol=1e-14)
    hold = torch.tensor([0.5, -0.5], dtype=f64)
    stats = esn.statistics(z, y, starts=[hold])
    phi = esn.features(esn.run_reservoir(z, esn.warm_state(hold)), z)
    torch.testing.assert_close(stats.gram, phi.T @ phi)
    with pytest.raises(ConfigError, match="needs the input to warm up on"):
        esn.initial_state(3)


def test_no_reservoir_is_the_ridge_readout_on_the_input():
    """reservoir_size 0: the memoryless baseline, ridge on [1; z~] alone."""
    esn = ESN(2, 2, 0, dtype=f64, ridge=1e-2)
    z, y = lti_data(100)
    esn.set_input_normalisation(z.mean(0), z.std(0))
    esn.fit(z, y)
    A = torch.cat([torch.ones(100, 1, dtype=f64), (z - z.mean(0)) / z.std(0)], 1)
    ref = torch.linalg.solve(A.T @ A + 1e-2 * torch.eye(3, dtype=f64), A.T @ y).T
    torch.testing.assert_close(esn.w_out, ref)
    assert esn.n_features == 3 and esn.measured_spectral_radius() == 0.0
    y_hat, last = esn(z)
    torch.testing.assert_close(y_hat, A @ ref.T)


def test_readout_parts_name_the_layout():
    esn = make(10)
    esn.w_out.copy_(torch.arange(esn.w_out.numel(), dtype=f64).view_as(esn.w_out))
    phi = esn.features(torch.randn(10, dtype=f64), torch.randn(2, dtype=f64))
    parts = esn.readout_bias * phi[0] + esn.readout_state @ phi[1:11] + esn.readout_input @ phi[11:]
    torch.testing.assert_close(parts, esn.readout(phi))
    B = torch.randn(2, 3, dtype=f64)
    v, s = torch.randn(3, dtype=f64), torch.randn(10, dtype=f64)
    G, D, d0 = esn.affine_readout(B)
    torch.testing.assert_close(G @ s + D @ v + d0, esn.readout(esn.features(s, B @ v)))
    W, b = esn.affine_input(B)
    torch.testing.assert_close(W @ v + b, esn.input_term(B @ v))


@pytest.mark.parametrize("forgetting", [1.0, 0.95])
def test_rls_in_three_parts_is_the_update_bit_for_bit(forgetting):
    """prepare (before the target) + correct + commit (any time before the next prepare)."""
    esn = make(30)
    z, y = lti_data(60)
    phi = esn.features(esn.run_reservoir(z), z)
    whole, split = esn.make_rls(forgetting=forgetting), esn.make_rls(forgetting=forgetting)
    w1, w2 = torch.zeros_like(esn.w_out), torch.zeros_like(esn.w_out)
    for k in range(60):
        e1 = whole.update(w1, phi[k], y[k])
        split.prepare(phi[k], w2)
        e2 = split.correct(w2, y[k])                      # the covariance update waits for the next prepare
        assert torch.equal(e1, e2) and torch.equal(w1, w2)
    assert torch.equal(whole.covariance(), split.covariance())
    rls = RLS(esn.n_features)
    with pytest.raises(Exception, match="prepare"):
        rls.correct(w1, y[0])


@pytest.mark.parametrize("compiled", [True, False])
def test_statistics_in_chunks_equal_the_explicit_features(compiled, monkeypatch):
    """The reservoir run in chunks (each chunk's reservoir in a worker thread while the last one's
    Gram matrix is added, in two halves on two threads) gives the statistics of the whole feature
    matrix, with a washout longer than a chunk and sequences of different batch sizes."""
    import esn_torch.fitting as fitting
    monkeypatch.setattr(fitting, "STATISTICS_CHUNK", 16)
    monkeypatch.setattr(fitting, "GRAM_SPLIT_ROWS", 4)                  # both halves of a chunk's Gram
    monkeypatch.setattr(kernels, "ENABLED", compiled)                    # the torch loop into the buffers too
    esn = make(40)
    seqs = [lti_data(T, seed=s) for s, T in ((1, 100), (2, 37))]
    zb, yb = lti_data(45, seed=3)                                       # and a batch of two sequences
    zb, yb = torch.stack([zb, zb.flip(0)], 1), torch.stack([yb, -yb], 1)
    stats = esn.statistics([z for z, _ in seqs] + [zb], [y for _, y in seqs] + [yb], washout=20)
    phi = torch.cat([features_after_washout(esn, z, 20) for z, _ in seqs]
                    + [esn.features(esn.run_reservoir(zb), zb)[20:].reshape(-1, esn.n_features)])
    y = torch.cat([y[20:] for _, y in seqs] + [yb[20:].reshape(-1, 2)])
    torch.testing.assert_close(stats.gram, phi.T @ phi, rtol=1e-12, atol=1e-10)
    torch.testing.assert_close(stats.cross, phi.T @ y, rtol=1e-12, atol=1e-10)
    torch.testing.assert_close(stats.target_sq, (y * y).sum(0))
    assert stats.count == 80 + 17 + 2 * 25
    torch.testing.assert_close(stats.last_states[1][0], esn.run_reservoir(seqs[1][0])[-1])
    torch.testing.assert_close(stats.last_states[2], esn.run_reservoir(zb)[-1])


def test_compiled_tanh_against_numpy_over_its_whole_range():
    """The compiled loop's vectorised tanh (``exp`` by range reduction and a polynomial, ``2^k`` in the
    exponent bits; the leaky step taken in its last pass) against numpy's, from 0 and subnormals through the clamp at ``exp(-40)`` to 1e300."""
    if not kernels.ENABLED:
        pytest.skip("numba is not installed")
    rng = np.random.default_rng(0)
    p = np.concatenate([rng.standard_normal(4000) * 3, rng.uniform(-25, 25, 2000), 10.0 ** rng.uniform(-300, 300, 2000),
                        -(10.0 ** rng.uniform(-300, 300, 2000)), [0.0, -0.0, 5e-324, 19.0, 20.0, 21.0, -1e300]])
    got, s0 = p.copy(), rng.uniform(-1, 1, p.size)
    s = s0.copy()
    kernels._tanh_lerp_(got, np.empty_like(p), np.empty_like(p), s, np.full(p.shape[0], 0.3))
    ref = np.tanh(p)
    np.testing.assert_allclose(s, s0 + 0.3 * (got - s0), rtol=0, atol=1e-15)    # the leaky step on the way
    assert np.abs(got - ref).max() <= 4.5e-16                          # two ulps of 1
    small = (np.abs(p) < 1.0) & (p != 0)
    assert (np.abs(got - ref)[small] / np.abs(ref[small])).max() < 1e-14   # relative, near zero too
    assert np.all(np.sign(got) == np.sign(ref)) and np.all(np.abs(got) <= 1.0)


def test_every_residual_net_takes_the_same_fit_arguments():
    """The pipeline fits an ESN and the MLP baseline the same way: ``washout`` drops each
    sequence's first steps (a memoryless net has none to wash out, but honours it), ``starts``
    changes nothing without a reservoir state."""
    from esn_torch import MLPFeatures, ResidualNet
    gen = torch.Generator().manual_seed(0)
    Z = [torch.randn(30, 3, generator=gen, dtype=torch.float64) for _ in range(2)]
    Y = [z[:, :1] ** 2 for z in Z]
    mlp = MLPFeatures(3, 1, (8,), ridge=1e-3, seed=0, dtype=torch.float64)
    assert isinstance(mlp, ResidualNet)
    stats = mlp.fit(Z, Y, washout=4, starts=[z[0] for z in Z])
    assert stats.count == 2 * (30 - 4)
    phi = mlp.features(torch.cat([z[4:] for z in Z]))
    ref = torch.linalg.solve(phi.T @ phi + 1e-3 * torch.eye(phi.shape[1], dtype=torch.float64),
                             phi.T @ torch.cat([y[4:] for y in Y])).T
    torch.testing.assert_close(mlp.w_out, ref)
    with pytest.raises(ShapeError, match="leaves no sample after washout 30"):
        mlp.statistics(Z, Y, washout=30)


def test_ridge_solve_on_scipy_and_where_the_factor_fails():
    """The CPU solve (SciPy's Cholesky in place on a copy) against a dense solve, the statistics left as
    they were; a singular system with a vanishing ridge falls back to the minimum-norm least squares."""
    g = torch.Generator().manual_seed(0)
    phi = torch.randn(50, 6, generator=g, dtype=f64)
    stats = Statistics.zeros(6, 2, dtype=f64, device="cpu")
    stats.add(phi, torch.randn(50, 2, generator=g, dtype=f64))
    gram = stats.gram.clone()
    ref = torch.linalg.solve(stats.gram + 0.3 * torch.eye(6, dtype=f64), stats.cross).T
    torch.testing.assert_close(ridge_solve(stats, 0.3), ref, rtol=1e-12, atol=1e-12)
    assert torch.equal(stats.gram, gram)
    flat = Statistics.zeros(4, 1, dtype=f64, device="cpu")
    flat.gram.fill_(1.0)                                                 # rank one
    flat.cross.fill_(1.0)
    torch.testing.assert_close(ridge_solve(flat, 1e-30), torch.full((1, 4), 0.25, dtype=f64))


def _data_evidence(Phi, Y, beta, shape):
    """The reference: the Gaussian marginal likelihood in the T-dimensional data space,
    ``y ~ N(0, s^2 (I + Phi diag(1 / (beta shape)) Phi'))``, ``s^2`` profiled per output."""
    T = Phi.shape[0]
    M = np.eye(T) + (Phi / (beta * shape)) @ Phi.T
    out = 0.0
    for y in Y.T:
        out += -T / 2 * np.log(y @ np.linalg.solve(M, y)) - 0.5 * np.linalg.slogdet(M)[1]
    return out


def test_the_evidence_matches_the_marginal_likelihood_and_finds_the_noise_over_prior_ratio():
    from esn_torch.ridge import log_evidence
    gen = np.random.default_rng(0)
    T, F, tau, sigma = 400, 12, 1.0, 0.5
    Phi = gen.standard_normal((T, F))
    Y = Phi @ (tau * gen.standard_normal((F, 2))) + sigma * gen.standard_normal((T, 2))
    stats = Statistics.zeros(F, 2, dtype=f64, device="cpu")
    stats.add(torch.from_numpy(Phi), torch.from_numpy(Y))
    betas = [0.01, 0.1, 0.25, 1.0, 10.0, 100.0]
    shape = np.linspace(0.5, 2.0, F)
    for s in (None, shape):
        got = log_evidence(stats, betas, None if s is None else torch.from_numpy(s)).numpy()
        want = np.array([_data_evidence(Phi, Y, b, np.ones(F) if s is None else s) for b in betas])
        np.testing.assert_allclose(got - got[0], want - want[0], rtol=1e-9, atol=1e-6)   # up to a constant
    grid = 10.0 ** np.arange(-3, 3.01, 0.125)
    best = grid[int(np.argmax(log_evidence(stats, grid).numpy()))]
    assert sigma ** 2 / tau ** 2 / 3 < best < 3 * sigma ** 2 / tau ** 2          # beta = noise / prior variance
    with pytest.raises(ShapeError, match="target_sq"):
        log_evidence(Statistics(stats.gram, stats.cross, stats.count), betas)
    each = log_evidence(stats, betas, per_output=True).numpy()                    # (R, O): each output's own
    for o in range(2):
        want = np.array([_data_evidence(Phi, Y[:, o:o + 1], b, np.ones(F)) for b in betas])
        np.testing.assert_allclose(each[:, o] - each[0, o], want - want[0], rtol=1e-9, atol=1e-6)
    np.testing.assert_allclose(each.sum(1), log_evidence(stats, betas).numpy(), rtol=1e-12)


def test_the_evidence_raises_the_ridge_for_noisy_targets_and_leaves_it_for_clean_ones():
    from mpc.experiment.pipeline import evidence_fit
    g = torch.Generator().manual_seed(1)
    u = torch.randn(300, 1, generator=g, dtype=f64)
    y = torch.sin(u.cumsum(0) * 0.1)                                    # a function of the inputs alone
    for noise, raised in ((0.0, False), (0.5, True)):
        esn = ESN(1, 1, 40, seed=0, ridge=1e-3, dtype=f64)
        target = y + noise * torch.randn(y.shape, generator=g, dtype=f64)
        stats, info = evidence_fit(esn, u, target, washout=20)
        assert (esn.ridge > 1e-3) is raised and esn.ridge == max(1e-3, info["evidence_ridge"])
        torch.testing.assert_close(esn.w_out, ridge_solve(stats, esn.penalty(esn.ridge)), rtol=0, atol=0)


def test_the_evidence_fits_an_output_of_pure_noise_at_its_own_larger_ridge():
    from mpc.experiment.pipeline import evidence_fit
    g = torch.Generator().manual_seed(2)
    u = torch.randn(300, 1, generator=g, dtype=f64)
    signal = torch.sin(u.cumsum(0) * 0.1)                               # what the features predict
    noise = 0.3 * torch.randn(300, 1, generator=g, dtype=f64)           # what they cannot
    esn = ESN(1, 2, 40, seed=0, ridge=1e-3, dtype=f64)
    _, plain = evidence_fit(esn, u, torch.cat([signal, noise], 1), washout=20)
    assert plain["output_ridges"] == [esn.ridge, esn.ridge]                      # one penalty unless asked
    stats, info = evidence_fit(esn, u, torch.cat([signal, noise], 1), washout=20, per_output=True)
    shared, rows = esn.ridge, info["output_ridges"]
    assert shared == max(1e-3, info["evidence_ridge"]) and rows[0] == shared and rows[1] > 1e3 * shared
    for o, ridge in enumerate(rows):                                     # each row: the closed form at its ridge
        torch.testing.assert_close(esn.w_out[o], ridge_solve(stats, esn.penalty(ridge))[o], rtol=0, atol=0)
    assert float(esn.w_out[1].abs().max()) < 1e-2 * float(esn.w_out[0].abs().max())


def test_fast_units_step_with_leak_rate_one_beside_the_others():
    """``fast_units``: ``round(q N_r)`` units drawn from the seed step with leak rate 1, the rest with
    ``leak_rate``; the weights are those of the network without them, the rates are rebuilt from the
    settings (not kept in a state dict), and a share outside [0, 1) is refused in one line."""
    slow, mixed = make(40, leak_rate=0.1), make(40, leak_rate=0.1, fast_units=0.25)
    assert slow.leak == 0.1 and isinstance(mixed.leak, torch.Tensor)
    assert int((mixed.leak_units == 1.0).sum()) == 10 and int((mixed.leak_units == 0.1).sum()) == 30
    for name in ("cols", "vals", "w_in", "bias"):
        assert torch.equal(getattr(slow, name), getattr(mixed, name)), name
    assert "leak_units" not in mixed.state_dict()
    again = ESN.from_config(2, 2, mixed.config(), dtype=f64)
    assert torch.equal(again.leak_units, mixed.leak_units)
    assert not torch.equal(make(40, leak_rate=0.1, fast_units=0.25, seed=1).leak_units, mixed.leak_units)
    s, inp = 0.3 * torch.randn(40, dtype=f64), torch.randn(40, dtype=f64)
    t = torch.tanh(mixed.recurrent(s) + inp)
    fast = mixed.leak_units == 1.0
    torch.testing.assert_close(mixed.update(s, inp)[fast], t[fast], rtol=0, atol=0)   # memoryless units
    torch.testing.assert_close(mixed.update(s, inp)[~fast], (s + 0.1 * (t - s))[~fast], rtol=1e-15, atol=1e-15)
    for bad in (1.0, -0.1, "half"):
        with pytest.raises(ConfigError, match="fast_units must be"):
            make(40, fast_units=bad)


def test_an_input_that_did_not_move_is_held_not_blown_up():
    """A constant input's std is rounding: refused as a scale, held at max(1, |center|) from data."""
    from esn_torch import DataWarning
    z, y = lti_data(80)
    z = torch.cat([z, torch.full((80, 1), 3.7, dtype=f64) + 1e-15 * torch.randn(80, 1, dtype=f64)], 1)
    esn = ESN(3, 2, 20, dtype=f64)
    with pytest.raises(ConfigError, match=r"scale\[2\] is .*barely moved.*set_input_normalisation_from"):
        esn.set_input_normalisation(z.mean(0), z.std(0))
    with pytest.warns(DataWarning, match="input 2 did not move"):
        held = esn.set_input_normalisation_from(z)
    assert held == [2]
    with pytest.warns(DataWarning, match=r"input 2 \(vent opening\) did not move"):   # by the names given
        esn.set_input_normalisation_from(z, names=["T_a", "T_m", "vent opening"])
    with pytest.raises(ShapeError, match="names must name the 3 inputs, got 2"):
        esn.set_input_normalisation_from(z, names=["T_a", "T_m"])
    torch.testing.assert_close(esn.z_scale, torch.cat([z[:, :2].std(0), torch.tensor([3.7], dtype=f64)]))
    torch.testing.assert_close(esn.z_center, z.mean(0))
    esn.fit(z, y)
    # its first move changes the prediction by an amount of its own size, not by 1 / 1e-15
    moved = z.clone()
    moved[:, 2] += 0.1
    assert float((esn(moved)[0] - esn(z)[0]).abs().max()) < 1.0


def test_a_new_normalisation_after_a_fit_is_warned():
    from esn_torch import DataWarning
    z, y = lti_data(60)
    esn = ESN(2, 2, 20, dtype=f64)
    esn.set_input_normalisation_from(z)
    esn.fit(z, y)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        esn.set_input_normalisation(esn.z_center.clone(), esn.z_scale.clone())      # the same: nothing said
    with pytest.warns(DataWarning, match="fit it again"):
        esn.set_input_normalisation(z.mean(0) + 1.0, z.std(0))


def test_a_state_dict_of_other_sizes_is_refused_by_name():
    """Another reservoir size, degree, direct-input readout or input count: one ConfigError naming
    what differs, not torch's "size mismatch for cols"."""
    a = ESN(3, 2, 50, degree=3, seed=0, dtype=f64)
    for kw, what in ((dict(reservoir_size=40), r"reservoir_size 50 saved, 40 here"),
                     (dict(degree=5), r"degree 3 saved, 5 here"),
                     (dict(input_to_readout=False), r"input_to_readout True saved, False here"),
                     (dict(input_size=4), r"a readout \(outputs, features\) of \(2, 54\) saved, \(2, 55\) here")):
        args = {"input_size": 3, "reservoir_size": 50, "degree": 3, **kw}
        b = ESN(args.pop("input_size"), 2, args.pop("reservoir_size"), seed=0, dtype=f64, **args)
        with pytest.raises(ConfigError, match=rf"^the state dict is of a network of other sizes \({what}\)"):
            b.load_state_dict(a.state_dict())
    c = ESN(3, 2, 50, degree=3, seed=0, dtype=f64)
    c.load_state_dict(a.state_dict())
    assert torch.equal(c.w_out, a.w_out)


def test_a_network_rebuilt_from_its_state_dict_alone_predicts_as_it_did(tmp_path):
    """Saved, then loaded in a process that knows nothing of it: sizes and settings from the file."""
    esn = ESN(3, 2, 40, degree=3, leak_rate=0.3, seed=4, dtype=f64)
    Z = torch.randn(60, 3, dtype=f64, generator=torch.Generator().manual_seed(0))
    esn.set_input_normalisation_from(Z)
    esn.fit(Z, torch.randn(60, 2, dtype=f64, generator=torch.Generator().manual_seed(1)))
    torch.save(esn.state_dict(), tmp_path / "esn.pt")
    back = ESN.from_state_dict(torch.load(tmp_path / "esn.pt"))
    assert back.config() == esn.config() and back.dtype == f64
    torch.testing.assert_close(back(Z)[0], esn(Z)[0], rtol=0, atol=0)
    with pytest.raises(ConfigError, match="holds no network settings"):
        ESN.from_state_dict({"w_out": esn.w_out})
