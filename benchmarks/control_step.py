"""Control-step time split into its parts, for nominal and compensated MPC.

    python benchmarks/control_step.py                 # sizes 100 500 1500 5000, horizons 10 20 50
    python benchmarks/control_step.py --sizes 1500 --horizons 20

Parts (medians over --reps, milliseconds): ``rollout`` of the model along the
horizon (reservoir included), ``jacobians`` (``comp/auto``: one batched autograd
pass; ``comp/anal``: the closed form, ``jacobians="analytic"``; ``/ms``: multiple
shooting, the reservoir driven along the guessed states, ``shooting="multiple"``,
where ``comp/anal/ms`` times the readouts, Jacobians and offsets together),
``assign`` (parameter values / OSQP vectors), ``solve``, ``extract`` (solution
back to torch); ``step`` is the whole ``controller(x)`` call. References in the
same run: the CVXPY QP alone (assign + solve + read back) and the same QP
through OSQP's own interface with matrix updates (``OsqpQP.solve``).

``prepare`` and ``feedback``: the same controller with ``prepare_ahead=True``
(nominal and multiple-shooting rows), where ``controller.prepare()`` does what
of the next step does not need its measurement (the nominal model: all of the
linearisation and the QP's stage data; the compensated model: the reservoir
pass along the shifted plan), and the call (``feedback``, measurement to input)
does the rest: for the compensated model the readout's part of the
linearisation, then the QP loaded and solved from the measured state. ``fb/QP``
is feedback over the QP alone. (In a closed loop with online learning the RLS
update also waits for the measurement: see ``update_ms`` in ``metrics.json``.)
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from esn_torch import ESN
from mpc import CompensatedModel, MPCController, MPCSettings
from mpc.experiment.scenarios import get_scenario
from mpc.models import JACOBIANS, SHOOTINGS, stage_jacobians
from mpc.threads import limited_threads


def median_ms(fn, reps: int) -> float:
    fn()
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts) * 1e3)


def prepared_parts(ctrl, x, reps) -> dict:
    """Medians of ``ctrl.prepare()`` and of the call it prepares (``prepare_ahead=True``)."""
    ctrl.reset()
    ctrl(x)                                                           # a plan to prepare from
    prep, feed = [], []
    for _ in range(reps + 1):
        t0 = time.perf_counter()
        if not ctrl.prepare():
            raise RuntimeError("the benchmark's controller could not prepare a step")
        t1 = time.perf_counter()
        ctrl(x)
        t2 = time.perf_counter()
        prep.append(t1 - t0)
        feed.append(t2 - t1)
    return {"prepare": float(np.median(prep[1:]) * 1e3), "feedback": float(np.median(feed[1:]) * 1e3)}


def parts(model, ctrl, x, reps):
    U = torch.zeros(ctrl.N, model.n_u, dtype=torch.float64)
    X, ctx = model.rollout(x, U)
    compensated = isinstance(model, CompensatedModel)
    multiple = compensated and model.shooting.preparable
    if multiple:                                     # the reservoir along a guess (here: the rollout)
        out = {"rollout": median_ms(lambda: model.stages_along(X, U), reps)}
    elif compensated:
        out = {"rollout": median_ms(lambda: model.rollout_stages(x, U), reps)}
    else:
        out = {"rollout": median_ms(lambda: model.rollout(x, U), reps)}
    if hasattr(model, "A"):
        out["jacobians"] = 0.0
    elif compensated:
        if multiple:                                 # readouts, Jacobians and offsets in one
            rec = model.stages_along(X, U)
            out["jacobians"] = median_ms(lambda: model.finish_linearization(rec), reps)
        else:
            rec = model.rollout_stages(x, U)
            out["jacobians"] = median_ms(lambda: model.jacobians(model, rec), reps)
    else:
        out["jacobians"] = median_ms(lambda: stage_jacobians(model.stage, X[:-1], U, ctx), reps)
    lin = model.linearize(x, U, X)
    A, B, c = (t.numpy() for t in (lin.A, lin.B, lin.c))
    qp, x0, r = ctrl.qp, x.numpy(), np.zeros(model.n_x)
    if hasattr(qp, "problem"):
        out["assign"] = median_ms(lambda: qp.load(A, B, c, r), reps)
        qp.solve_from(x0)                            # x0 stored too
        out["solve"] = median_ms(lambda: qp.problem.solve(solver=qp.settings.solver, warm_start=True,
                                                          **qp.solver_options), reps)
        out["extract"] = median_ms(lambda: (qp._u.value.T.copy(), qp._x.value.T.copy()), reps)
    else:
        out["assign+solve"] = median_ms(lambda: qp.solve(A, B, c, x0, r), reps)
    out["qp_alone"] = median_ms(lambda: qp.solve(A, B, c, x0, r), reps)
    ctrl.reset()
    out["step"] = median_ms(lambda: ctrl(x), reps)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", type=int, nargs="+", default=[100, 500, 1500, 5000])
    p.add_argument("--horizons", type=int, nargs="+", default=[10, 20, 50])
    p.add_argument("--backends", nargs="+", default=["cvxpy", "osqp"])
    p.add_argument("--jacobians", nargs="+", default=["autograd", "analytic"], choices=JACOBIANS,
                   help="compensated models' Jacobians (one row each)")
    p.add_argument("--shooting", nargs="+", default=["single", "multiple"], choices=SHOOTINGS,
                   help="compensated models' linearisation points (one row each; '/ms': multiple)")
    p.add_argument("--reps", type=int, default=30)
    ns = p.parse_args()
    with limited_threads(1):
        run(ns)


def run(ns) -> None:
    sc = get_scenario("physical")
    x = torch.tensor([10.0, 0.0], dtype=torch.float64)
    cols = ["rollout", "jacobians", "assign", "solve", "extract", "assign+solve", "qp_alone", "step", "prepare",
            "feedback"]
    print(f"{'backend':<7} {'model':<12} {'N_r':>5} {'N':>3} " + " ".join(f"{c:>12}" for c in cols)
          + "  step/QP  fb/QP")
    for backend in ns.backends:
        for N in ns.horizons:
            settings = MPCSettings(horizon=N, Q=sc.settings.Q, R=sc.settings.R, u_min=-50.0, u_max=50.0,
                                   backend=backend)
            rows = [("nominal", 0, sc.nominal)]
            for nr in ns.sizes:
                esn = ESN(3, 2, nr, dtype=torch.float64)
                esn.w_out.normal_(0, 0.01, generator=torch.Generator().manual_seed(0))
                bound = torch.ones(2, dtype=torch.float64)          # the guard is on in the pipeline
                for jac in ns.jacobians:
                    for shoot in ns.shooting:
                        rows.append((f"comp/{jac[:4]}" + ("/ms" if shoot == "multiple" else ""), nr,
                                     CompensatedModel(sc.nominal, esn, sc.B_n, sc.B_z, bound, jacobians=jac,
                                                      shooting=shoot)))
            for name, nr, model in rows:
                ctrl = MPCController(model, settings, sc.reference, terminal_model=sc.nominal)
                res = parts(model, ctrl, x, ns.reps)
                if model.preparable:                         # single shooting: its rollout needs the readout
                    ahead = MPCController(model, settings, sc.reference, terminal_model=sc.nominal,
                                          prepare_ahead=True)
                    res.update(prepared_parts(ahead, x, ns.reps))
                cells = " ".join(f"{res[c]:>12.3f}" if c in res else f"{'-':>12}" for c in cols)
                fb = f"{res['feedback'] / res['qp_alone']:>5.2f}" if "feedback" in res else f"{'-':>5}"
                print(f"{backend:<7} {name:<12} {nr:>5} {N:>3} {cells}  {res['step'] / res['qp_alone']:>7.2f}  {fb}",
                      flush=True)


if __name__ == "__main__":
    main()
