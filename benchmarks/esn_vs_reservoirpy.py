"""ESN fit/prediction on Mackey-Glass and the RLS step, against ReservoirPy 0.4 in the same run.

    pip install -r benchmarks/requirements.txt
    python benchmarks/esn_vs_reservoirpy.py [--reps 3]

Task: one-step prediction of the Mackey-Glass series (tau = 17, 10,000
samples), 7,000 training steps with a warm-up of 100, then the remaining
steps predicted with the reservoir carried on from training. Both networks:
1500 units, spectral radius 1, leak 0.4, ridge 1e-4, about 3 connections per
unit (ReservoirPy: rc_connectivity = 3/1500), input scaling 1, float64, the
readout on [1; reservoir state]. The runs are interleaved rep by rep (ours, ReservoirPy,
ours, ...) after one untimed warm-up run of each library; times are medians over ``--reps``
runs and the speed-ups medians of the per-rep ratios.
RLS: the time of one online update with 1500 features (ours: 1501 with the
bias), ours against ReservoirPy's RLS node (``partial_fit`` of one sample and,
for reference, its internal ``_learning_step``).
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from mackey_glass import mackey_glass

from esn_torch import ESN

UNITS, SR, LR, RIDGE, DEGREE, TRAIN, WARMUP, SAMPLES = 1500, 1.0, 0.4, 1e-4, 3, 7000, 100, 10000


def nrmse(pred: np.ndarray, y: np.ndarray) -> float:
    return float(np.sqrt(np.mean((pred - y) ** 2)) / np.std(y))


def ours(series, seed, input_to_readout=False):
    z = torch.as_tensor(series[:-1, None])
    y = torch.as_tensor(series[1:, None])
    esn = ESN(1, 1, UNITS, degree=DEGREE, spectral_radius=SR, leak_rate=LR, ridge=RIDGE, input_scaling=1.0,
              bias_scaling=1.0, input_to_readout=input_to_readout, seed=seed, dtype=torch.float64, start="zero")
    t0 = time.perf_counter()
    stats = esn.fit(z[:TRAIN], y[:TRAIN], washout=WARMUP)
    t_fit = time.perf_counter() - t0
    t0 = time.perf_counter()
    with torch.no_grad():                            # carry on from the state at the end of training
        pred, _ = esn(z[TRAIN:], stats.last_states[0][0])
    t_pred = time.perf_counter() - t0
    return t_fit, t_pred, nrmse(pred.numpy()[:, 0], y[TRAIN:].numpy()[:, 0])


def reservoirpy_run(series, seed):
    from reservoirpy.nodes import Reservoir, Ridge
    res = Reservoir(UNITS, lr=LR, sr=SR, input_scaling=1.0, rc_connectivity=DEGREE / UNITS, seed=seed)
    model = res >> Ridge(ridge=RIDGE)
    X, Y = series[:-1, None], series[1:, None]
    t0 = time.perf_counter()
    model.fit(X[:TRAIN], Y[:TRAIN], warmup=WARMUP)
    t_fit = time.perf_counter() - t0
    t0 = time.perf_counter()
    pred = model.run(X[TRAIN:])
    t_pred = time.perf_counter() - t0
    return t_fit, t_pred, nrmse(np.asarray(pred)[:, 0], Y[TRAIN:, 0])


def rls_ours(reps, forgetting=1.0):
    from esn_torch import RLS
    g = torch.Generator().manual_seed(0)
    phi = torch.randn(reps + 10, UNITS + 1, generator=g, dtype=torch.float64) * 0.3
    y = torch.randn(reps + 10, 1, generator=g, dtype=torch.float64)
    rls = RLS(UNITS + 1, ridge=1e-6, forgetting=forgetting, dtype=torch.float64)
    w = torch.zeros(1, UNITS + 1, dtype=torch.float64)
    ts = []
    for k in range(reps + 10):
        t0 = time.perf_counter()
        rls.update(w, phi[k], y[k])
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts[10:]) * 1e3)


def rls_reservoirpy(reps):
    from reservoirpy.nodes import RLS
    rng = np.random.default_rng(0)
    X, Y = rng.standard_normal((reps + 10, UNITS)) * 0.3, rng.standard_normal((reps + 10, 1))
    node = RLS(alpha=1e-6)
    node.partial_fit(X[:1], Y[:1])
    public, internal = [], []
    for k in range(1, reps + 10):
        t0 = time.perf_counter()
        node.partial_fit(X[k:k + 1], Y[k:k + 1])
        public.append(time.perf_counter() - t0)
    for k in range(reps):
        t0 = time.perf_counter()
        node._learning_step(X[k], Y[k])
        internal.append(time.perf_counter() - t0)
    return float(np.median(public[10:]) * 1e3), float(np.median(internal) * 1e3)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--reps", type=int, default=3, help="runs of each fit (seeds 0..reps-1)")
    p.add_argument("--rls-steps", type=int, default=200)
    ns = p.parse_args()
    series = mackey_glass(SAMPLES)
    try:
        import reservoirpy
        have_rpy = True
        print(f"reservoirpy {reservoirpy.__version__}, torch {torch.__version__}, {torch.get_num_threads()} threads")
    except ImportError:
        have_rpy = False
        print("reservoirpy not installed (pip install -r benchmarks/requirements.txt): ours only")
    ours(series, 0)                                  # warm-up runs, untimed: thread pools, first-touch pages
    if have_rpy:
        reservoirpy_run(series, 0)
    # Interleaved rep by rep (ours, theirs, ours, ...), so that a background load hits both sides;
    # the speed-ups are medians of the per-rep ratios.
    runs = {"esn_torch": [], "esn_torch (+input to readout)": [], "reservoirpy": []}
    for s in range(ns.reps):
        runs["esn_torch"].append(ours(series, s))
        if have_rpy:
            runs["reservoirpy"].append(reservoirpy_run(series, s))
        runs["esn_torch (+input to readout)"].append(ours(series, s, True))
    runs = {k: v for k, v in runs.items() if v}
    print(f"\nMackey-Glass one-step prediction, {UNITS} units, {TRAIN} training steps, medians of {ns.reps}")
    print(f"{'library':<30} {'fit s':>8} {'predict s':>10} {'test NRMSE':>12}")
    for name, rows in runs.items():
        a = np.median(np.array(rows), axis=0)
        print(f"{name:<30} {a[0]:>8.3f} {a[1]:>10.3f} {a[2]:>12.3e}")
    if have_rpy:
        o, r = np.array(runs["esn_torch"]), np.array(runs["reservoirpy"])
        fit, pred = r[:, 0] / o[:, 0], r[:, 1] / o[:, 1]
        print(f"speed-up over reservoirpy, median of per-rep ratios: fit {np.median(fit):.2f}x "
              f"(reps {np.round(fit, 2).tolist()}), prediction {np.median(pred):.2f}x (reps {np.round(pred, 2).tolist()})")
    print(f"\nRLS update, {UNITS} features, median of {ns.rls_steps} steps")
    t_ours = rls_ours(ns.rls_steps)
    print(f"{'esn_torch RLS.update':<36} {t_ours:>8.3f} ms")
    print(f"{'esn_torch RLS.update, forgetting 0.99':<36} {rls_ours(ns.rls_steps, 0.99):>8.3f} ms")
    if have_rpy:
        pub, internal = rls_reservoirpy(ns.rls_steps)
        print(f"{'reservoirpy RLS.partial_fit (1 step)':<36} {pub:>8.3f} ms   ({pub / t_ours:.1f}x ours)")
        print(f"{'reservoirpy RLS._learning_step':<36} {internal:>8.3f} ms   ({internal / t_ours:.1f}x ours)")


if __name__ == "__main__":
    main()
