"""The checked trust's rollouts: compiled against the torch loop they replace, interleaved.

    python benchmarks/check_rollout.py                       # 200, 300 and 1500 units, 3 runs
    python benchmarks/check_rollout.py --sizes 300 --runs 5

At a step where the one-step trust weights form a hybrid, :class:`mpc.CheckedTrust` predicts
its window (the MPC's horizon, 20 steps) open loop three times, once for each candidate
weighting of the residual: ``CompensatedModel.predict(x0, U, s0, scale=(3, n_d))``. That
rollout lies between the measurement and the input. The model here is the spring-damper's
compensated model with a guard and a random readout; each run times ``--reps`` calls of the
compiled path (:func:`mpc.models.kernels.predict`) and of the torch loop, alternated call by
call, and prints their medians (ms) and ratio; the range over the runs ends the table. Both
paths' predictions are compared first.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from esn_torch import ESN
from mpc import CompensatedModel
from mpc.experiment.plants import euler_spring_damper
from mpc.models import kernels
from mpc.threads import limited_threads


def model_of(size: int) -> CompensatedModel:
    f64 = torch.float64
    g = torch.Generator().manual_seed(size)
    esn = ESN(3, 2, size, seed=1, dtype=f64)
    esn.w_out.copy_(0.05 * torch.randn(esn.w_out.shape, generator=g, dtype=f64))
    return CompensatedModel(euler_spring_damper(1, 10, 0.5, 0.1), esn, torch.eye(2, dtype=f64),
                            torch.eye(3, dtype=f64), residual_bound=torch.tensor([0.5, 0.5], dtype=f64))


def one_run(model: CompensatedModel, horizon: int, reps: int) -> tuple[float, float]:
    f64 = torch.float64
    g = torch.Generator().manual_seed(0)
    x0, U = torch.randn(1, 2, generator=g, dtype=f64), torch.randn(1, horizon, 1, generator=g, dtype=f64)
    s0 = 0.3 * torch.randn(1, model.esn.reservoir_size, generator=g, dtype=f64)
    scale = torch.tensor([[0.05, 1.0], [1.0, 1.0], [0.05, 0.05]], dtype=f64)
    times = {True: [], False: []}
    out, enabled = {}, kernels.ENABLED
    try:
        for k in range(reps + 2):
            for compiled in (True, False):
                kernels.ENABLED = compiled
                t = time.perf_counter()
                out[compiled] = model.predict(x0, U, s0, scale=scale)
                if k >= 2:                                                 # two calls to warm up
                    times[compiled].append(time.perf_counter() - t)
    finally:
        kernels.ENABLED = enabled
    err = float((out[True] - out[False]).abs().max())
    if not err < 1e-9:
        raise SystemExit(f"the compiled rollout differs from the torch loop by {err:.3g}")
    return float(np.median(times[True])) * 1e3, float(np.median(times[False])) * 1e3


def main() -> None:
    if not kernels.ENABLED:
        raise SystemExit("check_rollout.py compares the compiled rollout with the torch loop: it needs numba")
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[200, 300, 1500])
    ap.add_argument("--horizon", type=int, default=20)
    ap.add_argument("--reps", type=int, default=100)
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args()
    with limited_threads(1):
        print(f"{'units':>6} {'run':>4} {'compiled ms':>12} {'torch ms':>9} {'ratio':>6}")
        for size in args.sizes:
            model = model_of(size)
            ratios = []
            for r in range(args.runs):
                c, t = one_run(model, args.horizon, args.reps)
                ratios.append(t / c)
                print(f"{size:6d} {r:4d} {c:12.3f} {t:9.3f} {t / c:6.1f}")
            print(f"{size:6d} torch / compiled over {args.runs} runs: {min(ratios):.1f}-{max(ratios):.1f}x")


if __name__ == "__main__":
    main()
