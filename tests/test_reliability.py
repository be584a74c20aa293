"""Faults, bad input and long runs: nothing stops the loop, nothing corrupts state."""
import os
from dataclasses import replace

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from esn_torch import ESN, RLS
from esn_torch.reservoir import to_scipy
from mpc import (
    CompensatedModel,
    ConfigError,
    EsnMpcError,
    MPCController,
    MPCSettings,
    ShapeError,
    SolverFailure,
    make_qp,
    run_closed_loop,
)
from mpc.experiment import ExperimentConfig
from mpc.experiment.checkpoint import load_checkpoint, save_checkpoint
from mpc.experiment.pipeline import (
    build_residual,
    collect,
    fit_readout,
    make_baselines,
    make_compensated,
    residual_data,
)
from mpc.experiment.scenarios import get_scenario

f64 = torch.float64


@pytest.fixture(scope="module")
def fitted():
    cfg = ExperimentConfig().replace(reservoir_size=60, horizon=8, steps=40)
    sc = get_scenario("physical", horizon=8, steps=40)
    traj = collect(sc)
    Z, Y = residual_data(sc, traj)
    esn = build_residual(cfg, sc, Z)
    stats = fit_readout(cfg, esn, Z, Y).stats
    return cfg, sc, esn, stats, Y


def test_injected_solver_failures_and_nan_measurements_are_survived(fitted, monkeypatch):
    cfg, sc, esn, stats, Y = fitted
    w0 = esn.w_out.clone()
    ctrl = make_compensated(cfg, sc, esn, stats, Y)
    rng = np.random.default_rng(0)
    real = ctrl.qp.solve_from
    failures = {"n": 0, "first": 0, "steps": set()}

    def flaky(*args):
        first = ctrl.k not in failures["steps"]                          # the step's first QP
        failures["steps"].add(ctrl.k)
        if rng.random() < 0.3:
            failures["n"] += 1
            failures["first"] += first
            raise SolverFailure("injected")
        return real(*args)

    monkeypatch.setattr(ctrl.qp, "solve_from", flaky)
    bad_steps = {5, 6, 20}
    measure = lambda k, x: torch.full_like(x, float("nan")) if k in bad_steps else x
    traj = run_closed_loop(sc.plant, ctrl, sc.x0, 40, measure=measure)
    s = traj.stats
    assert np.all(np.isfinite(traj.x)) and np.all(np.isfinite(traj.u)) and len(traj.u) == 40
    assert s["solver_failures"] == failures["n"] > 0
    assert s["nonfinite_measurements"] == len(bad_steps)
    # a failed first QP falls back; a failed later SQP iteration keeps the iteration before it
    assert s["fallbacks"] == failures["first"] + len(bad_steps) and failures["first"] > 0
    # a NaN measurement at step k spoils the transitions (k-1 -> k) and (k -> k+1)
    spoiled = {t for k in bad_steps for t in (k - 1, k)}
    assert s["skipped_observations"] == len(spoiled)
    assert s["rls_updates"] == 40 - len(spoiled)
    assert torch.isfinite(esn.w_out).all() and torch.isfinite(ctrl.model.state).all()
    assert not torch.equal(esn.w_out, w0), "the readout learned from the finite transitions"
    esn.w_out.copy_(w0)


def test_fallback_chain_shifted_plan_then_nominal_then_safe_input(fitted, monkeypatch, caplog):
    cfg, sc, esn, stats, Y = fitted
    ctrl = make_compensated(cfg, sc, esn, stats, Y)
    x = torch.as_tensor(sc.x0, dtype=f64)
    u_good = ctrl(x)
    monkeypatch.setattr(ctrl.qp, "solve_from", lambda *a: (_ for _ in ()).throw(SolverFailure("down")))
    plan = ctrl.plan.clone()
    with caplog.at_level("WARNING", logger="mpc.controller"):
        used = [ctrl(x) for _ in range(ctrl.N + 2)]
    assert "compensated, step 1: " in caplog.text and "applying the shifted previous plan" in caplog.text
    # one line a step only at first
    from mpc.controller import WARNINGS_PER_RUN
    warned = [r for r in caplog.records if r.levelname == "WARNING"]
    assert len(warned) == WARNINGS_PER_RUN < ctrl.N + 2 and "further events" in warned[-1].getMessage()
    for i in range(ctrl.N - 1):                                          # the shifted plan while it lasts
        torch.testing.assert_close(used[i], plan[i + 1])
    assert ctrl.stats.fallback_controller == 3                         # then the nominal controller
    assert ctrl.stats.fallbacks == ctrl.N + 2
    ctrl.fallback = None
    u = ctrl(x)                                                           # then the safe input
    assert torch.equal(u, torch.zeros(1, dtype=f64)) and torch.isfinite(u_good).all()


def test_guard_bounds_the_residual_far_outside_the_training_data(fitted):
    cfg, sc, esn, stats, Y = fitted
    import copy
    ctrl = make_compensated(cfg.replace(online=False), sc, copy.deepcopy(esn), stats, Y)   # the fitted readout
    model = ctrl.model
    bound = model.residual_bound
    assert bound is not None and torch.all(bound == cfg.fitting.guard_factor * Y.abs().amax(0))
    far = torch.tensor([[1e4, -3e3]], dtype=f64)
    u = torch.tensor([[5e3]], dtype=f64)
    gap = model.stage(far, u) - sc.nominal.stage(far, u)
    assert torch.all(gap.abs() <= bound + 1e-9)
    unguarded = CompensatedModel(sc.nominal, esn, sc.B_n, sc.B_z)
    assert (unguarded.stage(far, u) - sc.nominal.stage(far, u)).abs().max() > bound.max()
    # from a start far outside the training data (x0 = [10, 0] there) the closed loop stays finite,
    # is brought back, and costs no more than 10 % above the nominal controller from the same start
    traj = run_closed_loop(sc.plant, ctrl, [-25.0, 30.0], 60)
    nominal = run_closed_loop(sc.plant, make_baselines(cfg, sc).nominal, [-25.0, 30.0], 60)
    assert np.all(np.isfinite(traj.x)) and abs(traj.x[-1, 0]) < 1.0
    assert traj.cost < 1.1 * nominal.cost


@pytest.mark.parametrize("forgetting", [1.0, 0.99])
def test_rls_covariance_long_run_stays_symmetric_positive_definite(forgetting):
    F, steps = 31, 100_000
    g = torch.Generator().manual_seed(0)
    rls = RLS(F, forgetting=forgetting, ridge=1e-2, dtype=f64)
    w = torch.zeros(1, F, dtype=f64)
    w_true = torch.randn(1, F, generator=g, dtype=f64)
    feats = torch.randn(1000, F, generator=g, dtype=f64)
    noise = 0.01 * torch.randn(1000, generator=g, dtype=f64)
    for k in range(steps):
        phi = feats[k % 1000]
        rls.update(w, phi, (phi @ w_true[0] + noise[k % 1000]).reshape(1))
    cov = rls.covariance()
    eig = torch.linalg.eigvalsh(cov)
    assert torch.equal(cov, cov.T)
    assert eig.min() > 0 and torch.isfinite(eig).all()
    assert float(cov.diagonal().sum()) <= rls.max_trace * (1 + 1e-12)
    assert (w - w_true).abs().max() < 0.02


@pytest.mark.parametrize("forgetting, steps, blas", [(0.9, 300, True), (0.9, 300, False), (0.5, 400, True)])
def test_rls_lazy_scale_matches_textbook_recursion(forgetting, steps, blas):
    """The scaled storage ``P = c P_s`` against the plain recursion on the full matrix (numpy);
    at forgetting 0.5, ``c`` passes 1e100 and is folded back into ``P_s``."""
    F = 5
    g = torch.Generator().manual_seed(1)
    rls = RLS(F, forgetting=forgetting, ridge=1e-1, max_trace=1e300, dtype=f64)
    if not blas:
        rls._blas = lambda: None                                         # the generic (non-BLAS) path
    w = torch.zeros(2, F, dtype=f64)
    P_ref, w_ref = np.eye(F) / 1e-1, np.zeros((2, F))
    for _ in range(steps):
        phi = torch.randn(F, generator=g, dtype=f64)
        y = torch.randn(2, generator=g, dtype=f64)
        rls.update(w, phi, y)
        p, gk = phi.numpy(), P_ref @ phi.numpy()
        den = forgetting + p @ gk
        w_ref += np.outer(y.numpy() - w_ref @ p, gk / den)
        P_ref = (P_ref - np.outer(gk, gk) / den) / forgetting
    np.testing.assert_allclose(rls.covariance().numpy(), P_ref, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(w.numpy(), w_ref, rtol=1e-8, atol=1e-10)
    if forgetting == 0.5:
        assert rls.scale_folds >= 1              # 0.5 ** -400 = 2.6e120 left the range of c


def test_rls_with_forgetting_does_not_wind_up_without_excitation():
    F = 11
    rls = RLS(F, forgetting=0.95, ridge=1e-2, dtype=f64)
    w = torch.zeros(1, F, dtype=f64)
    phi = torch.zeros(F, dtype=f64)
    phi[0] = 1.0                                                         # excites one direction only
    for _ in range(5000):
        rls.update(w, phi, torch.tensor([2.0], dtype=f64))
    cov = rls.covariance()
    assert torch.isfinite(cov).all() and float(cov.diagonal().sum()) <= rls.max_trace * (1 + 1e-12)
    assert rls.rescales > 0 and torch.linalg.eigvalsh(cov).min() > 0
    assert abs(float(w[0, 0]) - 2.0) < 1e-4


def test_checkpoint_write_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "ck.pt"
    save_checkpoint(path, config={"v": 1}, esn_state={"w": torch.ones(3)}, data={})
    def crash(*a, **k):
        raise OSError("disk gone")
    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError):
        save_checkpoint(path, config={"v": 2}, esn_state={"w": torch.zeros(3)}, data={})
    assert load_checkpoint(path)["config"] == {"v": 1}                     # the old one, whole
    assert [p.name for p in tmp_path.iterdir()] == ["ck.pt"]              # no temporary left behind


def test_same_seed_same_results_bit_for_bit(fitted):
    cfg, sc, _, _, _ = fitted
    runs = []
    for _ in range(2):
        traj = collect(sc)
        Z, Y = residual_data(sc, traj)
        esn = build_residual(cfg, sc, Z)
        stats = fit_readout(cfg, esn, Z, Y).stats
        runs.append(run_closed_loop(sc.plant, make_compensated(cfg, sc, esn, stats, Y), sc.x0, 20))
    assert np.array_equal(runs[0].x, runs[1].x) and np.array_equal(runs[0].u, runs[1].u)
    assert runs[0].cost == runs[1].cost


def test_bad_inputs_get_typed_errors(fitted):
    cfg, sc, esn, stats, Y = fitted
    ctrl = MPCController(sc.nominal, sc.settings, sc.reference)
    cases = [
        (ShapeError, r"x must be a state of shape \(2,\), got shape \(3,\)", lambda: ctrl(torch.zeros(3, dtype=f64))),
        (ShapeError, r"x must be a state of shape \(2,\), got dict", lambda: ctrl({"x": 1.0})),
        (ShapeError, "x0", lambda: run_closed_loop(sc.plant, ctrl, [1.0, 2.0, 3.0], 5)),
        (ShapeError, "x0", lambda: run_closed_loop(sc.plant, ctrl, [1.0, float("nan")], 5)),
        (ConfigError, "steps", lambda: run_closed_loop(sc.plant, ctrl, sc.x0, 0)),
        (ShapeError, "B_n", lambda: CompensatedModel(sc.nominal, esn, torch.eye(3, dtype=f64), sc.B_z)),
        (ConfigError, "residual_bound",
         lambda: CompensatedModel(sc.nominal, esn, sc.B_n, sc.B_z, residual_bound=torch.tensor([1.0, -1.0]))),
        (ConfigError, "backend", lambda: MPCSettings(backend="gurobi-please")),
        (ConfigError, "forgetting", lambda: RLS(5, forgetting=1.5)),
        (ConfigError, "sqp_iters", lambda: MPCController(sc.nominal, sc.settings, sc.reference, sqp_iters=0)),
        (ShapeError, "reference", lambda: MPCController(sc.nominal, sc.settings, [0.0, 0.0, 0.0])),
        (ShapeError, "must be a torch.Tensor", lambda: ESN(2, 2, 10).fit([[1.0, 2.0]], [[1.0, 2.0]])),
    ]
    for kind, match, call in cases:
        with pytest.raises(kind, match=match) as info:
            call()
        assert isinstance(info.value, EsnMpcError), f"{kind.__name__} must derive from the one base class"
    u_list = MPCController(sc.nominal, sc.settings, sc.reference)(list(sc.x0))   # a list, as run_closed_loop takes
    u_tensor = MPCController(sc.nominal, sc.settings, sc.reference)(torch.as_tensor(sc.x0, dtype=f64))
    assert torch.equal(u_list, u_tensor)


# --------------------------------------------------------------------- properties
esn_settings = st.fixed_dictionaries({
    "n_in": st.integers(1, 3), "n_out": st.integers(1, 3), "n": st.integers(2, 60),
    "degree": st.integers(1, 6), "radius": st.floats(0.1, 2.0), "leak": st.floats(0.05, 1.0),
    "T": st.integers(12, 40), "B": st.integers(1, 3), "seed": st.integers(0, 10_000),
})


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(esn_settings)
def test_esn_properties(p):
    degree = min(p["degree"], p["n"])
    esn = ESN(p["n_in"], p["n_out"], p["n"], degree=degree, spectral_radius=p["radius"], leak_rate=p["leak"],
              ridge=1e-3, seed=p["seed"], dtype=f64)
    W = to_scipy(esn.cols, esn.vals, p["n"]).toarray()
    assert np.abs(np.linalg.eigvals(W)).max() == pytest.approx(p["radius"], rel=1e-6)
    g = torch.Generator().manual_seed(p["seed"])
    z = torch.randn(p["T"], p["B"], p["n_in"], generator=g, dtype=f64)
    y = torch.randn(p["T"], p["B"], p["n_out"], generator=g, dtype=f64)
    out, last = esn(z)
    assert out.shape == (p["T"], p["B"], p["n_out"]) and last.shape == (p["B"], p["n"])
    assert torch.all(esn.run_reservoir(z).abs() <= 1.0 + 1e-12)           # tanh, leaky: stays in [-1, 1]
    stats = esn.fit(z, y, washout=2)
    w_ridge = esn.w_out.clone()
    phi = esn.features(esn.run_reservoir(z), z)[2:].reshape(-1, esn.n_features)
    esn.w_out.zero_()
    rls = esn.make_rls(ridge=1e-3)
    for k in range(phi.shape[0]):
        rls.update(esn.w_out, phi[k], y[2:].reshape(-1, p["n_out"])[k])
    torch.testing.assert_close(esn.w_out, w_ridge, rtol=1e-5, atol=1e-6)
    assert stats.count == (p["T"] - 2) * p["B"]


qp_settings = st.fixed_dictionaries({
    "N": st.integers(1, 6), "nx": st.integers(1, 3), "nu": st.integers(1, 2), "ub": st.floats(0.05, 3.0),
    "xb": st.one_of(st.none(), st.floats(0.1, 5.0)), "seed": st.integers(0, 10_000),
    "backend": st.sampled_from(["cvxpy", "osqp", "daqp"]),
})


def _qp_cost(s: MPCSettings, sol) -> float:
    """The objective of :class:`MPCSettings` (reference 0, ``P_f = Q``) at a returned plan."""
    X, U = sol.x, sol.u
    J = sum(x @ s.Q @ x for x in X) + sum(u @ s.R @ u for u in U)
    if s.x_min is not None:
        e = np.maximum(0.0, np.maximum(s.x_min - X[1:], X[1:] - s.x_max))
        J += s.slack_l1 * e.max(1).sum() + s.slack_l2 * (e.max(1) ** 2).sum()
    return float(J)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(qp_settings)
def test_qp_properties(p):
    rng = np.random.default_rng(p["seed"])
    N, nx, nu = p["N"], p["nx"], p["nu"]
    Lq = rng.standard_normal((nx, nx))
    kw = dict(u_min=-p["ub"], u_max=p["ub"])
    if p["xb"] is not None:
        kw.update(x_min=-p["xb"], x_max=p["xb"])
    s = MPCSettings(horizon=N, Q=Lq @ Lq.T, R=np.eye(nu) * 0.5, backend=p["backend"], **kw)
    qp = make_qp(nx, nu, s)
    A = np.eye(nx) + 0.3 * rng.standard_normal((N, nx, nx))
    B = rng.standard_normal((N, nx, nu))
    c = 0.1 * rng.standard_normal((N, nx))
    x0 = 3 * rng.standard_normal(nx)
    sol = qp.solve(A, B, c, x0, np.zeros(nx))
    tol = 1e-5 * (1 + np.abs(sol.x).max())
    assert np.all(np.abs(sol.u) <= p["ub"] + tol)
    np.testing.assert_allclose(sol.x[0], x0, atol=tol)
    for k in range(N):                                                   # the dynamics hold
        np.testing.assert_allclose(sol.x[k + 1], A[k] @ sol.x[k] + B[k] @ sol.u[k] + c[k], atol=tol)
    # optimal: no worse than the CVXPY problem solved by CLARABEL at tight tolerances
    tight = dict(tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10, tol_ktratio=1e-8)
    ref = make_qp(nx, nu, replace(s, backend="cvxpy", solver="CLARABEL", solver_options=tight)).solve(
        A, B, c, x0, np.zeros(nx))
    J, J_ref = _qp_cost(s, sol), _qp_cost(s, ref)
    assert J <= J_ref + 1e-5 * (1 + abs(J_ref)), (J, J_ref)


@pytest.mark.parametrize("backend", ["cvxpy", "osqp"])
def test_qp_time_limit_cuts_solves_short_and_the_loop_falls_back(backend):
    def loop(limit):
        sc = get_scenario("physical", horizon=8, steps=10, backend=backend, qp_time_limit=limit)
        ctrl = MPCController(sc.nominal, sc.settings, sc.reference)
        return run_closed_loop(sc.plant, ctrl, sc.x0, 10)

    free, roomy, cut = loop(None), loop(10.0), loop(1e-9)
    np.testing.assert_array_equal(roomy.u, free.u)                       # a limit not reached changes nothing
    assert roomy.stats["solver_failures"] == 0
    assert cut.stats["solver_failures"] == 10 and cut.stats["fallbacks"] == 10
    assert np.all(np.isfinite(cut.x)) and np.all(np.isfinite(cut.u))


@pytest.mark.parametrize("limit", [0.0, -1.0, float("nan"), float("inf")])
def test_qp_time_limit_must_be_positive_and_finite(limit):
    with pytest.raises(ConfigError, match="time_limit") as info:
        get_scenario("physical", qp_time_limit=limit)
    assert info.value.field == "qp_time_limit"


def test_a_measurement_hook_may_return_an_array_and_a_wrong_one_is_named():
    sc = get_scenario("physical", horizon=8, steps=10)
    ctrl = make_baselines(ExperimentConfig().replace(horizon=8, steps=10), sc).nominal
    rng = np.random.default_rng(0)
    noisy = lambda k, x: np.asarray(x) + 0.01 * rng.standard_normal(2)    # numpy, as a user writes it
    tr = run_closed_loop(sc.plant, ctrl, sc.x0, 10, measure=noisy)
    assert np.all(np.isfinite(tr.x)) and not np.allclose(tr.measured, tr.x)
    with pytest.raises(ShapeError, match=r"measure\(k, x\) must return a state of shape \(2,\) .*got shape \(3,\)"):
        run_closed_loop(sc.plant, ctrl, sc.x0, 10, measure=lambda k, x: np.zeros(3))
    with pytest.raises(ShapeError, match=r"disturb\(k, x\) must return a state of shape \(2,\) .*got NoneType"):
        run_closed_loop(sc.plant, ctrl, sc.x0, 10, disturb=lambda k, x: None)
