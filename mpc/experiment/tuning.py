"""Hyperparameter search with Optuna: the search space, the two objectives, and the best settings as a file.

Each trial samples the ESN's settings (:data:`SPACE`: reservoir size, degree, leak rate,
spectral radius, input scaling, ridge, reservoir start) on top of a base
:class:`~mpc.experiment.ExperimentConfig`, and scores them over ``seeds`` (each seed a
fresh reservoir draw, phase 1 once for all):

- ``offline``: the held-out N-step open-loop prediction error of the compensated model along
  the recorded inputs (:func:`~mpc.experiment.pipeline.horizon_cv` at the trial's ridge);
  needs nothing but the phase-1 data, so it is what a real plant allows;
- ``closed_loop``: the part of the nominal controller's gap to the oracle that the
  compensated controller leaves, ``1 - recovered fraction``, averaged over the training
  starts. **Simulation only**: every trial runs the closed loops, and the oracle needs the
  true plant; on a real plant each trial would be an experiment.

Trials report after each seed, so that Optuna's median pruner stops bad ones early; the
study lives in an Optuna storage (a SQLite file by default, or any database URL Optuna
accepts), so that several processes or machines can work on one study.
"""
from __future__ import annotations

import json
import logging
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from esn_torch.config import Start
from esn_torch.validate import Mode

from ..errors import ConfigError
from ..loop import run_closed_loop
from .config import ExperimentConfig
from .pipeline import (
    collect_all,
    first_states,
    fit_esn,
    horizon_cv,
    make_baselines,
    make_compensated,
    recorded,
    scenario_for,
    start_inputs,
)
from .scenarios import Scenario


class Score(Mode):
    """What a trial is scored by (see the module docstring)."""

    OFFLINE = "offline"
    CLOSED_LOOP = "closed_loop"


OBJECTIVES = Score.names()


@dataclass(frozen=True)
class Dim:
    """One search dimension: ``kind`` is ``int`` or ``float`` (a range), or ``None`` (``choices``)."""

    kind: type | None = None
    low: float | None = None
    high: float | None = None
    log: bool = False
    choices: tuple = ()

    def suggest(self, trial, name: str):
        if self.kind is int:
            return trial.suggest_int(name, int(self.low), int(self.high), log=self.log)
        if self.kind is float:
            return trial.suggest_float(name, self.low, self.high, log=self.log)
        return trial.suggest_categorical(name, list(self.choices))


#: What a trial samples (flat setting names of :class:`~mpc.experiment.ExperimentConfig`).
SPACE = {
    "reservoir_size": Dim(int, 50, 1500, log=True),
    "degree": Dim(int, 1, 10),
    "leak_rate": Dim(float, 0.05, 1.0, log=True),
    "spectral_radius": Dim(float, 0.1, 1.5),
    "input_scaling": Dim(float, 0.1, 3.0, log=True),
    "ridge": Dim(float, 1e-6, 1e3, log=True),
    "start": Dim(choices=Start.names()),
}


class Objective:
    """The objective of a study (see the module docstring): ``objective(trial) -> float`` (lower is better)."""

    def __init__(self, base: ExperimentConfig, kind: str, seeds, on_trial=None) -> None:
        self.base, self.kind, self.seeds, self.on_trial = base, Score.parse("objective", kind), list(seeds), on_trial
        self.sc: Scenario = scenario_for(base)
        trajs, self.Zs, self.Ys = collect_all(base, self.sc)              # phase 1 once: it needs no ESN
        self.x0s, self.xus = first_states(trajs), recorded(trajs)
        self.starts = self.sc.training_states(base.train_states)
        self._baselines = None

    def baselines(self) -> list[tuple[float, float]]:
        """``(J_nominal, J_oracle)`` from each training start (once per study process)."""
        if self._baselines is None:
            b = make_baselines(self.base, self.sc)
            self._baselines = [(run_closed_loop(self.sc.plant, b.nominal, x0, self.sc.steps).cost,
                                run_closed_loop(self.sc.plant, b.oracle, x0, self.sc.steps).cost) for x0 in self.starts]
        return self._baselines

    def config(self, params: dict) -> ExperimentConfig:
        return trial_config(self.base, params)

    def score(self, cfg: ExperimentConfig, seed: int) -> float:
        cfg = cfg.replace(seed=seed)
        fitted = fit_esn(cfg, self.sc, self.Zs, self.Ys, x0s=self.x0s, xus=self.xus)
        esn, stats, cfg = fitted.net, fitted.stats, fitted.config
        if self.kind == Score.OFFLINE:
            starts = start_inputs(self.sc, self.x0s) if cfg.esn.start == Start.WARM else None
            _, info = horizon_cv(cfg, self.sc, esn, self.Zs, self.Ys, self.xus, starts=starts, ridges=[cfg.esn.ridge])
            return float(info["horizon_mse"][0])
        left = []
        for x0, (J_nom, J_orc) in zip(self.starts, self.baselines()):
            tr = run_closed_loop(self.sc.plant, make_compensated(cfg, self.sc, esn, stats, self.Ys), x0, self.sc.steps)
            left.append(1.0 if tr.diverged else (tr.cost - J_orc) / (J_nom - J_orc))
        return float(np.mean(left))

    def __call__(self, trial) -> float:
        import optuna
        params = {name: dim.suggest(trial, name) for name, dim in SPACE.items()}
        cfg = self.config(params)
        values = []
        for i, seed in enumerate(self.seeds):
            values.append(self.score(cfg, seed))
            trial.report(float(np.mean(values)), i)
            if trial.should_prune():
                if self.on_trial is not None:
                    self.on_trial(trial, params, float(np.mean(values)), values, pruned=True)
                raise optuna.TrialPruned()
        value = float(np.mean(values))
        if self.on_trial is not None:
            self.on_trial(trial, params, value, values, pruned=False)
        return value


def open_study(storage: str, study_name: str, sampler_seed: int = 0):
    """Create the study in ``storage`` (an Optuna storage URL), or join it; a storage that cannot
    be opened is a :class:`~mpc.ConfigError` of one line."""
    import optuna
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    if not isinstance(storage, str) or "://" not in storage:
        raise ConfigError(f"the storage must be a database URL such as sqlite:///runs/study.db, got {storage!r}",
                          field="storage")
    try:
        study = optuna.create_study(study_name=study_name, storage=storage, direction="minimize", load_if_exists=True,
                                    sampler=optuna.samplers.TPESampler(seed=sampler_seed),
                                    pruner=optuna.pruners.MedianPruner(n_startup_trials=5, n_warmup_steps=0))
    except Exception as err:                                               # SQLAlchemy's, Optuna's: one line
        why = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ConfigError(f"cannot open the storage {storage!r}: {why}", field="storage") from None
    if study.trials:                     # a process that joins a study proposes settings of its own: with the
        study.sampler = optuna.samplers.TPESampler(seed=sampler_seed + len(study.trials))   # first seed, those of
    return study                         # the study's first trials again


def run_study(base: ExperimentConfig, *, objective: str, trials: int, seeds, storage: str, study_name: str,
              timeout: float | None = None, sampler_seed: int = 0, on_trial=None):
    """Create (or join) the study and run ``trials`` trials in this process; returns the study."""
    study = open_study(storage, study_name, sampler_seed)
    logging.getLogger("mpc").setLevel(logging.ERROR)                        # fallbacks of bad trials
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")                                    # ridge-at-edge etc. of sampled trials
        with torch.no_grad():
            study.optimize(Objective(base, objective, seeds, on_trial), n_trials=trials, timeout=timeout,
                           catch=(RuntimeError, ValueError))
    return study


def trial_config(base: ExperimentConfig, params: dict) -> ExperimentConfig:
    """The base settings with a trial's: its ridge and reservoir are used as they are
    (``ridge_select`` and ``reservoir_select`` fixed); a warm start needs no washout."""
    extra = {"ridge_select": "fixed", "reservoir_select": "fixed"}
    if params.get("start") == Start.WARM:
        extra["washout"] = 0
    return base.replace(**params, **extra)


def best_settings(study, base: ExperimentConfig) -> dict:
    """The best trial as a settings file for ``train.py --config``: ``{"config": {...}, ...}``, the
    settings the trial was scored with (the base's that differ from the defaults, the scenario
    always, and the trial's), so that training with the file trains what the search scored."""
    best = study.best_trial
    cfg = trial_config(base, best.params)
    settings = {"scenario": cfg.scenario, **cfg.changed(), **best.params}
    return {"config": settings, "objective": best.value, "trial": best.number, "study": study.study_name,
            "trials": len(study.trials)}


def write_best(path: Path, study, base: ExperimentConfig) -> dict:
    data = best_settings(study, base)
    ExperimentConfig().replace(**data["config"])                          # the file must be a valid config
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(data, indent=2) + "\n")
    return data
