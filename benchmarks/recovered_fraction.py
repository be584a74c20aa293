"""Recovered fraction over seeds, for the default settings and the paper's hyperparameters.

    python benchmarks/recovered_fraction.py                         # physical, seeds 0-4
    python benchmarks/recovered_fraction.py --scenario paper --seeds 0 1 2 3 4
    python benchmarks/recovered_fraction.py --configs default paper-horizon --set jacobians=memory

The nominal and oracle closed loops do not depend on the ESN seed, so they
run once per scenario; phase 1, the fit and the compensated loop run per
seed exactly as ``train.py`` + ``evaluate.py`` do (same library calls).
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
from tqdm import tqdm

from mpc import run_closed_loop
from mpc.experiment import ExperimentConfig
from mpc.experiment.cli import run_main
from mpc.experiment.config import overrides_from_strings
from mpc.experiment.pipeline import (
    collect_all,
    fit_esn,
    make_baselines,
    make_compensated,
    recovered_fraction,
    scenario_for,
)
from mpc.threads import limited_threads

#: The paper's ESN: 1500 units, degree 3, spectral radius 1, leak rate 0.4, input scaling 1.
PAPER_ESN = {"reservoir_size": 1500, "degree": 3, "spectral_radius": 1.0, "leak_rate": 0.4, "input_scaling": 1.0}
CONFIGS = {
    "default": {},                                          # the library's defaults
    "default-offline": {"online": False},                   # no RLS in the closed loop
    "default-memory": {"jacobians": "memory"},              # exact sensitivities through the reservoir's memory
    "default-zero-start": {"start": "zero", "washout": 10},  # the paper's reservoir start, with its washout
    "linear": {"residual": "linear"},                       # memoryless readout on [1; z~]
    "mlp": {"residual": "mlp"},                             # a small MLP fitted with torch.optim
    # the paper's protocol as printed: ridge 1e-4, zero start, washout 10, single shooting
    "paper": {**PAPER_ESN, "ridge": 1e-4, "ridge_select": "fixed", "start": "zero", "washout": 10,
              "shooting": "single", "prepare_ahead": False},
    # the paper's reservoir, warm-started, ridge by the horizon-long criterion, the default controller
    "paper-horizon": {**PAPER_ESN, "ridge_select": "horizon"},
    "paper-horizon-memory": {**PAPER_ESN, "ridge_select": "horizon", "jacobians": "memory"},
}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="physical")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--configs", nargs="+", default=["default", "paper"], choices=sorted(CONFIGS))
    p.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="config overrides on top of each --configs entry, e.g. shooting=multiple")
    p.add_argument("--json", default=None, help="write the results here")
    ns = p.parse_args(argv)
    extra = overrides_from_strings(ns.set)
    base = ExperimentConfig(scenario=ns.scenario)
    for name in ns.configs:                                                 # a bad setting: refused before any run
        scenario_for(base.replace(**{**CONFIGS[name], **extra}))
    with limited_threads(1):
        run(ns, extra)
    return 0


def run(ns, extra) -> None:
    base = ExperimentConfig(scenario=ns.scenario)
    sc = scenario_for(base)
    b = make_baselines(base, sc)
    t0 = time.perf_counter()
    J_nom = run_closed_loop(sc.plant, b.nominal, sc.x0, sc.steps).cost
    J_orc = run_closed_loop(sc.plant, b.oracle, sc.x0, sc.steps).cost
    print(f"scenario {ns.scenario}: nominal {J_nom:.2f}, oracle {J_orc:.2f} "
          f"(nominal/oracle = {J_nom / J_orc:.4f}; {time.perf_counter() - t0:.1f} s)")
    results = {"scenario": ns.scenario, "nominal": J_nom, "oracle": J_orc, "configs": {}}
    for name in ns.configs:
        rows, overrides = [], {**CONFIGS[name], **extra}
        for seed in tqdm(ns.seeds, desc=name, leave=False, disable=None):
            cfg = base.replace(seed=seed, **overrides)
            sc = scenario_for(cfg)
            trajs, Zs, Ys = collect_all(cfg, sc)
            fitted = fit_esn(cfg, sc, Zs, Ys, trajs=trajs)
            esn, stats, cfg = fitted.net, fitted.stats, fitted.config
            tr = run_closed_loop(sc.plant, make_compensated(cfg, sc, esn, stats, Ys), sc.x0, sc.steps)
            rows.append({"seed": seed, "cost": tr.cost, "ridge": esn.ridge, "recovered_fraction": recovered_fraction(J_nom, tr.cost, J_orc),
                         "step_ms_median": float(np.median(tr.step_ms))})
        rf = np.array([r["recovered_fraction"] for r in rows])
        results["configs"][name] = {"overrides": overrides, "runs": rows, "mean": float(rf.mean()),
                                    "min": float(rf.min()), "std": float(rf.std())}
        print(f"{name:<16} recovered fraction per seed {np.round(rf, 3).tolist()}  mean {rf.mean():.3f}  "
              f"min {rf.min():.3f}  compensated cost mean {np.mean([r['cost'] for r in rows]):.2f}  "
              f"ridges {sorted({r['ridge'] for r in rows})}")
    if ns.json:
        with open(ns.json, "w") as fh:
            json.dump(results, fh, indent=2)


if __name__ == "__main__":
    sys.exit(run_main("recovered_fraction.py", main))
