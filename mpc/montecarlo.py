"""Monte Carlo evaluation on unseen initial states, over seeds and scenarios, in parallel.

Jobs are plain picklable dataclasses run by :func:`run_job`; :func:`run_jobs`
hands them to any :class:`concurrent.futures.Executor` (by default a
``ProcessPoolExecutor`` whose workers are spawned, not forked). An engine that offers that interface
runs them on a cluster unchanged, for example Dask's
``distributed.Client().get_executor()`` or Ray's
``ray.util.multiprocessing``-backed executors: pass it as ``executor``.

A ``baseline`` job runs the nominal and the oracle controllers from one test
state; a ``compensated`` job fits the ESN of one seed on the phase-1 data of
the scenario's training states and runs the compensated controller from one
test state. Phase-1 data are cached per process.
"""
from __future__ import annotations

import concurrent.futures as cf
import functools
import multiprocessing as mp
from dataclasses import asdict, dataclass, replace

import numpy as np
import torch
from tqdm import tqdm

from .config import ExperimentConfig, config_from_dict
from .loop import run_closed_loop
from .pipeline import (
    EVAL_NOISE_SEED,
    build_esn,
    collect_all,
    fit_esn,
    make_controllers,
    noise,
    recovered_fraction,
    scenario_for,
)


@dataclass(frozen=True)
class Job:
    kind: str            # "baseline" | "compensated"
    config: tuple        # ExperimentConfig as sorted items (hashable, picklable)
    state: int           # index into the scenario's test_x0
    seed: int = 0


def _cfg(job: Job) -> ExperimentConfig:
    return config_from_dict(dict(job.config))


@functools.lru_cache(maxsize=16)
def _phase1(config: tuple):
    """Phase-1 sequences (Z_i, Y_i) from each training state, nominal MPC (noise seeded as in train.py)."""
    cfg = config_from_dict(dict(config))
    _, Zs, Ys = collect_all(cfg, scenario_for(cfg))
    return Zs, Ys


def run_job(job: Job) -> dict:
    cfg = _cfg(job)
    sc = scenario_for(cfg)
    x0 = sc.test_x0[job.state]
    out = {"scenario": cfg.scenario, "kind": job.kind, "state": job.state, "seed": job.seed, "x0": x0.tolist()}
    if job.kind == "baseline":
        esn = build_esn(cfg, sc, _phase1(job.config)[0][0])
        c = make_controllers(cfg, sc, esn, None)
        hooks = noise(sc, EVAL_NOISE_SEED + job.state)
        out["nominal"] = run_closed_loop(sc.plant, c.nominal, x0, sc.steps, **hooks).cost
        hooks = noise(sc, EVAL_NOISE_SEED + job.state)                     # the same draws for each controller
        out["oracle"] = run_closed_loop(sc.plant, c.oracle, x0, sc.steps, **hooks).cost
        return out
    Zs, Ys = _phase1(job.config)
    cfg = replace(cfg, seed=job.seed)
    esn, stats, cfg = fit_esn(cfg, sc, Zs, Ys)
    c = make_controllers(cfg, sc, esn, stats, torch.cat(Ys))
    hooks = noise(sc, EVAL_NOISE_SEED + job.state)
    out["compensated"] = run_closed_loop(sc.plant, c.compensated, x0, sc.steps, rls=c.rls, **hooks).cost
    out["ridge"] = esn.ridge
    out["reservoir"] = {k: getattr(cfg, k) for k in ("leak_rate", "spectral_radius", "input_scaling")}
    return out


def jobs_for_test_set(cfg: ExperimentConfig, seeds, states=None) -> list[Job]:
    """Jobs for the scenario's test states (all, or the indices ``states``) and ``seeds``."""
    sc = scenario_for(cfg)
    key = tuple(sorted(asdict(cfg).items()))
    idx = range(len(sc.test_x0)) if states is None else states
    jobs = [Job("baseline", key, i) for i in idx]
    jobs += [Job("compensated", key, i, s) for s in seeds for i in idx]
    return jobs


def run_jobs(jobs: list[Job], executor: cf.Executor | None = None, max_workers: int | None = None,
             progress: bool = True) -> list[dict]:
    """Run ``jobs`` on ``executor`` (default: a process pool), with a progress bar."""
    own = executor is None
    # "spawn", not fork: a process forked after torch has started its OpenMP
    # threads can deadlock on its first parallel op (seen here with evaluate.py --test).
    executor = executor or cf.ProcessPoolExecutor(max_workers=max_workers, mp_context=mp.get_context("spawn"))
    try:
        futures = [executor.submit(run_job, j) for j in jobs]
        results = []
        for fut in tqdm(cf.as_completed(futures), total=len(futures), desc="monte carlo", disable=not progress):
            results.append(fut.result())
    finally:
        if own:
            executor.shutdown()
    return sorted(results, key=lambda r: (r["scenario"], r["kind"], r["state"], r["seed"]))


def summarise(results: list[dict]) -> dict:
    """The ``test`` object of ``metrics.json``: per state and overall recovered fractions."""
    base = {r["state"]: r for r in results if r["kind"] == "baseline"}
    per_state, all_rf = [], []
    for i in sorted(base):
        comp = [r["compensated"] for r in results if r["kind"] == "compensated" and r["state"] == i]
        rf = [recovered_fraction(base[i]["nominal"], c, base[i]["oracle"]) for c in comp]
        all_rf += rf
        per_state.append({"x0": base[i]["x0"], "nominal_cost": base[i]["nominal"], "oracle_cost": base[i]["oracle"],
                          "compensated_cost_mean": float(np.mean(comp)), "compensated_cost_std": float(np.std(comp)),
                          "recovered_fraction_mean": float(np.mean(rf)), "recovered_fraction_std": float(np.std(rf))})
    return {"states": per_state, "seeds": len(all_rf) // max(1, len(per_state)),
            "recovered_fraction_mean": float(np.mean(all_rf)), "recovered_fraction_std": float(np.std(all_rf)),
            "ridges": sorted({r["ridge"] for r in results if r["kind"] == "compensated" and "ridge" in r}),
            "nominal_cost_mean": float(np.mean([s["nominal_cost"] for s in per_state])),
            "compensated_cost_mean": float(np.mean([s["compensated_cost_mean"] for s in per_state])),
            "oracle_cost_mean": float(np.mean([s["oracle_cost"] for s in per_state]))}
