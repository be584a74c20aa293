"""A whole compensated closed loop with one thread against the libraries' default threads, on an idle
machine and beside busy processes.

    python benchmarks/loop_threads.py                          # physical, 200 units, 0 and 2 busy processes
    python benchmarks/loop_threads.py --busy 0 1 2 --reps 5 --set reservoir_size=1500

The compensated controller is built as ``evaluate.py`` builds it (phase 1, the fit, online RLS);
each rep runs ``mpc.run_closed_loop`` on the scenario's plant once with ``threads=1`` (its default)
and once with ``threads=None`` (BLAS and torch as the process found them: one thread per core),
alternated, in a process that never limited its threads itself. ``--busy B`` first starts ``B``
processes that spin on the CPU (a machine shared with other work) and stops them after. Printed:
the median wall time of a loop (s) for each setting, the median of the per-rep ratios, and the
largest relative difference of the two loops' costs (threaded BLAS sums in another order).
"""
from __future__ import annotations

import argparse
import copy
import multiprocessing as mp
import time

import numpy as np

from mpc import run_closed_loop
from mpc.experiment import ExperimentConfig
from mpc.experiment.config import overrides_from_strings
from mpc.experiment.pipeline import collect_all, fit_esn, make_compensated, scenario_for


def _spin() -> None:                                                       # a busy process
    while True:
        pass


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="physical")
    p.add_argument("--busy", type=int, nargs="+", default=[0, 2], help="busy processes beside the loop (default: 0 2)")
    p.add_argument("--reps", type=int, default=3, help="loops per setting and load (default: 3)")
    p.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE", help="ExperimentConfig overrides")
    ns = p.parse_args(argv)
    cfg = ExperimentConfig(scenario=ns.scenario).replace(**overrides_from_strings(ns.set))
    sc = scenario_for(cfg)
    trajs, Zs, Ys = collect_all(cfg, sc)
    fitted = fit_esn(cfg, sc, Zs, Ys, trajs=trajs)

    def loop(threads) -> tuple[float, float]:
        ctrl = make_compensated(fitted.config, sc, copy.deepcopy(fitted.net), fitted.stats, Ys)
        t0 = time.perf_counter()
        tr = run_closed_loop(sc.plant, ctrl, sc.x0, sc.steps, threads=threads)
        return time.perf_counter() - t0, tr.cost

    loop(1), loop(None)                                                    # compile and load the kernels
    print(f"{ns.scenario}, {sc.steps} steps, {fitted.net.n_features - 1 - fitted.net.input_size} units: "
          f"wall time of a closed loop (s), median of {ns.reps}")
    print(f"{'busy':>4} {'threads=1':>10} {'default':>10} {'default / 1':>12} {'cost diff':>10}")
    for busy in ns.busy:
        spinners = [mp.Process(target=_spin, daemon=True) for _ in range(busy)]
        for s in spinners:
            s.start()
        try:
            time.sleep(0.5 if busy else 0.0)
            one, default, diff = [], [], 0.0
            for _ in range(ns.reps):
                (a, ca), (b, cb) = loop(1), loop(None)
                one.append(a)
                default.append(b)
                diff = max(diff, abs(ca - cb) / abs(ca))
        finally:
            for s in spinners:
                s.terminate()
            for s in spinners:
                s.join()
        ratio = np.median(np.asarray(default) / np.asarray(one))
        print(f"{busy:>4} {np.median(one):>10.3f} {np.median(default):>10.3f} {ratio:>11.2f}x {diff:>10.1e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
