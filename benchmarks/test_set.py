"""Recovered fraction on each scenario's unseen test states, over seeds, in parallel processes.

    python benchmarks/test_set.py --scenarios physical deadzone pendulum two_mass --seeds 0 1 2 3 4

Training uses the scenario's training starts (``train_states='all'``); the
QP goes through the OSQP backend (the same QP as CVXPY's, faster).
"""
from __future__ import annotations

import argparse
import json
import sys

from mpc.experiment import ExperimentConfig
from mpc.experiment.cli import run_main
from mpc.experiment.config import overrides_from_strings
from mpc.experiment.montecarlo import jobs_for_test_set, run_jobs, summarise
from mpc.experiment.pipeline import scenario_for
from mpc.threads import limited_threads


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenarios", nargs="+", default=["physical", "deadzone", "pendulum", "two_mass"])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--measurement-noise", type=float, default=None, help="fraction of each state's range")
    p.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="further ExperimentConfig fields, e.g. ridge_select=cv reservoir_size=500")
    p.add_argument("--json", default=None)
    ns = p.parse_args(argv)
    extra = overrides_from_strings(ns.set)
    jobs, table = [], {}
    for name in ns.scenarios:
        cfg = ExperimentConfig(scenario=name).replace(train_states="all",
                                                      measurement_noise=ns.measurement_noise, **{"backend": "osqp", **extra})
        scenario_for(cfg)                                                    # a bad setting: refused before any run
        jobs += jobs_for_test_set(cfg, ns.seeds)
    with limited_threads(1):
        results = run_jobs(jobs, max_workers=ns.workers)
    w = max([10] + [len(n) + 1 for n in ns.scenarios])                 # a user's module:function is long
    print(f"{'scenario':<{w}} {'states':>6} {'seeds':>5} {'nominal':>9} {'compens.':>9} {'oracle':>9} "
          f"{'recovered mean':>15} {'std':>6}")
    for name in ns.scenarios:
        t = summarise([r for r in results if r["scenario"] == name])
        table[name] = t
        print(f"{name:<{w}} {len(t['states']):>6} {t['seeds']:>5} {t['nominal_cost_mean']:>9.2f} "
              f"{t['compensated_cost_mean']:>9.2f} {t['oracle_cost_mean']:>9.2f} "
              f"{_num(t['recovered_fraction_mean']):>15} {_num(t['recovered_fraction_std']):>6}"
              + (f"  ({t['diverged']} loops diverged)" if t["diverged"] else "")
              + (f"  (starts {t['no_yardstick']} without a yardstick left out)" if t["no_yardstick"] else ""))
    if ns.json:
        with open(ns.json, "w") as fh:
            json.dump(table, fh, indent=2)
    return 0


def _num(v) -> str:
    return "-" if v is None else f"{v:.3f}"


if __name__ == "__main__":
    sys.exit(run_main("test_set.py", main))
