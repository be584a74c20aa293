"""Trust weights: their rules against closed forms, and in closed loop a wrong readout ends no worse
than the nominal model while a good one keeps its trust."""
import copy

import numpy as np
import pytest
import torch
from conftest import compensated_model

from mpc import ConfigError, ShapeError, run_closed_loop
from mpc.experiment import ExperimentConfig
from mpc.experiment.pipeline import collect_all, fit_esn, make_baselines, make_compensated, scenario_for
from mpc.models.trust import (
    BothTrust,
    CheckedTrust,
    HorizonTrust,
    OneStepTrust,
    Trust,
    Window,
    _argmin_on_grid,
    make_trust,
)

f64 = torch.float64


def test_one_step_trust_is_the_weighted_least_squares_coefficient():
    g = torch.Generator().manual_seed(1)
    d = torch.randn(30, 2, generator=g, dtype=f64)
    y = d * torch.tensor([0.6, -0.4], dtype=f64) + 0.1 * torch.randn(30, 2, generator=g, dtype=f64)
    rules = [OneStepTrust(memory=8.0, gain=1.0), OneStepTrust(memory=8.0)]   # the least-squares weight, the default
    for t in rules:
        t.start(2, f64)
        for k in range(30):
            t.observe(None, None, None, None, None, d[k], y[k], None)
    w = (1 - 1 / 8.0) ** torch.arange(29, -1, -1, dtype=f64)[:, None]      # the newest weighs 1
    ls = (w * d * y).sum(0) / (w * d * d).sum(0)
    assert ls[0] > 0 > ls[1]                                                 # one kept, one clipped
    assert torch.allclose(rules[0].tau, ls.clamp(0, 1), atol=1e-12)
    assert torch.allclose(rules[1].tau, (1.25 * ls).clamp(0, 1), atol=1e-12) and rules[1].gain == 1.25


def test_one_step_trust_under_noise_is_the_posterior_mean_of_its_coefficient():
    """With the measured residual's noise variance ``v`` and a prior ``beta ~ N(1, p^2)``, the weight is
    the posterior mean: against a least-squares fit with one pseudo-observation of ``beta = 1`` of
    weight ``v / p^2`` at the run's start, before the 12 transitions, forgotten with them
    (exponentially weighted, the newest weighing 1)."""
    g = torch.Generator().manual_seed(3)
    d = 0.3 * torch.randn(12, 2, generator=g, dtype=f64)
    y = d * torch.tensor([0.3, -0.2], dtype=f64) + 0.5 * torch.randn(12, 2, generator=g, dtype=f64)
    y[0] = -3.0 * d[0]                                                   # a first transition against the residual
    v, p = np.array([0.25, 0.04]), 0.8
    rule, plain = OneStepTrust(memory=6.0, gain=1.0, prior=p), OneStepTrust(memory=6.0, gain=1.0)
    rule.expect_noise(v)
    first = []
    for t in (rule, plain):
        t.start(2, f64)
        for k in range(12):
            t.observe(None, None, None, None, None, d[k], y[k], None)
            if k == 0:
                first.append(t.tau.clone())
    w = ((1 - 1 / 6.0) ** np.arange(12, -1, -1))[:, None]                 # the prior first, 12 steps old
    for o in range(2):
        rows = np.sqrt(w[:, 0]) * np.concatenate([[np.sqrt(v[o]) / p], d[:, o].numpy()])
        rhs = np.sqrt(w[:, 0]) * np.concatenate([[np.sqrt(v[o]) / p], y[:, o].numpy()])
        beta = np.linalg.lstsq(rows[:, None], rhs, rcond=None)[0][0]
        assert abs(float(rule.tau[o]) - min(max(beta, 0.0), 1.0)) < 1e-12
    assert bool((first[0] >= first[1]).all()) and bool((first[0] > first[1]).any())   # held up at the start
    rule.expect_noise(None)
    rule.start(2, f64)
    assert np.array_equal(rule.kappa, np.zeros(2))                          # noise-free: the plain rule
    with pytest.raises(ConfigError, match="trust_prior"):
        OneStepTrust(prior=0.0)
    with pytest.raises(ConfigError, match="one per output"):
        rule.expect_noise([1.0, 2.0, 3.0])
        rule.start(2, f64)


def test_the_measured_residuals_noise_variance_against_draws():
    """``expect_noise``: the variance of ``pinv(B_n) (n' - A n + w)`` formed in closed form against
    200,000 draws of the sensor and process noise (the spring-damper's Euler model, whose A couples the states)."""
    reduced = compensated_model(20, trust=OneStepTrust())
    std = np.array([0.2, 0.6])
    reduced.expect_noise(std, [0.0, 0.1])
    A = reduced.nominal.A.numpy()
    n = np.random.default_rng(0).standard_normal((2, 200_000, 2)) * std
    w = np.random.default_rng(1).standard_normal((200_000, 2)) * [0.0, 0.1]   # the plant's own noise
    draws = (n[1] - n[0] @ A.T + w) @ reduced.B_n_pinv.numpy().T             # (draws, n_d)
    assert np.allclose(reduced.trust.noise_var, draws.var(0), rtol=0.02)
    with pytest.raises(ConfigError, match="sensor_std"):
        reduced.expect_noise([0.1, 0.2, 0.3])


def test_a_shared_weight_is_the_smallest_of_the_outputs_own_and_both_is_the_smaller_rule():
    g = torch.Generator().manual_seed(2)
    d = torch.randn(40, 3, generator=g, dtype=f64)
    y = d * torch.tensor([0.9, 0.3, -0.2], dtype=f64) + 0.1 * torch.randn(40, 3, generator=g, dtype=f64)
    own, shared = OneStepTrust(memory=8.0), OneStepTrust(memory=8.0, shared=True)
    for t in (own, shared):
        t.start(3, f64)
    for k in range(40):
        a = own.observe(None, None, None, None, None, d[k], y[k], None)
        b = shared.observe(None, None, None, None, None, d[k], y[k], None)
        assert torch.equal(b, a.min().expand(3))                            # the least-trusted output's, for all
    assert float(own.tau.max()) > 0.5 > float(own.tau.min()) == 0.0        # the outputs differ, so the test bites
    model = compensated_model(30)
    both, parts = BothTrust(memory=5.0, horizon=4), (OneStepTrust(memory=5.0), HorizonTrust(memory=5.0, horizon=4))
    for t in (both, *parts):
        t.start(2, f64)
    x = torch.tensor([0.5, -0.2], dtype=f64)
    s = model.esn.initial_state(z=model.z(x, torch.zeros(1, dtype=f64)))
    for k in range(12):
        u = torch.randn(1, generator=g, dtype=f64)
        x_next = model.nominal.stage(x, u) + 0.1 * x
        dk, yk = 0.05 * torch.randn(2, generator=g, dtype=f64), 0.03 * torch.randn(2, generator=g, dtype=f64)
        got = both.observe(model, x, u, s, x_next, dk, yk, None)
        one, window = (t.observe(model, x, u, s, x_next, dk, yk, None) for t in parts)
        torch.testing.assert_close(got, torch.minimum(one, window), rtol=0, atol=0)
        s = model.esn.step(model.z(x, u), s)
        x = x_next
    assert make_trust("both", horizon=4, shared=True).shared and isinstance(make_trust("both", horizon=4), BothTrust)


class Fixed(Trust):
    """A rule that always proposes the same weights."""

    def __init__(self, w):
        super().__init__()
        self.w = w

    def weights(self, *args):
        return self.w.clone()


@pytest.mark.parametrize("truth", ["rule", "highest", "lowest"])
def test_checked_trust_keeps_the_rule_only_while_it_predicts_no_worse_than_one_shared_weight(truth):
    """The plant is the compensated model itself with one of three residual weights: the rule's own
    (a hybrid, one output's residual dropped), its largest weight for both outputs (the full residual)
    or its smallest (none). Whichever it is predicts the window without error, so the check must plan
    with exactly that one."""
    g = torch.Generator().manual_seed(3)
    model = compensated_model(30)
    w = torch.tensor([1.0, 0.0], dtype=f64)
    true_scale = {"rule": w, "highest": torch.ones(2, dtype=f64), "lowest": torch.zeros(2, dtype=f64)}[truth]
    t = CheckedTrust(Fixed(w), horizon=4, weight=np.diag([1.0, 0.1]))
    t.start(2, f64)
    x = torch.tensor([0.5, -0.2], dtype=f64)
    s = model.esn.initial_state(z=model.z(x, torch.zeros(1, dtype=f64)))
    for k in range(8):
        u = torch.randn(1, generator=g, dtype=f64)
        x_next = model.predict(x[None], u[None, None], s[None], scale=true_scale[None])[0, 0, 1]
        got = t.observe(model, x, u, s, x_next, None, None, None)
        assert t.chosen == truth and torch.equal(got, true_scale)
        s = model.esn.step(model.z(x, u), s)
        x = x_next


def test_checked_trust_tolerates_a_rule_a_little_worse_and_is_made_by_name():
    """Within ``tolerance`` of the better reference the rule's weights stay. The plant is the full model
    plus noise and the rule proposes 0.05 of the second output's residual; the windows' errors are
    computed by hand (each weight's rollout from each window's first state, averaged over steps), and a
    tolerance just above their ratio keeps the rule's weights, one just below replaces them by the
    rule's largest weight for both outputs (here the full residual). Weights within ``spread`` of
    each other are not checked; weights further apart than it are, a dropped output or not."""
    g = torch.Generator().manual_seed(4)
    model = compensated_model(30)
    w, one = torch.tensor([1.0, 0.05], dtype=f64), torch.ones(2, dtype=f64)
    x = torch.tensor([0.5, -0.2], dtype=f64)
    s = model.esn.initial_state(z=model.z(x, torch.zeros(1, dtype=f64)))
    steps = []
    for k in range(6):
        u = torch.randn(1, generator=g, dtype=f64)
        x_next = model.predict(x[None], u[None, None], s[None])[0, 1] + 0.005 * torch.randn(2, generator=g, dtype=f64)
        steps.append((x, u, s, x_next))
        s = model.esn.step(model.z(x, u), s)
        x = x_next
    Q = torch.diag(torch.tensor([1.0, 0.1], dtype=f64))
    J, rho = np.zeros(2), 1 - 1 / 20                                         # averaged over steps, memory 20
    for k in range(len(steps)):
        win = steps[max(0, k - 3):k + 1]                                     # the window: the last 4 steps
        x0, _, s0, _ = win[0]
        U, X = torch.stack([st[1] for st in win])[None], torch.stack([st[3] for st in win])
        J = rho * J + [float(torch.einsum("li,ij,lj->", e, Q, e)) / len(win)
                       for e in (model.predict(x0[None], U, s0[None], scale=sc[None])[0, 0, 1:] - X
                                 for sc in (w, one))]
    ratio = J[0] / J[1]
    assert ratio > 1.05                                                     # the rule is the worse one
    for tol, want in [(ratio - 1 + 0.01, w), (ratio - 1 - 0.01, one)]:
        t = CheckedTrust(Fixed(w), horizon=4, weight=Q, tolerance=tol)
        t.start(2, f64)
        for st in steps:
            got = t.observe(model, *st, None, None, None)
        assert torch.equal(got, want) and t.chosen == ("rule" if want is w else "highest")
    for kept in ([0.9, 0.9], [1.0, 0.75], [0.05, 0.0], [0.05, 0.3]):        # within the spread 0.3
        t = CheckedTrust(Fixed(torch.tensor(kept, dtype=f64)), horizon=4, weight=Q, tolerance=0.0)
        t.start(2, f64)
        for st in steps:                                                     # so nothing to check
            assert torch.equal(t.observe(model, *st, None, None, None), torch.tensor(kept, dtype=f64))
        assert not t.err.any()
    apart = torch.tensor([1.0, 0.5], dtype=f64)                             # no output dropped, but far apart
    for spread, checked in ((0.3, True), (0.6, False)):
        t = CheckedTrust(Fixed(apart), horizon=4, weight=Q, tolerance=0.0, spread=spread)
        t.start(2, f64)
        for st in steps:
            t.observe(model, *st, None, None, None)
        assert bool(t.err.any()) == checked                                  # the window was scored, or not
    t = make_trust("checked", horizon=5, weight=np.eye(2), gain=1.5)
    assert isinstance(t, CheckedTrust) and isinstance(t.inner, OneStepTrust) and t.inner.gain == 1.5
    for bad, match in [(dict(tolerance=-1.0), "trust_tolerance"), (dict(weight=np.ones(3)), "square matrix"),
                       (dict(inner=t), "another rule"), (dict(spread=1.0), r"spread must be a number in \[0, 1\)")]:
        with pytest.raises(ConfigError, match=match):
            CheckedTrust(**bad)


def test_one_step_trust_leverage_divides_the_weight():
    t = OneStepTrust(leverage=2.0)
    t.start(1, f64)
    one = torch.ones(1, dtype=f64)
    assert float(t.observe(None, None, None, None, None, one, one, 0.5)) == pytest.approx(0.5)


def test_parabolic_refinement_finds_the_minimiser_between_grid_points():
    taus = torch.linspace(0, 1, 11, dtype=f64)
    best = torch.tensor([0.0, 0.237, 0.55, 1.0, 1.4, -0.3], dtype=f64)
    err = (taus[:, None] - best[None]) ** 2 + 0.1
    assert torch.allclose(_argmin_on_grid(taus, err), best.clamp(0, 1), atol=1e-12)
    flat = torch.ones(11, 1, dtype=f64)                                     # no curvature: the grid point
    assert float(_argmin_on_grid(taus, flat)) == 0.0


def test_predict_with_a_scale_weighs_the_residual():
    """``predict(scale=...)`` against the nominal model plus the residual of ``scale = 1`` weighted by hand."""
    model = compensated_model(30)
    x0 = torch.tensor([[1.0, -0.5]], dtype=f64)
    U = torch.randn(1, 6, 1, dtype=f64)
    s0 = model.state[None]
    full = model.predict(x0, U, s0)                                          # (1, 7, 2)
    scales = torch.tensor([[0.0, 0.0], [1.0, 1.0], [0.3, 0.7]], dtype=f64)
    out = model.predict(x0, U, s0, scale=scales)                             # (3, 1, 7, 2)
    assert torch.allclose(out[1], full)
    x, s = x0[0], s0[0]                                                      # the scaled model stepped by hand
    for k in range(6):
        z = torch.cat([x, U[0, k]]) @ model.B_z.T
        s = model.esn.step(z, s)
        x = model.nominal.stage(x, U[0, k]) + scales[2] * model.guard(model.esn.readout(model.esn.features(s, z)))
        assert torch.allclose(out[2, 0, k + 1], x)
    nominal = [x0[0]]
    for k in range(6):
        nominal.append(model.nominal.stage(nominal[-1], U[0, k]))
    assert torch.allclose(out[0, 0], torch.stack(nominal))


def test_the_model_plans_with_the_trusted_residual_and_learns_the_whole_one():
    model = compensated_model(30, trust=OneStepTrust(init=0.25))
    model.reset(torch.zeros(2, dtype=f64)) if model.esn.start == "warm" else model.reset()
    x, u = torch.tensor([0.5, 0.1], dtype=f64), torch.tensor([0.2], dtype=f64)
    d = model.guard(model.esn.readout(model.esn.features(model.esn.step(model.z(x, u), model.state), model.z(x, u))))
    assert torch.allclose(model(x, u), model.nominal.stage(x, u) + 0.25 * d)
    y = torch.tensor([0.3, 0.0], dtype=f64)                                 # the target is the whole residual
    assert torch.allclose(model.target(x, u, model.nominal.stage(x, u) + y), y)


@pytest.mark.parametrize("bad", [dict(init=-0.1), dict(init=1.5), dict(memory=0.5), dict(memory=float("inf"))])
def test_bad_trust_settings_are_refused(bad):
    with pytest.raises(ConfigError):
        OneStepTrust(**bad)
    with pytest.raises(ConfigError):
        HorizonTrust(**bad)


def test_make_trust_by_name():
    assert make_trust("off") is None and isinstance(make_trust("horizon", horizon=5), HorizonTrust)
    with pytest.raises(ConfigError, match="trust must be one of"):
        make_trust("always")


@pytest.fixture(scope="module")
def fitted():
    """The physical scenario's phase 1 and a small ESN fitted on it (no online learning: only the trust adapts)."""
    cfg = ExperimentConfig(scenario="physical").replace(reservoir_size=60, steps=60, online=False, backend="osqp")
    sc = scenario_for(cfg)
    trajs, Zs, Ys = collect_all(cfg, sc)
    fitted = fit_esn(cfg, sc, Zs, Ys, trajs=trajs)
    esn, stats, cfg = fitted.net, fitted.stats, fitted.config
    nominal = run_closed_loop(sc.plant, make_baselines(cfg, sc).nominal, sc.x0, sc.steps)
    return cfg, sc, esn, stats, Ys, nominal


@pytest.mark.parametrize("rule", ["one_step", "horizon", "both", "checked"])
def test_a_wrong_readout_ends_no_worse_than_nominal(fitted, rule):
    """The fitted readout negated predicts the opposite of the residual: planned with in full it is far
    worse than the nominal model; with the trust on, the weights fall to about 0 within a few steps
    and the loop costs about what the nominal one does."""
    cfg, sc, esn, stats, Ys, nominal = fitted
    wrong = copy.deepcopy(esn)
    wrong.w_out.neg_()
    costs = {}
    for trust in ("off", rule):
        c = cfg.replace(trust=trust)
        costs[trust] = run_closed_loop(sc.plant, make_compensated(c, sc, copy.deepcopy(wrong), stats, Ys), sc.x0,
                                       sc.steps)
    assert costs["off"].cost > 1.05 * nominal.cost                          # the wrong readout does harm ...
    tr = costs[rule]
    assert tr.cost <= 1.02 * nominal.cost                                    # ... which the trust takes away
    assert tr.trust.shape == (sc.steps, 2) and float(tr.trust[10:].max()) < 0.1
    assert tr.summary()["trust_off_fraction"] > 0.8


def test_a_wrong_readout_under_sensor_noise_ends_no_worse_than_nominal(fitted):
    """The negated readout under 1 % sensor noise, the checked trust with its prior on the one-step
    coefficient weighed against the noise (the default): the prior does not keep a readout that the
    evidence condemns."""
    cfg, sc, esn, stats, Ys, _ = fitted
    from mpc.experiment.pipeline import noise
    noisy = scenario_for(cfg.replace(measurement_noise=0.01))
    wrong = copy.deepcopy(esn)
    wrong.w_out.neg_()
    nominal = run_closed_loop(noisy.plant, make_baselines(cfg, noisy).nominal, noisy.x0, noisy.steps, **noise(noisy, 0))
    ctrl = make_compensated(cfg, noisy, wrong, stats, Ys)
    assert (ctrl.model.trust.inner.noise_var > 0).all()
    tr = run_closed_loop(noisy.plant, ctrl, noisy.x0, noisy.steps, **noise(noisy, 0))
    assert tr.cost <= 1.02 * nominal.cost and float(tr.trust[10:].max()) < 0.1


@pytest.mark.parametrize("rule", ["one_step", "horizon", "checked"])
def test_a_good_readout_keeps_its_trust(fitted, rule):
    cfg, sc, esn, stats, Ys, nominal = fitted
    tr = run_closed_loop(sc.plant, make_compensated(cfg.replace(trust=rule), sc, copy.deepcopy(esn), stats, Ys),
                         sc.x0, sc.steps)
    assert tr.cost < nominal.cost
    assert float(np.median(tr.trust)) > 0.8 and tr.summary()["trust_off_fraction"] == 0.0


def test_input_gains_against_finite_differences(fitted):
    """The learned model's input gain along the data against a central difference of its stage at
    the same point and reservoir state; the physical scenario's learned gain keeps the nominal sign."""
    from mpc import CompensatedModel
    from mpc.experiment.pipeline import collect, input_gains, residual_bound
    cfg, sc, esn, stats, Ys, nominal = fitted
    tr = collect(sc)
    gains = input_gains(cfg, sc, esn, Ys, [tr])
    (pair,) = gains["pairs"]                                                 # velocity / force (position has none)
    assert pair["input"] == sc.input_names[0] and pair["same_sign"] == 1.0 and not gains["flipped"]
    assert pair["strength"] == 1.0                                           # the input's only, so its largest
    model = CompensatedModel(sc.nominal, esn, sc.B_n, sc.B_z, residual_bound=residual_bound(cfg, Ys))
    X, U = torch.as_tensor(tr.x), torch.as_tensor(tr.u)
    model.reset(X[0])
    ratios = []
    for k in range(U.shape[0]):
        s = model.state
        eps = 1e-6
        up, dn = (model.stage(X[k], U[k] + e, (s, model.esn.recurrent(s)))[1] for e in (eps, -eps))
        ratios.append(float((up - dn) / (2 * eps)) / float(sc.nominal.B[1, 0]))
        model.advance(X[k], U[k])
    assert pair["median_ratio"] == pytest.approx(float(np.median(ratios)), rel=1e-6)


def test_phase1_dither_is_added_within_the_bounds():
    from mpc.experiment.pipeline import collect, dither, nominal_controller
    sc = scenario_for(ExperimentConfig(scenario="physical").replace(steps=30))
    d = dither(sc, 0.1, 3, seed=4)
    assert all(abs(abs(float(d(k)[0])) - 10.0) < 1e-12 for k in range(30))          # 0.1 of the range 100
    assert float(d(0)[0]) == float(d(2)[0])                                          # held 3 steps
    plain = collect(sc, seed=4)
    dithered = collect(sc, seed=4, excitation=0.1, hold=3)
    assert not np.allclose(plain.u, dithered.u)
    assert np.isclose(dithered.u[0, 0], np.clip(plain.u[0, 0] + float(d(0)[0]), -50, 50))
    big = collect(sc, seed=4, excitation=1.0, hold=3)                               # clipped into [-50, 50]
    assert np.abs(big.u).max() <= 50.0 + 1e-12 and np.isclose(np.abs(big.u).max(), 50.0)
    unbounded = scenario_for(ExperimentConfig(scenario="physical"))
    unbounded.settings = type(unbounded.settings)(horizon=5, Q=np.eye(2), R=np.eye(1))
    with pytest.raises(ConfigError, match="finite input bounds"):
        dither(unbounded, 0.1, 3, 0)
    assert nominal_controller(sc).dither is None


def test_input_gain_floor_keeps_the_nominal_direction():
    """A readout that makes the input act backwards: with the floor, every input gain of the linearisation
    is at least ``f`` times the nominal one in its direction, the others are as learned, and each stage's
    affine model still passes through the model's prediction at its point."""
    plain, kept = compensated_model(30), compensated_model(30, input_gain_floor=0.5)
    plain.esn.w_out[:, -1] = -50.0                                            # the readout's input column
    kept.esn.w_out.copy_(plain.esn.w_out)
    kept.state = plain.state.clone()
    x0, U = torch.tensor([0.5, -0.2], dtype=f64), 0.3 * torch.ones(8, 1, dtype=f64)
    a, b = plain.linearize(x0, U), kept.linearize(x0, U)
    B0 = plain.nominal.B
    assert bool((a.B[:, 1, 0] < 0.5 * B0[1, 0]).any())                      # the learned gain is reversed
    assert bool((b.B[:, 1, 0] >= 0.5 * B0[1, 0] - 1e-15).all()) and kept.stats.input_gains_kept > 0
    ok = a.B >= 0.5 * B0                                                     # where the floor does not bind
    assert torch.equal(a.B[ok], b.B[ok]) and torch.equal(a.A, b.A)
    fa = torch.einsum("kij,kj->ki", a.A, a.x[:-1]) + torch.einsum("kij,kj->ki", a.B, a.u) + a.c
    fb = torch.einsum("kij,kj->ki", b.A, b.x[:-1]) + torch.einsum("kij,kj->ki", b.B, b.u) + b.c
    assert torch.allclose(fa, fb, atol=1e-12)                                 # the same prediction at the point
    with pytest.raises(ConfigError, match="input_gain_floor"):
        compensated_model(30, input_gain_floor=-1.0)


@pytest.mark.parametrize("jacobians", ["autograd", "analytic"])
def test_the_floor_holds_the_listed_pairs_and_the_sign_of_the_rest(monkeypatch, jacobians):
    """``floored_pairs``: a listed pair is held at ``f`` times the nominal gain, an unlisted one only to its
    sign (a reversed gain becomes 0, a weakened one stays), on the plain and the compiled paths."""
    from mpc.models import kernels
    b0 = 0.1                                                                   # the nominal dv/dF, dt / m
    for compiled, weight in ((True, -0.3), (True, -0.07), (False, -0.3), (False, -0.07)):   # reversed, weakened
        monkeypatch.setattr(kernels, "ENABLED", compiled)
        lins = {}
        for name, kw in (("plain", {}), ("all", {"floored_pairs": None}),
                         ("none", {"floored_pairs": torch.zeros(2, 1, dtype=torch.bool)})):
            torch.manual_seed(3)                                               # the same readout and state
            model = compensated_model(30, jacobians=jacobians, shooting="multiple",
                                      **({} if name == "plain" else {"input_gain_floor": 0.5, **kw}))
            model.esn.w_out[:, -1] = weight                                    # the readout's input column
            x0, U = torch.tensor([0.5, -0.2], dtype=f64), torch.linspace(-3, 3, 8, dtype=f64)[:, None]
            lins[name] = model.linearize(x0, U)
        plain, held, signed = (lins[n].B[:, 1, 0] for n in ("plain", "all", "none"))
        assert bool((plain < 0).all()) if weight < -0.2 else bool(((plain > 0) & (plain < 0.5 * b0)).all())
        torch.testing.assert_close(held, plain.clamp_min(0.5 * b0), rtol=0, atol=1e-15)
        torch.testing.assert_close(signed, plain.clamp_min(0.0), rtol=0, atol=1e-15)
    with pytest.raises(ShapeError, match="floored_pairs"):
        compensated_model(30, input_gain_floor=0.5, floored_pairs=torch.ones(1, 2, dtype=torch.bool))


def test_floored_pairs_are_those_below_the_floor_on_most_of_the_data():
    from mpc.models import floored_pairs
    B0 = torch.tensor([[0.0, 2.0], [1.0, -1.0]], dtype=f64)
    B = B0.expand(10, 2, 2).clone()
    B[:6, 1, 0] = 0.5                                                          # below 0.7 x 1 on 6 of 10 steps
    B[:4, 1, 1] = 2.0                                                          # reversed on 4 of 10 steps
    B[:, 0, 0] = -5.0                                                          # no nominal gain: never held
    mask = floored_pairs(B, B0, 0.7)
    assert mask.tolist() == [[False, False], [True, False]]
    assert floored_pairs(B, B0, 0.7, share=0.3).tolist() == [[False, False], [True, True]]
    with pytest.raises(ShapeError, match="gains along the data"):
        floored_pairs(B[0], B0, 0.7)


def test_phase_2_writes_the_floored_pairs_into_the_config(fitted):
    """'data' resolves to the pairs :func:`floored_pairs` finds along phase 1's records, and the
    compensated controller holds those (here none at 0.7, the velocity's force gain at 5)."""
    from mpc.experiment.config import floor_pairs
    from mpc.experiment.pipeline import gains_along, recorded
    from mpc.models import floored_pairs
    cfg, sc, esn, stats, Ys, nominal = fitted
    base = ExperimentConfig(scenario="physical").replace(reservoir_size=60, steps=60, online=False, backend="osqp")
    trajs, Zs, Ys = collect_all(base, sc)
    for floor, expect in ((0.7, ""), (5.0, "1:0")):
        out = fit_esn(base.replace(input_gain_floor=floor), sc, Zs, Ys, trajs=trajs)
        B = gains_along(out.config, sc, out.net, Ys, recorded(trajs))
        assert out.config.control.input_gain_floor_pairs == expect
        assert floor_pairs(expect) == [tuple(p) for p in floored_pairs(B, sc.nominal.B, floor).nonzero().tolist()]
        model = make_compensated(out.config, sc, out.net, out.stats, Ys).model
        assert model.floored_pairs.tolist() == [[False], [expect == "1:0"]]
    all_pairs = fit_esn(base.replace(input_gain_floor_pairs="all"), sc, Zs, Ys, trajs=trajs).config
    assert all_pairs.control.input_gain_floor_pairs == "all"
    assert make_compensated(all_pairs, sc, esn, stats, Ys).model.floored_pairs.tolist() == [[False], [True]]
    for bad in ("x", "1-0", "0:a"):
        with pytest.raises(ConfigError, match="input_gain_floor_pairs must be"):
            base.replace(input_gain_floor_pairs=bad)
    with pytest.raises(ConfigError, match="2 states and 1 inputs; got 2:0"):
        scenario_for(base.replace(input_gain_floor_pairs="2:0"))


@pytest.mark.parametrize("grad", [True, False])
@pytest.mark.parametrize("learns, trust", [(True, "one_step"), (True, "leverage"), (True, "shared"), (True, None),
                                          (False, "one_step"), (True, "checked"), (True, "noisy")])
def test_compiled_observe_equals_the_target_rls_correction_and_trust_it_fuses(learns, trust, grad):
    """A model that observes through the compiled kernel (target, RLS correction, one-step trust in
    one call) against a copy that takes the numpy/torch path, transition by transition: the same
    readout, covariance, trust weights and planning ``B_n``; a non-finite measurement falls back to
    that path (the update skipped and counted) in both. Without gradients (as in a closed loop)
    ``observe`` calls the kernel directly, and on the non-finite step once more on the whole path."""
    from esn_torch import RLS
    rules = {"one_step": lambda: OneStepTrust(memory=5.0, gain=0.5), "leverage": lambda: OneStepTrust(memory=5.0, leverage=0.3),
             "shared": lambda: OneStepTrust(memory=5.0, gain=0.5, shared=True), None: lambda: None,
             "checked": lambda: CheckedTrust(OneStepTrust(memory=5.0, gain=2.0), horizon=4, tolerance=0.0),
             "noisy": lambda: OneStepTrust(memory=5.0, gain=0.5, prior=0.5)}
    model = compensated_model(30, trust=rules[trust](),
                              learner=RLS(34, forgetting=0.98, ridge=1.0, dtype=f64) if learns else None)
    if trust == "noisy":                                                   # the prior's weight in the kernel too
        model.expect_noise([0.02, 0.05])
        model.reset(torch.tensor([0.5, -0.2], dtype=f64))
        assert (model.trust.kappa > 0).all()
    models = [model, copy.deepcopy(model)]
    models[1]._observe_compiled = lambda e, x_next: False
    calls, chosen, moved, overrides = [], set(), False, 0
    fused = models[0]._observe_compiled
    models[0]._observe_compiled = lambda e, x_next: calls.append(fused(e, x_next)) or calls[-1]
    g = torch.Generator().manual_seed(4)
    x = torch.tensor([0.5, -0.2], dtype=f64)
    for k in range(25):
        u = torch.randn(1, generator=g, dtype=f64)
        x_next = models[1].nominal.stage(x, u) + 0.05 * torch.randn(2, generator=g, dtype=f64) + 0.1 * x
        if k == 12:
            x_next = torch.tensor([float("nan"), 0.0], dtype=f64)
        with torch.set_grad_enabled(grad):
            for m in models:
                m.expect(x, u)
                m.observe(x, u, x_next)
        a, b = models
        torch.testing.assert_close(a.esn.w_out, b.esn.w_out, rtol=1e-13, atol=1e-15)
        if learns:
            torch.testing.assert_close(a.learner.covariance(), b.learner.covariance(), rtol=1e-13, atol=1e-15)
        if trust:
            torch.testing.assert_close(a.trust_weights, b.trust_weights, rtol=1e-13, atol=1e-15)
            torch.testing.assert_close(a.B_n, b.B_n, rtol=1e-13, atol=1e-15)
        if trust == "checked":
            assert a.trust.chosen == b.trust.chosen
            chosen.add(a.trust.chosen)
            overrides += k != 12 and a.trust.chosen != "rule"
        if trust:
            moved = moved or not torch.equal(a.trust_weights, torch.ones(2, dtype=f64))
        if k != 12:
            x = x_next
    assert calls.count(True) == 24 and calls.count(False) == (1 if grad else 2)   # the NaN step fell back
    assert a.stats == b.stats and a.stats.skipped_observations == 1
    if learns:
        assert (a.learner.updates, a.learner.skipped) == (b.learner.updates, b.learner.skipped) == (24, 1)
    if trust:
        assert moved                                                         # the weights did move
    if trust == "checked":
        assert len(chosen) > 1 and a.stats.trust_overrides == overrides > 0  # the check did decide, counted


def test_a_reset_with_the_checked_trust_loads_its_compiled_rollout_before_the_run(monkeypatch):
    """The check's rollouts run between a measurement and its input: their compiled call is made (and
    so loaded or compiled) at the reset, not at the first hybrid step of a run; not by a rule that does
    not roll out."""
    from mpc.models import kernels
    calls = []
    real = kernels.predict
    monkeypatch.setattr(kernels, "predict", lambda *a: calls.append(a[-3].shape) or real(*a))
    compensated_model(trust=CheckedTrust()).reset(torch.zeros(2, dtype=torch.float64))
    assert calls == [(1, 2)]                                                # one start, before any step
    compensated_model(trust=HorizonTrust()).reset(torch.zeros(2, dtype=torch.float64))
    assert len(calls) == 2                                                  # every rule that rolls out
    compensated_model(trust=OneStepTrust()).reset(torch.zeros(2, dtype=torch.float64))
    assert len(calls) == 2


def _one_step(t, d, y, leverage=None):
    return t.observe(None, None, None, None, None, torch.tensor(d, dtype=f64), torch.tensor(y, dtype=f64), leverage)


def test_an_output_without_evidence_keeps_its_own_weight_not_the_shared_or_divided_one():
    """An output whose predicted residual has been exactly 0 keeps its own weight (``init``): shared
    weights do not ratchet down through it, nor does the leverage's division compound on it."""
    t = OneStepTrust(shared=True, gain=1.0, memory=5.0)
    t.start(2, f64)
    _one_step(t, [0.0, 1.0], [0.0, -1.0])                                # one bad transition on output 1
    for _ in range(60):                                                  # then output 1 predicted right
        tau = _one_step(t, [0.0, 1.0], [0.0, 1.0])
    own = float(np.clip(t.dy[1] / t.dd[1], 0, 1))
    assert own > 0.99 and np.allclose(tau.tolist(), [own, own])          # min(init = 1, own)
    t = OneStepTrust(leverage=1.0, gain=1.0, memory=5.0)
    t.start(2, f64)
    for _ in range(10):
        tau = _one_step(t, [0.0, 1.0], [0.0, 1.0], leverage=0.5)
    np.testing.assert_allclose(tau.tolist(), [1 / 1.5, 1 / 1.5])        # (init or beta) / (1 + 1 * 0.5), once
    tau = _one_step(t, [0.0, 1.0], [0.0, 1.0], leverage=-0.5)            # an indefinite P's phi' P phi
    np.testing.assert_allclose(tau.tolist(), [1.0, 1.0])                 # no division by less than 1


def test_a_gap_in_the_measurements_starts_the_trust_window_afresh():
    """After a non-finite measurement the two transitions through it are skipped; the window must not
    then predict across the gap. The plant is the model at ``tau = 1``, so every honest window error
    at ``tau = 1`` is 0, and the weights stay 1."""
    from mpc.experiment.plants import euler_spring_damper
    from mpc.models import ResidualModel

    class Feat:
        input_size, output_size, n_features = 3, 2, 5

        def __init__(self):
            self.w_out = torch.tensor([[0.0, 0.05, 0.0, 0.1, 0.2], [0.01, -0.1, 0.05, 0.2, -0.3]], dtype=f64)

        def features(self, z):
            return torch.cat([torch.ones_like(z[..., :1]), z, torch.tanh(3 * z[..., :1])], -1)

    nominal, I2, I3 = euler_spring_damper(1, 10, 0.5, 0.1), torch.eye(2, dtype=f64), torch.eye(3, dtype=f64)
    for rule in (HorizonTrust(horizon=5, memory=5.0), CheckedTrust(horizon=5)):
        m = ResidualModel(nominal, Feat(), I2, I3, trust=rule)
        truth = ResidualModel(nominal, Feat(), I2, I3)
        g = torch.Generator().manual_seed(0)
        x, prev, worst = torch.tensor([0.5, -0.2], dtype=f64), None, 0.0
        for k in range(20):
            u = torch.randn(1, generator=g, dtype=f64)
            x_true = truth.stage(x, u)
            y = torch.full_like(x, float("nan")) if k == 9 else x_true
            xm = x if prev is None else prev
            m.expect(xm, u)
            m.observe(xm, u, y)
            prev, x = y, x_true
            if rule.window.hist:
                worst = max(worst, float(rule.window.errors(m, torch.ones(1, 2, dtype=f64)).abs().max()))
        assert m.stats.skipped_observations == 2 and worst < 1e-12
        assert m.trust_weights.tolist() == [1.0, 1.0]


@pytest.mark.parametrize("compiled", [True, False])
def test_a_non_finite_predicted_residual_is_skipped_not_learned_into_the_trust(compiled):
    """Features of a user's own that are not finite at one state (``log1p`` of a state below -1):
    that transition is skipped and counted, and the trust goes on judging the others (it drops the
    residual of output 1 once its sign turns), on the compiled path and the numpy one."""
    from mpc.experiment.plants import euler_spring_damper
    from mpc.models import ResidualModel

    class Feat:
        input_size, output_size, n_features = 3, 2, 5

        def __init__(self):
            self.w_out = torch.zeros(2, 5, dtype=f64)
            self.w_out[1, 1] = 0.1

        def features(self, z):
            return torch.cat([torch.ones_like(z[..., :1]), z, torch.log1p(z[..., :1])], -1)

    m = ResidualModel(euler_spring_damper(1, 10, 0.5, 0.1), Feat(), torch.eye(2, dtype=f64), torch.eye(3, dtype=f64),
                      trust=OneStepTrust(memory=5.0))
    if not compiled:
        m._observe_compiled = lambda e, x_next: False
    g = torch.Generator().manual_seed(0)
    x = torch.tensor([0.5, -0.2], dtype=f64)
    for k in range(40):
        u = torch.randn(1, generator=g, dtype=f64)
        xin = torch.tensor([-1.5, 0.0], dtype=f64) if k == 2 else x
        m.expect(xin, u)
        x_next = m.nominal.stage(xin, u) + torch.tensor([0.0, (1.0 if k < 10 else -1.0) * 0.1 * float(xin[0])], dtype=f64)
        m.observe(xin, u, x_next)
        x = x_next.clamp(-0.9, 0.9)
    assert m.stats.skipped_observations == 1 and np.isfinite(m.trust.dd).all()
    assert m.trust_weights.tolist()[1] < 0.1


def test_smoothed_targets_with_no_smoothing_learn_what_the_live_learner_learns():
    """``learn_from_smoothed`` with every window 0 (each sample as measured, lag 0): the same
    features paired with the same raw targets as a live learner, one ``expect`` later."""
    from esn_torch import ESN, RLS
    from mpc import CompensatedModel
    from mpc.experiment.plants import euler_spring_damper

    def model(windows):
        esn = ESN(3, 2, 20, seed=0, dtype=f64)
        esn.w_out.copy_(0.05 * torch.randn(esn.w_out.shape, generator=torch.Generator().manual_seed(1), dtype=f64))
        m = CompensatedModel(euler_spring_damper(1, 10, 0.5, 0.1), esn, torch.eye(2, dtype=f64),
                             torch.eye(3, dtype=f64), learner=RLS(esn.n_features, ridge=1e-2, dtype=f64))
        if windows is not None:
            m.learn_from_smoothed(windows)
        return m

    rng = np.random.default_rng(0)
    plant = euler_spring_damper(1.3, 10, 0.7, 0.1)
    X = [torch.tensor([1.0, 0.0], dtype=f64)]
    U = torch.as_tensor(rng.uniform(-1, 1, (30, 1)))
    for k in range(30):
        X.append(plant.stage(X[-1], U[k]))
    live, smooth = model(None), model([0, 0])
    for m in (live, smooth):
        m.reset(X[0])
        for k in range(30):
            m.expect(X[k], U[k])
            m.observe(X[k], U[k], X[k + 1])
    smooth.expect(X[30], U[0])                                           # learns the transitions made ready
    assert smooth.learner.updates == live.learner.updates == 30
    torch.testing.assert_close(smooth.esn.w_out, live.esn.w_out, rtol=0, atol=1e-12)


def test_a_copy_made_between_expect_and_observe_learns_as_the_original():
    """The compiled update's arguments gathered by ``expect`` are views of the model's arrays; a deep
    copy made before the measurement drops them (and takes the reference path once), so that each
    model learns into its own readout and trust."""
    from esn_torch import RLS
    model = compensated_model(30, trust=CheckedTrust(OneStepTrust(memory=5.0, gain=0.5), horizon=4),
                              learner=RLS(34, forgetting=0.98, ridge=1.0, dtype=f64))
    g = torch.Generator().manual_seed(2)
    x = torch.tensor([0.5, -0.2], dtype=f64)
    with torch.no_grad():
        for k in range(6):
            u = torch.randn(1, generator=g, dtype=f64)
            x_next = model.nominal.stage(x, u) + 0.05 * torch.randn(2, generator=g, dtype=f64) + 0.1 * x
            model.expect(x, u)
            if k == 3:
                twin = copy.deepcopy(model)
                assert model._expected.fast is not None and twin._expected.fast is None
                before = model.esn.w_out.clone()
                twin.observe(x, u, x_next)
                assert torch.equal(model.esn.w_out, before)                  # the twin wrote into its own
            model.observe(x, u, x_next)
            if k == 3:
                torch.testing.assert_close(twin.esn.w_out, model.esn.w_out, rtol=1e-13, atol=1e-15)
                torch.testing.assert_close(twin.trust_weights, model.trust_weights, rtol=1e-13, atol=1e-15)
                assert twin.learner.updates == model.learner.updates == 4
            x = x_next


def test_a_transition_pushed_later_gives_the_window_it_would_have_given_at_once():
    """``Window.push(..., later=True)`` holds a transition until the next flush or push (or ``errors``):
    the same transitions in the same order, a gap restarting the window as it would have (the checked
    trust holds those of the steps it does not check, and ``expect`` flushes them)."""
    g = torch.Generator().manual_seed(1)
    xs = [torch.randn(2, generator=g, dtype=f64) for _ in range(9)]
    us = [torch.randn(1, generator=g, dtype=f64) for _ in range(8)]
    now, held = Window(4), Window(4)
    for k in range(8):
        x = xs[k] if k != 5 else xs[k] + 1.0                            # a gap before step 5
        now.push(x, us[k], None, xs[k + 1])
        held.push(x, us[k], None, xs[k + 1], later=k % 3 != 0)
        if k % 2:
            held.flush()
        if held.pending is not None:                                      # as the window would be flushed
            held = copy.copy(held)
            held.hist = copy.copy(held.hist)
            held.flush()
        assert len(held.hist) == len(now.hist) and all(a[3] is b[3] for a, b in zip(held.hist, now.hist))
    assert len(now.hist) == 3                                             # restarted at the gap


@pytest.mark.parametrize("between", ["restart", "trust"])
def test_what_replaces_the_trust_between_expect_and_observe_is_what_observe_learns_with(between):
    """A restart of the trust's averages (``learn_from_smoothed`` starts a run) or a new trust rule
    between ``expect`` and ``observe``: the compiled update, whose arguments ``expect`` gathered,
    does not write into the arrays replaced; the step learns as the numpy and torch path does."""
    from esn_torch import RLS
    models = []
    for compiled in (True, False):
        torch.manual_seed(0)
        m = compensated_model(30, trust=OneStepTrust(memory=5.0, gain=0.5),
                              learner=RLS(34, forgetting=0.98, ridge=1.0, dtype=f64))
        if not compiled:
            m._observe_compiled = lambda e, x_next: False
        models.append(m)
    g = torch.Generator().manual_seed(2)
    x = torch.tensor([0.5, -0.2], dtype=f64)
    with torch.no_grad():
        for k in range(6):
            u = torch.randn(1, generator=g, dtype=f64)
            x_next = models[0].nominal.stage(x, u) + 0.05 * torch.randn(2, generator=g, dtype=f64) + 0.3 * x
            for m in models:
                m.expect(x, u)
                if k == 5 and between == "restart":
                    m.learn_from_smoothed(None)
                elif k == 5:
                    m.trust = OneStepTrust(memory=3.0, gain=0.8)
                    m.trust.start(2, f64)
                m.observe(x, u, x_next)
            x = x_next
    a, b = (m.trust for m in models)
    assert a.raw.tolist() == b.raw.tolist() and a.dd.tolist() == b.dd.tolist() and torch.equal(a.tau, b.tau)
    torch.testing.assert_close(models[0].esn.w_out, models[1].esn.w_out, rtol=1e-13, atol=1e-15)


def test_the_scripts_leverage_is_on_where_the_learner_learns_from_measured_transitions(fitted):
    """``trust_leverage`` unset: :data:`~mpc.models.trust.LEVERAGE` for an online learner of the
    measured transitions under a one-step rule, off for a learner of smoothed targets (whose
    covariance is not the live transition's), another rule or no online learning; set, as set."""
    from mpc.experiment.pipeline import trust_leverage
    from mpc.models.trust import LEVERAGE
    cfg, sc, esn, stats, Ys, _ = fitted
    cfg = cfg.replace(online=True)                                          # the fixture's learner is off
    assert cfg.control.trust_leverage is None and LEVERAGE > 0
    assert make_compensated(cfg, sc, copy.deepcopy(esn), stats, Ys).model.trust.inner.leverage == LEVERAGE
    noisy = cfg.replace(measurement_noise=0.01)
    assert trust_leverage(noisy, scenario_for(noisy)) == 0.0
    assert trust_leverage(cfg.replace(trust="horizon"), sc) == 0.0
    assert trust_leverage(cfg.replace(online=False), sc) == 0.0
    assert trust_leverage(cfg.replace(trust_leverage=0.5), sc) == 0.5
    assert trust_leverage(cfg.replace(trust_leverage=0.0), sc) == 0.0
