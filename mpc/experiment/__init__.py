"""The experiment harness behind ``train.py`` and ``evaluate.py``: not needed to use the library.

- :class:`ExperimentConfig` (with its groups ``esn``, ``fitting``, ``control``) and the command line;
- :class:`Scenario`, :func:`register_scenario`, :func:`get_scenario` (registered names or
  ``module:function``), the built-in scenarios and their plants (:mod:`.plants`);
- :mod:`.pipeline`: the paper's three phases (:func:`collect_all`, :func:`fit_esn`,
  :func:`make_baselines`, :func:`make_compensated`, :func:`evaluate`, :func:`baseline_gap`);
- run directories, checkpoints, Monte Carlo (:mod:`.montecarlo`), figures (:mod:`.plotting`)
  and TensorBoard logs (:mod:`.tblog`); :func:`load_run` takes a run of ``train.py`` into a loop of
  one's own (:meth:`TrainedRun.controller`).
"""
from .checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from .config import ControlConfig, ExperimentConfig, FitConfig
from .pipeline import (
    CONTROLLERS,
    Evaluation,
    ResultWarning,
    WorseThanNominal,
    baseline_gap,
    build_residual,
    collect,
    collect_all,
    evaluate,
    first_states,
    fit_esn,
    fit_readout,
    make_baselines,
    make_compensated,
    recovered_fraction,
    residual_data,
    scenario_for,
)
from .runs import RunDirError, latest_run
from .scenarios import Scenario, get_scenario, register_scenario, scenario_names, unregister_scenario
from .trained import TrainedRun, load_run

__all__ = ["CONTROLLERS", "CheckpointError", "ControlConfig", "Evaluation", "ExperimentConfig", "FitConfig",
           "ResultWarning", "RunDirError", "TrainedRun", "WorseThanNominal", "Scenario", "baseline_gap", "build_residual", "collect", "collect_all",
           "evaluate", "first_states", "fit_esn", "fit_readout", "get_scenario", "latest_run", "load_checkpoint", "load_run",
           "make_baselines", "make_compensated", "recovered_fraction", "register_scenario", "residual_data",
           "save_checkpoint", "scenario_for", "scenario_names", "unregister_scenario"]
