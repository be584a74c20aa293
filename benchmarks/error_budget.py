"""Where the compensated controller's gap to the oracle goes, by cause, each piece swapped for its exact version.

    python benchmarks/error_budget.py                                  # every scenario, seeds 0-2
    python benchmarks/error_budget.py --scenarios paper --seeds 0 1 2 3 4 --set reservoir_size=1500

For each scenario and seed (the paper's protocol: one training run from ``x0``, the ESN of
the given settings), closed loops from ``x0`` of:

- ``nominal`` and ``oracle`` (MPC on the true plant, SQP to convergence);
- the compensated controller with each combination of **linearisation** (``stage``: each
  stage's Jacobian holds the reservoir state fixed; ``memory``: exact sensitivities of the
  rollout through the reservoir's memory, :class:`mpc.models.MemoryJacobians`) and
  **iteration** (``rti``: one QP a step; ``sqp``: SQP to convergence on the compensated model),
  and ``memory/config`` (exact sensitivities, the configured iteration), all from copies of the
  same fitted ESN, learning online as configured;
- ``oracle_long``: the oracle with a horizon ``--long-factor`` times longer.

The gap ``J(config) - J(oracle)`` of the configured controller splits along the chain
configured -> exact linearisation -> exact iteration (the compensated model planned exactly)
-> the true model (the oracle): **linearisation**, **iteration** and **model** error, in cost
units and as fractions of the nominal controller's gap. **Finite horizon**:
``J(oracle) - J(oracle_long)``, what even the oracle leaves (it makes recovered fractions
above 1 possible). Model error is also reported as prediction errors along the configured
controller's own closed loop: one-step and N-step (open loop under the applied inputs, from
the model's state at each step), RMS over steps, horizon and states, the compensated model
against the nominal one.
"""
from __future__ import annotations

import argparse
import concurrent.futures as cf
import copy
import json
import logging
import multiprocessing as mp
import time
import warnings

import numpy as np
import torch

from mpc import run_closed_loop
from mpc.experiment import ExperimentConfig
from mpc.experiment.config import overrides_from_strings
from mpc.experiment.pipeline import collect_all, fit_esn, make_baselines, make_compensated, scenario_for
from mpc.models import JACOBIANS
from mpc.threads import limited_threads

VARIANTS = {"stage/rti": ("analytic", 1), "memory/rti": ("memory", 1), "stage/sqp": ("analytic", None),
            "memory/sqp": ("memory", None)}


def _recording(ctrl):
    """Wrap the controller's step so that the model's live state and readout are kept before each step."""
    snaps, step = [], ctrl._step

    def recorded(x):
        m = ctrl.model
        snaps.append((m.state.clone(), m.esn.w_out.clone()))
        return step(x)

    ctrl._step = recorded
    return snaps


def prediction_errors(model, nominal, traj, snaps, N: int) -> dict:
    """One-step and N-step open-loop RMS prediction errors of the compensated and the nominal
    model along ``traj``, from the compensated model's state at each step."""
    X = torch.as_tensor(traj.measured)
    U = torch.as_tensor(traj.u)
    T = U.shape[0]
    probe = copy.copy(model)
    probe.esn = copy.deepcopy(model.esn)
    err = {"comp1": [], "compN": [], "nom1": [], "nomN": []}
    with torch.no_grad():
        for k in range(T):
            n = min(N, T - k)
            probe.state, _ = snaps[k]
            probe.esn.w_out.copy_(snaps[k][1])
            Xc, _ = probe.rollout(X[k], U[k:k + n])
            Xn, _ = nominal.rollout(X[k], U[k:k + n])
            ref = X[k + 1:k + 1 + n]
            err["comp1"].append(((Xc[1] - ref[0]) ** 2).mean().item())
            err["nom1"].append(((Xn[1] - ref[0]) ** 2).mean().item())
            err["compN"].extend(((Xc[1:] - ref) ** 2).mean(1).tolist())
            err["nomN"].extend(((Xn[1:] - ref) ** 2).mean(1).tolist())
    return {k: float(np.sqrt(np.mean(v))) for k, v in err.items()}


def budget_job(args) -> dict:
    scenario, seed, extra, long_factor, sqp_iters, threads = args
    logging.getLogger("mpc").setLevel(logging.ERROR)
    warnings.simplefilter("ignore")
    with limited_threads(threads):
        cfg = ExperimentConfig(scenario=scenario).replace(seed=seed, **extra)
        sc = scenario_for(cfg)
        trajs, Zs, Ys = collect_all(cfg, sc)
        fitted = fit_esn(cfg, sc, Zs, Ys, trajs=trajs)
        esn, stats, cfg = fitted.net, fitted.stats, fitted.config
        b = make_baselines(cfg, sc)
        out = {"scenario": scenario, "seed": seed, "ridge": esn.ridge, "costs": {}, "step_ms": {}}
        for name in ("nominal", "oracle"):
            tr = run_closed_loop(sc.plant, getattr(b, name), sc.x0, sc.steps)
            out["costs"][name], out["step_ms"][name] = tr.cost, float(np.median(tr.step_ms))
        long = cfg.replace(horizon=long_factor * sc.settings.horizon)
        tr = run_closed_loop(sc.plant, make_baselines(long, scenario_for(long)).oracle, sc.x0, sc.steps)
        out["costs"]["oracle_long"] = tr.cost
        runs = {"config": cfg, "memory/config": cfg.replace(jacobians="memory")}   # the configured iteration
        for name, (jac, iters) in VARIANTS.items():
            runs[name] = cfg.replace(jacobians=jac, sqp_iters=iters or sqp_iters)
        for name, c in runs.items():
            ctrl = make_compensated(c, sc, copy.deepcopy(esn), stats, Ys)
            if name.endswith("/sqp"):                                         # to convergence
                ctrl.sqp_tol, ctrl.sqp_rel_tol = cfg.control.oracle_sqp_tol, 0.0
            snaps = _recording(ctrl) if name == "config" else None
            t0 = time.perf_counter()
            tr = run_closed_loop(sc.plant, ctrl, sc.x0, sc.steps)
            out["costs"][name] = tr.cost
            out["step_ms"][name] = float(np.median(tr.step_ms))
            if name == "config":
                out["wall_s"] = time.perf_counter() - t0
                out["prediction"] = prediction_errors(ctrl.model, sc.nominal, tr, snaps, sc.settings.horizon)
        return out


def split(costs: dict) -> dict:
    """The configured controller's gap split by cause (cost units), along the chain configured ->
    exact linearisation (the configured iteration) -> SQP to convergence -> the true model."""
    J = costs
    return {"linearisation": J["config"] - J["memory/config"],
            "iteration": J["memory/config"] - J["memory/sqp"],
            "model": J["memory/sqp"] - J["oracle"],
            "finite_horizon": J["oracle"] - J["oracle_long"]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenarios", nargs="+", default=["physical", "paper", "deadzone", "pendulum", "two_mass"])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE", help="settings of the configured controller")
    p.add_argument("--long-factor", type=int, default=3, help="horizon of oracle_long, in multiples of N")
    p.add_argument("--sqp-iters", type=int, default=30, help="most SQP iterations of the 'sqp' variants")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--json", default=None)
    ns = p.parse_args()
    extra = overrides_from_strings(ns.set)
    cfg = ExperimentConfig().replace(**extra)
    c = cfg.control
    config_is = ("memory" if JACOBIANS[c.jacobians].memory else "stage") + (
        "/rti" if c.sqp_iters == 1 else f"/up to {c.sqp_iters} iterations (tol {c.sqp_tol}, rel. tol {c.sqp_rel_tol})")
    jobs = [(s, seed, extra, ns.long_factor, ns.sqp_iters, 1) for s in ns.scenarios for seed in ns.seeds]
    with cf.ProcessPoolExecutor(max_workers=ns.workers, mp_context=mp.get_context("spawn")) as ex:
        results = list(ex.map(budget_job, jobs))
    print(f"configured controller: {extra or 'defaults'} ({config_is}); seeds {ns.seeds}; "
          "gap shares are of the nominal controller's gap J_nom - J_oracle")
    head = (f"{'scenario':<10} {'J_nom':>9} {'J_orc':>9} {'J_cfg':>9} {'rf cfg':>7} {'rf mem/rti':>10} "
            f"{'rf mem/sqp':>10} {'lin':>7} {'iter':>7} {'model':>7} {'horiz.':>7} {'pred1 c/n':>13} "
            f"{'predN c/n':>13}")
    print(head)
    table = {}
    for s in ns.scenarios:
        rows = [r for r in results if r["scenario"] == s]
        mean = lambda f: float(np.mean([f(r) for r in rows]))
        gap = lambda r: r["costs"]["nominal"] - r["costs"]["oracle"]
        rf = lambda name: mean(lambda r: (r["costs"]["nominal"] - r["costs"][name]) / gap(r))
        parts = {k: mean(lambda r, k=k: split(r["costs"])[k] / gap(r)) for k in
                 ("linearisation", "iteration", "model", "finite_horizon")}
        pred = {k: mean(lambda r, k=k: r["prediction"][k]) for k in ("comp1", "nom1", "compN", "nomN")}
        table[s] = {"runs": rows, "recovered": {n: rf(n) for n in ("config", *VARIANTS)}, "shares": parts,
                    "prediction": pred}
        print(f"{s:<10} {mean(lambda r: r['costs']['nominal']):>9.2f} {mean(lambda r: r['costs']['oracle']):>9.2f} "
              f"{mean(lambda r: r['costs']['config']):>9.2f} {rf('config'):>7.3f} {rf('memory/rti'):>10.3f} "
              f"{rf('memory/sqp'):>10.3f} {parts['linearisation']:>7.3f} {parts['iteration']:>7.3f} "
              f"{parts['model']:>7.3f} {parts['finite_horizon']:>7.3f} "
              f"{pred['comp1']:>6.3f}/{pred['nom1']:<6.3f} {pred['compN']:>6.3f}/{pred['nomN']:<6.3f}", flush=True)
    print("recovered fraction of each variant (mean over seeds):")
    for s in ns.scenarios:
        print(f"  {s:<10} " + "  ".join(f"{n} {table[s]['recovered'][n]:.3f}" for n in ("config", *VARIANTS))
              + "  step ms " + " ".join(f"{n} {np.mean([r['step_ms'][n] for r in table[s]['runs']]):.1f}"
                                        for n in ("config", *VARIANTS)))
    if ns.json:
        with open(ns.json, "w") as fh:
            json.dump(table, fh, indent=2)


if __name__ == "__main__":
    main()
