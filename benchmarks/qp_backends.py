"""Every QP backend on the same MPC problems: build time, load, solve, the whole re-solve, and the QP's size.

    python benchmarks/qp_backends.py                   # three problem shapes, every backend
    python benchmarks/qp_backends.py --reps 500

Problems: random stable time-varying stage models (new ones every solve, as a linearising
controller gives them), a new initial state every solve, hard input bounds; ``+soft`` adds
soft state bounds that bind. Shapes: the default scenarios' ``n_x = 2, n_u = 1, N = 20`` and a
reactor's ``n_x = 4, n_u = 2, N = 20``. Each backend is built once and re-solved (``load`` then
``solve_from``); medians in milliseconds over ``--reps`` solves, all backends interleaved
solve by solve. ``max |du|`` is the largest input difference from CVXPY/CLARABEL at tight
tolerances on the same problems (every tenth); ``failed``: solves that gave no plan (the
solver's status), left out of the times.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from mpc import SolverFailure
from mpc.qp import MPCSettings, make_qp
from mpc.threads import limited_threads

TIGHT = dict(tol_gap_abs=1e-11, tol_gap_rel=1e-11, tol_feas=1e-11, tol_ktratio=1e-9)
SHAPES = {"2x1 N=20": (2, 1, 20, False), "2x1 N=20 +soft": (2, 1, 20, True), "4x2 N=20 +soft": (4, 2, 20, True)}


def problems(nx, nu, N, count, seed=0):
    rng = np.random.default_rng(seed)
    base = np.eye(nx) + 0.05 * rng.standard_normal((nx, nx))
    base /= max(1.0, np.abs(np.linalg.eigvals(base)).max())
    Bb = 0.3 * rng.standard_normal((nx, nu))
    for i in range(count):
        A = base + 0.01 * rng.standard_normal((N, nx, nx))
        B = Bb + 0.01 * rng.standard_normal((N, nx, nu))
        c = 0.01 * rng.standard_normal((N, nx))
        x0 = 3.0 * np.cos(0.3 * i + np.arange(nx))
        yield A, B, c, x0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--reps", type=int, default=300)
    p.add_argument("--backends", nargs="+", default=["cvxpy", "osqp", "daqp"])
    ns = p.parse_args()
    print(f"{'problem':<16} {'backend':<7} {'vars':>5} {'rows':>5} {'build ms':>9} {'load':>7} {'solve':>7} "
          f"{'whole':>7} {'max |du|':>9} {'failed':>7}")
    with limited_threads(1):
        for label, (nx, nu, N, soft) in SHAPES.items():
            kw = dict(horizon=N, Q=np.eye(nx), R=0.1 * np.eye(nu), u_min=-1.0, u_max=1.0)
            if soft:
                kw.update(x_min=-2.0, x_max=2.0)
            qps, built = {}, {}
            for be in ns.backends:
                t0 = time.perf_counter()
                qps[be] = make_qp(nx, nu, MPCSettings(**kw, backend=be))
                built[be] = (time.perf_counter() - t0) * 1e3
            ref = make_qp(nx, nu, MPCSettings(**kw, backend="cvxpy", solver="CLARABEL", solver_options=TIGHT))
            times = {be: [] for be in ns.backends}
            err = {be: 0.0 for be in ns.backends}
            failed = {be: 0 for be in ns.backends}
            r = np.zeros(nx)
            for i, (A, B, c, x0) in enumerate(problems(nx, nu, N, ns.reps + 5)):
                u_ref = ref.solve(A, B, c, x0, r).u if i % 10 == 0 else None
                for be, qp in qps.items():
                    t0 = time.perf_counter()
                    qp.load(A, B, c, r)
                    t1 = time.perf_counter()
                    try:
                        sol = qp.solve_from(x0)
                    except SolverFailure:
                        failed[be] += 1
                        continue
                    t2 = time.perf_counter()
                    if i >= 5:
                        times[be].append((t1 - t0, t2 - t1))
                    if u_ref is not None:
                        err[be] = max(err[be], float(np.abs(sol.u - u_ref).max()))
            for be, qp in qps.items():
                t = np.array(times[be]) * 1e3
                load, solve = np.median(t[:, 0]), np.median(t[:, 1])
                whole = np.median(t.sum(1))
                nvar, nrow = size(qp, nx, nu, N)
                print(f"{label:<16} {be:<7} {nvar:>5} {nrow:>5} {built[be]:>9.1f} {load:>7.3f} {solve:>7.3f} "
                      f"{whole:>7.3f} {err[be]:>9.1e} {failed[be]:>7}")


def size(qp, nx, nu, N) -> tuple[int, int]:
    """Variables and constraint rows of the problem the backend's solver sees."""
    name = type(qp).__name__
    if name == "CondensedQP":
        return qp.nU, qp.nU + qp.nS                                       # simple bounds + soft rows
    if name == "OsqpQP":
        return qp.nX + qp.nU + qp.nS, len(qp.l)
    prob = qp.problem
    return sum(v.size for v in prob.variables()), sum(c.size for c in prob.constraints)


if __name__ == "__main__":
    main()
