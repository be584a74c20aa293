"""Learning over episodes: closed-loop cost over the training starts per episode.

    python benchmarks/episodes.py --scenarios physical deadzone pendulum two_mass --episodes 3

Episode 0 is nominal MPC (phase 1); each later episode refits the readout on
all data so far, runs the compensated controller from every training start
and adds its transitions (:func:`mpc.experiment.pipeline.learn_over_episodes`).
"""
from __future__ import annotations

import argparse
import json

from mpc.experiment import ExperimentConfig
from mpc.experiment.config import overrides_from_strings
from mpc.experiment.pipeline import learn_over_episodes, scenario_for
from mpc.threads import limited_threads


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenarios", nargs="+", default=["physical", "deadzone", "pendulum", "two_mass"])
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--measurement-noise", type=float, default=None)
    p.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="further ExperimentConfig fields, e.g. ridge_select=cv")
    p.add_argument("--json", default=None)
    ns = p.parse_args()
    extra = overrides_from_strings(ns.set)
    out = {}
    print(f"{'scenario':<10} " + " ".join(f"{'ep ' + str(e):>10}" for e in range(ns.episodes + 1))
          + "   ep3 <= ep1")
    for name in ns.scenarios:
        cfg = ExperimentConfig(scenario=name).replace(train_states="all", seed=ns.seed,
                                                      measurement_noise=ns.measurement_noise, **{"backend": "osqp", **extra})
        with limited_threads(1):
            records = learn_over_episodes(cfg, scenario_for(cfg), ns.episodes).records
        out[name] = records
        costs = [r["cost"] for r in records]
        ok = costs[min(3, ns.episodes)] <= costs[1]
        print(f"{name:<10} " + " ".join(f"{c:>10.2f}" for c in costs) + f"   {ok}", flush=True)
    if ns.json:
        with open(ns.json, "w") as fh:
            json.dump(out, fh, indent=2)


if __name__ == "__main__":
    main()
