"""Smoothing noisy measurements before learning (mpc.smoothing) and where the pipeline applies it."""
import warnings
from dataclasses import replace

import numpy as np
import pytest
import torch
from scipy.signal import savgol_filter

from mpc.errors import ConfigError, NonFiniteError, ShapeError
from mpc.experiment import ExperimentConfig, ResultWarning
from mpc.experiment.pipeline import (
    collect_all,
    fit_esn,
    for_learning,
    learned_states,
    make_compensated,
    residual_data,
    scenario_for,
)
from mpc.smoothing import MIN_WINDOW, ORDER, smooth_measurements

TINY = dict(steps=30, horizon=4, reservoir_size=20, washout=2, oracle_sqp_iters=3, backend="osqp")


def noisy_record(T=300, sigma=(0.05, 0.2), seed=0):
    t = np.arange(T) * 0.1
    X = np.stack([np.sin(0.7 * t), 3 * np.cos(0.4 * t) + 0.5 * np.sin(1.3 * t)], axis=1)
    return X, X + np.random.default_rng(seed).standard_normal(X.shape) * np.asarray(sigma)


def test_each_state_gets_the_widest_window_that_removes_no_more_than_its_noise():
    X, Y = noisy_record()
    sigma = np.array([0.05, 0.2])
    S, windows = smooth_measurements(Y, sigma)
    assert np.all(windows >= MIN_WINDOW)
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


def test_the_pipeline_learns_from_smoothed_measurements_when_asked_and_refuses_it_without_noise():
    noisy = ExperimentConfig().replace(**TINY, measurement_noise=0.02)
    with pytest.raises(ConfigError, match="needs measurement_noise > 0"):
        scenario_for(noisy.replace(measurement_noise=0.0, denoise=True))
    sc = scenario_for(noisy)
    assert all(t.smoothed is None for t in collect_all(noisy, sc)[0])   # off by default

    cfg = noisy.replace(denoise=True)
    trajs, Zs, Ys = collect_all(cfg, sc)
    tr = trajs[0]
    assert tr.smoothed is not None and tr.smoothed.shape == tr.measured.shape
    assert not np.array_equal(tr.smoothed, tr.measured)
    assert learned_states(tr) is tr.smoothed
    Z, Y = residual_data(sc, tr)                                          # built from the smoothed states
    X, U = torch.as_tensor(tr.smoothed), torch.as_tensor(tr.u)
    torch.testing.assert_close(Z, torch.cat([X[:len(U)], U], dim=-1) @ sc.B_z.T)
    torch.testing.assert_close(Y, (X[1:len(U) + 1] - sc.nominal.stage(X[:len(U)], U)) @ torch.linalg.pinv(sc.B_n).T)
    torch.testing.assert_close(Zs[0], Z)
    fitted = fit_esn(cfg, sc, Zs, Ys, trajs=trajs)
    assert make_compensated(cfg.replace(online=False), sc, fitted.net, fitted.stats, Ys).model.learner is None


def test_a_record_with_a_non_finite_measurement_is_learned_from_as_measured_with_a_warning():
    cfg = ExperimentConfig().replace(**TINY, measurement_noise=0.02, denoise=True)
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
