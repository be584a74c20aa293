"""Phase 3: nominal, compensated (online RLS) and oracle MPC in the closed loop.

    python evaluate.py                    # the latest run of train.py
    python evaluate.py --run-dir runs/physical-s0-...  --no-online

Writes ``metrics.json`` and ``fig4_closed_loop.png`` into the run directory
and logs per-step scalars, the figure and hparams to its TensorBoard logs.
"""
from __future__ import annotations

import os

# numpy's and scipy's OpenBLAS threads spin after each call and, on a machine with few cores,
# stall torch's small operations in the control loop (measured on 2 cores: the compensated
# step 10.3 -> 7.5 ms, evaluate.py 16.3 -> 14.3 s). Their work here is small, so one thread;
# set OPENBLAS_NUM_THREADS yourself to override. It must happen before numpy loads.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
# torch's own OpenMP threads likewise: with other busy processes on the machine (here two
# Monte Carlo workers) each parallel region waits for a descheduled thread, and the
# compensated step took 116-124 ms instead of 3.5-7 ms; with one thread it kept its time,
# and unloaded it is as fast. Set OMP_NUM_THREADS yourself to override; before torch loads.
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import sys
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from mpc import plotting
from mpc.checkpoint import CheckpointError, load_checkpoint
from mpc.config import config_from_dict
from mpc.montecarlo import jobs_for_test_set, run_jobs, summarise
from mpc.pipeline import CONTROLLERS, build_esn, evaluate, recovered_fraction, scenario_for
from mpc.runs import RunDirError, latest_run, write_json


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run-dir", default=None, help="run directory of train.py (default: the latest)")
    p.add_argument("--runs-root", default="runs", help="folder holding the LATEST marker")
    p.add_argument("--online", action=argparse.BooleanOptionalAction, default=None,
                   help="online RLS updates of the readout (default: as trained)")
    p.add_argument("--forgetting", type=float, default=None, help="RLS forgetting factor (default: as trained)")
    p.add_argument("--steps", type=int, default=None, help="closed-loop steps (default: as trained)")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier metrics.json of this run")
    p.add_argument("--test", action="store_true",
                   help="also evaluate on the scenario's unseen test states over --test-seeds (Monte Carlo)")
    p.add_argument("--test-seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4], help="ESN seeds of the test set")
    p.add_argument("--workers", type=int, default=2, help="processes of the Monte Carlo runs")
    return p.parse_args(argv)


def load_run(run_dir: Path):
    """Checkpoint -> (config, scenario, fitted ESN, phase-1 data); clear errors on any mismatch."""
    ck = load_checkpoint(run_dir / "checkpoint.pt")
    try:
        cfg = config_from_dict(ck["config"])
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"checkpoint config does not fit this version: {err}") from err
    sc = scenario_for(cfg)
    Z, Y = ck["data"]["Z"], ck["data"]["Y"]
    esn = build_esn(cfg, sc, Z)
    fresh = {k: v.clone() for k, v in esn.state_dict().items()}
    try:
        esn.load_state_dict(ck["esn_state"], strict=True)
    except RuntimeError as err:
        raise CheckpointError(f"checkpoint ESN does not match its config {cfg.esn_kwargs()}: {err}") from err
    # The draw is exact except for ``vals``' rescaling by a computed spectral radius, whose last
    # bits depend on the LAPACK build and its thread count; another seed or version differs at O(1).
    for name in ("cols", "vals", "w_in", "bias"):
        stored = esn.state_dict()[name]
        same = (torch.equal(fresh[name], stored) if name != "vals"
                else torch.allclose(fresh[name], stored, rtol=1e-10, atol=0.0))
        if not same:
            raise CheckpointError(
                f"checkpoint reservoir buffer {name!r} differs from the one its config (seed {cfg.seed}) draws: "
                "it was written by another config or library version"
            )
    return cfg, sc, esn, Z, Y


def main(argv=None) -> int:
    ns = parse_args(argv)
    run_dir = Path(ns.run_dir) if ns.run_dir else latest_run(Path(ns.runs_root))
    if (run_dir / "metrics.json").exists() and not ns.overwrite:
        raise RunDirError(f"{run_dir / 'metrics.json'} exists; pass --overwrite to replace it")
    cfg, sc, esn, Z, Y = load_run(run_dir)
    overrides = {k: v for k, v in (("online", ns.online), ("forgetting", ns.forgetting), ("steps", ns.steps))
                 if v is not None}
    if overrides:
        cfg = replace(cfg, **overrides)
        sc = scenario_for(cfg)
    torch.manual_seed(cfg.seed)
    stats = esn.statistics(Z, Y, washout=cfg.washout)

    writer = SummaryWriter(log_dir=str(run_dir / "tb"))
    bar = tqdm(total=len(CONTROLLERS) * sc.steps, desc="closed loops", unit="step", leave=False)

    def logger(name):
        def log_step(k, rec):
            bar.update(1)
            writer.add_scalar(f"{name}/stage_cost", rec["stage_cost"], k)
            writer.add_scalar(f"{name}/prediction_error", rec["prediction_error"], k)
            for i, xi in enumerate(rec["x"]):
                writer.add_scalar(f"{name}/x{i}", xi, k)
            for i, ui in enumerate(rec["u"]):
                writer.add_scalar(f"{name}/u{i}", ui, k)
        return log_step

    trajs = evaluate(cfg, sc, esn, stats, Y, callbacks={n: logger(n) for n in CONTROLLERS})
    bar.close()
    metrics = {"scenario": cfg.scenario, "steps": sc.steps, "online": cfg.online}
    metrics.update({name: tr.summary() for name, tr in trajs.items()})
    J = {name: trajs[name].cost for name in CONTROLLERS}
    metrics["recovered_fraction"] = recovered_fraction(J["nominal"], J["compensated"], J["oracle"])
    if ns.test:
        results = run_jobs(jobs_for_test_set(cfg, ns.test_seeds), max_workers=ns.workers)
        metrics["test"] = summarise(results)
        fig = plotting.test_set(metrics["test"], title=f"{cfg.scenario}: unseen test states")
        writer.add_figure("test_set", fig, close=False)
        plotting.save(fig, run_dir / "test_set.png")
        writer.add_scalar("test/recovered_fraction_mean", metrics["test"]["recovered_fraction_mean"], 0)
    write_json(run_dir / "metrics.json", metrics)

    fig = plotting.fig4(trajs, sc.dt, title=f"{cfg.scenario}: closed loop on the true plant (Fig. 4)")
    writer.add_figure("fig4_closed_loop", fig, close=False)
    plotting.save(fig, run_dir / "fig4_closed_loop.png")
    hparams = {k: v for k, v in asdict(cfg).items() if isinstance(v, (int, float, str, bool))}
    final = {f"metrics/{n}_cost": J[n] for n in CONTROLLERS}
    final["metrics/recovered_fraction"] = metrics["recovered_fraction"]
    writer.add_hparams(hparams, final, run_name="hparams")
    writer.close()

    print(f"run directory: {run_dir}  (scenario {cfg.scenario}, {sc.steps} steps, online RLS {cfg.online})")
    print(f"{'controller':<12} {'cost':>10} {'pred. rmse':>11} {'step ms':>8} {'update ms':>10} {'prepare ms':>11}"
          "  final state")
    ms = lambda v: "-" if v is None else f"{v:.2f}"
    for n in CONTROLLERS:
        m = metrics[n]
        print(f"{n:<12} {m['cost']:>10.2f} {m['prediction_rmse']:>11.4f} {m['step_ms_median']:>8.2f} "
              f"{ms(m['update_ms_median']):>10} {ms(m['prepare_ms_median']):>11}  {np.round(m['final_state'], 4).tolist()}")
    print(f"recovered fraction: {metrics['recovered_fraction']:.3f}")
    if ns.test:
        t = metrics["test"]
        print(f"test set ({len(t['states'])} unseen states x {t['seeds']} seeds): recovered fraction "
              f"{t['recovered_fraction_mean']:.3f} +- {t['recovered_fraction_std']:.3f}")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except (CheckpointError, RunDirError) as err:
        sys.exit(f"evaluate.py: {err}")
