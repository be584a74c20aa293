"""Is the compensated controller ever worse than the nominal one? Every scenario's protocol runs and
unseen starts, with their minimum, in parallel processes.

    python benchmarks/never_worse.py                                   # every registered scenario, seeds 0-4
    python benchmarks/never_worse.py --scenarios cstr --seeds 0 1 --set trust=off

Per scenario: the paper's protocol (phase 1 from ``x0`` alone, the compensated loop from ``x0``)
and, where the scenario has test starts, the unseen starts (phase 1 from its training starts,
the compensated loop from each test start); the recovered fraction's mean and minimum over
seeds (and starts); ``worse``, the compensated loops that cost more than the nominal loop from
the same start (by the costs, on every start, with or without a yardstick); ``more viol.``, the compensated loops whose true state, after the start, left
the MPC's state bounds by more than the nominal loop's from the same start (by 10 % of it and 1 % of the
bounded states' scale; ``-``:
no bounds); the compensated loop's QP solves per step and step time (medians over the runs: what
further SQP iterations cost, ``--set sqp_iters=3 sqp_tol=0.001``); ``mostly off``, the compensated
loops whose trust weights were all under 0.1 (the residual off) on more than half of the steps. The last line is the
minimum over every run, and the count of loops worse than the nominal controller. Uses each scenario's QP backend (DAQP for the built-in ones;
``--set backend=osqp`` for another).
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from mpc.experiment import ExperimentConfig
from mpc.experiment.cli import run_main
from mpc.experiment.config import OneLineParser, overrides_from_strings
from mpc.experiment.montecarlo import PROTOCOL_STATE, jobs_for_test_set, run_jobs, summarise
from mpc.experiment.pipeline import scenario_for
from mpc.experiment.scenarios import get_scenario, scenario_names
from mpc.threads import limited_threads


def main(argv=None) -> int:
    p = OneLineParser(prog="never_worse.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenarios", nargs="+", default=None, help="default: every registered scenario")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4],
                   help="ESN seeds (and noise draws) of every run (default: 0 1 2 3 4)")
    p.add_argument("--workers", type=int, default=2, help="processes running the loops (default: 2)")
    p.add_argument("--no-unseen", action="store_true", help="the protocol runs only")
    p.add_argument("--measurement-noise", type=float, default=None,
                   help="sensor noise std, a fraction of each state's range (0.01 for one percent)")
    p.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE", help="ExperimentConfig overrides")
    p.add_argument("--json", default=None, help="write the table here")
    ns = p.parse_args(argv)
    extra = overrides_from_strings(ns.set)
    names = ns.scenarios or scenario_names()
    jobs, groups = [], []
    for name in names:
        base = ExperimentConfig(scenario=name).replace(**{"measurement_noise": ns.measurement_noise, **extra})
        scenario_for(base)                                                   # a bad setting: refused before any run
        jobs += jobs_for_test_set(base.replace(train_states="x0"), ns.seeds, states=[PROTOCOL_STATE])
        groups.append((name, "protocol"))
        if get_scenario(name).test_x0 and not ns.no_unseen:
            jobs += jobs_for_test_set(base.replace(train_states="all"), ns.seeds)
            groups.append((name, "unseen"))
    with limited_threads(1):
        results = run_jobs(jobs, max_workers=ns.workers)
    table, worst = {}, []
    w = max([12] + [len(n) + 1 for n in names])                          # a user's module:function is long
    print(f"{'scenario':<{w}} {'runs':<9} {'n':>3} {'nominal':>9} {'compens.':>9} {'oracle':>9} {'mean':>7} {'min':>7} "
          f"{'worse':>5} {'mostly off':>10} {'more viol.':>10} {'QPs/step':>8} {'step ms':>7}")
    worse = total = 0
    for name, kind in groups:
        rows = [r for r in results if r["scenario"] == name and (r["state"] == PROTOCOL_STATE) == (kind == "protocol")]
        t = summarise(rows)
        comp = [r for r in rows if r["kind"] == "compensated"]
        off = [r.get("trust_off_fraction") for r in comp]
        t["mostly_off"] = int(sum(1 for f in off if f is not None and f > 0.5))
        for key in ("step_ms", "qp_per_step"):                           # medians over the runs
            vals = [r[key] for r in comp if r.get(key) is not None]
            t[key] = float(np.median(vals)) if vals else None
        table[f"{name}/{kind}"] = t
        n = t["seeds"] * len(t["states"])
        worse, total = worse + t["worse_than_nominal"], total + n
        if t["diverged"] or t["recovered_fraction_min"] is not None:
            worst.append(t["recovered_fraction_min"] if t["diverged"] == 0 else -np.inf)
        print(f"{name:<{w}} {kind:<9} {n:>3} {t['nominal_cost_mean']:>9.2f} {t['compensated_cost_mean']:>9.2f} "
              f"{t['oracle_cost_mean']:>9.2f} {_num(t['recovered_fraction_mean'], 3):>7} {_num(t['recovered_fraction_min'], 3):>7} "
              f"{t['worse_than_nominal']:>5} {t['mostly_off']:>10} {t.get('violating_more_than_nominal', '-'):>10} "
              f"{_num(t['qp_per_step'], 2):>8} {_num(t['step_ms'], 2):>7}"
              + (f"  ({t['diverged']} loops diverged)" if t["diverged"] else "")
              + (f"  (starts {['x0' if i == -1 else i for i in t['no_yardstick']]} without a yardstick left out: compensated "
                 f"{t['no_yardstick_cost_ratio']:.3f} x nominal there)" if t.get("no_yardstick_cost_ratio") is not None
                 else ""))
    print(f"minimum over every run: {_num(min(worst) if worst else None, 3)}; {worse} of {total} compensated loops cost "
          "more than the nominal controller from the same start")
    if ns.json:
        with open(ns.json, "w") as fh:
            json.dump({"settings": extra, "seeds": ns.seeds, "table": table}, fh, indent=2)
    return 0


def _num(v, digits: int) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


if __name__ == "__main__":
    sys.exit(run_main("never_worse.py", main))
