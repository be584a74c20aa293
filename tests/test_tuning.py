"""The hyperparameter search: a study in a shared storage, both objectives, the best settings as a train.py config."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from mpc import ConfigError
from mpc.experiment import ExperimentConfig
from mpc.experiment.config import load_config_file
from mpc.experiment.tuning import SPACE, Objective, open_study, run_study, trial_config, write_best

optuna = pytest.importorskip("optuna")
ROOT = Path(__file__).resolve().parents[1]
TINY = dict(steps=12, horizon=8, oracle_sqp_iters=3, backend="osqp")


def test_a_study_is_shared_through_its_storage_and_its_best_settings_train(tmp_path):
    base = ExperimentConfig().replace(**TINY)
    storage = f"sqlite:///{tmp_path / 'study.db'}"
    seen = []
    first = run_study(base, objective="closed_loop", trials=2, seeds=[0], storage=storage, study_name="s",
                      on_trial=lambda t, p, v, vs, pruned: seen.append((t.number, v, pruned)))
    n_first = len(first.trials)
    again = run_study(base, objective="closed_loop", trials=1, seeds=[0], storage=storage, study_name="s")
    assert n_first == 2 and len(again.trials) == 3                          # a second process joins the study
    assert [n for n, _, _ in seen] == [0, 1] and all(np.isfinite(v) for _, v, _ in seen)
    for t in again.trials:
        assert set(t.params) == set(SPACE)
        assert 50 <= t.params["reservoir_size"] <= 1500 and t.params["start"] in ("zero", "warm")
    out = write_best(tmp_path / "best.json", again, base)
    data = json.loads((tmp_path / "best.json").read_text())
    assert data["objective"] == again.best_value
    cfg = ExperimentConfig.from_dict({}).replace(**load_config_file(tmp_path / "best.json"))
    assert cfg.esn.reservoir_size == out["config"]["reservoir_size"] and cfg.esn.ridge == out["config"]["ridge"]
    # every setting the trial was scored with, the base's too (steps, horizon, backend, ...)
    assert cfg == trial_config(base, again.best_trial.params) and cfg.control.steps == 12 and cfg.control.backend == "osqp"


def test_a_process_that_joins_a_study_proposes_settings_of_its_own(tmp_path):
    """The sampler of a study with trials is seeded past them: a second process does not score the
    study's first settings again (a fresh study is seeded as before, so a search is repeatable)."""
    storage = f"sqlite:///{tmp_path / 'study.db'}"
    first = open_study(storage, "s")
    for _ in range(2):
        t = first.ask()
        first.tell(t, t.suggest_float("a", 0.0, 1.0))
    scored = [t.params["a"] for t in first.trials]
    again = open_study(storage, "s").ask().suggest_float("a", 0.0, 1.0)
    assert again not in scored
    fresh = open_study(f"sqlite:///{tmp_path / 'other.db'}", "s").ask().suggest_float("a", 0.0, 1.0)
    assert fresh == scored[0]


def test_a_storage_that_cannot_be_opened_is_one_line(tmp_path):
    with pytest.raises(ConfigError, match=r"^the storage must be a database URL such as sqlite:///runs/study.db, "
                                          r"got 'nodir/study.db'$"):
        open_study("nodir/study.db", "s")
    with pytest.raises(ConfigError, match=r"^cannot open the storage 'sqlite:///.*/nodir/x/study.db': .*unable to open "
                                          r"database file$"):
        open_study(f"sqlite:///{tmp_path / 'nodir' / 'x' / 'study.db'}", "s")


def test_the_objectives_score_what_they_say():
    base = ExperimentConfig().replace(**TINY)
    closed, offline = Objective(base, "closed_loop", [0]), Objective(base, "offline", [0])
    good = {"reservoir_size": 60, "degree": 3, "leak_rate": 0.4, "spectral_radius": 0.9, "input_scaling": 1.0,
            "ridge": 1.0, "start": "warm"}
    cfg = closed.config(good)
    assert cfg.fitting.ridge_select == "fixed" and cfg.fitting.washout == 0 and cfg.esn.ridge == 1.0
    left = closed.score(cfg, 0)                                           # 1 - recovered fraction over the starts
    (J_nom, J_orc), = closed.baselines()
    assert np.isfinite(left) and J_nom > J_orc
    mse = offline.score(offline.config(good), 0)
    assert np.isfinite(mse) and mse > 0
    # A readout crushed to zero leaves the nominal model: its score is the nominal model's N-step
    # error from every recorded step, rolled out here directly.
    crushed = offline.score(offline.config({**good, "ridge": 1e12}), 0)
    nominal, N = offline.sc.nominal, offline.sc.settings.horizon
    X = [torch.as_tensor(x, dtype=torch.float64) for x, _ in offline.xus]
    U = [torch.as_tensor(u, dtype=torch.float64) for _, u in offline.xus]
    scale = torch.cat(X).std(0)
    errs = []
    for x, u in zip(X, U):
        for k in range(u.shape[0]):
            xk = x[k]
            for j in range(k, min(k + N, u.shape[0])):
                xk = nominal.stage(xk, u[j])
                errs.append((((xk - x[j + 1]) / scale) ** 2).mean())
    assert crushed == pytest.approx(float(torch.stack(errs).mean()), rel=1e-6)


@pytest.mark.slow
def test_tune_script_writes_settings_that_train_reads(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    args = ["--trials", "2", "--seeds", "0", "--steps", "12", "--horizon", "4", "--oracle-sqp-iters", "3",
            "--backend", "osqp", "--out-dir", "runs/t"]
    res = subprocess.run([sys.executable, str(ROOT / "tune.py"), *args], cwd=tmp_path, env=env, capture_output=True,
                         text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    best = tmp_path / "runs" / "t" / "best.json"
    assert best.is_file() and (tmp_path / "runs" / "t" / "study.db").is_file()
    assert "SIMULATION ONLY" in subprocess.run([sys.executable, str(ROOT / "tune.py"), "--help"], cwd=tmp_path, env=env,
                                               capture_output=True, text=True).stdout
    res = subprocess.run([sys.executable, str(ROOT / "train.py"), "--config", str(best), "--steps", "30", "--horizon",
                          "4", "--run-dir", "runs/from-best"], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, res.stderr
    train = json.loads((tmp_path / "runs" / "from-best" / "train.json").read_text())
    assert train["config"]["esn"]["reservoir_size"] == json.loads(best.read_text())["config"]["reservoir_size"]
