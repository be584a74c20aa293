"""Measurement-to-input time of whole closed loops, against the QP alone, interleaved step by step.

    python benchmarks/step_ratio.py                                     # 1500 and 300 units, every backend
    python benchmarks/step_ratio.py --sizes 300 --backends cvxpy --with-previous

Each controller is built as ``evaluate.py`` builds it (phase 1, the fit, online RLS, the
scenario's settings) and run on the true plant. All loops advance together, one step each
in turn. Just before and just after each controller's step a second QP of the same settings
(its own warm start) is loaded with the stage models and initial state that the controller's
QP got last and solved: the **QP alone** is the mean of those two solves, timed in the same
instant as the step it is compared with (one before, one after, so that neither side always
runs with the code hot in the caches). Per step:

- ``feedback``: ``controller(y)``, from the measurement to the input (the linearisation's
  part that needs the measurement or the new readout, the QP loaded and solved);
- ``update``: ``model.observe``, the RLS correction that the next step waits for (with
  ``learn_after_input`` it runs after the input is out, and the next step's preparation waits
  for it instead);
- ``m2i = update + feedback``: measurement to input (``feedback`` alone with ``learn_after_input``);
- the ratios ``feedback / QP`` and ``m2i / QP`` of the same step; medians over all steps of
  all ``--reps`` runs are printed (per-step ratios, so a slow moment hits both sides).

``--with-reference-update`` adds each default controller with its update on the numpy and
torch path (the reference of the compiled call), in the same interleaved run.
``--with-learn-after-input`` adds each default controller with ``learn_after_input`` (the model
learns after the input is out, so measurement to input is the prepared QP's solve), in the same
interleaved run. ``--with-fold-ahead`` adds each with ``fold_ahead`` (the readout's products
prepared for the readout the update will give; measurement to input is the update and the
finishing from ``s`` alone, the condensing and the solve); it is the default, so compare it
with ``--set fold_ahead=false`` for the default rows. ``--with-jacobians-ahead`` adds each with ``jacobians_ahead`` (the Jacobians
prepared with the readout before the update; measurement to input is the update, the offsets,
the QP's linear term and its solve). ``--with-previous`` adds the previous default controller (300 units, degree 3, spectral
radius 1, leak rate 0.4, zero start, washout 10, cross-validated ridge, single shooting,
Jacobians through the stage's graph, nothing prepared ahead) to every size, in the same
interleaved run.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from mpc.experiment import ExperimentConfig
from mpc.experiment.config import overrides_from_strings
from mpc.experiment.pipeline import collect_all, fit_esn, make_compensated, scenario_for
from mpc.qp import make_qp, terminal_weight
from mpc.threads import limited_threads

PREVIOUS = {"reservoir_size": 300, "degree": 3, "spectral_radius": 1.0, "leak_rate": 0.4, "input_scaling": 1.0,
            "start": "zero", "washout": 10, "ridge_select": "cv", "shooting": "single", "prepare_ahead": False,
            "jacobians": "graph"}


class Recording:
    """A QP that passes every call on and keeps the arguments of the last ``load`` and ``solve_from``."""

    def __init__(self, qp) -> None:
        self.qp, self.loaded, self.start = qp, None, None
        if hasattr(qp, "load_offsets"):                                   # only where the QP has it
            self.load_offsets = self._load_offsets

    def __getattr__(self, name):
        return getattr(self.qp, name)

    def load(self, *args):
        self.loaded = args
        return self.qp.load(*args)

    def _load_offsets(self, c):
        self.loaded = (*self.loaded[:2], c, *self.loaded[3:])              # the shadow loads it all
        return self.qp.load_offsets(c)

    def solve_from(self, *args):
        self.start = args
        return self.qp.solve_from(*args)


class Loop:
    """One closed loop, stepped by hand in the order of :func:`mpc.run_closed_loop`."""

    def __init__(self, name: str, cfg: ExperimentConfig, compiled_update: bool = True) -> None:
        self.name, self.cfg, self.compiled_update = name, cfg, compiled_update
        sc = self.sc = scenario_for(cfg)
        trajs, Zs, Ys = collect_all(cfg, sc)
        fitted = fit_esn(cfg, sc, Zs, Ys, trajs=trajs)
        esn, stats, cfg = fitted.net, fitted.stats, fitted.config
        self.esn0, self.stats0, self.Ys = esn, stats, Ys
        self.shadow = make_qp(sc.plant.n_x, sc.plant.n_u, sc.settings,
                              terminal_weight(sc.settings, sc.nominal.A.numpy(), sc.nominal.B.numpy()))
        self.rows: list[tuple[float, ...]] = []     # (feedback, update in m2i, qp, update) ms

    def reset(self) -> None:
        import copy
        self.ctrl = make_compensated(self.cfg, self.sc, copy.deepcopy(self.esn0), self.stats0, self.Ys)
        self.ctrl.qp = Recording(self.ctrl.qp)
        self.model = self.ctrl.model
        if not self.compiled_update:                                      # the reference path of observe
            self.model._observe_compiled = lambda e, x_next: False
        self.x = torch.as_tensor(self.sc.x0, dtype=torch.float64)
        self.ctrl.reset()
        self.model.reset(self.x)
        self.k, self.update_ms, self.pending = 0, 0.0, None

    def qp_alone(self) -> float | None:
        """The shadow QP loaded and solved with what the controller's QP got last, in ms."""
        qp = self.ctrl.qp
        if qp.loaded is None or qp.start is None:
            return None
        t0 = time.perf_counter()
        self.shadow.load(*qp.loaded)
        self.shadow.solve_from(*qp.start)
        return (time.perf_counter() - t0) * 1e3

    @torch.no_grad()
    def step(self) -> None:
        ctrl, model, y = self.ctrl, self.model, self.x
        before = self.qp_alone()                                # the last step's QP, just before this step
        t0 = time.perf_counter()
        u = ctrl(y)
        feedback = (time.perf_counter() - t0) * 1e3
        after = self.qp_alone()                                 # this step's QP, just after it
        late = ctrl.learn_after_input                           # the update after the input: not in m2i
        if self.pending is not None:
            t0 = time.perf_counter()
            model.observe(*self.pending)
            self.update_ms = (time.perf_counter() - t0) * 1e3
            self.pending = None
        if self.k and before is not None and after is not None:  # the first step builds the plan: not counted
            self.rows.append((feedback, 0.0 if late else self.update_ms, 0.5 * (before + after), self.update_ms))
        x_pred = model(y, u)
        model.expect(y, u)
        early = ctrl.prepares_before_learning                   # prepared before the model learns
        if early and self.k + 1 < self.sc.steps:
            ctrl.prepare(x_pred)
        x_next = self.sc.plant.stage(self.x, u)
        if late:
            self.pending = (y, u, x_next)
        else:
            t0 = time.perf_counter()
            model.observe(y, u, x_next)
            self.update_ms = (time.perf_counter() - t0) * 1e3
        self.k += 1
        if self.k < self.sc.steps and not early:
            ctrl.prepare(x_pred)
        self.x = x_next

    def summary(self) -> dict:
        a = np.array(self.rows)
        fb, up, qp = a[:, 0], a[:, 1], a[:, 2]
        return {"feedback_ms": float(np.median(fb)), "update_ms": float(np.median(a[:, 3])),
                "m2i_ms": float(np.median(fb + up)), "qp_ms": float(np.median(qp)),
                "feedback_over_qp": float(np.median(fb / qp)), "m2i_over_qp": float(np.median((fb + up) / qp)),
                "steps": len(a)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="physical")
    p.add_argument("--sizes", type=int, nargs="+", default=[1500, 300])
    p.add_argument("--backends", nargs="+", default=["cvxpy", "osqp", "daqp"])
    p.add_argument("--reps", type=int, default=3, help="closed-loop runs of every controller")
    p.add_argument("--with-previous", action="store_true", help="add the previous default controller")
    p.add_argument("--with-reference-update", action="store_true",
                   help="add each default controller with its update (target, RLS, trust) on the numpy and torch "
                        "path in place of the compiled call")
    p.add_argument("--with-learn-after-input", action="store_true",
                   help="add each default controller with learn_after_input (the readout folded in before the "
                        "measurement, the model learning after the input), in the same interleaved run")
    p.add_argument("--with-jacobians-ahead", action="store_true",
                   help="add each default controller with jacobians_ahead (the readout folded into the Jacobians "
                        "before the measurement, the offsets formed again after the update), in the same run")
    p.add_argument("--with-fold-ahead", action="store_true",
                   help="add each default controller with fold_ahead (the readout's products formed before the "
                        "measurement for the readout its RLS update will give), in the same run; fold_ahead is the "
                        "default, so give --set fold_ahead=false for the default rows")
    p.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE", help="settings of the default rows")
    ns = p.parse_args()
    extra = overrides_from_strings(ns.set)
    with limited_threads(1):
        loops = []
        for backend in ns.backends:
            for n in ns.sizes:
                base = ExperimentConfig(scenario=ns.scenario).replace(backend=backend)
                loops.append(Loop(f"{backend} default {n}", base.replace(reservoir_size=n, **extra)))
                if ns.with_learn_after_input:
                    loops.append(Loop(f"{backend} learn late {n}",
                                      base.replace(reservoir_size=n, **(extra | {"learn_after_input": True}))))
                if ns.with_fold_ahead:
                    loops.append(Loop(f"{backend} fold ahead {n}",
                                      base.replace(reservoir_size=n, **(extra | {"fold_ahead": True}))))
                if ns.with_jacobians_ahead:
                    loops.append(Loop(f"{backend} jac. ahead {n}",
                                      base.replace(reservoir_size=n, **(extra | {"jacobians_ahead": True}))))
                if ns.with_reference_update:
                    loops.append(Loop(f"{backend} ref. update {n}", base.replace(reservoir_size=n, **extra),
                                      compiled_update=False))
            if ns.with_previous:
                loops.append(Loop(f"{backend} previous 300", base.replace(**PREVIOUS)))
        for _ in range(ns.reps):
            for lp in loops:
                lp.reset()
            for _k in range(loops[0].sc.steps):
                for lp in loops:
                    lp.step()
    print(f"{'controller':<22} {'feedback':>9} {'update':>7} {'m2i':>7} {'QP alone':>9} {'fb/QP':>6} {'m2i/QP':>7}")
    for lp in loops:
        s = lp.summary()
        print(f"{lp.name:<22} {s['feedback_ms']:>9.3f} {s['update_ms']:>7.3f} {s['m2i_ms']:>7.3f} "
              f"{s['qp_ms']:>9.3f} {s['feedback_over_qp']:>6.2f} {s['m2i_over_qp']:>7.2f}")
    by = {lp.name: lp for lp in loops}
    if ns.with_reference_update:
        for backend in ns.backends:
            for n in ns.sizes:
                cur, ref = (np.array(by[f"{backend} {kind} {n}"].rows) for kind in ("default", "ref. update"))
                m = min(len(ref), len(cur))
                print(f"{backend} {n}: compiled / reference update, median of step ratios: update "
                      f"{np.median(cur[:m, 3] / ref[:m, 3]):.2f}, measurement to input "
                      f"{np.median((cur[:m, 0] + cur[:m, 1]) / (ref[:m, 0] + ref[:m, 1])):.2f}")
    if ns.with_previous:
        for backend in ns.backends:
            prev = np.array(by[f"{backend} previous 300"].rows)
            for n in ns.sizes:
                cur = np.array(by[f"{backend} default {n}"].rows)
                m = min(len(prev), len(cur))
                r = (cur[:m, 0] + cur[:m, 1]) / (prev[:m, 0] + prev[:m, 1])
                print(f"{backend}: default {n} / previous default, measurement to input, median of step ratios: "
                      f"{np.median(r):.2f}")


if __name__ == "__main__":
    main()
