"""The paper's three phases as functions the scripts (and users) call.

1. :func:`collect` - nominal MPC on the true plant, recording the transitions.
2. :func:`residual_data`, :func:`build_esn`, :func:`fit_readout` - the ESN's
   inputs ``z_k = B_z [x_k; u_k]`` and targets ``pinv(B_n) mu_{k+1}``, with
   ``mu_{k+1} = x_{k+1} - f_nom(x_k, u_k)``, and the offline fit.
3. :func:`make_controllers` / :func:`evaluate` - nominal, compensated (with
   online RLS) and oracle controllers in the closed loop.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import torch

from esn_torch import ESN, RLS, Statistics

from .config import ExperimentConfig
from .controller import MPCController
from .loop import Trajectory, run_closed_loop
from .models import CompensatedModel
from .scenarios import Scenario, get_scenario

#: Floor on the per-input standard deviation used to normalise ESN inputs, so
#: that an input that never moved in the training data is not blown up.
MIN_INPUT_STD = 1e-6

CONTROLLERS = ("nominal", "compensated", "oracle")

#: Noise seeds of the evaluation runs differ from those of phase 1 (``seed * 1000 + i``).
EVAL_NOISE_SEED = 10**6


def scenario_for(cfg: ExperimentConfig) -> Scenario:
    return get_scenario(cfg.scenario, horizon=cfg.horizon, steps=cfg.steps or None, backend=cfg.backend,
                        measurement_noise=cfg.measurement_noise or None, process_noise=cfg.process_noise or None,
                        qp_time_limit=cfg.qp_time_limit or None)


def noise(sc: Scenario, seed: int) -> dict:
    """``measure``/``disturb`` hooks for :func:`run_closed_loop` adding the scenario's Gaussian noise.

    Standard deviations are ``measurement_noise`` and ``process_noise`` times
    ``state_range``; the draws come from a generator seeded by ``seed``, so a
    run is reproducible. Empty when the scenario is noise-free.
    """
    hooks = {}
    gen = torch.Generator().manual_seed(seed)
    for key, level in (("measure", sc.measurement_noise), ("disturb", sc.process_noise)):
        if level:
            std = torch.as_tensor(level * sc.state_range, dtype=torch.float64)
            hooks[key] = lambda k, x, std=std: x + std * torch.randn(x.shape, generator=gen, dtype=x.dtype)
    return hooks


def collect(sc: Scenario, callback=None, x0=None, seed: int = 0) -> Trajectory:
    """Phase 1: nominal MPC on the true plant from ``x0`` (default: the scenario's initial state)."""
    ctrl = MPCController(sc.nominal, sc.settings, sc.reference, terminal_model=sc.nominal)
    return run_closed_loop(sc.plant, ctrl, sc.x0 if x0 is None else x0, sc.steps, callback=callback,
                           **noise(sc, seed))


def collect_all(cfg: ExperimentConfig, sc: Scenario, callback=None) -> tuple[list[Trajectory], list, list]:
    """Phase 1 from every training start (``cfg.train_states``): trajectories and ``(Z_i, Y_i)``."""
    trajs, Zs, Ys = [], [], []
    for i, x0 in enumerate(sc.training_states(cfg.train_states)):
        tr = collect(sc, callback, x0, seed=cfg.seed * 1000 + i)
        Z, Y = residual_data(sc, tr)
        trajs.append(tr)
        Zs.append(Z)
        Ys.append(Y)
    return trajs, Zs, Ys


def residual_data(sc: Scenario, traj: Trajectory) -> tuple[torch.Tensor, torch.Tensor]:
    """``(Z (T, n_z), Y (T, n_d))`` from a trajectory: ESN inputs and residual targets.

    Built from the *measured* states (what a real system logs; the true ones when noise-free).
    """
    X = torch.as_tensor(traj.x if traj.measured is None else traj.measured, dtype=torch.float64)
    U = torch.as_tensor(traj.u, dtype=torch.float64)
    Z = torch.cat([X[:-1], U], dim=-1) @ sc.B_z.T
    mu = X[1:] - sc.nominal.stage(X[:-1], U)
    return Z.contiguous(), (mu @ torch.linalg.pinv(sc.B_n).T).contiguous()


def build_esn(cfg: ExperimentConfig, sc: Scenario, Z) -> ESN:
    """An unfitted ESN for the scenario, inputs normalised by the statistics of ``Z`` (a tensor or a list)."""
    Z = torch.cat(list(Z)) if isinstance(Z, (list, tuple)) else Z
    kw = {**cfg.esn_kwargs(), **sc.esn_overrides}
    esn = ESN(sc.n_z, sc.n_d, dtype=torch.float64, **kw)
    esn.set_input_normalisation(Z.mean(0), Z.std(0).clamp_min(MIN_INPUT_STD))
    return esn


def fit_readout(cfg: ExperimentConfig, esn: ESN, Z: torch.Tensor, Y: torch.Tensor,
                report: dict | None = None) -> Statistics:
    """Phase 2: fit ``W_out`` on ``(Z, Y)``; returns the ridge statistics (for RLS).

    With ``cfg.ridge_select == "cv"`` the penalty is chosen by
    :meth:`ESN.fit_cv` and left in ``esn.ridge`` (the RLS updater then uses
    it too); its table goes into ``report`` when one is given.
    """
    if cfg.ridge_select == "cv":
        stats, info = esn.fit_cv(Z, Y, washout=cfg.washout)
        if report is not None:
            report.update(info)
        if cfg.fit == "sgd":
            esn.fit_sgd(Z, Y, washout=cfg.washout, epochs=cfg.sgd_epochs, lr=cfg.sgd_lr, seed=cfg.seed)
        return stats
    if cfg.fit == "sgd":
        esn.fit_sgd(Z, Y, washout=cfg.washout, epochs=cfg.sgd_epochs, lr=cfg.sgd_lr, seed=cfg.seed)
        return esn.statistics(Z, Y, washout=cfg.washout)
    return esn.fit(Z, Y, washout=cfg.washout)


#: Reservoir settings ``--reservoir-select cv`` chooses from: the configured ones, and
#: less memory (leak 1), a shorter echo (spectral radius 0.5) and gentler inputs (0.5).
RESERVOIR_GRID = tuple({"leak_rate": a, "spectral_radius": r, "input_scaling": s}
                       for a in (0.4, 1.0) for r in (1.0, 0.5) for s in (1.0, 0.5))


def fit_esn(cfg: ExperimentConfig, sc: Scenario, Zs, Ys,
            report: dict | None = None) -> tuple[ESN, Statistics, ExperimentConfig]:
    """Phase 2 whole: build and fit the ESN; returns it, its statistics and the config it used.

    With ``cfg.reservoir_select == "cv"`` every setting of :data:`RESERVOIR_GRID`
    (with the rest of ``cfg``) is built and scored by the held-out error of
    :meth:`ESN.fit_cv` (needs ``ridge_select == "cv"``), and the best is kept:
    the returned config carries its leak rate, spectral radius, input scaling
    and ridge, so that a checkpoint of it rebuilds the same network.
    """
    candidates = [cfg]
    if cfg.reservoir_select == "cv":
        if cfg.ridge_select != "cv":
            raise ValueError("reservoir_select='cv' needs ridge_select='cv' (it compares held-out errors)")
        candidates = [replace(cfg, **g) for g in RESERVOIR_GRID]
    best = None
    for cand in candidates:
        esn = build_esn(cand, sc, Zs)
        info: dict = {}
        stats = fit_readout(cand, esn, Zs, Ys, info)
        score = min(info["cv_mse"]) if info else 0.0
        if report is not None and len(candidates) > 1:
            report.setdefault("reservoir_cv", []).append(
                {k: getattr(esn, k) for k in CHOSEN_SETTINGS} | {"cv_mse": score})
        if best is None or score < best[0]:
            best = (score, esn, stats, cand, info)
    _, esn, stats, chosen, info = best
    if report is not None:
        report.update(info)
    return esn, stats, config_of(chosen, esn)


#: The settings that selection may choose, so a config records them from the network.
CHOSEN_SETTINGS = ("ridge", "leak_rate", "spectral_radius", "input_scaling")


def config_of(cfg: ExperimentConfig, esn: ESN) -> ExperimentConfig:
    """``cfg`` with the chosen settings (ridge, reservoir) of the fitted ``esn``: the config that
    rebuilds this network and gives its RLS the same penalty."""
    return replace(cfg, **{k: getattr(esn, k) for k in CHOSEN_SETTINGS})


@dataclass
class Controllers:
    nominal: MPCController
    compensated: MPCController
    oracle: MPCController
    rls: RLS | None


def residual_bound(cfg: ExperimentConfig, Y: torch.Tensor) -> torch.Tensor | None:
    """The guard's soft bound: ``guard_factor`` times the largest training residual, per output."""
    if cfg.guard_factor <= 0:
        return None
    return cfg.guard_factor * Y.abs().amax(0).clamp_min(MIN_INPUT_STD)


def make_controllers(cfg: ExperimentConfig, sc: Scenario, esn: ESN, stats: Statistics | None,
                     Y: torch.Tensor | None = None) -> Controllers:
    """The three controllers of the comparison, sharing settings and terminal weight.

    The compensated controller falls back on the nominal one; ``Y`` (the
    training targets) sets the compensated model's residual guard.
    """
    Y = torch.cat(list(Y)) if isinstance(Y, (list, tuple)) else Y
    bound = None if Y is None else residual_bound(cfg, Y)
    comp_model = CompensatedModel(sc.nominal, esn, sc.B_n, sc.B_z, residual_bound=bound, jacobians=cfg.jacobians,
                                  shooting=cfg.shooting)
    common = dict(terminal_model=sc.nominal)
    rls = esn.make_rls(stats, forgetting=cfg.forgetting) if cfg.online else None
    nominal_backup = MPCController(sc.nominal, sc.settings, sc.reference, **common)
    common["prepare_ahead"] = cfg.prepare_ahead
    return Controllers(
        nominal=MPCController(sc.nominal, sc.settings, sc.reference, sqp_iters=cfg.sqp_iters, **common),
        compensated=MPCController(comp_model, sc.settings, sc.reference, sqp_iters=cfg.sqp_iters,
                                  fallback=nominal_backup, **common),
        oracle=MPCController(sc.plant, sc.settings, sc.reference, sqp_iters=cfg.oracle_sqp_iters,
                             sqp_tol=cfg.oracle_sqp_tol, **common),
        rls=rls,
    )


def recovered_fraction(nominal: float, compensated: float, oracle: float) -> float:
    """``(J_nom - J_comp) / (J_nom - J_oracle)``: 1 = all of the gap closed, 0 = none."""
    gap = nominal - oracle
    return float("nan") if gap == 0 else (nominal - compensated) / gap


def evaluate(cfg: ExperimentConfig, sc: Scenario, esn: ESN, stats: Statistics | None, Y: torch.Tensor | None = None,
             callbacks: dict | None = None, progress=None) -> dict[str, Trajectory]:
    """Phase 3: the three closed loops from the scenario's initial state."""
    ctrls = make_controllers(cfg, sc, esn, stats, Y)
    out = {}
    for name in CONTROLLERS:
        cb = (callbacks or {}).get(name)
        if progress is not None:
            progress.set_description(name)
        rls = ctrls.rls if name == "compensated" else None
        out[name] = run_closed_loop(sc.plant, getattr(ctrls, name), sc.x0, sc.steps, rls=rls, callback=cb,
                                    **noise(sc, EVAL_NOISE_SEED + cfg.seed))   # same noise for all three
        if progress is not None:
            progress.update(1)
    return out


def learn_over_episodes(cfg: ExperimentConfig, sc: Scenario, episodes: int, progress=None):
    """Train, run the compensated controller, add its data, refit; ``episodes`` times.

    Episode 0 is phase 1 (nominal MPC from every training start). Episode
    ``e >= 1`` fits the readout on all data gathered so far, runs the
    compensated controller (readout fixed within the episode: the refit is
    the learning) from every training start, and adds those transitions.
    Returns the per-episode records (total closed-loop cost over the starts,
    samples used for the fit) and the final ``(esn, stats, Zs, Ys)``.
    """
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be an int >= 1, got {episodes!r}")
    trajs, Zs, Ys = collect_all(cfg, sc)
    starts = sc.training_states(cfg.train_states)
    records = [{"episode": 0, "controller": "nominal", "cost": float(sum(t.cost for t in trajs)),
                "samples": int(sum(z.shape[0] for z in Zs))}]
    no_online = replace(cfg, online=False)
    for ep in range(1, episodes + 1):
        esn, stats, _ = fit_esn(cfg, sc, Zs, Ys)
        ctrl = make_controllers(no_online, sc, esn, stats, Ys).compensated
        cost, fitted_on = 0.0, int(sum(z.shape[0] for z in Zs))
        for i, x0 in enumerate(starts):
            tr = run_closed_loop(sc.plant, ctrl, x0, sc.steps, **noise(sc, cfg.seed * 1000 + 100 * ep + i))
            cost += tr.cost
            Z, Y = residual_data(sc, tr)
            Zs.append(Z)
            Ys.append(Y)
        records.append({"episode": ep, "controller": "compensated", "cost": cost, "samples": fitted_on})
        if progress is not None:
            progress.update(1)
    esn, stats, _ = fit_esn(cfg, sc, Zs, Ys)
    return records, (esn, stats, Zs, Ys)
