"""A run directory of ``train.py`` loaded for a loop of one's own: the fitted network, its config and
scenario, and the compensated controller as ``evaluate.py`` builds it.

    run = load_run("runs/physical-s0-...")          # or latest_run(Path("runs"))
    ctrl = run.controller()                          # MPC on the compensated model, learning online
    traj = mpc.run_closed_loop(run.scenario.plant, ctrl, run.scenario.x0, run.scenario.steps)

On a scenario with sensor or process noise ``evaluate.py`` passes its noise hooks too;
:func:`mpc.experiment.evaluate` ``(run.config, run.scenario, run.esn, run.statistics(), run.Y,
windows=run.windows)`` runs its three loops as it does. Everything is checked as ``evaluate.py`` checks it: the checkpoint's digest and format, its config
against this version, the scenario against the probe the run kept (other sizes refused, other
values warned), the network's buffers against the reservoir its config draws.
"""
from __future__ import annotations

import copy
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from esn_torch import ESN, Start, Statistics

from ..controller import MPCController
from ..errors import ConfigError
from .checkpoint import CheckpointError, load_checkpoint
from .config import ExperimentConfig
from .pipeline import (
    ResultWarning,
    build_residual,
    make_compensated,
    probe_changes,
    scenario_for,
    start_inputs,
)
from .runs import RunDirError
from .scenarios import Scenario


@dataclass
class TrainedRun:
    """What a run directory holds: ``config`` (with what phase 2 chose), ``scenario``, the fitted
    network ``esn``, the phase-1 data ``Z (T, n_z)``, ``Y (T, n_d)`` (lists of records where the run
    had several) and the starts ``x0s`` of its records (``None`` for an older run), and the smoothing
    windows of an online learner of smoothed measurements (``None`` where there are none)."""

    config: ExperimentConfig
    scenario: Scenario
    esn: ESN
    Z: object
    Y: object
    x0s: list[np.ndarray] | None
    windows: list | None

    def statistics(self) -> Statistics:
        """The fit's sufficient statistics, from which online RLS continues it (:meth:`ESN.make_rls`)."""
        esn, cfg = self.esn, self.config
        if esn.memoryless:
            return esn.statistics(self.Z, self.Y)
        starts = start_inputs(self.scenario, self.x0s) if esn.start == Start.WARM else None
        return esn.statistics(self.Z, self.Y, washout=cfg.fitting.washout, starts=starts)

    def controller(self) -> MPCController:
        """MPC on the compensated model of a copy of the network (the run's stays as fitted), as
        ``evaluate.py`` builds it: online RLS from the fit's statistics where the run learns online,
        the trust weights, the guard, the fallback on the nominal controller."""
        return make_compensated(self.config, self.scenario, copy.deepcopy(self.esn), self.statistics(), self.Y,
                                self.windows)


def load_run(run_dir) -> TrainedRun:
    """The run directory ``run_dir`` (its ``checkpoint.pt``) as a :class:`TrainedRun`;
    :class:`~mpc.experiment.RunDirError` where ``run_dir`` is no directory;
    :class:`~mpc.experiment.CheckpointError` where its checkpoint is missing or does not fit this version, its
    scenario's sizes changed or its reservoir is not the one its config draws (a
    :class:`~mpc.experiment.ResultWarning` where only the scenario's values changed)."""
    if not isinstance(run_dir, (str, os.PathLike)):
        raise RunDirError(f"load_run takes a run directory's path, got {type(run_dir).__name__}")
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunDirError(f"{run_dir} is {'a file' if run_dir.exists() else 'not there'}, not a run directory of "
                          "train.py")
    ck = load_checkpoint(run_dir / "checkpoint.pt")
    try:
        cfg = ExperimentConfig.from_dict(ck["config"])
    except ConfigError as err:
        raise CheckpointError(f"checkpoint config does not fit this version: {err}") from err
    sc = scenario_for(cfg)
    probe = ck.get("extra", {}).get("scenario_probe")
    if probe:
        sizes, values = probe_changes(probe, sc)
        if sizes:
            raise CheckpointError(f"scenario {cfg.scenario!r} has changed since this run was trained ({'; '.join(sizes)}): "
                                  "train it again")
        if values:
            warnings.warn(f"scenario {cfg.scenario!r} has changed since this run was trained (changed: "
                          f"{', '.join(values)}): the model was fitted to the scenario as it was", ResultWarning,
                          stacklevel=2)
    Z, Y, x0s = ck["data"]["Z"], ck["data"]["Y"], ck["data"].get("x0")
    esn = build_residual(cfg, sc, Z, quiet=True)          # its normalisation comes from the checkpoint
    fresh = {k: v.clone() for k, v in esn.state_dict().items() if torch.is_tensor(v)}   # the buffers (not the
    stored = ck["esn_state"]                                                           # settings beside them)
    tensors = {k for k, v in stored.items() if torch.is_tensor(v)}
    wrong = sorted(set(fresh) ^ tensors) + [f"{k} {tuple(stored[k].shape)} stored, {tuple(v.shape)} expected"
                                            for k, v in fresh.items() if k in tensors and stored[k].shape != v.shape]
    if wrong:
        raise CheckpointError(f"checkpoint ESN does not match its config (reservoir_size "
                              f"{cfg.esn.reservoir_size}): {'; '.join(wrong)}")
    esn.load_state_dict(stored, strict=True)
    # The draw is exact except for ``vals``' rescaling by a computed spectral radius, whose last
    # bits depend on the LAPACK build and its thread count; another seed or version differs at O(1).
    for name in esn.seeded_buffers:
        stored = esn.state_dict()[name]
        same = (torch.equal(fresh[name], stored) if name != "vals"
                else torch.allclose(fresh[name], stored, rtol=1e-10, atol=0.0))
        if not same:
            raise CheckpointError(
                f"checkpoint reservoir buffer {name!r} differs from the one its config (seed {cfg.seed}) draws: "
                "it was written by another config or library version"
            )
    return TrainedRun(cfg, sc, esn, Z, Y, [np.asarray(x) for x in x0s] if x0s is not None else None,
                      ck["data"].get("windows"))
