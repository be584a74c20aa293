"""Phases 1 and 2: collect data with nominal MPC on the true plant, fit the ESN readout.

    python train.py                       # default scenario ('physical')
    python train.py --scenario paper --reservoir-size 1500

Writes into the run directory: ``checkpoint.pt`` (ESN weights, the full
config, the library version and the phase-1 data), ``fig5_residual.png``,
``train.json`` and TensorBoard logs under ``tb/``; points ``runs/LATEST`` at it.
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")   # before numpy loads; why: see evaluate.py
os.environ.setdefault("OMP_NUM_THREADS", "1")        # before torch loads; why: see evaluate.py

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

import esn_torch
from mpc import plotting, scenario_names
from mpc.checkpoint import save_checkpoint
from mpc.config import ExperimentConfig, add_dataclass_args, from_namespace
from mpc.pipeline import build_esn, collect_all, config_of, fit_esn, fit_readout, learn_over_episodes, scenario_for
from mpc.runs import RunDirError, mark_latest, new_run_dir, write_json


def parse_args(argv=None) -> tuple[ExperimentConfig, argparse.Namespace]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_dataclass_args(p, ExperimentConfig)
    p.add_argument("--run-dir", default=None, help="run directory (default: RUNS_ROOT/<scenario>-s<seed>-<time>)")
    p.add_argument("--runs-root", default="runs", help="folder of run directories and the LATEST marker")
    p.add_argument("--overwrite", action="store_true", help="allow writing into a non-empty --run-dir")
    ns = p.parse_args(argv)
    cfg = from_namespace(ExperimentConfig, ns)
    if cfg.scenario not in scenario_names():
        p.error(f"unknown --scenario {cfg.scenario!r}; choose from {', '.join(scenario_names())}")
    if cfg.reservoir_select == "cv" and cfg.ridge_select != "cv":
        p.error("--reservoir-select cv compares held-out errors, so it needs --ridge-select cv")
    if not 0 < cfg.train_fraction < 1:
        p.error(f"--train-fraction must be in (0, 1), got {cfg.train_fraction}")
    if cfg.prepare_ahead and cfg.shooting != "multiple":
        p.error("--prepare-ahead needs --shooting multiple: a single-shooting rollout of the compensated model "
                "depends on the readout, which the update after each measurement changes")
    return cfg, ns


def rmse(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(torch.sqrt(torch.mean((a - b) ** 2)))


def main(argv=None) -> int:
    cfg, ns = parse_args(argv)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    sc = scenario_for(cfg)
    run_dir = new_run_dir(Path(ns.runs_root), f"{cfg.scenario}-s{cfg.seed}", ns.run_dir, ns.overwrite)
    writer = SummaryWriter(log_dir=str(run_dir / "tb"))
    writer.add_text("config", "```\n" + json.dumps(asdict(cfg), indent=2) + "\n```")

    # Phase 1: nominal MPC on the true plant.
    bar = tqdm(total=sc.steps, desc="phase 1: nominal MPC", unit="step", leave=False)

    def log_step(k, rec):
        bar.update(1)
        writer.add_scalar("phase1/stage_cost", rec["stage_cost"], k)
        for i, xi in enumerate(rec["x"]):
            writer.add_scalar(f"phase1/x{i}", xi, k)

    bar.total = sc.steps * len(sc.training_states(cfg.train_states))
    trajs, Zs, Ys = collect_all(cfg, sc, callback=log_step)
    bar.close()
    traj, Z, Y = trajs[0], Zs[0], Ys[0]                    # the x0 run: Fig. 5 and the summary

    T = Z.shape[0]
    split = int(round(cfg.train_fraction * T))
    if split <= cfg.washout:
        raise SystemExit(f"train fraction {cfg.train_fraction} of {T} steps leaves nothing after washout {cfg.washout}")

    # Phase 2: the readout on all phase-1 data (one sequence per training start).
    ridge_cv = {}
    esn, _, _ = fit_esn(cfg, sc, Zs, Ys, report=ridge_cv)
    # Held-out check (the paper's Fig. 5): fit on the first steps, predict the rest, with the
    # reservoir phase 2 chose (with --reservoir-select cv it saw all steps; the readout and its
    # penalty see only the first ones).
    check = build_esn(config_of(cfg, esn), sc, Z)
    fit_readout(cfg, check, Z[:split], Y[:split])
    with torch.no_grad():
        pred, _ = check(Z)
    heldout = rmse(pred[split:], Y[split:])
    split_train = rmse(pred[cfg.washout:split], Y[cfg.washout:split])
    fig = plotting.fig5(Y.numpy(), pred.numpy(), split, cfg.washout, sc.dt,
                        title=f"{cfg.scenario}: ESN residual prediction, {split} training steps (Fig. 5)")
    writer.add_figure("fig5_residual", fig, close=False)
    plotting.save(fig, run_dir / "fig5_residual.png")

    episode_records = None
    if cfg.episodes:
        # Learning over episodes: the checkpoint then holds the final refit on all data.
        ebar = tqdm(total=cfg.episodes, desc="episodes", leave=False)
        episode_records, (esn, _, Zs, Ys) = learn_over_episodes(cfg, sc, cfg.episodes, progress=ebar)
        ebar.close()
        for rec in episode_records:
            writer.add_scalar("episodes/cost", rec["cost"], rec["episode"])
        fig = plotting.episodes(episode_records, title=f"{cfg.scenario}: cost per episode")
        writer.add_figure("episodes", fig, close=False)
        plotting.save(fig, run_dir / "episodes.png")
    # The checkpoint's config carries what was chosen (penalty, reservoir settings), so that
    # evaluate.py rebuilds the same network and its RLS uses the same penalty.
    cfg = config_of(cfg, esn)
    with torch.no_grad():
        pred_all, _ = esn(Z)
    train_rmse = rmse(pred_all[cfg.washout:], Y[cfg.washout:])
    zero_rmse = rmse(torch.zeros_like(Y[cfg.washout:]), Y[cfg.washout:])
    summary = {
        "scenario": cfg.scenario,
        "phase1_cost": traj.cost,
        "train_rmse": train_rmse,
        "residual_rms": zero_rmse,
        "heldout_rmse": heldout,
        "heldout_train_rmse": split_train,
        "heldout_split": split,
        "spectral_radius_measured": esn.measured_spectral_radius(),
        "episodes": episode_records,
        "ridge": esn.ridge,
        "ridge_cv": ridge_cv or None,
    }
    for k in ("train_rmse", "heldout_rmse", "residual_rms"):
        writer.add_scalar(f"fit/{k}", summary[k], 0)
    save_checkpoint(
        run_dir / "checkpoint.pt",
        config=asdict(cfg),
        esn_state=esn.state_dict(),
        data={"Z": Zs, "Y": Ys, "x": [torch.as_tensor(t.x) for t in trajs], "u": [torch.as_tensor(t.u) for t in trajs]},
        extra=summary,
    )
    write_json(run_dir / "train.json", {"config": asdict(cfg), "library_version": esn_torch.__version__, **summary})
    writer.close()
    mark_latest(Path(ns.runs_root), run_dir)
    print(f"run directory: {run_dir}")
    print(f"phase 1 cost {traj.cost:.2f}; residual rms {zero_rmse:.4f}; ESN train rmse {train_rmse:.4f}; "
          f"held-out rmse ({T - split} steps after {split}) {heldout:.4f}")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except RunDirError as err:
        sys.exit(f"train.py: {err}")
