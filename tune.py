"""Hyperparameter search (Optuna, TPE sampler with pruning) over the ESN's settings on one scenario.

    python tune.py --scenario physical --trials 50                       # closed-loop objective
    python tune.py --scenario two_mass --trials 40 --objective offline --train-states all
    python tune.py --scenario physical --trials 20 --storage postgresql://host/db   # several machines

Searched: reservoir size, degree, leak rate, spectral radius, input scaling, ridge and the
reservoir start, on top of the settings given as flags (as for train.py). Objectives:
``closed_loop`` (default), the part of the nominal controller's gap to the oracle that the
compensated controller leaves, over the training starts -- SIMULATION ONLY: each trial runs
closed loops on the plant and the oracle needs the true plant, so on a real plant every trial
would be an experiment; ``offline``, the held-out N-step open-loop prediction error of the
compensated model along the recorded phase-1 inputs, which needs only the logged data.
Each trial scores the settings over --seeds (fresh reservoir draws). The study is kept in
--storage (a SQLite file by default): run the same command in several processes or on several
machines sharing a database and they work on one study. The best settings go to --out, which
``python train.py --config FILE`` reads; each trial is one TensorBoard run (with its settings
as HParams) under the output folder.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mpc.errors import ConfigError, EsnMpcError
from mpc.experiment.cli import add_threads_arg, cli_config_error, run_main
from mpc.experiment.config import OneLineParser, add_config_args, int_arg, parse_config
from mpc.experiment.pipeline import scenario_for
from mpc.experiment.runs import make_dir
from mpc.experiment.tblog import RunLog, flat_hparams
from mpc.experiment.tuning import OBJECTIVES, SPACE, open_study, run_study, write_best
from mpc.threads import limited_threads

PROG = "tune.py"


def build_parser() -> OneLineParser:
    p = OneLineParser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_args(p)
    p.add_argument("--trials", type=int_arg, default=30, help="trials this process runs (default: 30)")
    p.add_argument("--objective", default="closed_loop", choices=OBJECTIVES,
                   help="closed_loop (simulation only: each trial is a set of closed-loop experiments) or offline "
                        "(held-out N-step prediction error of the recorded data) (default: closed_loop)")
    p.add_argument("--seeds", type=int_arg, nargs="+", default=[0, 1, 2], help="reservoir seeds each trial is scored on (default: 0 1 2)")
    p.add_argument("--storage", default=None,
                   help="Optuna storage URL (default: sqlite:///OUT_DIR/study.db); any URL Optuna accepts")
    p.add_argument("--study-name", default=None, help="study name (default: <scenario>-<objective>)")
    p.add_argument("--out-dir", default=None, help="folder of the study, its logs and best.json "
                                                   "(default: runs/tune-<study name>)")
    p.add_argument("--out", default=None, help="file of the best settings (default: OUT_DIR/best.json)")
    p.add_argument("--timeout", type=float, default=None, help="stop starting trials after this many seconds")
    add_threads_arg(p)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    cfg, ns = parse_config(parser, argv)
    try:
        import optuna  # noqa: F401
    except ImportError:
        sys.stderr.write(f"{PROG}: error: the search needs Optuna, which is not installed: "
                         "pip install 'esn-mpc[tune]' (or pip install optuna)\n")
        return 2
    try:
        if ns.trials < 1:
            raise ConfigError(f"trials must be an int >= 1, got {ns.trials}", field="trials")
        if not ns.seeds:
            raise ConfigError("seeds must name at least one seed", field="seeds")
        for key, allowed in (("ridge_select", ("fixed", "evidence", "evidence_rows")),
                             ("reservoir_select", ("fixed",))):
            if getattr(cfg.fitting, key) not in allowed:                # the search sets them itself (fixed)
                raise ConfigError(f"{key} must be fixed in a search, which samples the ridge and the reservoir "
                                  f"itself; got {getattr(cfg.fitting, key)}", field=key)
        searched = [k for k in cfg.changed() if k in SPACE]
        if searched:                                                       # the search would override them
            flags = ", ".join(f"--{k.replace('_', '-')}" for k in searched)
            it = "it" if len(searched) == 1 else "them"
            raise ConfigError(f"tune.py searches {it}{'' if len(searched) == 1 else f' ({flags})'} (its space: "
                              f"{', '.join(sorted(SPACE))}), so each trial would replace the value given; drop {it}",
                              field=searched[0])
        scenario_for(cfg)
        name = ns.study_name or f"{cfg.scenario.replace(':', '_')}-{ns.objective}"
        out_dir = Path(ns.out_dir or Path("runs") / f"tune-{name}")
        make_dir(out_dir, "output folder")
        storage = ns.storage or f"sqlite:///{out_dir / 'study.db'}"
        open_study(storage, name)                                           # a bad --storage, before any work
    except EsnMpcError as err:
        return cli_config_error(PROG, err)
    log = RunLog(out_dir)

    def on_trial(trial, params, value, values, pruned):
        w = log.writer(f"trial-{trial.number:04d}")
        for i in range(len(values)):
            w.add_scalar("tune/objective_mean_over_seeds", sum(values[:i + 1]) / (i + 1), i)   # after i + 1 seeds
        metrics = {"tune/objective": value, "tune/pruned": float(pruned)}
        from torch.utils.tensorboard.summary import hparams
        for summary in hparams(flat_hparams(params), metrics):
            w.file_writer.add_summary(summary)
        for k, v in metrics.items():
            w.add_scalar(k, v, 0)
        w.flush()
        state = "pruned" if pruned else "done"
        print(f"trial {trial.number:>4} {state:<6} objective {value:.4f}  " +
              " ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in params.items()), flush=True)

    with limited_threads(ns.threads):
        study = run_study(cfg, objective=ns.objective, trials=ns.trials, seeds=ns.seeds, storage=storage,
                          study_name=name, timeout=ns.timeout, on_trial=on_trial)
    log.close()
    done = [t for t in study.trials if t.value is not None and t.state.name == "COMPLETE"]
    if not done:
        sys.stderr.write(f"{PROG}: error: no trial of study {name} completed\n")
        return 1
    out = Path(ns.out or out_dir / "best.json")
    best = write_best(out, study, cfg)
    print(f"study {name} ({storage}): {len(study.trials)} trials, best {best['objective']:.4f} (trial {best['trial']})")
    print(f"best settings -> {out}: " + " ".join(f"{k}={v}" for k, v in best["config"].items() if k in SPACE))
    return 0


if __name__ == "__main__":
    sys.exit(run_main(PROG, main))
