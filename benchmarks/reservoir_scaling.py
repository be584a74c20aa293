"""Memory and time of one reservoir step from 1,000 to 100,000 units.

    python benchmarks/reservoir_scaling.py [--sizes 1000 3000 10000 30000 100000] [--build-reps 1]

Memory: bytes held by the network's buffers (reservoir indices and weights,
input weights, bias, normalisation, readout), which should grow linearly in
the number of units; time: median of ``--reps`` calls of ``esn.step`` on one
state (batch 1, float64) and on a batch of 32; build: construction time
(median of ``--build-reps`` constructions, seeds 0, 1, ...), including the
spectral radius (Krylov-Schur on a power of ``W``, see
``esn_torch.reservoir.spectral_radius``), which is most of it at 1e4 units and up.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from esn_torch import ESN


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", type=int, nargs="+", default=[1000, 3000, 10000, 30000, 100000])
    p.add_argument("--reps", type=int, default=200)
    p.add_argument("--build-reps", type=int, default=1, help="constructions per size (seeds 0, 1, ...); median")
    ns = p.parse_args()
    print(f"{'units':>8} {'buffers MB':>11} {'bytes/unit':>11} {'build s':>8} {'step ms (B=1)':>14} {'step ms (B=32)':>15}")
    for n in ns.sizes:
        builds = []
        for seed in range(ns.build_reps):
            t0 = time.perf_counter()
            esn = ESN(3, 2, n, degree=3, seed=seed, dtype=torch.float64, start="zero")
            builds.append(time.perf_counter() - t0)
        build = float(np.median(builds))
        mem = sum(b.numel() * b.element_size() for b in esn.buffers())
        row = []
        with torch.no_grad():
            for B in (1, 32):
                s, z = esn.initial_state(B), torch.randn(B, 3, dtype=torch.float64)
                for _ in range(10):
                    s = esn.step(z, s)
                ts = []
                for _ in range(ns.reps):
                    t1 = time.perf_counter()
                    s = esn.step(z, s)
                    ts.append(time.perf_counter() - t1)
                row.append(np.median(ts) * 1e3)
        print(f"{n:>8} {mem / 1e6:>11.2f} {mem / n:>11.1f} {build:>8.2f} {row[0]:>14.3f} {row[1]:>15.3f}", flush=True)


if __name__ == "__main__":
    main()
