"""Monte Carlo evaluation on unseen initial states, over seeds and scenarios, in parallel.

Jobs are plain picklable dataclasses run by :func:`run_job`; :func:`run_jobs`
hands them to any :class:`concurrent.futures.Executor` (by default a
``ProcessPoolExecutor`` whose workers are spawned, not forked). An engine that
offers that interface runs them on a cluster unchanged, for example Dask's
``distributed.Client(...).get_executor()``: pass it as ``executor``. A job limits
its process to ``threads`` BLAS and torch threads while it runs (several workers
with several threads each wait for each other on a small machine).

A ``baseline`` job runs the nominal and the oracle controllers from one test
state; a ``compensated`` job fits the ESN of one seed on the phase-1 data of
the scenario's training states and runs the compensated controller from one
test state. Phase-1 data are cached per process. A scenario registered from a
user module travels as ``module:function`` (:func:`~mpc.experiment.scenarios.scenario_ref`),
so workers that never imported it find it.
"""
from __future__ import annotations

import concurrent.futures as cf
import functools
import json
import multiprocessing as mp
import os
import signal
import sys
import warnings
from dataclasses import dataclass

import numpy as np
import torch
from threadpoolctl import threadpool_limits
from tqdm import tqdm

from esn_torch import DataWarning
from esn_torch.validate import Mode

from ..loop import run_closed_loop, trust_summary, violation_scale, violation_summary
from ..metrics import FAR_ABOVE_ORACLE, MORE_VIOLATION, ORACLE_LOST, VIOLATION_FLOOR, costs_more, farther_out  # noqa: F401 - evaluate.py names them here
from ..qp.settings import state_box
from .config import ExperimentConfig
from .pipeline import (
    MIN_RELATIVE_GAP,
    ResultWarning,
    collect_all,
    evaluation_noise_seed,
    fit_esn,
    make_baselines,
    make_compensated,
    missing_yardstick,
    noise,
    recovered_fraction,
    scenario_for,
    smoothing_windows,
)
from .scenarios import scenario_ref


class JobKind(Mode):
    """A job runs the baselines (nominal and oracle, once per start) or one seed's compensated
    controller."""

    BASELINE = "baseline"
    COMPENSATED = "compensated"


@dataclass(frozen=True)
class Job:
    kind: JobKind
    config: str          # ExperimentConfig.to_dict() as sorted JSON (hashable, picklable)
    state: int           # index into the scenario's test_x0; PROTOCOL_STATE: its x0
    seed: int = 0
    threads: int = 1     # BLAS and torch threads while the job runs


#: ``Job.state`` of a run from the scenario's own ``x0`` (the paper's protocol) instead of a test state.
PROTOCOL_STATE = -1


def _cfg(config: str) -> ExperimentConfig:
    return ExperimentConfig.from_dict(json.loads(config))


@functools.lru_cache(maxsize=16)
def _phase1(config: str):
    """Phase-1 sequences (Z_i, Y_i) and trajectories from each training state, nominal MPC
    (noise seeded as in train.py)."""
    cfg = _cfg(config)
    trajs, Zs, Ys = collect_all(cfg, scenario_for(cfg))
    return Zs, Ys, trajs


def run_job(job: Job) -> dict:
    """Run one job (see the module docstring); returns its costs (``None`` for a loop that diverged)."""
    threads = torch.get_num_threads()
    try:
        with threadpool_limits(limits=job.threads), warnings.catch_warnings():
            warnings.simplefilter("ignore", DataWarning)                   # the trained run said it once
            torch.set_num_threads(job.threads)
            return _run_job(job)
    finally:
        torch.set_num_threads(threads)


def _cost(tr) -> float | None:
    return None if tr.diverged else tr.cost


def _violations_of(tr, out: dict, name: str) -> None:
    """A loop's state-bound violations after its start into ``out``: ``{name}_violation`` the largest for
    its bounds' scale, in the units of its state ``{name}_violation_state``, and
    ``{name}_violation_by_state`` each state's largest (``None`` each: no bounds, or it diverged)."""
    by = None if tr.diverged or tr.bound_violation_by_state is None else tr.bound_violation_by_state
    s = violation_summary(tr.bound_violation, tr.bound_violation_state, by) if by is not None else {}
    out[f"{name}_violation"] = s.get("state_bound_violation_max")
    out[f"{name}_violation_state"] = s.get("state_bound_violation_state")
    out[f"{name}_violation_by_state"] = s.get("state_bound_violation_by_state")


def _run_job(job: Job) -> dict:
    cfg = _cfg(job.config)
    sc = scenario_for(cfg)
    x0 = sc.x0 if job.state == PROTOCOL_STATE else sc.test_x0[job.state]
    out = {"scenario": cfg.scenario, "kind": job.kind, "state": job.state, "seed": job.seed, "x0": x0.tolist()}
    if job.kind == JobKind.BASELINE:
        b = make_baselines(cfg, sc)
        for name in ("nominal", "oracle"):                                # the same draws for each controller
            tr = run_closed_loop(sc.plant, getattr(b, name), x0, sc.steps, **noise(sc, evaluation_noise_seed(job.state)))
            out[name] = _cost(tr)
            _violations_of(tr, out, name)
        out["violation_floor"] = violation_floor(sc)
        out["violation_floors"] = violation_floors(sc).tolist()
        return out
    Zs, Ys, trajs = _phase1(job.config)
    cfg = cfg.replace(seed=job.seed)
    fitted = fit_esn(cfg, sc, Zs, Ys, trajs=trajs)
    esn = fitted.net
    ctrl = make_compensated(fitted.config, sc, esn, fitted.stats, Ys, smoothing_windows(cfg, sc, trajs))
    tr = run_closed_loop(sc.plant, ctrl, x0, sc.steps, **noise(sc, evaluation_noise_seed(job.state)))
    out["compensated"] = _cost(tr)
    _violations_of(tr, out, "compensated")
    out["ridge"] = esn.ridge
    out["trust_off_fraction"] = trust_summary(tr.trust).get("trust_off_fraction")
    summary = tr.summary()
    out["step_ms"] = summary["step_ms_median"]                           # what the iterations cost
    out["qp_per_step"] = summary["sqp_iterations_mean"]
    if not esn.memoryless:                                               # an MLP or a linear map has no reservoir
        out["reservoir"] = {k: getattr(esn, k) for k in ("leak_rate", "spectral_radius", "input_scaling")}
    return out


def jobs_for_test_set(cfg: ExperimentConfig, seeds, states=None, threads: int = 1) -> list[Job]:
    """Jobs for the scenario's test states (all, or the indices ``states``; :data:`PROTOCOL_STATE`
    for its ``x0``) and ``seeds``."""
    cfg = cfg.replace(scenario=scenario_ref(cfg.scenario))
    sc = scenario_for(cfg)
    key = json.dumps(cfg.to_dict(), sort_keys=True)
    idx = range(len(sc.test_x0)) if states is None else states
    jobs = [Job(JobKind.BASELINE, key, i, threads=threads) for i in idx]
    jobs += [Job(JobKind.COMPENSATED, key, i, s, threads=threads) for s in seeds for i in idx]
    return jobs


def _quiet_interrupt() -> None:
    """A worker's Ctrl-C ends it at once and without a traceback: the parent, which gets the same
    signal, says it in one line. Its warnings are one line each, as the scripts' own."""
    signal.signal(signal.SIGINT, lambda *_: os._exit(130))
    warnings.showwarning = lambda message, category, *_a, **_k: sys.stderr.write(f"worker: warning: {message}\n")


def run_jobs(jobs: list[Job], executor: cf.Executor | None = None, max_workers: int | None = None,
             progress: bool = True) -> list[dict]:
    """Run ``jobs`` on ``executor`` (default: a spawned process pool), with a progress bar."""
    own = executor is None
    # "spawn", not fork: a process forked after torch has started its OpenMP
    # threads can deadlock on its first parallel op.
    executor = executor or cf.ProcessPoolExecutor(max_workers=max_workers, mp_context=mp.get_context("spawn"),
                                                  initializer=_quiet_interrupt)
    try:
        futures = [executor.submit(run_job, j) for j in jobs]
        results = []
        base = sum(j.kind == JobKind.BASELINE for j in jobs)
        desc = f"monte carlo: {base} baseline + {len(jobs) - base} compensated jobs"
        for fut in tqdm(cf.as_completed(futures), total=len(futures), desc=desc,
                        disable=None if progress else True):       # None: only on a terminal
            results.append(fut.result())
    finally:
        if own:
            executor.shutdown()
    return sorted(results, key=lambda r: (r["scenario"], r["kind"], r["state"], r["seed"]))


def violation_floors(sc) -> np.ndarray:
    """``(n_x,)``: each state's violation of its bounds that counts as none, :data:`VIOLATION_FLOOR`
    times its scale (:func:`mpc.loop.violation_scale`: its ``state_range`` where the scenario has one,
    else its bounds' width, else its bound's size; 1e-6 at least)."""
    n = sc.plant.n_x
    lo, hi = state_box(sc.settings, n)
    return np.maximum(1e-6, VIOLATION_FLOOR * violation_scale(lo, hi, n, sc.state_range))


def violation_floor(sc) -> float:
    """The smallest of the bounded states' :func:`violation_floors` (1e-6 without bounds)."""
    n = sc.plant.n_x
    lo, hi = state_box(sc.settings, n)
    bounded = np.isfinite(lo) | np.isfinite(hi)
    return float(violation_floors(sc)[bounded].min()) if bounded.any() else 1e-6


def _violations(results: list[dict], base: dict) -> dict:
    """The largest state-bound violation of the nominal loops and of the compensated ones, and how many
    compensated loops left the bounds by more than the nominal loop from their start (empty without bounds)."""
    comp = [r for r in results if r["kind"] == JobKind.COMPENSATED and r.get("compensated_violation") is not None]
    if not comp:
        return {}
    more = sum(farther_out(*_against(r, base.get(r["state"], {}), "nominal"))
               for r in comp)                                         # a diverged nominal loop: no yardstick
    nom_top, nom_state = _worst(base.values(), "nominal", base)
    comp_top, comp_state = _worst(comp, "compensated", base)
    return {"nominal_violation_max": nom_top, "nominal_violation_state": nom_state,
            "compensated_violation_max": comp_top, "compensated_violation_state": comp_state,
            "violating_more_than_nominal": int(more)}


def _against(run: dict, base: dict, name: str) -> tuple:
    """``(a, b, floor)`` for :func:`~mpc.metrics.farther_out`: the compensated ``run``'s violations against the
    ``name`` loop's of the same start (``base``), one per state where both have them."""
    a, b = run.get("compensated_violation_by_state"), base.get(f"{name}_violation_by_state")
    if a is not None and b is not None and base.get("violation_floors") is not None:
        return a, b, base["violation_floors"]
    return run.get("compensated_violation"), base.get(f"{name}_violation"), base.get("violation_floor", 1e-6)


def bounds_bought(compensated, oracle, floor) -> bool:
    """Whether a compensated loop left the state bounds farther than the oracle (:func:`~mpc.metrics.farther_out`:
    one violation per state each, with each state's floor, or the largest ones and one floor): a
    cost below the oracle's is then bought by leaving the soft bounds, which the cost does not count."""
    return farther_out(compensated, oracle, floor)


def _worst(results, name: str, base: dict) -> tuple[float | None, int | None]:
    """The largest violation for its bounds' scale over the loops of ``results`` (``{name}_violation``,
    each loop's in the units of its state), and its state; ``(None, None)`` without bounds. The loops
    are compared by their violation over that state's floor (:func:`violation_floors`, from the
    baseline record of their start in ``base``) where it is known."""
    rows = [r for r in results if r.get(f"{name}_violation") is not None]
    if not rows:
        return None, None

    def scaled(r):
        i, floors = r.get(f"{name}_violation_state"), base.get(r["state"], {}).get("violation_floors")
        return r[f"{name}_violation"] / floors[i] if i is not None and floors is not None else r[f"{name}_violation"]
    worst = max(rows, key=scaled)
    return worst[f"{name}_violation"], worst.get(f"{name}_violation_state")


def summarise(results: list[dict]) -> dict:
    """The ``test`` object of ``metrics.json``: per state and overall recovered fractions
    (loops that diverged are counted in ``diverged`` and left out of the means) and, where the
    MPC has state bounds, the largest violations of them (:func:`mpc.loop.bound_violation`).

    Per state: each seed's compensated cost (``None`` where it diverged) beside the means, and the
    compensated loops' mean cost over the nominal loop's (``compensated_over_nominal``; below 1: the
    learned model helped there, whatever the oracle did).
    A start has a yardstick where the oracle beats the nominal controller by more than
    :data:`~mpc.metrics.MIN_RELATIVE_GAP` (:func:`~mpc.metrics.missing_yardstick`). Elsewhere its
    fractions are kept per state but left out of the overall mean, spread and minimum (one start
    with a 0.5 % gap would otherwise swing them by whole units), and ``None`` where the oracle lost
    (its negative gap flips their sign: a loop worse than the nominal one would show a gain), and named in ``no_yardstick``
    with the compensated loops' mean cost over the nominal one's there (``no_yardstick_cost_ratio``);
    ``worse_than_nominal`` counts by the costs on every start. ``above_oracle_outside_bounds`` names the starts
    with a yardstick where a compensated loop recovered more than 1 and left the state bounds
    farther than the oracle (:func:`bounds_bought`, each by its largest violation in the units of
    the state it was in); ``far_above_oracle`` the other starts with a yardstick whose mean fraction is
    above :data:`~mpc.metrics.FAR_ABOVE_ORACLE` (the oracle far from the best controller there).
    ``recovered_fraction_pooled`` is the
    share of the summed gap closed over those starts, ``sum (J_nom - J_comp) / sum (J_nom - J_oracle)``
    (each start weighed by its gap, so that a start near rest, whose gap is a few hundredths,
    cannot swing it as it swings the mean)."""
    base = {r["state"]: r for r in results if r["kind"] == JobKind.BASELINE}
    per_state, all_rf, diverged, worse, comp_diverged = [], [], 0, 0, 0
    unmeasured, ratios, above, far = {}, [], [], []                      # start -> why it has no yardstick
    closed = gap = 0.0                                                   # summed over the starts with one
    for i in sorted(base):
        runs = sorted((r for r in results if r["kind"] == JobKind.COMPENSATED and r["state"] == i),
                      key=lambda r: r["seed"])
        comp = [r["compensated"] for r in runs]
        comp_diverged += sum(c is None for c in comp)
        diverged += sum(c is None for c in comp) + (base[i]["nominal"] is None) + (base[i]["oracle"] is None)
        inf = lambda v: np.inf if v is None else v
        rf = rf_all = [recovered_fraction(inf(base[i]["nominal"]), inf(c), inf(base[i]["oracle"])) for c in comp]
        why = missing_yardstick(base[i]["nominal"], base[i]["oracle"])
        rf = [v for v in rf if v is not None] if why != "lost" else []     # a lost oracle flips its sign
        ok = [c for c in comp if c is not None]
        if base[i]["nominal"] is not None:                                # by the costs: a fraction's sign
            worse += sum(costs_more(c, base[i]["nominal"]) for c in ok)
        if why is None:
            all_rf += rf
            closed += sum(base[i]["nominal"] - c for c in ok)
            gap += len(ok) * (base[i]["nominal"] - base[i]["oracle"])
        elif why != "missing":
            unmeasured[i] = why
            ratios += [c / base[i]["nominal"] for c in ok if base[i]["nominal"] > 0]   # none at a cost of 0
        if why is None and any(v is not None and v > 1.0 and bounds_bought(*_against(r, base[i], "oracle"))
                               for v, r in zip(rf_all, runs)):          # a loop above 1 by leaving the bounds
            above.append(i)
        elif why is None and rf and np.mean(rf) > FAR_ABOVE_ORACLE:      # ... or an oracle far from the best
            far.append(i)
        per_state.append({"x0": base[i]["x0"], "nominal_cost": base[i]["nominal"], "oracle_cost": base[i]["oracle"],
                          "yardstick": why is None,
                          "nominal_violation": base[i].get("nominal_violation"),
                          "oracle_violation": base[i].get("oracle_violation"),
                          "compensated_violation_max": _worst(runs, "compensated", base)[0],
                          "seeds": [r["seed"] for r in runs], "compensated_costs": comp,
                          "compensated_cost_mean": float(np.mean(ok)) if ok else None,
                          "compensated_cost_std": float(np.std(ok)) if ok else None,
                          "compensated_over_nominal": float(np.mean(ok)) / base[i]["nominal"]
                          if ok and base[i]["nominal"] is not None and base[i]["nominal"] > 0 else None,
                          "recovered_fraction_mean": float(np.mean(rf)) if rf else None,
                          "recovered_fraction_std": float(np.std(rf)) if rf else None})
    named = lambda idx: "[" + ", ".join("x0" if i == PROTOCOL_STATE else str(i) for i in idx) + "]"   # x0: the protocol's
    lost = [i for i, why in unmeasured.items() if why == "lost"]
    close = [i for i, why in unmeasured.items() if why == "close"]
    if unmeasured:
        reasons = [f"the oracle (MPC on the true plant) costs more than the nominal controller on {named(lost)}: "
                   f"from there {ORACLE_LOST}; check it with evaluate.py --gap and the oracle's loops"] * \
            bool(lost) + [f"the nominal controller is within {100 * MIN_RELATIVE_GAP:g} % of the oracle on {named(close)}"] * \
            bool(close)
        there = f"; there the compensated controller cost {np.mean(ratios):.3f} times the nominal one" if ratios else ""
        warnings.warn(f"test states {named(unmeasured)} have no yardstick ({'; '.join(reasons)}), so their recovered fractions "
                      f"are left out of the mean and minimum{there}", ResultWarning, stacklevel=2)
    mean = lambda key: float(np.mean([s[key] for s in per_state if s[key] is not None]))
    return {"states": per_state, **_violations(results, base), "seeds": len([r for r in results if r["kind"] == JobKind.COMPENSATED]) // max(1, len(base)),
            "diverged": diverged, "compensated_diverged": comp_diverged,
            "recovered_fraction_mean": float(np.mean(all_rf)) if all_rf else None,
            "recovered_fraction_std": float(np.std(all_rf)) if all_rf else None,
            "recovered_fraction_min": float(np.min(all_rf)) if all_rf else None,
            "recovered_fraction_pooled": closed / gap if gap > 0 else None,
            "worse_than_nominal": worse, "no_yardstick": list(unmeasured), "above_oracle_outside_bounds": above,
            "far_above_oracle": far,
            "no_yardstick_cost_ratio": float(np.mean(ratios)) if ratios else None,
            "ridges": sorted({r["ridge"] for r in results if r["kind"] == JobKind.COMPENSATED and "ridge" in r}),
            "nominal_cost_mean": mean("nominal_cost"), "compensated_cost_mean": mean("compensated_cost_mean"),
            "oracle_cost_mean": mean("oracle_cost")}
