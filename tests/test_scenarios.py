"""The registered scenarios build and run; new plants' Jacobians against finite differences; Monte Carlo."""
import concurrent.futures as cf

import numpy as np
import pytest
import torch

from mpc import LinearModel, MPCController, get_scenario, run_closed_loop, scenario_names
from mpc.config import ExperimentConfig
from mpc.montecarlo import jobs_for_test_set, run_jobs, summarise
from mpc.plants import Actuated, Pendulum, SpringDamper, TwoMass

f64 = torch.float64


@pytest.mark.parametrize("name", ["physical", "paper", "pendulum", "two_mass", "deadzone"])
def test_scenario_builds_and_runs(name):
    assert name in scenario_names()
    sc = get_scenario(name, horizon=5, steps=6, backend="osqp")
    assert len(sc.test_x0) >= 8 or name == "paper"
    ctrl = MPCController(sc.nominal, sc.settings, sc.reference, terminal_model=sc.nominal)
    traj = run_closed_loop(sc.plant, ctrl, sc.x0, 6)
    assert np.all(np.isfinite(traj.x)) and traj.stats["solver_failures"] == 0


@pytest.mark.parametrize("plant", [Pendulum(), TwoMass(), Actuated(SpringDamper())], ids=["pendulum", "two_mass", "deadzone"])
def test_plant_jacobians_match_finite_differences(plant):
    g = torch.Generator().manual_seed(3)
    x = torch.randn(plant.n_x, generator=g, dtype=f64)
    U = 3 * torch.randn(4, plant.n_u, generator=g, dtype=f64)
    lin = plant.linearize(x, U)
    eps = 1e-6
    for k in range(4):
        f = lambda xx, uu: plant.stage(xx, uu)
        for j in range(plant.n_x):
            e = torch.zeros(plant.n_x, dtype=f64)
            e[j] = eps
            fd = (f(lin.x[k] + e, U[k]) - f(lin.x[k] - e, U[k])) / (2 * eps)
            torch.testing.assert_close(lin.A[k][:, j], fd, rtol=1e-5, atol=1e-6)
        for j in range(plant.n_u):
            e = torch.zeros(plant.n_u, dtype=f64)
            e[j] = eps
            fd = (f(lin.x[k], U[k] + e) - f(lin.x[k], U[k] - e)) / (2 * eps)
            torch.testing.assert_close(lin.B[k][:, j], fd, rtol=1e-5, atol=1e-6)


def test_affine_nominal_model_linearises_to_its_offset():
    sc = get_scenario("pendulum")
    assert isinstance(sc.nominal, LinearModel) and torch.any(sc.nominal.c != 0)
    lin = sc.nominal.linearize(torch.zeros(2, dtype=f64), torch.zeros(3, 1, dtype=f64))
    torch.testing.assert_close(lin.c, sc.nominal.c.expand(3, -1))
    # the linearisation is exact at the operating point: f_true(th_ref, 0, u_hold) ~ f_nom (same gravity term)
    x = torch.tensor([np.pi / 4, 0.0], dtype=f64)
    u = torch.tensor([9.81 * np.sin(np.pi / 4) * 1.6], dtype=f64)
    torch.testing.assert_close(sc.nominal.stage(x, u), x, atol=1e-12, rtol=0)


def test_noise_settings_are_checked():
    with pytest.raises(ValueError, match="measurement_noise"):
        get_scenario("physical", measurement_noise=-0.1)
    with pytest.raises(ValueError, match="state_range"):
        get_scenario("paper", measurement_noise=0.01)


def test_monte_carlo_runs_on_any_executor():
    cfg = ExperimentConfig(scenario="physical", steps=8, horizon=4, reservoir_size=20, washout=2,
                           oracle_sqp_iters=3, train_states="all", backend="osqp")
    jobs = jobs_for_test_set(cfg, seeds=[0, 1], states=[0, 2])
    with cf.ThreadPoolExecutor(max_workers=2) as ex:                     # any concurrent.futures executor
        results = run_jobs(jobs, executor=ex, progress=False)
    assert len(results) == len(jobs) == 2 + 4
    t = summarise(results)
    assert len(t["states"]) == 2 and t["seeds"] == 2
    assert np.isfinite(t["recovered_fraction_mean"]) and np.isfinite(t["recovered_fraction_std"])
    again = run_jobs(jobs, executor=cf.ThreadPoolExecutor(max_workers=1), progress=False)
    assert [r.get("compensated") for r in again] == [r.get("compensated") for r in results]


def test_measurement_and_process_noise_are_applied_and_reproducible():
    from mpc.pipeline import noise
    sc = get_scenario("physical", horizon=4, steps=10, measurement_noise=0.01, process_noise=0.001, backend="osqp")
    ctrl = MPCController(sc.nominal, sc.settings, sc.reference)
    a = run_closed_loop(sc.plant, ctrl, sc.x0, 10, **noise(sc, 3))
    b = run_closed_loop(sc.plant, ctrl, sc.x0, 10, **noise(sc, 3))
    clean = run_closed_loop(sc.plant, ctrl, sc.x0, 10)
    assert np.array_equal(a.x, b.x) and np.array_equal(a.measured, b.measured)
    err = a.measured - a.x
    assert 0.3 * 0.01 * 20.0 < np.std(err[:, 0]) < 3 * 0.01 * 20.0          # 1 % of the position range
    assert not np.array_equal(a.x, clean.x)
    assert np.array_equal(clean.measured, clean.x)


def test_learning_over_episodes_adds_data_each_episode():
    from mpc.pipeline import learn_over_episodes
    cfg = ExperimentConfig(scenario="physical", steps=10, horizon=4, reservoir_size=20, washout=2,
                           train_states="all", backend="osqp")
    records, (esn, stats, Zs, Ys) = learn_over_episodes(cfg, get_scenario("physical", horizon=4, steps=10,
                                                                          backend="osqp"), 2)
    assert [r["episode"] for r in records] == [0, 1, 2]
    assert records[0]["samples"] == 30 and records[1]["samples"] == 30 and records[2]["samples"] == 60
    assert len(Zs) == 9 and all(np.isfinite(r["cost"]) for r in records)
    assert stats.count == 9 * (10 - 2)


def test_cross_validated_ridge_reaches_the_online_updater():
    from esn_torch.esn import DEFAULT_RIDGES
    from mpc.pipeline import build_esn, collect_all, fit_readout, make_controllers
    cfg = ExperimentConfig(scenario="physical", steps=20, horizon=4, reservoir_size=30, washout=2,
                           train_states="all", backend="osqp", ridge_select="cv", measurement_noise=0.02)
    sc = get_scenario("physical", horizon=4, steps=20, backend="osqp", measurement_noise=0.02)
    _, Zs, Ys = collect_all(cfg, sc)
    esn = build_esn(cfg, sc, Zs)
    report = {}
    stats = fit_readout(cfg, esn, Zs, Ys, report)
    assert report["folds"] == 3 and report["ridge"] == esn.ridge and esn.ridge in DEFAULT_RIDGES
    assert len(report["cv_mse"]) == len(DEFAULT_RIDGES) and stats.count == 3 * (20 - 2)
    assert make_controllers(cfg, sc, esn, stats, Ys).rls.ridge == esn.ridge


def test_config_of_an_older_checkpoint_keeps_its_fixed_ridge():
    from dataclasses import asdict

    from mpc.config import config_from_dict
    old = asdict(ExperimentConfig())
    del old["ridge_select"]                                   # written before the field existed
    assert config_from_dict(old).ridge_select == "fixed"
    assert config_from_dict(asdict(ExperimentConfig())) == ExperimentConfig()


def test_reservoir_selection_keeps_the_best_held_out_setting_and_its_config_rebuilds_it():
    from dataclasses import replace

    from mpc.pipeline import RESERVOIR_GRID, build_esn, collect_all, fit_esn
    cfg = ExperimentConfig(scenario="physical", steps=20, horizon=4, reservoir_size=30, washout=2,
                           train_states="all", backend="osqp", reservoir_select="cv")
    sc = get_scenario("physical", horizon=4, steps=20, backend="osqp")
    _, Zs, Ys = collect_all(cfg, sc)
    report = {}
    esn, stats, chosen = fit_esn(cfg, sc, Zs, Ys, report)
    scores = [r["cv_mse"] for r in report["reservoir_cv"]]
    assert len(scores) == len(RESERVOIR_GRID)
    best = report["reservoir_cv"][scores.index(min(scores))]
    assert (chosen.leak_rate, chosen.spectral_radius, chosen.input_scaling, chosen.ridge) == (
        best["leak_rate"], best["spectral_radius"], best["input_scaling"], best["ridge"])
    rebuilt = build_esn(chosen, sc, Zs)
    for name in ("cols", "vals", "w_in", "bias"):
        assert torch.equal(getattr(rebuilt, name), getattr(esn, name))
    with pytest.raises(ValueError, match="ridge_select"):
        fit_esn(replace(cfg, ridge_select="fixed"), sc, Zs, Ys)
