"""Smoothing noisy measurements before learning (mpc.smoothing) and where the pipeline applies it."""
import warnings
from dataclasses import replace

import numpy as np
import pytest
import torch
from scipy.signal import savgol_coeffs, savgol_filter

from esn_torch import ESN, RLS
from mpc import CompensatedModel
from mpc.errors import ConfigError, NonFiniteError, ShapeError
from mpc.experiment import ExperimentConfig, ResultWarning
from mpc.experiment.pipeline import (
    collect_all,
    denoises,
    fit_esn,
    for_learning,
    input_response,
    learned_states,
    make_compensated,
    online_data,
    residual_data,
    scenario_for,
    smoothing_windows,
)
from mpc.experiment.scenarios import physical
from mpc.smoothing import (
    MAX_WINDOW,
    MIN_WINDOW,
    ORDER,
    LaggedSmoother,
    fitted_gain,
    response_terms,
    smooth_measurements,
    smooth_state,
    window_terms,
)

TINY = dict(steps=30, horizon=4, reservoir_size=20, washout=2, oracle_sqp_iters=3, backend="osqp")


def noisy_record(T=300, sigma=(0.05, 0.2), seed=0):
    t = np.arange(T) * 0.1
    X = np.stack([np.sin(0.7 * t), 3 * np.cos(0.4 * t) + 0.5 * np.sin(1.3 * t)], axis=1)
    return X, X + np.random.default_rng(seed).standard_normal(X.shape) * np.asarray(sigma)


def test_each_state_gets_the_widest_window_that_removes_no_more_than_its_noise():
    X, Y = noisy_record()
    sigma = np.array([0.05, 0.2])
    assert smooth_measurements(Y, sigma)[1].max() <= MAX_WINDOW               # the default cap
    S, windows = smooth_measurements(Y, sigma, max_window=61)
    assert np.all(windows >= MIN_WINDOW) and np.all(windows < 61)
    for i, w in enumerate(windows):                                       # by scipy's filter directly
        np.testing.assert_allclose(S[:, i], savgol_filter(Y[:, i], w, ORDER, mode="interp"))
        assert np.mean((Y[:, i] - S[:, i]) ** 2) <= sigma[i] ** 2
        wider = savgol_filter(Y[:, i], w + 2, ORDER, mode="interp")
        assert np.mean((Y[:, i] - wider) ** 2) > sigma[i] ** 2
        # closer to the true states than the measurements are, by a clear margin
        assert np.sqrt(np.mean((S[:, i] - X[:, i]) ** 2)) < 0.6 * np.sqrt(np.mean((Y[:, i] - X[:, i]) ** 2))


def test_a_state_without_noise_and_a_record_too_short_are_left_as_measured():
    X, Y = noisy_record()
    S, windows = smooth_measurements(Y, [0.0, 0.2])
    assert windows[0] == 0 and np.array_equal(S[:, 0], Y[:, 0]) and windows[1] > 0
    S, windows = smooth_measurements(Y[:4], 0.2)
    assert np.array_equal(S, Y[:4]) and not windows.any()


def test_smoothing_removes_most_of_the_errors_in_variables_bias_of_a_learned_slope():
    """x+ = 0.98 x + u under a slowly varying input, measured with noise: least squares of the measured
    next state on the measured state and the input attenuates the slope towards zero."""
    rng = np.random.default_rng(1)
    T, a = 2000, 0.98
    u = np.repeat(rng.standard_normal(T // 50), 50) * 0.05
    x = np.zeros(T + 1)
    for k in range(T):
        x[k + 1] = a * x[k] + u[k]
    y = x + 0.1 * rng.standard_normal(T + 1)

    def slope(s):
        return np.linalg.lstsq(np.stack([s[:-1], u], axis=1), s[1:], rcond=None)[0][0]

    S, _ = smooth_measurements(y[:, None], 0.1)
    raw, smoothed = slope(y), slope(S[:, 0])
    assert abs(smoothed - a) < 0.3 * abs(raw - a)


def test_bad_input_is_refused_with_what_was_expected():
    _, Y = noisy_record(T=20)
    with pytest.raises(ShapeError, match=r"\(T, n_x\)"):
        smooth_measurements(Y[:, 0], 0.1)
    bad = Y.copy()
    bad[3, 1] = np.nan
    with pytest.raises(NonFiniteError, match=r"rows \[3\]"):
        smooth_measurements(bad, 0.1)
    for std in (-0.1, [0.1, 0.1, 0.1], np.inf):
        with pytest.raises(ConfigError, match="noise_std"):
            smooth_measurements(Y, std)
    with pytest.raises(ConfigError, match="target"):
        smooth_measurements(Y, 0.1, target=0)


def test_under_measurement_noise_the_pipeline_learns_from_smoothed_targets_by_default():
    clean = ExperimentConfig().replace(**TINY)
    noisy = clean.replace(measurement_noise=0.02)
    sc_clean, sc = scenario_for(clean), scenario_for(noisy)
    assert not denoises(clean, sc_clean) and online_data(clean, sc_clean) == "measured"
    assert denoises(noisy, sc) and online_data(noisy, sc) == "smoothed"
    assert not denoises(noisy.replace(denoise=False), sc)
    assert online_data(noisy.replace(online_data="measured"), sc) == "measured"
    assert online_data(noisy.replace(online=False), sc) == "measured"
    for bad in (dict(denoise=True), dict(online_data="smoothed")):
        with pytest.raises(ConfigError, match="needs measurement_noise > 0"):
            scenario_for(clean.replace(**bad))
    assert all(t.smoothed is None for t in collect_all(clean, sc_clean)[0])
    assert all(t.smoothed is None for t in collect_all(noisy.replace(denoise=False), sc)[0])

    trajs, Zs, Ys = collect_all(noisy, sc)
    tr = trajs[0]
    assert tr.smoothed is not None and tr.smoothed.shape == tr.measured.shape
    assert not np.array_equal(tr.smoothed, tr.measured)
    assert learned_states(tr) is tr.smoothed
    Z, Y = residual_data(sc, tr)                       # inputs as measured, targets from the smoothed states
    X, M, U = torch.as_tensor(tr.smoothed), torch.as_tensor(tr.measured), torch.as_tensor(tr.u)
    torch.testing.assert_close(Z, torch.cat([M[:len(U)], U], dim=-1) @ sc.B_z.T)
    torch.testing.assert_close(Y, (X[1:len(U) + 1] - sc.nominal.stage(X[:len(U)], U)) @ torch.linalg.pinv(sc.B_n).T)
    torch.testing.assert_close(Zs[0], Z)
    # the nominal model's response to the inputs is taken out of each window (a linear nominal model)
    S, _ = smooth_measurements(tr.measured, 0.02 * sc.state_range, U=tr.u, model=input_response(sc))
    np.testing.assert_array_equal(tr.smoothed, S)
    fitted = fit_esn(noisy, sc, Zs, Ys, trajs=trajs)
    windows = smoothing_windows(noisy, sc, trajs)
    assert make_compensated(noisy, sc, fitted.net, fitted.stats, Ys, windows).model.feed is not None
    assert make_compensated(noisy.replace(online=False), sc, fitted.net, fitted.stats, Ys).model.learner is None


def test_a_record_with_a_non_finite_measurement_is_learned_from_as_measured_with_a_warning():
    cfg = ExperimentConfig().replace(**TINY, measurement_noise=0.02)
    sc = scenario_for(cfg)
    trajs, _, _ = collect_all(cfg, sc)
    measured = trajs[0].measured.copy()
    measured[5, 0] = np.nan
    tr = replace(trajs[0], measured=measured, smoothed=None)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = for_learning(cfg, sc, tr)
    assert out is tr and any(issubclass(w.category, ResultWarning) and "non-finite" in str(w.message)
                             for w in caught)


def test_the_lagged_smoother_gives_what_the_whole_record_smoothing_gives_lag_steps_late():
    _, Y = noisy_record(T=200)
    sigma = [0.05, 0.2]
    S, windows = smooth_measurements(Y, sigma)
    sm = LaggedSmoother(windows)
    assert sm.lag == (max(windows) - 1) // 2
    out = []
    for k, y in enumerate(Y):
        new = sm.push(y)
        assert all(j <= k - sm.lag for j, _ in new)                       # never ahead of its lag
        out += new
    assert [j for j, _ in out] == list(range(len(Y) - sm.lag))
    np.testing.assert_allclose(np.stack([s for _, s in out]), S[:len(out)], rtol=0, atol=1e-12)
    for bad in ([4, 5], [6, 0], [5.0, 5.0], [[5, 5]]):
        with pytest.raises(ConfigError, match="windows"):
            LaggedSmoother(bad)


def _learning_model(windows=None):
    f64 = torch.float64
    sc = physical()
    esn = ESN(3, 2, 30, seed=0, dtype=f64)
    esn.w_out.copy_(0.05 * torch.randn(esn.w_out.shape, generator=torch.Generator().manual_seed(1), dtype=f64))
    rls = RLS(esn.n_features, ridge=1e-2, dtype=f64)
    model = CompensatedModel(sc.nominal, esn, sc.B_n, sc.B_z, learner=rls)
    if windows is not None:
        model.learn_from_smoothed(windows)
    return sc, model


def test_a_learner_of_smoothed_measurements_takes_the_live_features_and_the_smoothed_targets_lag_steps_late():
    """The model's readout after a record, against RLS run by hand on the record smoothed whole: the
    features of the reservoir driven by the measurements, the targets of the smoothed states."""
    f64 = torch.float64
    rng = np.random.default_rng(3)
    T = 60
    U = torch.as_tensor(rng.uniform(-1, 1, (T, 1)))
    sc, truth = _learning_model()
    X = [torch.tensor([2.0, 0.0], dtype=f64)]
    for k in range(T):
        X.append(sc.plant.stage(X[-1], U[k]))
    Ymeas = torch.stack(X) + torch.as_tensor(rng.standard_normal((T + 1, 2)) * [0.05, 0.2])
    S, windows = smooth_measurements(Ymeas.numpy(), [0.05, 0.2])
    assert windows.max() > 0

    _, model = _learning_model(windows.tolist())
    model.reset(Ymeas[0])
    for k in range(T):
        model.expect(Ymeas[k], U[k])
        model.observe(Ymeas[k], U[k], Ymeas[k + 1])

    _, ref = _learning_model()                                         # the same readout and RLS, by hand
    ref.reset(Ymeas[0])
    phis = [ref.advance(Ymeas[k], U[k]).clone() for k in range(T)]      # what the readout saw live
    lag = (windows.max() - 1) // 2
    St = torch.as_tensor(S)
    # transitions j -> j + 1 smoothed by the last measurement, less the one it completed: learned at the
    # next expect, once the next input is out
    for j in range(T - lag - 1):
        ref.learner.update(ref.esn.w_out, phis[j], ref.target(St[j], U[j], St[j + 1]))
    assert model.learner.updates == ref.learner.updates == T - lag - 1
    torch.testing.assert_close(model.esn.w_out, ref.esn.w_out, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(model.state, ref.state)                 # the live reservoir as without smoothing


def test_a_non_finite_measurement_restarts_the_smoothed_record_and_learns_nothing_from_it():
    f64 = torch.float64
    sc, model = _learning_model([5, 5])
    x = torch.tensor([1.0, 0.0], dtype=f64)
    model.reset(x)
    u = torch.tensor([0.2], dtype=f64)
    ys = [x + 0.01 * k for k in range(30)]
    ys[10] = torch.tensor([float("nan"), 0.0], dtype=f64)
    for k in range(29):
        model.expect(ys[k], u)
        model.observe(ys[k], u, ys[k + 1])
    assert torch.isfinite(model.esn.w_out).all()
    # 10 finite samples before the gap (7 transitions smoothed by the 2-step lag); after it the record
    # restarts at the measurement after the first finite one, 18 samples (15, the last learned at the
    # next expect)
    assert model.learner.updates == 7 + 14


def test_learning_from_smoothed_measurements_is_refused_where_it_cannot_work():
    _, model = _learning_model()
    with pytest.raises(ShapeError, match="one per state"):
        model.learn_from_smoothed([5, 5, 5])
    sc = physical()
    no_learner = CompensatedModel(sc.nominal, ESN(3, 2, 10, seed=0, dtype=torch.float64), sc.B_n, sc.B_z)
    with pytest.raises(ConfigError, match="needs a learner"):
        no_learner.learn_from_smoothed([5, 5])
    with pytest.raises(ConfigError, match="needs --online"):
        ExperimentConfig().replace(online=False, online_data="smoothed")
    cfg = ExperimentConfig().replace(**TINY, measurement_noise=0.02)
    sc = scenario_for(cfg)
    trajs, Zs, Ys = collect_all(cfg, sc)
    fitted = fit_esn(cfg, sc, Zs, Ys, trajs=trajs)
    with pytest.warns(ResultWarning, match="raw measurements"):
        assert make_compensated(cfg, sc, fitted.net, fitted.stats, Ys).model.feed is None
    with pytest.raises(ConfigError, match="smoothing windows"):
        make_compensated(cfg.replace(online_data="smoothed"), sc, fitted.net, fitted.stats, Ys)
    with pytest.raises(ConfigError, match="online-data measured"):
        make_compensated(cfg.replace(trust_leverage=1.0), sc, fitted.net, fitted.stats, Ys, [5, 5])
    windows = smoothing_windows(cfg, sc, trajs)
    ctrl = make_compensated(cfg, sc, fitted.net, fitted.stats, Ys, windows)
    assert ctrl.model.feed is not None and list(ctrl.model.feed.smoother.windows) == windows


def _linear_record(T=200, seed=4):
    rng = np.random.default_rng(seed)
    A = np.array([[0.95, 0.1, 0.0], [0.0, 0.85, 0.1], [0.0, 0.0, 0.6]])
    B = np.array([[0.0], [0.05], [0.4]])
    U = np.repeat(rng.uniform(-1, 1, (T // 10, 1)), 10, axis=0)[:T - 1]   # steps every 10 samples
    X = np.zeros((T, 3))
    for k in range(T - 1):
        X[k + 1] = A @ X[k] + B @ U[k]
    return A, B, U, X


def test_with_a_model_the_window_smooths_the_measurements_less_the_models_response_to_its_inputs():
    A, B, U, X = _linear_record()
    Y = X + np.random.default_rng(0).standard_normal(X.shape) * 0.01
    w, i, j = 11, 2, 57
    h = (w - 1) // 2
    c, g = window_terms(w, i, (A, B))
    v = np.zeros((w, 3))                                                 # by simulation, from the window's start
    for t in range(w - 1):
        v[t + 1] = A @ v[t] + B @ U[j - h + t]
    by_hand = v[h, i] + savgol_coeffs(w, ORDER, use="dot") @ (Y[j - h:j + h + 1, i] - v[:, i])
    assert c @ Y[j - h:j + h + 1, i] + np.sum(g * U[j - h:j + h]) == pytest.approx(by_hand, abs=1e-12)
    np.testing.assert_allclose(smooth_state(Y[:, i], i, w, U, (A, B))[j], by_hand, atol=1e-12)   # no sigma: gain 1
    # without a model, scipy's own filter
    np.testing.assert_allclose(smooth_state(Y[:, i], i, w), savgol_filter(Y[:, i], w, ORDER, mode="interp"),
                               atol=1e-12)


def test_an_input_step_survives_smoothing_with_the_model_and_is_smeared_without_it():
    A, B, U, X = _linear_record()
    for i in range(3):
        with_model = np.abs(smooth_state(X[:, i], i, 21, U, (A, B)) - X[:, i]).max()
        without = np.abs(smooth_state(X[:, i], i, 21) - X[:, i]).max()
        assert with_model < 0.2 * without


def test_each_window_fits_the_gain_of_the_models_response_by_least_squares_with_its_prior():
    """Against a regression by hand: the window's samples on the cubics and the response, with the
    prior ``g ~ N(1, prior^2)`` as one more row; a plant moving at half the model's gain gives about 0.5."""
    A, B, U, X = _linear_record()
    half = np.zeros_like(X)
    for k in range(len(U)):
        half[k + 1] = A @ half[k] + 0.5 * B @ U[k]
    sigma, w, i = 0.002, 21, 2
    Y = half + np.random.default_rng(3).standard_normal(X.shape) * sigma
    h, L, Q = (w - 1) // 2, *response_terms(w, i, (A, B))
    P = np.vander(np.arange(-h, h + 1, dtype=float), ORDER + 1)
    for j, prior in ((57, 1.0), (103, 1.0), (57, 1e-4)):
        y, u = Y[j - h:j + h + 1, i], U[j - h:j + h]
        r = L @ u.reshape(-1)
        v = np.zeros(w)                                                    # the response by simulation
        z = np.zeros(3)
        for t in range(w - 1):
            z = A @ z + B @ u[t]
            v[t + 1] = z[i]
        np.testing.assert_allclose(r, v, atol=1e-12)
        kappa = (sigma / prior) ** 2                                       # one prior row: sqrt(kappa) (g - 1) = 0
        M = np.vstack([np.c_[P, r], np.r_[np.zeros(ORDER + 1), np.sqrt(kappa)]])
        coef = np.linalg.lstsq(M, np.r_[y, np.sqrt(kappa)], rcond=None)[0]
        g = fitted_gain(y[None], (Q @ r)[None], sigma, prior)[0]
        assert g == pytest.approx(coef[-1], abs=1e-9)
        if prior == 1.0:
            assert g == pytest.approx(0.5, abs=0.1)                         # the plant's gain, not the model's
            smoothed = smooth_state(Y[:, i], i, w, U, (A, B), sigma, prior)[j]
            assert smoothed == pytest.approx(coef[:ORDER + 1] @ P[h] + coef[-1] * r[h], abs=1e-9)
        else:
            assert g == pytest.approx(1.0, abs=0.05)                        # a tight prior keeps the model's
    S_fit, _ = smooth_measurements(Y, sigma, U=U, model=(A, B))
    S_nom, _ = smooth_measurements(Y, sigma, U=U, model=(A, B), gain_prior=None)
    assert np.abs(S_fit - half).mean() < np.abs(S_nom - half).mean()       # closer to the true states (0.81x)
    with pytest.raises(ConfigError, match="gain_prior must be"):
        smooth_measurements(Y, sigma, U=U, model=(A, B), gain_prior=0.0)


def test_the_lagged_smoother_with_a_model_gives_the_whole_record_smoothing():
    A, B, U, X = _linear_record()
    Y = X + np.random.default_rng(1).standard_normal(X.shape) * [0.01, 0.005, 0.02]
    for prior in (None, 1.0):                                            # the nominal response, and fitted gains
        S, windows = smooth_measurements(Y, [0.01, 0.005, 0.02], U=U, model=(A, B), gain_prior=prior)
        assert windows.min() > 0
        sm = LaggedSmoother(windows, (A, B), [0.01, 0.005, 0.02], gain_prior=prior)
        out = []
        for k in range(len(Y)):
            out += sm.push(Y[k], None if k == 0 else U[k - 1])
        assert [j for j, _ in out] == list(range(len(Y) - sm.lag))
        np.testing.assert_allclose(np.stack([s for _, s in out]), S[:len(out)], atol=1e-12)
    pushed = LaggedSmoother(windows, (A, B))
    pushed.push(Y[0])
    with pytest.raises(ShapeError, match="the input that led"):
        pushed.push(Y[1])
    with pytest.raises(ShapeError, match="inputs U"):
        smooth_measurements(Y, 0.01, model=(A, B))
    with pytest.raises(ShapeError, match=r"\(199, 1\)"):
        smooth_measurements(Y, 0.01, U=U[:-1], model=(A, B))


def test_a_state_measured_exactly_takes_no_noise_and_is_learned_from_as_measured():
    from mpc.experiment.scenarios import register_scenario, unregister_scenario

    register_scenario("exact_velocity")(lambda: replace(physical(), name="exact_velocity",
                                                        state_range=np.array([2.0, 0.0])))
    try:
        cfg = ExperimentConfig(scenario="exact_velocity").replace(**TINY, measurement_noise=0.02)
        sc = scenario_for(cfg)
        trajs, Zs, Ys = collect_all(cfg, sc)
        t = trajs[0]
        assert np.array_equal(t.measured[:, 1], t.x[:, 1]) and not np.allclose(t.measured[:, 0], t.x[:, 0])
        assert np.array_equal(t.smoothed[:, 1], t.measured[:, 1])          # nothing to smooth away
        windows = smoothing_windows(cfg, sc, trajs)
        fitted = fit_esn(cfg, sc, Zs, Ys, trajs=trajs)
        ctrl = make_compensated(cfg, sc, fitted.net, fitted.stats, Ys, windows)
        assert ctrl.model.feed is not None
    finally:
        unregister_scenario("exact_velocity")


def test_a_non_finite_input_or_state_is_refused_with_its_rows_and_record():
    from mpc import NonFiniteError
    from mpc.smoothing import record_windows, smooth_measurements

    rng = np.random.default_rng(0)
    A, B = np.array([[1.0, 0.1], [0.0, 0.9]]), np.array([[0.0], [0.1]])
    Y, U = rng.standard_normal((30, 2)), rng.standard_normal((29, 1))
    U[7] = np.nan
    with pytest.raises(NonFiniteError, match=r"^smooth_measurements needs finite inputs U; rows \[7\] are not$"):
        smooth_measurements(Y, 0.1, U=U, model=(A, B))
    Y2 = Y.copy()
    Y2[3] = np.inf
    with pytest.raises(NonFiniteError, match=r"^record 1: smooth_measurements needs finite measured states; rows \[3\]"):
        record_windows([Y, Y2], 0.1, inputs=[np.zeros((29, 1)), np.zeros((29, 1))], model=(A, B))
