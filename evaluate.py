"""Phase 3: nominal, compensated (online RLS) and oracle MPC in the closed loop.

    python evaluate.py                    # the latest run of train.py
    python evaluate.py --run-dir runs/physical-s0-...  --no-online
    python evaluate.py --test             # also the scenario's unseen test starts, over seeds
    python evaluate.py --gap my_module:my_plant   # nominal against oracle alone, no run needed

Writes ``metrics.json`` and ``fig4_closed_loop.png`` into the run directory and logs
each controller's closed loop to its own TensorBoard run (``<run>/tb/<controller>``),
with the run's settings and final metrics as one HParams row. A closed loop that
diverges is reported as such, and the exit code is then 1.
"""
from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from mpc.errors import ConfigError, EsnMpcError
from mpc.experiment import trained
from mpc.experiment.cli import add_threads_arg, cli_config_error, run_main
from mpc.experiment.config import ExperimentConfig, OneLineParser, TrainStates, int_arg
from mpc.experiment.montecarlo import (
    MORE_VIOLATION,
    PROTOCOL_STATE,
    VIOLATION_FLOOR,
    bounds_bought,
    jobs_for_test_set,
    run_jobs,
    summarise,
    violation_floor,
    violation_floors,
)
from mpc.experiment.pipeline import (
    CONTROLLERS,
    MIN_RELATIVE_GAP,
    ResultWarning,
    WorseThanNominal,
    baseline_gap,
    denoises,
    evaluate,
    missing_yardstick,
    online_data,
    outside_bounds_line,
    scenario_for,
)
from mpc.experiment.runs import RunDirError, RunLock, latest_run, write_json
from mpc.experiment.tblog import EVALUATE_SUFFIX, RunLog, final_metrics
from mpc.loop import TRUST_OFF
from mpc.metrics import ABOVE_ORACLE, FAR_ABOVE_ORACLE, ORACLE_LOST, costs_more, same_cost
from mpc.threads import limited_threads

PROG = "evaluate.py"


def build_parser() -> OneLineParser:
    p = OneLineParser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                      reads_run=True)
    p.add_argument("--run-dir", default=None, help="run directory of train.py (default: the latest)")
    p.add_argument("--runs-root", default="runs", help="folder holding the LATEST marker")
    p.add_argument("--online", action=argparse.BooleanOptionalAction, default=None,
                   help="online RLS updates of the readout (default: as trained)")
    p.add_argument("--forgetting", type=float, default=None, help="RLS forgetting factor (default: as trained)")
    p.add_argument("--steps", type=int_arg, default=None, help="closed-loop steps (default: as trained)")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier metrics.json of this run")
    p.add_argument("--fail-if-worse", action="store_true",
                   help="exit with code 3 when the compensated controller costs more than the nominal one (on the "
                        "run, or on a loop of --test), for a script or CI that must not take such a model")
    p.add_argument("--test", action="store_true",
                   help="also evaluate on the scenario's unseen test states over --test-seeds (Monte Carlo); with "
                        "--gap: the gap from each test state too")
    p.add_argument("--test-seeds", type=int_arg, nargs="+", default=None,
                   help="with --test: ESN seeds of the test set, ints >= 0 (default: 0 1 2 3 4)")
    p.add_argument("--workers", type=int_arg, default=2, help="processes of the Monte Carlo runs (default: 2)")
    p.add_argument("--gap", metavar="SCENARIO", default=None,
                   help="only run the nominal and the oracle controller of SCENARIO and print their costs "
                        "(how much there is to recover, before any training)")
    p.add_argument("--measurement-noise", type=float, default=None,
                   help="with --gap: Gaussian sensor noise, std as a fraction of each state's range (a trained run "
                        "is evaluated with the noise it was trained with)")
    add_threads_arg(p)
    return p


def load_run(run_dir: Path):
    """Checkpoint -> (config, scenario, fitted ESN, phase-1 data ``Z, Y, x0s``, the online smoothing
    windows or ``None``): :func:`mpc.experiment.load_run`'s fields; clear errors on any mismatch."""
    r = trained.load_run(run_dir)
    return r.config, r.scenario, r.esn, r.Z, r.Y, r.x0s, r.windows


def show_gap(name: str, measurement_noise: float | None = None, test: bool = False, workers: int = 2,
             threads: int = 1) -> int:
    try:
        cfg = ExperimentConfig(scenario=name).replace(measurement_noise=measurement_noise)
        sc = scenario_for(cfg)
    except EsnMpcError as err:
        return cli_config_error(PROG, err)
    if test and not sc.test_x0:
        return cli_config_error(PROG, ConfigError(f"--gap {name} --test: the scenario has no test states (test_x0)"))
    outside = outside_bounds_line(sc)
    if outside:
        print(outside)
    g = baseline_gap(sc, cfg)
    ratio = "-" if g["ratio"] is None else f"{g['ratio']:.4f}"
    print(f"scenario {name}: nominal cost {g['nominal']:.2f}, oracle cost {g['oracle']:.2f}, "
          f"nominal / oracle = {ratio} (from x0 = {sc.x0.tolist()}, {sc.steps} steps)")
    if test:
        for line in gap_lines(run_jobs(jobs_for_test_set(cfg, [], threads=threads), max_workers=workers), sc):
            print(line)
    return 0


def gap_lines(results: list[dict], sc) -> list[str]:
    """A line per test state of the nominal and oracle loops of ``results`` (baseline jobs): their costs,
    whether the start has a yardstick, and how far each left the state bounds."""
    lines = []
    for r in sorted(results, key=lambda r: r["state"]):
        nom, orc = r["nominal"], r["oracle"]
        cost = lambda v: "diverged" if v is None else f"{v:.2f}"
        why = missing_yardstick(nom, orc)
        judged = {None: "a yardstick", "close": f"no yardstick (within {100 * MIN_RELATIVE_GAP:g} %)",
                  "lost": "no yardstick (the oracle lost)"}.get(why, "no yardstick")
        ratio = f", nominal / oracle = {nom / orc:.4f}" if why is None and orc > 0 else ""
        line = (f"  test state {r['state']} {(np.round(r['x0'], 4) + 0.0).tolist()}: nominal {cost(nom)}, oracle "
                f"{cost(orc)}{ratio}; {judged}")
        if r.get("nominal_violation") is not None or r.get("oracle_violation") is not None:
            line += (f"; state bounds left by at most: nominal {_size(r.get('nominal_violation'))}"
                     f"{_in(sc, r.get('nominal_violation_state'))}, oracle {_size(r.get('oracle_violation'))}"
                     f"{_in(sc, r.get('oracle_violation_state'))}")
        lines.append(line)
    return lines


def main(argv=None) -> int:
    ns = build_parser().parse_args(argv)
    for flag, n in (("--threads", ns.threads), ("--workers", ns.workers)):
        if n < 1:
            return cli_config_error(PROG, ConfigError(f"{flag} must be an int >= 1, got {n}"))
    if ns.test_seeds is not None and not ns.test:
        return cli_config_error(PROG, ConfigError("--test-seeds goes with --test (the seeds of the unseen test states' "
                                                  "runs)"))
    ns.test_seeds = [0, 1, 2, 3, 4] if ns.test_seeds is None else ns.test_seeds
    bad = [s for s in ns.test_seeds if s < 0]
    if bad:
        return cli_config_error(PROG, ConfigError(f"--test-seeds must be ints >= 0, got {bad[0]}"))
    twice = sorted({s for s in ns.test_seeds if ns.test_seeds.count(s) > 1})
    if twice:                                                       # the same runs again: a spread of nothing
        return cli_config_error(PROG, ConfigError(f"--test-seeds must differ, got {twice[0]} twice"))
    if ns.steps is not None and ns.steps < 1:                       # before the run is looked up
        return cli_config_error(PROG, ConfigError(f"--steps must be an int >= 1, got {ns.steps}"))
    if ns.forgetting is not None and not 0.0 < ns.forgetting <= 1.0:
        return cli_config_error(PROG, ConfigError(f"--forgetting must be in (0, 1], got {ns.forgetting}"))
    with limited_threads(ns.threads):
        if ns.gap is not None:
            if ns.fail_if_worse:
                return cli_config_error(PROG, ConfigError("--fail-if-worse goes with a trained run, not --gap (which "
                                                          "runs no compensated controller)"))
            for flag, given in (("--run-dir", ns.run_dir), ("--overwrite", ns.overwrite)):
                if given:                                                   # silently ignored otherwise
                    return cli_config_error(PROG, ConfigError(f"{flag} goes with a trained run, not --gap (which "
                                                              "reads no run and writes nothing)"))
            return show_gap(ns.gap, ns.measurement_noise, ns.test, ns.workers, ns.threads)
        if ns.measurement_noise is not None:
            return cli_config_error(PROG, ConfigError("--measurement-noise goes with --gap: a trained run is "
                                                      "evaluated with the noise it was trained with"))
        lock = None
        try:                                             # everything that can be refused, before any work
            run_dir = Path(ns.run_dir) if ns.run_dir else latest_run(Path(ns.runs_root))
            if run_dir.exists() and not run_dir.is_dir():
                raise RunDirError(f"--run-dir {run_dir} is a file, not a run directory")
            if run_dir.is_dir():                         # held before the run is read: no writer beside it
                lock = RunLock(run_dir).acquire()
            cfg, sc, esn, Z, Y, x0s, windows = load_run(run_dir)
            overrides = {k: v for k, v in (("online", ns.online), ("forgetting", ns.forgetting), ("steps", ns.steps))
                         if v is not None}
            if overrides:                                # a bad value is named before the run's state is
                cfg = cfg.replace(**overrides)
                sc = scenario_for(cfg)
            if ns.test and not sc.test_x0:
                raise ConfigError(f"--test runs the scenario's unseen test starts, and {sc.name!r} has none "
                                  "(Scenario(test_x0=[...]) gives them)")
            if (run_dir / "metrics.json").exists() and not ns.overwrite:
                raise RunDirError(f"{run_dir / 'metrics.json'} exists; pass --overwrite to replace it"
                                  + (" (this run's closed loops run again beside the test set, to the same figures: "
                                     "they start from the same seed)" if ns.test else ""))
        except EsnMpcError as err:
            if lock is not None:
                lock.release()
            return cli_config_error(PROG, err)
        with lock:
            if not ns.test and _has_test(run_dir / "metrics.json"):
                print(f"note: {run_dir / 'metrics.json'} held test-set results; this evaluation replaces it without "
                      "them (--test runs them again)")
            return run(cfg, sc, esn, Z, Y, x0s, run_dir, ns, windows)


def run(cfg, sc, esn, Z, Y, x0s, run_dir: Path, ns, windows=None) -> int:
    from mpc.experiment import plotting  # matplotlib loads here, after every check that can refuse

    torch.manual_seed(cfg.seed)
    stats = trained.TrainedRun(cfg, sc, esn, Z, Y, x0s, windows).statistics()
    log = RunLog(run_dir, suffix=EVALUATE_SUFFIX)
    log.clear_evaluation(list(CONTROLLERS) + ["test"])
    bar = tqdm(total=len(CONTROLLERS) * sc.steps, desc="closed loops", unit="step", leave=False,
               disable=None)                                       # no bar where stderr is not a terminal
    callbacks = {n: log.closed_loop(n, sc.state_names, sc.input_names, on_step=lambda: bar.update(1),
                                    output_names=sc.output_names)
                 for n in CONTROLLERS}
    with warnings.catch_warnings():                                     # said after the table, by worse_line
        warnings.simplefilter("ignore", WorseThanNominal)
        try:
            ev = evaluate(cfg, sc, esn, stats, Y, callbacks=callbacks, windows=windows)
        finally:                                                        # the steps are written once the loops
            log.flush()                                                 # are done, or have failed
    bar.close()
    metrics = {"scenario": cfg.scenario, "steps": sc.steps, "online": cfg.control.online,
               "online_data": online_data(cfg, sc).value if cfg.control.online else None,
               "denoised": denoises(cfg, sc)}
    metrics.update({name: ev[name].summary() for name in CONTROLLERS})
    metrics["recovered_fraction"] = ev.recovered_fraction
    metrics["diverged"] = [n for n in CONTROLLERS if ev[n].diverged]
    if ns.test:
        results = run_jobs(jobs_for_test_set(cfg, ns.test_seeds, threads=ns.threads), max_workers=ns.workers)
        with warnings.catch_warnings(record=True) as said:              # shown with the test set's line
            warnings.simplefilter("always", ResultWarning)
            metrics["test"] = t = summarise(results)
        test_warnings = [w for w in said if issubclass(w.category, ResultWarning)]
        for w in said:
            if w not in test_warnings:
                warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
        fig = plotting.test_set(t, title=f"{cfg.scenario}: unseen test states")
        log.writer().add_figure("test_set", fig)
        plotting.save(fig, run_dir / "test_set.png")
        for i, s in enumerate(t["states"]):
            for name, key in (("nominal", "nominal_cost"), ("compensated", "compensated_cost_mean"),
                              ("oracle", "oracle_cost")):
                if s[key] is not None:
                    log.writer(f"test/{name}").add_scalar("test/cost", s[key], i)
            if s["recovered_fraction_mean"] is not None:
                log.writer("test/compensated").add_scalar("test/recovered_fraction", s["recovered_fraction_mean"], i)
    write_json(run_dir / "metrics.json", metrics)
    if not ns.test:
        (run_dir / "test_set.png").unlink(missing_ok=True)                 # an earlier --test's, not this run's

    fig = plotting.fig4(ev.trajectories, sc.dt, sc.state_names, sc.input_names,
                        title=f"{cfg.scenario}: closed loop on the true plant (Fig. 4)",
                        reference=sc.reference, bounds={k: getattr(sc.settings, k) for k in ("x_min", "x_max",
                                                                                           "u_min", "u_max")},
                        output_names=sc.output_names)
    log.writer().add_figure("fig4_closed_loop", fig)
    plotting.save(fig, run_dir / "fig4_closed_loop.png")
    log.hparams(cfg.to_dict(), final_metrics(metrics))
    log.close()

    print(f"run directory: {run_dir}  (scenario {cfg.scenario}, {sc.steps} steps, online RLS {cfg.control.online})")
    print(f"{'controller':<12} {'cost':>10} {'pred. rmse':>11} {'step ms':>8} {'QPs/step':>8} {'update ms':>10} "
          f"{'prepare ms':>11}  final state")
    ms = lambda v: "-" if v is None else f"{v:.2f}"
    for n in CONTROLLERS:
        m = metrics[n]
        if ev[n].diverged:
            print(f"{n:<12} {'diverged at step ' + str(m['diverged_at']):>40}")
            continue
        print(f"{n:<12} {m['cost']:>10.2f} {m['prediction_rmse']:>11.4f} {ms(m['step_ms_median']):>8} "
              f"{ms(m.get('sqp_iterations_mean')):>8} {ms(m['update_ms_median']):>10} {ms(m['prepare_ms_median']):>11}  "
              f"{(np.round(m['final_state'], 4) + 0.0).tolist()}")                      # + 0.0: no -0.0
    if sc.measurement_noise:
        print("(pred. rmse: each step's prediction from the measured state against the true next state, so under "
              "sensor noise not even the oracle's is 0)")
    rf = metrics["recovered_fraction"]
    note = _yardstick_note(metrics) or (f" ({NOISY_ORACLE})" if _above_a_noisy_oracle(rf, sc) else "") or \
        _bounds_note(metrics, sc) or (f" ({ABOVE_ORACLE})" if rf is not None and rf > FAR_ABOVE_ORACLE else "")
    print(f"recovered fraction: {'-' if rf is None else f'{rf:.3f}'}" + note)
    for line in (trust_line(metrics["compensated"]), violation_line(metrics, sc), worse_line(metrics)):
        if line:
            print(line)
    if ns.test:
        t = metrics["test"]
        for line in test_lines(t, sc, cfg):
            print(line)
        for w in test_warnings:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    if metrics["diverged"]:
        sys.stderr.write(f"{PROG}: error: closed loop diverged: {', '.join(metrics['diverged'])} "
                         "(see metrics.json)\n")
        return 1
    worse = (worse_line(metrics) is not None) + (metrics["test"].get("worse_than_nominal", 0) if ns.test else 0)
    lost = metrics["test"].get("compensated_diverged", 0) if ns.test else 0
    if ns.fail_if_worse and (worse or lost):
        what = [f"cost more than the nominal one on {worse} loop(s)"] * bool(worse) + \
            [f"diverged on {lost} loop(s) of the test set"] * bool(lost)
        sys.stderr.write(f"{PROG}: error: the compensated controller {' and '.join(what)} (--fail-if-worse)\n")
        return 3
    return 0


def _has_test(path: Path) -> bool:
    """Whether the metrics file at ``path`` holds a test-set block (false where it is missing or unreadable)."""
    try:
        return "test" in json.loads(path.read_text())
    except (OSError, ValueError):
        return False


#: Said of a recovered fraction above 1 bought by leaving the soft state bounds.
BOUGHT = ("above 1, with the compensated loop outside the state bounds farther than the oracle's: the cost does not "
          "count soft bounds (the state-bounds line below)")

#: Said of a recovered fraction above 1 under sensor noise.
NOISY_ORACLE = ("above 1: under sensor noise the oracle plans from the same noisy measurements, so it bounds nothing "
                "here; compare the costs")


def _bounds_note(metrics: dict, sc) -> str:
    """:data:`BOUGHT` where the run's fraction is above 1 and its compensated loop left the state bounds
    farther than the oracle's (:func:`~mpc.experiment.montecarlo.bounds_bought`), else nothing."""
    rf = metrics["recovered_fraction"]
    c, o = metrics["compensated"], metrics["oracle"]
    per_state = "state_bound_violation_by_state"
    args = (c.get(per_state), o.get(per_state), violation_floors(sc)) if per_state in c and per_state in o else \
        (c.get("state_bound_violation_max"), o.get("state_bound_violation_max"), violation_floor(sc))
    bought = rf is not None and rf > 1.0 and bounds_bought(*args)
    return f" ({BOUGHT})" if bought else ""


def _above_a_noisy_oracle(fraction: float | None, sc) -> bool:
    """Whether ``fraction`` is above 1 (by more than 0.05) on a scenario with sensor noise."""
    return bool(sc.measurement_noise) and fraction is not None and fraction > 1.05


def _yardstick_note(metrics: dict) -> str:
    """What the run's recovered fraction is worth where it has no yardstick (else nothing)."""
    J = {n: metrics[n]["cost"] for n in CONTROLLERS}
    if None not in J.values() and same_cost(J["nominal"], J["oracle"]):
        return (" (no gap: the nominal controller and the oracle cost the same, to rounding; the compensated "
                f"controller cost {J['compensated'] / J['nominal']:.3f} times the nominal one)")
    why = missing_yardstick(J["nominal"], J["oracle"])
    if metrics["recovered_fraction"] is None or why is None:
        return ""
    how = (f"is within {100 * MIN_RELATIVE_GAP:g} % of the oracle" if why == "close" else
           f"costs less than the oracle: from this start {ORACLE_LOST}")
    return (f" (no yardstick: the nominal controller {how}; "
            f"the compensated controller cost {J['compensated'] / J['nominal']:.3f} times the nominal one)")


def test_lines(t: dict, sc, cfg=None) -> list[str]:
    """What the test set's summary (``metrics["test"]``) says, a line each: the recovered fraction over
    the starts with a yardstick; the starts without one, and what the compensated loops cost there;
    the state bounds; the loops that diverged; a warning of its own for loops that cost more than
    the nominal controller (counted by the costs, on every start)."""
    n_runs = len(t["states"]) * t["seeds"]
    head = f"test set ({len(t['states'])} unseen states x {t['seeds']} seeds): recovered fraction "
    if t["recovered_fraction_mean"] is None:
        head += "-: no start with a yardstick"
    else:
        head += (f"{t['recovered_fraction_mean']:.3f} +- {t['recovered_fraction_std']:.3f} (over every start and seed), min "
                 f"{t['recovered_fraction_min']:.3f}, {t['recovered_fraction_pooled']:.3f} of the summed gap (each start "
                 f"weighed by its gap), over the {len(t['states']) - len(t['no_yardstick'])} starts with a yardstick")
        if _above_a_noisy_oracle(t["recovered_fraction_mean"], sc):
            head += f"; {NOISY_ORACLE}"
    lines = [head]
    if cfg is not None and cfg.train_states == TrainStates.X0 and sc.train_x0:
        lines.append("  each seed's network learned from phase 1 from x0 alone, as this run's did "
                     f"(train.py --train-states all adds the {len(sc.train_x0)} training starts, as "
                     "benchmarks/never_worse.py's unseen starts do, so its figures differ)")
    if t["no_yardstick"]:
        ratio = t.get("no_yardstick_cost_ratio")
        lines.append(f"  {len(t['no_yardstick'])} starts without a yardstick (nominal within {100 * MIN_RELATIVE_GAP:g} % "
                     "of the oracle, or the oracle lost), left out of those figures"
                     + ("" if ratio is None else f": there the compensated controller cost {ratio:.3f} times the "
                        "nominal one"))
    more = t.get("violating_more_than_nominal")
    if more is not None:
        lines.append(f"  state bounds, every start: {_loops(more)} of {n_runs} left them by more than the nominal loop "
                     f"from the same start (some state by {100 * MORE_VIOLATION:g} % of its violation there and "
                     f"{100 * VIOLATION_FLOOR:g} % of its scale); largest violation for its scale: compensated "
                     f"{_size(t.get('compensated_violation_max'))}{_in(sc, t.get('compensated_violation_state'))}, "
                     f"nominal {_size(t.get('nominal_violation_max'))}{_in(sc, t.get('nominal_violation_state'))}")
    if t.get("above_oracle_outside_bounds"):
        idx = ["x0" if i == PROTOCOL_STATE else str(i) for i in t["above_oracle_outside_bounds"]]
        lines.append(f"  start{'s' if len(idx) > 1 else ''} {', '.join(idx)}: loops above 1 that left the state "
                     "bounds farther than the oracle's: the cost does not count soft bounds")
    if t.get("far_above_oracle"):
        idx = ["x0" if i == PROTOCOL_STATE else str(i) for i in t["far_above_oracle"]]
        lines.append(f"  start{'s' if len(idx) > 1 else ''} {', '.join(idx)}: recovered fractions above "
                     f"{FAR_ABOVE_ORACLE:g} on average, {ABOVE_ORACLE}")
    if t["diverged"]:
        lines.append(f"  {_loops(t['diverged'])} diverged")
    if t.get("worse_than_nominal"):
        lines.append(f"warning: on the test set {t['worse_than_nominal']} of {n_runs} compensated loops cost more than "
                     "the nominal controller from the same start (metrics.json: compensated_over_nominal per start)")
    lines.append("  each start's costs and fractions: metrics.json, under test.states")
    return lines


def _loops(n: int) -> str:
    return f"{n} loop" if n == 1 else f"{n} loops"


def _size(v) -> str:
    return "-" if v is None else f"{v:.3g}"


def _in(sc, state: int | None) -> str:
    """`` in <the state's name>`` for a violation's state index (nothing for ``None``), in its own units."""
    if state is None:
        return ""
    names = sc.state_names if sc is not None and sc.state_names else None
    return f" in {names[state]}" if names and state < len(names) else f" in state {state}"


def violation_line(metrics: dict, sc=None) -> str | None:
    """One line on how far each controller's true state left the MPC's state bounds (``None`` without
    bounds): the largest violation for its bounds' scale, named by its state, in whose units it is:
    soft bounds are not in the cost, so a lower cost could hide a larger violation."""
    runs = {n: metrics[n] for n in CONTROLLERS if "state_bound_violation_max" in metrics[n]}
    if not runs:
        return None
    parts = [f"{n} {m['state_bound_violation_max']:.3g}{_in(sc, m.get('state_bound_violation_state'))} "
             f"({m['state_bound_violation_steps']} steps)" for n, m in runs.items()]
    return "state bounds left by at most: " + ", ".join(parts)


def worse_line(metrics: dict) -> str | None:
    """A warning when the compensated loop cost more than the nominal one (``None`` otherwise, and
    where either diverged): the learned model then made control worse, and a user must hear it."""
    comp, nom = metrics["compensated"].get("cost"), metrics["nominal"].get("cost")
    if comp is None or nom is None or not costs_more(comp, nom):
        return None
    pct = 100 * (comp - nom) / abs(nom) if nom else None
    more = "" if pct is None else f"{pct:.0f} % " if pct >= 1 else f"{pct:.2g} % "
    return (f"warning: the compensated controller cost {comp:.2f}, {more}more than the nominal controller's "
            f"{nom:.2f}: the learned model made control worse on this run")


def trust_line(m: dict) -> str | None:
    """One line on the compensated loop's trust weights (``None`` without a trust rule): their mean, the
    steps whose hybrid weights the check replaced, and a warning when the compensation was off
    (every weight below ``TRUST_OFF``) most of the time."""
    if "trust_mean" not in m:
        return None
    mean = ", ".join(f"{v:.2f}" for v in m["trust_mean"])
    off = m["trust_off_fraction"]
    if off > 0.5:
        return (f"compensation mostly off: every trust weight below {TRUST_OFF} on {100 * off:.0f} % of the steps "
                f"(mean weights {mean}); the learned residual did not predict better than the nominal model")
    checked = m.get("trust_overrides", 0)
    checked = (f"; on {checked} steps the weights would have weighed the outputs' residuals far apart, and the plan "
               "used one weight for all outputs instead (it predicted better)") \
        if checked else ""
    return f"trust weights: mean {mean}, off on {100 * off:.0f} % of the steps{checked}"


if __name__ == "__main__":
    sys.exit(run_main(PROG, main))
