"""Reliability figures: bad inputs by kind, injected faults, and a long RLS run.

    python benchmarks/reliability.py [--rls-steps 100000] [--features 301]
    python benchmarks/reliability.py --only faults --prepare-ahead

1. Bad inputs: a catalogue of wrong calls to the public entry points; each
   must raise one of the library's typed errors (a ValueError/KeyError/
   RuntimeError subclass of ours) with a message.
2. Faults: closed loops of the compensated controller (physical scenario,
   100 steps) with QP failures injected at random and NaN measurements; a
   loop survives if it finishes with finite states and inputs. With
   ``--prepare-ahead`` (and multiple shooting, analytic Jacobians) the
   failures are injected into the prepared solves too.
3. Long run: RLS updates with and without forgetting; the largest asymmetry
   of the covariance, its smallest eigenvalue and trace, and (forgetting 1)
   its distance to the exact ``(Phi^T Phi + beta I)^{-1}``.
"""
from __future__ import annotations

import argparse
import logging
import tempfile
from collections import Counter
from pathlib import Path

import numpy as np
import torch

from esn_torch import ESN, RLS
from mpc import CompensatedModel, CvxpyQP, EsnMpcError, MPCController, MPCSettings, SolverFailure, run_closed_loop
from mpc.experiment import ExperimentConfig
from mpc.experiment.checkpoint import load_checkpoint, save_checkpoint
from mpc.experiment.pipeline import build_residual, collect, fit_readout, make_compensated, residual_data
from mpc.experiment.scenarios import get_scenario
from mpc.threads import limited_threads

TYPED = (EsnMpcError,)                        # every error the library raises on purpose
f64 = torch.float64


def catalogue(tmp: Path):
    sc = get_scenario("physical", horizon=5)
    esn = ESN(3, 2, 30, dtype=f64)
    ctrl = MPCController(sc.nominal, sc.settings, sc.reference)
    good = tmp / "good.pt"
    save_checkpoint(good, config={}, esn_state={"w": torch.ones(2)}, data={})
    raw = good.read_bytes()
    (tmp / "trunc.pt").write_bytes(raw[: len(raw) // 3])
    (tmp / "junk.pt").write_bytes(b"not a checkpoint")
    tampered = bytearray(raw)
    tampered[-30] ^= 0x10                                                  # one bit of the body
    (tmp / "tampered.pt").write_bytes(bytes(tampered))
    nan = float("nan")
    return {
        "shape": [lambda: esn(torch.zeros(5, 4, dtype=f64)), lambda: esn(torch.zeros(5, dtype=f64)),
                  lambda: esn.fit(torch.zeros(9, 3, dtype=f64), torch.zeros(8, 2, dtype=f64)),
                  lambda: esn(torch.zeros(5, 3, dtype=f64), torch.zeros(7, dtype=f64)),
                  lambda: ctrl(torch.zeros(3, dtype=f64)), lambda: run_closed_loop(sc.plant, ctrl, [1.0], 3),
                  lambda: CvxpyQP(3, 1, MPCSettings()),
                  lambda: CompensatedModel(sc.nominal, esn, torch.eye(3, dtype=f64), sc.B_z),
                  lambda: CvxpyQP(2, 1, MPCSettings(horizon=3)).solve(np.zeros((2, 2, 2)), np.zeros((3, 2, 1)),
                                                                    np.zeros((3, 2)), np.zeros(2), np.zeros(2))],
        "dtype/device": [lambda: esn(torch.zeros(5, 3)), lambda: esn(torch.zeros(5, 3, dtype=torch.long))],
        "non-finite": [lambda: esn(torch.tensor([[nan, 0.0, 0.0]], dtype=f64)),
                       lambda: esn.fit(torch.zeros(9, 3, dtype=f64), torch.full((9, 2), nan, dtype=f64)),
                       lambda: run_closed_loop(sc.plant, ctrl, [nan, 0.0], 3),
                       lambda: CvxpyQP(2, 1, MPCSettings(Q=np.diag([1.0, nan]))),
                       lambda: esn.set_input_normalisation(torch.zeros(3, dtype=f64),
                                                           torch.tensor([1.0, nan, 1.0], dtype=f64))],
        "out-of-range setting": [lambda: ESN(3, 2, 30, leak_rate=-0.1), lambda: ESN(3, 2, 30, leak_rate=2.0),
                                 lambda: ESN(3, 2, 30, spectral_radius=0.0), lambda: ESN(3, 2, 30, degree=31),
                                 lambda: ESN(3, 2, -1), lambda: ESN(3, 2, 30, ridge=-1.0),
                                 lambda: ESN(3, 2, 30, activation="relu6"),
                                 lambda: MPCSettings(horizon=0),
                                 lambda: CvxpyQP(2, 1, MPCSettings(Q=-np.eye(2))),
                                 lambda: CvxpyQP(2, 1, MPCSettings(R=np.zeros((1, 1)))),
                                 lambda: CvxpyQP(2, 1, MPCSettings(u_min=1.0, u_max=-1.0)),
                                 lambda: MPCSettings(backend="nope"),
                                 lambda: RLS(5, forgetting=0.0), lambda: RLS(5, ridge=0.0),
                                 lambda: MPCController(sc.nominal, sc.settings, sc.reference, sqp_iters=0),
                                 lambda: esn.fit(torch.zeros(9, 3, dtype=f64), torch.zeros(9, 2, dtype=f64),
                                                 washout=9),
                                 lambda: esn.set_input_normalisation(torch.zeros(3, dtype=f64),
                                                                     torch.tensor([1.0, -1.0, 1.0], dtype=f64))],
        "unknown name": [lambda: get_scenario("nope"), lambda: MPCSettings(terminal="lqr?")],
        "checkpoint": [lambda: load_checkpoint(tmp / "missing.pt"), lambda: load_checkpoint(tmp / "trunc.pt"),
                       lambda: load_checkpoint(tmp / "junk.pt"), lambda: load_checkpoint(tmp / "tampered.pt")],
    }


def bad_inputs() -> Counter:
    tried, typed = Counter(), Counter()
    with tempfile.TemporaryDirectory() as d:
        for kind, calls in catalogue(Path(d)).items():
            for call in calls:
                tried[kind] += 1
                try:
                    call()
                except TYPED as err:
                    typed[kind] += int(bool(str(err)))
                except Exception as err:  # noqa: BLE001 - counted as untyped
                    print(f"  untyped: {kind}: {type(err).__name__}: {err}")
                else:
                    print(f"  accepted silently: {kind}")
    print(f"\n{'bad input kind':<22} {'tried':>6} {'typed error':>12}")
    for kind in tried:
        print(f"{kind:<22} {tried[kind]:>6} {typed[kind]:>12}")
    print(f"{'total':<22} {sum(tried.values()):>6} {sum(typed.values()):>12}")
    return tried


def faults(seeds: int, prepare_ahead: bool = False) -> None:
    cfg = ExperimentConfig()
    if prepare_ahead:
        cfg = cfg.replace(prepare_ahead=True, shooting="multiple", jacobians="analytic")
    sc = get_scenario("physical")
    traj = collect(sc)
    Z, Y = residual_data(sc, traj)
    print(f"\n{'QP failure rate':>15} {'NaN meas.':>9} {'loops':>6} {'survived':>9} {'failures':>9} "
          f"{'fallbacks':>10} {'to nominal':>11} {'RLS skipped':>12} {'mean cost':>10}"
          + (f" {'prepared':>9}" if prepare_ahead else ""))
    for rate, n_nan in ((0.1, 0), (0.3, 0), (0.5, 0), (0.0, 10), (0.3, 10)):
        agg, survived, costs = Counter(), 0, []
        for seed in range(seeds):
            esn = build_residual(cfg, sc, Z)
            stats = fit_readout(cfg, esn, Z, Y).stats
            ctrl = make_compensated(cfg, sc, esn, stats, Y)
            rng = np.random.default_rng(seed)
            real = ctrl.qp.solve_from                           # every solve ends there, prepared or not

            def flaky(*a, real=real, rng=rng, rate=rate):
                if rng.random() < rate:
                    raise SolverFailure("injected")
                return real(*a)

            ctrl.qp.solve_from = flaky
            bad = set(rng.choice(np.arange(1, 100), size=n_nan, replace=False).tolist()) if n_nan else set()
            measure = lambda k, x, bad=bad: torch.full_like(x, float("nan")) if k in bad else x
            tr = run_closed_loop(sc.plant, ctrl, sc.x0, sc.steps, measure=measure)
            ok = bool(np.all(np.isfinite(tr.x)) and np.all(np.isfinite(tr.u)) and len(tr.u) == sc.steps)
            survived += ok
            costs.append(tr.cost)
            for key in ("solver_failures", "fallbacks", "fallback_controller", "skipped_observations", "prepared_steps"):
                agg[key] += tr.stats[key]
        print(f"{rate:>15.1f} {n_nan:>9} {seeds:>6} {survived:>9} {agg['solver_failures']:>9} {agg['fallbacks']:>10} "
              f"{agg['fallback_controller']:>11} {agg['skipped_observations']:>12} {np.mean(costs):>10.1f}"
              + (f" {agg['prepared_steps']:>9}" if prepare_ahead else ""))


def long_run(steps: int, F: int) -> None:
    print(f"\nRLS long run: {steps} updates, {F} features (reservoir states of a 1-input ESN on a random signal)")
    print(f"{'forgetting':>10} {'max |P-P^T|':>12} {'min eig':>11} {'trace':>11} {'max trace':>10} "
          f"{'rel. dev. from exact inverse':>28}")
    esn = ESN(1, 1, F - 1, input_to_readout=False, dtype=f64)
    g = torch.Generator().manual_seed(0)
    z = torch.randn(4000, 1, generator=g, dtype=f64)
    phi = esn.features(esn.run_reservoir(z), z)                             # (4000, F), cycled
    y = torch.sin(z.cumsum(0) * 0.3)
    for lam in (1.0, 0.999, 0.99):
        rls = RLS(F, forgetting=lam, ridge=1e-4, dtype=f64)
        w = torch.zeros(1, F, dtype=f64)
        for k in range(steps):
            rls.update(w, phi[k % 4000], y[k % 4000])
        cov = rls.covariance()
        eig = torch.linalg.eigvalsh(cov)
        dev = "-"
        if lam == 1.0:
            reps, rest = divmod(steps, 4000)
            G = reps * phi.T @ phi + phi[:rest].T @ phi[:rest] + 1e-4 * torch.eye(F, dtype=f64)
            exact = torch.linalg.inv(G)
            dev = f"{float((cov - exact).abs().max() / exact.abs().max()):.2e}"
        print(f"{lam:>10} {float((cov - cov.T).abs().max()):>12.1e} {float(eig.min()):>11.3e} "
              f"{float(cov.diagonal().sum()):>11.4e} {rls.max_trace:>10.3g} {dev:>28}")


def main() -> None:
    logging.getLogger("mpc").setLevel(logging.ERROR)      # the fallbacks' warnings, thousands of them
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rls-steps", type=int, default=100_000)
    p.add_argument("--features", type=int, default=301)
    p.add_argument("--seeds", type=int, default=3, help="loops per fault setting")
    p.add_argument("--prepare-ahead", action="store_true", help="fault loops with steps prepared ahead")
    p.add_argument("--only", nargs="+", choices=("inputs", "faults", "rls"), default=("inputs", "faults", "rls"))
    ns = p.parse_args()
    with limited_threads(1):
        if "inputs" in ns.only:
            bad_inputs()
        if "faults" in ns.only:
            faults(ns.seeds, ns.prepare_ahead)
        if "rls" in ns.only:
            long_run(ns.rls_steps, ns.features)


if __name__ == "__main__":
    main()
