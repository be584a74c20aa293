"""Phases 1 and 2: nominal MPC on the true plant collects data; the ESN readout is fitted offline.

    python train.py                                  # the paper's spring-damper, default settings
    python train.py --scenario paper --reservoir-size 1500 --ridge-select fixed
    python train.py --scenario my_module:my_plant    # a scenario factory of your own
    python train.py --config best.json               # settings written by tune.py

Writes a run directory (``runs/<scenario>-s<seed>-<time>``, or ``--run-dir``) with the
checkpoint, ``train.json``, the Fig. 5 residual plot and TensorBoard logs, and marks it as
the latest run for ``evaluate.py``. Every bad setting is refused before any work.
"""
from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

import esn_torch
from esn_torch import Start
from mpc.errors import EsnMpcError
from mpc.experiment.checkpoint import save_checkpoint
from mpc.experiment.cli import add_threads_arg, cli_config_error, run_main
from mpc.experiment.config import OneLineParser, OnlineData, Residual, add_config_args, floor_pairs, parse_config
from mpc.experiment.pipeline import (
    build_residual,
    collect_all,
    config_of,
    denoises,
    esn_config,
    first_states,
    fit_esn,
    fit_readout,
    input_gains,
    learn_over_episodes,
    online_data,
    outside_bounds_line,
    scenario_for,
    scenario_probe,
    smoothing_windows,
    start_inputs,
)
from mpc.experiment.runs import mark_latest, new_run_dir, write_json
from mpc.experiment.scenarios import scenario_names
from mpc.experiment.tblog import RunLog
from mpc.models import LinearModel
from mpc.models.trust import TrustRule
from mpc.threads import limited_threads

PROG = "train.py"
#: Input gains weaker than this share of the input's largest nominal gain are listed in train.json, not printed.
WEAK_COUPLING = 0.1
#: A strong pair whose learned gain is this many times the nominal model's (median along the data) is
#: warned of: a nominal model tens of percent off gives ratios near 1, so this is a readout fitted on
#: too little or too narrow data, which the plan would believe.
OUTSIZED_GAIN = 10.0


def gain_report(gains: dict, floor: float | None, trust: bool = True, excitation: float = 0.0,
                held: str | None = None) -> list[str]:
    """The lines ``train.py`` prints of :func:`mpc.experiment.pipeline.input_gains`: the strong pairs'
    ratios, a warning for a strong pair whose effect the learned model reverses (saying what keeps
    the plan from it: the input-gain ``floor``, the ``trust`` weights, or nothing; a dither suggested
    only where phase 1 had none, ``excitation`` 0), a note for weak ones (under ``WEAK_COUPLING`` of
    the input's largest nominal gain), whose reversal moves the plan little, and which pairs the
    floor holds where phase 2 chose them (``held``, the config's ``input_gain_floor_pairs``)."""
    if not gains["pairs"]:
        return ["input gains of the learned model along the data: nothing to check, since no input moves a state "
                "the residual enters within one step in the nominal model (an input acting through a delay or "
                "another state); neither this check nor --input-gain-floor acts on such an input"]
    strong = [p for p in gains["pairs"] if p["strength"] >= WEAK_COUPLING]
    weak = len(gains["pairs"]) - len(strong)
    lines = ["input gains of the learned model along the data, against the nominal model's: " + "; ".join(
        f"{p['state']} / {p['input']} {p['median_ratio']:.2f}x, same sign on {100 * p['same_sign']:.0f} %"
        for p in strong) + (f" ({weak} weaker coupling{'s' * (weak > 1)}, under {WEAK_COUPLING:.0%} of the input's "
                            "largest nominal gain, not shown: train.json has "
                            f"{'them' if weak > 1 else 'it'})" if weak else "")]
    flipped = [f"{p['state']} / {p['input']}" for p in strong if p["same_sign"] < 0.5]
    weak_flipped = len(gains["flipped"]) - len(flipped)
    if flipped:
        if floor is None:
            kept = ("the trust weights alone will have to catch it online (--input-gain-floor is off)" if trust
                    else "nothing keeps the plan from believing it (--input-gain-floor and --trust are off)")
        else:
            kept = (f"the plan does not believe it, since --input-gain-floor keeps such a gain at least {floor:g} "
                    "times the nominal model's" + (", and the trust weights shrink what mispredicts online" if trust
                                                   else ""))
        why = "feedback-correlated data? try --excitation" if not excitation else \
            f"with phase 1's dither of {excitation:g} too: a larger one, or more --steps"
        lines.append(f"warning: the learned model reverses the effect of the input on {', '.join(flipped)} "
                     f"along most of the data ({why}); {kept}")
    outsized = [f"{p['state']} / {p['input']} {p['median_ratio']:.3g}x" for p in strong
                if p["same_sign"] >= 0.5 and abs(p["median_ratio"]) > OUTSIZED_GAIN]
    if outsized:
        lines.append(f"warning: the learned model's input gain is more than {OUTSIZED_GAIN:g} times the nominal "
                     f"model's along the data on {', '.join(outsized)}: a readout fitted on too little or too "
                     "narrow data (more --steps, a larger --ridge, or --excitation); the plan will believe it")
    if weak_flipped:
        lines.append(f"note: the learned model also reverses {weak_flipped} weaker coupling{'s' * (weak_flipped > 1)} "
                     f"(under {WEAK_COUPLING:.0%} of the input's largest nominal gain; train.json has them), "
                     "which move the plan little")
    chosen = None if held is None or floor is None else floor_pairs(held)
    if isinstance(chosen, list):
        names = {tuple(p["index"]): f"{p['state']} / {p['input']}" for p in gains["pairs"] if "index" in p}
        listed = [names.get(ij, f"{ij[0]}:{ij[1]}") for ij in chosen]
        lines.append(f"the plan holds {', '.join(listed)} at least {floor:g} times the nominal gain (below it along most "
                     "of the data) and keeps the nominal sign of every other input gain" if listed else
                     f"no input gain lies below {floor:g} times the nominal one along most of the data: the plan keeps "
                     "only the nominal sign of each (--input-gain-floor-pairs all holds every one)")
    return lines


#: The settings of the ESN's reservoir, which the memoryless residuals do not use.
RESERVOIR_SETTINGS = ("reservoir_size", "degree", "spectral_radius", "leak_rate", "fast_units", "input_scaling",
                      "bias_scaling")


def build_parser() -> OneLineParser:
    p = OneLineParser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_args(p)
    p.add_argument("--run-dir", default=None, help="run directory (default: RUNS_ROOT/<scenario>-s<seed>-<time>)")
    p.add_argument("--runs-root", default="runs", help="folder of run directories and the LATEST marker")
    p.add_argument("--overwrite", action="store_true", help="allow writing into a non-empty --run-dir")
    p.add_argument("--list-scenarios", action="store_true", help="print the registered scenarios and exit")
    add_threads_arg(p)
    return p


def rmse(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(torch.sqrt(torch.mean((a - b) ** 2)))


def main(argv=None) -> int:
    parser = build_parser()
    cfg, ns = parse_config(parser, argv)
    if ns.list_scenarios:
        print("\n".join(scenario_names()))
        return 0
    try:                                                 # everything that can be refused, before any work
        sc = scenario_for(cfg)
        esn_config(cfg, sc)
        if not isinstance(sc.nominal, LinearModel):                        # phase 3 plans with its A and B
            raise esn_torch.ConfigError(f"scenario {sc.name!r}: the compensated model needs a linear nominal model "
                                        f"(mpc.models.LinearModel; linearize_at makes one), got "
                                        f"{type(sc.nominal).__name__}", field="scenario")
        if sc.steps < 2:
            raise esn_torch.ConfigError(f"steps must be >= 2 for a fit (phase 1's record), got {sc.steps}",
                                        field="steps")
        split = int(round(cfg.fitting.train_fraction * sc.steps))
        if split <= cfg.fitting.washout:
            raise esn_torch.ConfigError(
                f"train_fraction {cfg.fitting.train_fraction} of {sc.steps} steps leaves nothing after washout "
                f"{cfg.fitting.washout} for the held-out check", field="train_fraction")
        if cfg.train_states == "all" and not sc.train_x0:                  # silently x0 alone otherwise
            raise esn_torch.ConfigError(f"--train-states all adds the scenario's training starts to x0, and "
                                        f"{sc.name!r} has none (Scenario(train_x0=[...]) gives them)",
                                        field="train_states")
        if ns.threads < 1:
            raise esn_torch.ConfigError(f"--threads must be an int >= 1, got {ns.threads}", field="threads")
        unused = [k for k in RESERVOIR_SETTINGS if k in cfg.changed()] if cfg.fitting.residual != Residual.ESN else []
        if unused:                                                         # silently ignored otherwise
            raise esn_torch.ConfigError(f"sets the ESN's reservoir, which the {Residual(cfg.fitting.residual).value!r} "
                                        "residual has none of: drop it, or learn with --residual esn", field=unused[0])
        name = re.sub(r"[^0-9A-Za-z_.-]+", "_", sc.name)
        run_dir, lock = new_run_dir(Path(ns.runs_root), f"{name}-s{cfg.seed}", ns.run_dir, ns.overwrite)
    except EsnMpcError as err:
        return cli_config_error(PROG, err)
    with lock:
        outside = outside_bounds_line(sc)
        if outside:
            print(outside)
        with limited_threads(ns.threads):
            return train(cfg, sc, run_dir, Path(ns.runs_root), split)


def train(cfg, sc, run_dir: Path, runs_root: Path, split: int) -> int:
    from mpc.experiment import plotting  # matplotlib loads here, after every check that can refuse

    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    log = RunLog(run_dir)
    w = log.writer()
    w.add_text("config", "```\n" + json.dumps(cfg.to_dict(), indent=2) + "\n```")

    # Phase 1: nominal MPC on the true plant, from each training start.
    starts = sc.training_states(cfg.train_states)
    bar = tqdm(total=sc.steps * len(starts), desc="phase 1: nominal MPC", unit="step", leave=False,
               disable=None)                                       # no bar where stderr is not a terminal
    loggers = [log.closed_loop("phase1" if i == 0 else f"phase1_start{i}", sc.state_names, sc.input_names,
                               on_step=lambda: bar.update(1)) for i in range(len(starts))]
    try:
        whole: list = []                                               # the records as they ran
        trajs, Zs, Ys = collect_all(cfg, sc, callback=lambda i, k, rec: loggers[i](k, rec), whole=whole)
    finally:                                                            # the steps are written once the loops
        log.flush()                                                     # are done, or have failed
    bar.close()
    x0s = first_states(trajs)
    Z, Y = Zs[0], Ys[0]                                    # the x0 run: Fig. 5 and the summary
    T = Z.shape[0]
    if T < sc.steps:                                        # it diverged: learned up to its last finite state
        split = max(int(round(cfg.fitting.train_fraction * T)), min(T - 1, cfg.fitting.washout + 1))

    # Phase 2: the readout on all phase-1 data (one sequence per training start).
    configured_ridge = cfg.esn.ridge
    fitted = fit_esn(cfg, sc, Zs, Ys, trajs=trajs)
    esn, ridge_cv = fitted.net, fitted.selection
    gains = input_gains(cfg, sc, esn, Ys, trajs)
    # Held-out check (the paper's Fig. 5): fit on the first steps, predict the rest, with the
    # reservoir phase 2 chose (the readout and its penalty see only the first steps).
    check = build_residual(config_of(cfg, esn), sc, Z, quiet=True)   # the fit above said what did not move
    start = start_inputs(sc, x0s[:1]) if check.start == Start.WARM else None
    fit_readout(cfg, check, Z[:split], Y[:split], starts=start)
    pred = check.predict_sequence(Z, None if start is None else start[0])
    wo = cfg.fitting.washout
    heldout = rmse(pred[split:], Y[split:])
    heldout_zero = rmse(torch.zeros_like(Y[split:]), Y[split:])
    split_train = rmse(pred[wo:split], Y[wo:split])
    fig = plotting.fig5(Y.numpy(), pred.numpy(), split, wo, sc.dt, names=sc.state_names if sc.n_d == sc.plant.n_x
                        else None, title=f"{cfg.scenario}: ESN residual prediction, {split} training steps (Fig. 5)")
    w.add_figure("fig5_residual", fig)
    plotting.save(fig, run_dir / "fig5_residual.png")

    episode_records = None
    if cfg.episodes:
        # Learning over episodes: the checkpoint then holds the final refit on all data.
        ebar = tqdm(total=cfg.episodes, desc="episodes", leave=False, disable=None)
        ep = learn_over_episodes(cfg, sc, cfg.episodes, progress=ebar)
        episode_records, esn, Zs, Ys, x0s = ep.records, ep.net, ep.Zs, ep.Ys, ep.x0s
        ebar.close()
        for rec in episode_records:
            w.add_scalar("episodes/total_cost", rec["cost"], rec["episode"])
            for i, c in enumerate(rec["costs"]):
                log.writer(f"episodes/start{i}").add_scalar("episodes/cost", c, rec["episode"])
        fig = plotting.episodes(episode_records, title=f"{cfg.scenario}: cost per episode")
        w.add_figure("episodes", fig)
        plotting.save(fig, run_dir / "episodes.png")
    # The checkpoint's config carries what was chosen (penalty, reservoir settings, the floor's
    # pairs), so that evaluate.py rebuilds the same network and its RLS uses the same penalty.
    cfg = ep.config if cfg.episodes else fitted.config
    pred_all = esn.predict_sequence(Z, None if start is None else start[0])
    train_rmse = rmse(pred_all[wo:], Y[wo:])
    zero_rmse = rmse(torch.zeros_like(Y[wo:]), Y[wo:])
    summary = {
        "scenario": cfg.scenario,
        "phase1_cost": whole[0].cost,
        "train_rmse": train_rmse,
        "residual_rms": zero_rmse,
        "heldout_rmse": heldout,
        "heldout_residual_rms": heldout_zero,
        "heldout_train_rmse": split_train,
        "heldout_split": split,
        "spectral_radius_measured": None if esn.memoryless else esn.measured_spectral_radius(),
        "episodes": episode_records,
        "ridge": esn.ridge,
        "ridge_cv": ridge_cv or None,
        "input_gains": gains,
        "scenario_probe": scenario_probe(sc),
    }
    for k in ("train_rmse", "heldout_rmse", "residual_rms"):
        w.add_scalar(f"fit/{k}", summary[k], 0)
    save_checkpoint(
        run_dir / "checkpoint.pt",
        config=cfg.to_dict(),
        esn_state=esn.state_dict(),
        data={"Z": Zs, "Y": Ys, "x0": [torch.as_tensor(x) for x in x0s], "x": [torch.as_tensor(t.x) for t in trajs],
              "u": [torch.as_tensor(t.u) for t in trajs], "windows": smoothing_windows(cfg, sc, trajs)},
        extra=summary,
    )
    write_json(run_dir / "train.json", {"config": cfg.to_dict(), "library_version": esn_torch.__version__, **summary})
    log.close()
    mark_latest(runs_root, run_dir)
    print(f"run directory: {run_dir}")
    drawn = " (under phase 1's own draw of the sensor noise: evaluate.py's nominal run takes another)" \
        if sc.measurement_noise else ""
    if cfg.excitation:
        drawn += " (the nominal controller with the dither added, so not evaluate.py's nominal cost)"
    print(f"phase 1 cost {whole[0].cost:.2f}{drawn}; residual rms {zero_rmse:.4g}; ESN train rmse {train_rmse:.4g}; "
          f"held-out rmse ({T - split} steps after {split}{' of the record from x0' if len(trajs) > 1 else ''}) "
          f"{heldout:.4g}, against {heldout_zero:.4g} for predicting no residual")
    scale = max([1.0] + [float(np.abs(np.asarray(t.x)).max()) for t in trajs])
    nothing = all(float(y.abs().max()) <= 1e-12 * scale for y in Ys)   # the nominal model is exact along the data
    if not nothing and heldout_zero < 0.1 * zero_rmse:                  # (nothing to learn: said below)
        print(f"note: the record settled before step {split} (the held-out residual rms is {heldout_zero:.2g}, "
              f"against {zero_rmse:.2g} over the whole record), so the held-out rmse says little; the fit takes the "
              "whole record")
    elif not nothing and heldout > heldout_zero:
        more = "--train-fraction" + (", --train-states all" if len(trajs) == 1 and sc.train_x0 else "")
        held = ("the trust weights will have to hold the compensation back" if cfg.control.trust != TrustRule.OFF
                else "with --trust off nothing holds the compensation back")
        print(f"warning: the readout fitted on the steps before {split} predicts the held-out steps worse than "
              f"predicting no residual: {held} ({more} for more data)")
    if nothing:
        print("note: the residual targets are zero along every phase-1 record (the nominal model predicts each "
              "step exactly there"
              + (", and phase 1 never left the reference: a start at rest on it" if whole[0].cost == 0 else "")
              + "): there is nothing to learn, and the readout is about zero")
    elif "evidence_ridge" in ridge_cv and esn.ridge > configured_ridge:
        print(f"ridge {configured_ridge:g} raised to {esn.ridge:.3g}, where the evidence of the targets peaks: they are "
              "noisier than --ridge assumes (--ridge-select fixed keeps it)")
    own = [o for o, r in enumerate(ridge_cv.get("output_ridges") or []) if r > esn.ridge]
    if own:
        print("readout rows fitted at a larger ridge of their own, where their targets' evidence peaks: "
              + ", ".join(f"{sc.output_names[o]} {ridge_cv['output_ridges'][o]:.3g}" for o in own)
              + " (their targets hold more noise than the features predict)")
    if denoises(cfg, sc) and cfg.control.online and online_data(cfg, sc) == OnlineData.MEASURED:
        print("note: the residual was learned from smoothed measurements, but the compensated loop will learn online "
              "from raw ones, whose noise biases it (--online-data smoothed, or --no-online)")
    if gains is not None:
        print("\n".join(gain_report(gains, cfg.control.input_gain_floor, cfg.control.trust != TrustRule.OFF,
                                     cfg.excitation, cfg.control.input_gain_floor_pairs)))
    return 0


if __name__ == "__main__":
    sys.exit(run_main(PROG, main))
