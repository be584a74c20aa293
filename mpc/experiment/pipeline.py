"""The paper's three phases as functions the scripts (and users) call.

1. :func:`collect` / :func:`collect_all` (``cfg``, scenario) - nominal MPC on the true
   plant, recording the transitions.
2. :func:`residual_data` (scenario, trajectory) - the ESN's inputs
   ``z_k = B_z [x_k; u_k]`` and targets ``pinv(B_n) mu_{k+1}``, with
   ``mu_{k+1} = x_{k+1} - f_nom(x_k, u_k)``; :func:`build_residual` and :func:`fit_readout`,
   or both at once with reservoir selection, :func:`fit_esn` (``cfg``, scenario, data).
3. :func:`make_baselines` (nominal and oracle controllers, no ESN needed),
   :func:`make_compensated` (``cfg``, scenario, fitted ESN), and :func:`evaluate`,
   which runs the three in closed loop and leaves the ESN it is given unchanged.

:func:`baseline_gap` shows a scenario's nominal-versus-oracle gap before any ESN exists.
Every function takes an :class:`~mpc.experiment.ExperimentConfig` ``cfg`` where it needs
settings and a :class:`~mpc.experiment.Scenario` ``sc``.
"""
from __future__ import annotations

import copy
import warnings
from dataclasses import dataclass, replace

import numpy as np
import torch

from esn_torch import ESN, DataWarning, MLPFeatures, ResidualNet, Statistics, ridge_solve
from esn_torch.config import Start
from esn_torch.validate import check_int

from ..controller import MPCController
from ..errors import ConfigError
from ..loop import OK, Trajectory, reference_rows, run_closed_loop
from ..metrics import MIN_RELATIVE_GAP, ResultWarning, costs_more, missing_yardstick, same_cost  # noqa: F401 - the harness names them here too
from ..models import ClosedFormJacobians, CompensatedModel, ResidualModel, floored_pairs
from ..models.trust import LEVERAGE, ONE_STEP_RULES, make_trust
from ..smoothing import record_windows, smooth_measurements
from .config import (
    ExperimentConfig,
    Fit,
    FloorPairs,
    InputRidgeSelect,
    OnlineData,
    ReservoirSelect,
    Residual,
    RidgeSelect,
    floor_pairs,
    floor_pairs_text,
)
from .scenarios import Scenario, get_scenario

#: Floor on the per-input standard deviation used to normalise ESN inputs, so
#: that an input that never moved in the training data is not blown up.
MIN_INPUT_STD = 1e-6

#: The controllers phase 3 runs, in order.
CONTROLLERS = ("nominal", "compensated", "oracle")

#: Noise seeds of the evaluation runs differ from those of phase 1 (:func:`training_noise_seed`).
EVAL_NOISE_SEED = 10**6


def training_noise_seed(seed: int, start: int, episode: int = 0) -> int:
    """The noise seed of the training run from training start ``start`` in ``episode`` (0: phase 1)."""
    return seed * 1000 + 100 * episode + start


def evaluation_noise_seed(k: int) -> int:
    """The noise seed of the evaluation runs numbered ``k`` (a run's seed, or a test start's index),
    the same draws for every controller."""
    return EVAL_NOISE_SEED + k

class WorseThanNominal(ResultWarning):
    """The compensated controller cost more than the nominal one: the learned model made control worse."""


def scenario_for(cfg: ExperimentConfig) -> Scenario:
    """The scenario of ``cfg``, with the settings ``cfg`` gives (and the scenario's own for the rest)."""
    c = cfg.control
    sc = get_scenario(cfg.scenario, horizon=c.horizon, steps=c.steps, backend=c.backend,
                      measurement_noise=cfg.measurement_noise, process_noise=cfg.process_noise,
                      qp_time_limit=c.qp_time_limit, hard_state_bounds=c.hard_state_bounds)
    if cfg.excitation:
        dither(sc, cfg.excitation, cfg.excitation_hold, cfg.seed)          # refused now, not after phase 1
    for name, asked in (("online_data 'smoothed'", cfg.control.online_data == OnlineData.SMOOTHED),
                        ("denoise", bool(cfg.fitting.denoise))):
        if asked and not sc.measurement_noise:
            raise ConfigError(f"{name} smooths each state by as much as its sensor noise, so scenario {sc.name!r} "
                              "needs measurement_noise > 0 (a fraction of each state's range)",
                              field=name.split()[0])
    check_leverage(cfg, sc)
    floor_mask(cfg, sc)                                                     # its pairs within the plant's
    return sc


def outside_bounds_line(sc: Scenario) -> str | None:
    """A warning line naming the scenario's starts that lie outside the MPC's state bounds
    (:meth:`Scenario.starts_outside_bounds`), or ``None``: the bounds are soft, so the loops run, but
    each begins by leaving them, and its cost and violations say more of the start than of the
    controller."""
    out = sc.starts_outside_bounds()
    if not out:
        return None
    return (f"warning: scenario {sc.name}: {len(out)} start{'s' * (len(out) > 1)} outside the MPC's (soft) state "
            f"bounds, whose loops begin by leaving them: {'; '.join(out)}")


def check_leverage(cfg: ExperimentConfig, sc: Scenario) -> None:
    """Refuse a ``trust_leverage`` set where the online learner learns from smoothed targets."""
    if cfg.control.trust_leverage and online_data(cfg, sc) == OnlineData.SMOOTHED:
        raise ConfigError("trust_leverage weighs the trust by the RLS covariance at the live transition's features, "
                          "which a learner of smoothed targets takes later: set --online-data measured with it",
                          field="trust_leverage")


def trust_leverage(cfg: ExperimentConfig, sc: Scenario) -> float:
    """The one-step trust's ``leverage``: ``cfg.control.trust_leverage`` where set, else
    :data:`mpc.models.trust.LEVERAGE` where the online learner learns from the measured
    transitions (the covariance at the live features is then the one it learns at) under a rule
    that weighs the one-step trust, and 0 elsewhere."""
    c = cfg.control
    if c.trust_leverage is not None:
        return c.trust_leverage
    return LEVERAGE if c.online and c.trust in ONE_STEP_RULES and online_data(cfg, sc) == OnlineData.MEASURED else 0.0


def sensor_noise(sc: Scenario) -> np.ndarray:
    """The standard deviation of each state's measurement noise ``(n_x,)``: ``measurement_noise``
    times ``state_range``."""
    return sc.measurement_noise * np.asarray(sc.state_range, dtype=float)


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


def nominal_controller(sc: Scenario, *, sqp_iters: int = 1, sqp_tol: float = 0.0, sqp_rel_tol: float = 0.0,
                       prepare_ahead: bool = False, name: str = "nominal") -> MPCController:
    """MPC on the scenario's nominal model (its terminal model too)."""
    return MPCController(sc.nominal, sc.settings, sc.reference, terminal_model=sc.nominal, sqp_iters=sqp_iters,
                         input_reference=sc.input_reference,
                         sqp_tol=sqp_tol, sqp_rel_tol=sqp_rel_tol, prepare_ahead=prepare_ahead, name=name)


def collect(sc: Scenario, callback=None, x0=None, seed: int = 0, excitation: float = 0.0,
            hold: int = 3) -> Trajectory:
    """Phase 1: nominal MPC on the true plant from ``x0`` (default: the scenario's initial state), with
    a dither of ``excitation`` times each input's range added (:func:`dither`, seeded by ``seed``)."""
    ctrl = nominal_controller(sc)
    if excitation:
        ctrl.dither = dither(sc, excitation, hold, seed)
    return run_closed_loop(sc.plant, ctrl, sc.x0 if x0 is None else x0, sc.steps, callback=callback,
                           **noise(sc, seed))


def dither(sc: Scenario, amplitude: float, hold: int, seed: int):
    """``dither(k) -> (n_u,)``: ``amplitude (u_max - u_min)`` times a random sign per input, each sign held
    ``hold`` steps (a PRBS-like excitation), reproducible from ``seed``. Needs finite input bounds."""
    lo, hi = (np.broadcast_to(np.asarray(b, float), (sc.plant.n_u,)) if b is not None else None
              for b in (sc.settings.u_min, sc.settings.u_max))
    if lo is None or hi is None or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise ConfigError(f"excitation is a fraction of each input's range, so scenario {sc.name!r} needs finite "
                          "input bounds u_min and u_max", field="excitation")
    signs = np.random.default_rng(seed).choice([-1.0, 1.0], size=(sc.steps // hold + 1, sc.plant.n_u))
    scale = amplitude * (hi - lo)
    return lambda k: scale * signs[min(k // hold, len(signs) - 1)]


def collect_all(cfg: ExperimentConfig, sc: Scenario, callback=None, *,
                whole: list | None = None) -> tuple[list[Trajectory], list, list]:
    """Phase 1 from every training start (``cfg.train_states``): trajectories and ``(Z_i, Y_i)``, the
    measurements smoothed first where :func:`denoises` (``Trajectory.smoothed``). ``whole``: a list
    that takes each record as it ran (for its cost), where the returned ones may be cut.

    What is learned from is where the controller works. A record that diverged is learned from up
    to its last finite state. A record from a further training start (not ``x0``'s, which is the
    protocol's and is kept whole) in which the nominal controller lost the plant
    (:func:`lost_the_plant`) is learned from only up to :func:`lost_from`, the step at which its
    state had gone :data:`LOST_CUT` times as far from the reference as the records' scale, and
    left out where that leaves less than a horizon (and the washout); a :class:`ResultWarning`
    names each, and ``cfg.keep_lost_records`` learns from all of it. On a cart-pole written from
    the README one training start of four let the pole fall, and a residual fitted on the
    spinning pole planned the upright one as a stable pendulum (docs/benchmarks.md, *Records that
    lost the plant*)."""
    runs = []
    for i, x0 in enumerate(sc.training_states(cfg.train_states)):
        runs.append(collect(sc, None if callback is None else (lambda k, rec, i=i: callback(i, k, rec)), x0,
                            seed=training_noise_seed(cfg.seed, i), excitation=cfg.excitation,
                            hold=cfg.excitation_hold))
    if whole is not None:
        whole.extend(runs)
    typical = float(min(_distances(sc, tr)[0].max() for tr in runs))    # the calmest record's
    heads, notes = [], []
    for i, tr in enumerate(runs):
        k = len(tr.x) - 1 if tr.diverged else len(tr.u)                  # the finite part
        why = None if cfg.keep_lost_records else lost_the_plant(sc, tr, typical)
        if why is not None and i == 0:
            notes.append(f"x0 {np.round(tr.x[0], 4).tolist()} ({why}): the protocol's record, learned from whole")
        elif why is not None:
            k = min(k, lost_from(sc, tr, typical))
            named = f"start {i} {np.round(tr.x[0], 4).tolist()} ({why})"
            if k < cfg.fitting.washout + sc.settings.horizon:
                notes.append(f"{named}: left out, lost within a horizon of its start")
                continue
            notes.append(f"{named}: the residual is learned from its first {k} steps, until its state was "
                         f"{LOST_CUT:g} times as far from the reference as the records' scale")
        heads.append(tr if k == len(tr.u) and not tr.diverged else _first_steps(tr, k))
    if notes:
        warnings.warn(f"scenario {sc.name}: the nominal controller lost the plant in phase 1 from {'; '.join(notes)} "
                      "(keep_lost_records / --keep-lost-records learns from all of it)", ResultWarning, stacklevel=2)
    trajs, Zs, Ys = [], [], []
    for tr in heads:
        tr = for_learning(cfg, sc, tr)
        Z, Y = residual_data(sc, tr)
        trajs.append(tr)
        Zs.append(Z)
        Ys.append(Y)
    return trajs, Zs, Ys


#: A phase-1 record lost the plant where its largest distance from the reference (in the MPC's ``Q``)
#: exceeds this many times its scale, the largest of its start's distance, the reference's own
#: travel and the smallest over the records of their largest distances, and it ends at more than
#: :data:`LOST_AT_END` of that largest distance: still far off when the run ends. Over the
#: registered scenarios and nineteen plants written from the README the largest ratio of a record
#: that recovered was 3.6 (a reactor's ignition); a cart-pole whose pole fell reached 14.4, and a car
#: that spun out of a slalom 7.2.
LOST_FACTOR = 5.0
#: ... and it is still lost at the end where it ends more than this share of its largest distance away.
LOST_AT_END = 0.5
#: Such a record is learned from until its distance first exceeded this many times that scale.
LOST_CUT = 3.0


def _distances(sc: Scenario, traj: Trajectory, typical: float = 0.0) -> tuple[np.ndarray, float]:
    """``(d (T+1,), scale)``: the true state's distance from the reference at each finite step of
    ``traj``, ``sqrt((x - r)' Q (x - r))``, and its scale, the largest of the start's, the
    reference's own travel from its start and ``typical`` (1e-12 at least)."""
    X = np.asarray(traj.x, dtype=float)
    X = X[:np.flatnonzero(~np.isfinite(X).all(1))[0]] if not np.isfinite(X).all() else X
    R = reference_rows(sc.reference, len(X), X.shape[1])
    Q = np.asarray(sc.settings.Q, dtype=float)
    Q = np.diag(Q) if Q.ndim == 1 else Q
    dist = lambda E: np.sqrt(np.maximum(np.einsum("ki,ij,kj->k", E, Q, E), 0.0))
    d = dist(X - R)
    return d, max(float(d[0]), float(dist(R - R[0]).max()), typical, 1e-12)


def lost_the_plant(sc: Scenario, traj: Trajectory, typical: float = 0.0) -> str | None:
    """Why the controller lost the plant in ``traj`` (a loop of ``sc``), or ``None`` where it did not:
    it diverged, or its true state went :data:`LOST_FACTOR` times farther from the reference than its
    scale (its start's distance, the reference's own travel or ``typical``, the calmest record's
    largest distance, whichever is largest: a start on the reference and a little noise is not a
    loss) and was still more than :data:`LOST_AT_END` of that far off at the end."""
    if traj.diverged:
        return f"the loop diverged at step {traj.diverged_at}"
    d, scale = _distances(sc, traj, typical)
    peak = float(d.max())
    if peak > LOST_FACTOR * scale and d[-1] > LOST_AT_END * peak:
        return (f"its state went {peak / scale:.1f} times as far from the reference as the records' scale and "
                f"ended {d[-1] / scale:.1f} times as far, cost {traj.cost:.4g}")
    return None


def lost_from(sc: Scenario, traj: Trajectory, typical: float = 0.0) -> int:
    """The first step of ``traj`` whose state was more than :data:`LOST_CUT` times as far from the
    reference as the scale of :func:`lost_the_plant` (its finite length where it never was)."""
    d, scale = _distances(sc, traj, typical)
    far = np.flatnonzero(d > LOST_CUT * scale)
    return len(d) - 1 if not far.size else int(far[0])


def _first_steps(traj: Trajectory, k: int) -> Trajectory:
    """``traj``'s first ``k`` steps (states ``0 .. k``), for learning from: a loop that ran well so far."""
    head = lambda a, n: None if a is None else a[:n]
    return replace(traj, x=traj.x[:k + 1], u=traj.u[:k], x_pred=traj.x_pred[:k], stage_cost=traj.stage_cost[:k],
                   step_ms=traj.step_ms[:k], measured=head(traj.measured, k + 1), smoothed=head(traj.smoothed, k + 1),
                   trust=head(traj.trust, k), bound_violation=head(traj.bound_violation, k + 1), status=OK,
                   diverged_at=None)


def for_learning(cfg: ExperimentConfig, sc: Scenario, traj: Trajectory) -> Trajectory:
    """``traj`` with its measurements smoothed (``Trajectory.smoothed``, by
    :func:`mpc.smoothing.smooth_measurements` with the scenario's sensor noise) where
    :func:`denoises`; ``traj`` itself elsewhere, and where a measurement is not finite (with a
    warning)."""
    if not denoises(cfg, sc) or traj.measured is None:
        return traj
    if not np.all(np.isfinite(traj.measured)):
        warnings.warn(f"scenario {sc.name}: a phase-1 record holds non-finite measurements, so it is learned "
                      "from as measured, not smoothed", ResultWarning, stacklevel=2)
        return traj
    S, _ = smooth_measurements(traj.measured[:len(traj.u) + 1], sensor_noise(sc), U=traj.u, model=input_response(sc),
                               gain_prior=cfg.fitting.denoise_gain_prior)
    return replace(traj, smoothed=S)


def input_response(sc: Scenario) -> tuple[np.ndarray, np.ndarray] | None:
    """``(A, B)`` of the scenario's nominal model where it is linear (a :class:`~mpc.LinearModel`), whose
    response to the inputs the smoothing takes out before it smooths (:mod:`mpc.smoothing`); else ``None``."""
    A, B = getattr(sc.nominal, "A", None), getattr(sc.nominal, "B", None)
    if not (isinstance(A, torch.Tensor) and isinstance(B, torch.Tensor)):
        return None
    return A.detach().cpu().double().numpy(), B.detach().cpu().double().numpy()


def denoises(cfg: ExperimentConfig, sc: Scenario) -> bool:
    """Whether phase 2 learns its targets from smoothed measurements: ``cfg.fitting.denoise``, by
    default where the scenario has measurement noise."""
    return bool(sc.measurement_noise) if cfg.fitting.denoise is None else cfg.fitting.denoise


def online_data(cfg: ExperimentConfig, sc: Scenario) -> OnlineData:
    """What the online learner learns from: ``cfg.control.online_data``, by default ``"smoothed"``
    where the scenario has measurement noise and ``"measured"`` elsewhere."""
    if cfg.control.online_data is not None:
        return OnlineData(cfg.control.online_data)
    return OnlineData.SMOOTHED if sc.measurement_noise and cfg.control.online else OnlineData.MEASURED


def smoothing_windows(cfg: ExperimentConfig, sc: Scenario, trajs) -> list[int] | None:
    """The windows the online learner smooths with where :func:`online_data` is ``"smoothed"``
    (:func:`mpc.smoothing.record_windows` over the phase-1 measurements), else ``None``."""
    if online_data(cfg, sc) != OnlineData.SMOOTHED:
        return None
    kept = [t for t in trajs if t.measured is not None and np.all(np.isfinite(t.measured))]
    if not kept:
        raise ConfigError("online_data 'smoothed' needs a finite phase-1 record of measurements to choose its windows",
                          field="online_data")
    return record_windows([t.measured[:len(t.u) + 1] for t in kept], sensor_noise(sc), inputs=[t.u for t in kept],
                          model=input_response(sc), gain_prior=cfg.fitting.denoise_gain_prior).tolist()


def learned_states(traj: Trajectory) -> np.ndarray:
    """The states a residual's targets are learned from: the smoothed measurements, else the
    measured, else (noise-free) the true ones ``(T+1, n_x)``."""
    return next(a for a in (traj.smoothed, traj.measured, traj.x) if a is not None)


def seen_states(traj: Trajectory) -> np.ndarray:
    """The states the controller saw, the residual's inputs: the measured ones, else (noise-free) the
    true ones ``(T+1, n_x)``."""
    return traj.x if traj.measured is None else traj.measured


def residual_data(sc: Scenario, traj: Trajectory) -> tuple[torch.Tensor, torch.Tensor]:
    """``(Z (T, n_z), Y (T, n_d))`` from a trajectory: ESN inputs and residual targets.

    The inputs from the *measured* states (what a real system logs, and what the reservoir sees in
    the closed loop; the true ones when noise-free); the targets from :func:`learned_states`, the
    measured states smoothed where :func:`for_learning` smoothed them. Smoothed targets do not carry
    the noise of the inputs, whose correlation with it biases the fit (:mod:`mpc.smoothing`).
    """
    U = torch.as_tensor(traj.u, dtype=torch.float64)
    X = torch.as_tensor(learned_states(traj), dtype=torch.float64)[:U.shape[0] + 1]
    M = torch.as_tensor(seen_states(traj), dtype=torch.float64)[:U.shape[0]]
    Z = torch.cat([M, U], dim=-1) @ sc.B_z.T
    mu = X[1:] - sc.nominal.stage(X[:-1], U)
    return Z.contiguous(), (mu @ torch.linalg.pinv(sc.B_n).T).contiguous()


@torch.no_grad()
def scenario_probe(sc: Scenario) -> dict:
    """What a trained run's checkpoint keeps of its scenario, to tell whether the scenario has changed
    since (:func:`probe_changes`): the sizes, the nominal model, ``B_n``, ``B_z``, ``dt`` and the
    plant's step from ``x0`` under the rest input (which moves where the plant's code or parameters do)."""
    x0 = torch.as_tensor(sc.x0, dtype=torch.float64)
    u = torch.as_tensor(sc.u_rest, dtype=torch.float64)
    if hasattr(sc.plant, "at_step"):                                   # a plant that changes: as it starts
        sc.plant.at_step(0)
    return {"n_x": sc.plant.n_x, "n_u": sc.plant.n_u, "n_z": sc.n_z, "n_d": sc.n_d, "dt": float(sc.dt),
            "nominal_A": sc.nominal.A.tolist(), "nominal_B": sc.nominal.B.tolist(), "nominal_c": sc.nominal.c.tolist(),
            "B_n": sc.B_n.tolist(), "B_z": sc.B_z.tolist(), "plant_step": sc.plant.stage(x0, u).tolist()}


def probe_changes(stored: dict, sc: Scenario) -> tuple[list[str], list[str]]:
    """``(sizes, values)``: what differs between a stored :func:`scenario_probe` and ``sc`` now, as
    short phrases; the sizes make the stored network unusable, the values make it another problem."""
    now = scenario_probe(sc)
    sizes = [f"{k} {stored[k]} then, {now[k]} now" for k in ("n_x", "n_u", "n_z", "n_d") if stored.get(k, now[k]) != now[k]]
    names = {"nominal_A": "the nominal model's A", "nominal_B": "its B", "nominal_c": "its c", "B_n": "B_n", "B_z": "B_z",
             "dt": "dt", "plant_step": "the plant's step from x0"}
    values = [] if sizes else [
        names[k] for k in names if k in stored
        and not np.allclose(np.asarray(stored[k], float), np.asarray(now[k], float), rtol=1e-9, atol=1e-12)]
    return sizes, values


def first_states(trajs) -> list[np.ndarray]:
    """The first measured state of each trajectory: where a warm-started reservoir settles."""
    return [np.asarray(seen_states(t)[0], dtype=float) for t in trajs]


def recorded(trajs) -> list[tuple[np.ndarray, np.ndarray]]:
    """Each trajectory's learned states (:func:`learned_states`) and applied inputs, ``(X (T+1, n_x),
    U (T, n_u))``: what the open-loop predictions of a held-out check are scored against."""
    return [(learned_states(t), t.u) for t in trajs]


def start_inputs(sc: Scenario, x0s) -> list[torch.Tensor]:
    """What a warm-started reservoir holds before each training sequence: ``B_z [x_0; u_rest]``
    for each sequence's first state ``x_0`` (the closed loop does the same from its start)."""
    u = torch.as_tensor(sc.u_rest, dtype=torch.float64)
    return [torch.cat([torch.as_tensor(np.asarray(x0, float), dtype=torch.float64), u]) @ sc.B_z.T for x0 in x0s]


def esn_config(cfg: ExperimentConfig, sc: Scenario):
    """The ESN settings of ``cfg`` with the scenario's overrides (no reservoir for the 'linear' residual)."""
    esn = replace(cfg.esn, **sc.esn_overrides) if sc.esn_overrides else cfg.esn
    return replace(esn, reservoir_size=0, input_to_readout=True) if cfg.fitting.residual == Residual.LINEAR else esn


def build_residual(cfg: ExperimentConfig, sc: Scenario, Z, *, quiet: bool = False):
    """The unfitted residual learner of ``cfg.fitting.residual``, inputs normalised by the statistics
    of ``Z`` (a tensor or a list): an :class:`~esn_torch.ESN` ('esn'; 'linear' is one without a
    reservoir) or an :class:`~esn_torch.MLPFeatures` ('mlp'). ``quiet``: an input that did not move
    in ``Z`` is not warned of (a run trained already said so)."""
    Z = torch.cat(list(Z)) if isinstance(Z, (list, tuple)) else Z
    if cfg.fitting.residual == Residual.MLP:
        fc = cfg.fitting
        learner = MLPFeatures(sc.n_z, sc.n_d, (fc.mlp_width,) * fc.mlp_layers, ridge=cfg.esn.ridge, seed=cfg.seed,
                              dtype=torch.float64)
    else:
        learner = ESN.from_config(sc.n_z, sc.n_d, esn_config(cfg, sc), dtype=torch.float64)
    with warnings.catch_warnings():
        if quiet:                                                      # said when the run was trained
            warnings.simplefilter("ignore", DataWarning)
        learner.set_input_normalisation_from(Z, names=sc.z_names)
    return learner


@dataclass(frozen=True)
class ReadoutFit:
    """A readout fit: the ridge statistics (where RLS continues from) and, for a selected
    penalty, the selection's table ``{"ridge", "ridges", "cv_mse", "folds", ...}`` (empty for
    a fixed one)."""

    stats: Statistics
    selection: dict


def fit_readout(cfg: ExperimentConfig, esn: ResidualNet, Z, Y, starts=None, sc: Scenario | None = None,
                xus=None) -> ReadoutFit:
    """Phase 2: fit ``W_out`` on ``(Z, Y)`` (tensors or lists of sequences).

    With ``cfg.fitting.ridge_select == "evidence"`` (the default) the configured ridge is raised to
    the evidence's choice where that is larger (:func:`evidence_fit`); with ``"cv"`` the penalty is
    chosen by :meth:`ESN.fit_cv` (the held-out one-step error), with ``"horizon"`` by :func:`horizon_cv` (the held-out N-step
    open-loop prediction error of the compensated model, which needs the scenario ``sc`` and the
    recorded states and inputs ``xus``), and left in ``esn.ridge`` (the RLS updater then uses it
    too). A penalty at the edge of the grid gives a :class:`ResultWarning`. ``starts``: the
    inputs a warm-started reservoir holds before each sequence. A memoryless learner has no
    transient, so nothing is washed out of its data.
    """
    fc = cfg.fitting
    esn.fit_features(Z, Y, epochs=fc.mlp_epochs, lr=fc.sgd_lr)            # a fixed reservoir: nothing
    kw = dict(washout=0 if esn.memoryless else fc.washout, starts=starts)
    if fc.ridge_select == RidgeSelect.FIXED:
        if fc.fit == Fit.SGD:
            esn.fit_sgd(Z, Y, epochs=fc.sgd_epochs, lr=fc.sgd_lr, seed=cfg.seed, **kw)
            return ReadoutFit(esn.statistics(Z, Y, **kw), {})
        return ReadoutFit(esn.fit(Z, Y, **kw), {})
    if fc.ridge_select in (RidgeSelect.EVIDENCE, RidgeSelect.EVIDENCE_ROWS):
        fit = ReadoutFit(*evidence_fit(esn, Z, Y, per_output=fc.ridge_select == RidgeSelect.EVIDENCE_ROWS, **kw))
        if fc.fit == Fit.SGD:
            esn.fit_sgd(Z, Y, epochs=fc.sgd_epochs, lr=fc.sgd_lr, seed=cfg.seed, **kw)
        return fit
    if fc.ridge_select == RidgeSelect.CV:
        stats, info = esn.fit_cv(Z, Y, **kw)
    else:
        if sc is None or xus is None:
            raise ConfigError("ridge_select 'horizon' needs the scenario and the recorded states and inputs "
                              "(fit_esn(..., trajs=...))", field="ridge_select")
        stats, info = horizon_cv(cfg, sc, esn, Z, Y, xus, starts=starts)
    if info["ridge"] in (min(info["ridges"]), max(info["ridges"])):
        warnings.warn(f"the cross-validated ridge {info['ridge']:.3g} is at the edge of its grid "
                      f"[{min(info['ridges']):.3g}, {max(info['ridges']):.3g}]: the best penalty may lie "
                      "beyond it", ResultWarning, stacklevel=2)
    if fc.fit == Fit.SGD:
        esn.fit_sgd(Z, Y, epochs=fc.sgd_epochs, lr=fc.sgd_lr, seed=cfg.seed, **kw)
    return ReadoutFit(stats, info)


@torch.no_grad()
def evidence_fit(esn: ResidualNet, Z, Y, *, per_output: bool = False, **kw) -> tuple[Statistics, dict]:
    """The readout at ``max(esn.ridge, beta_e)``, ``beta_e`` the penalty of
    :data:`esn_torch.ridge.EVIDENCE_RIDGES` with the largest evidence
    (:func:`esn_torch.ridge.log_evidence`); sets ``esn.ridge`` to it. The configured ridge is a
    floor: on noise-free data the evidence peaks far below it, and a lighter readout plans worse;
    noisy targets move the peak above it.

    With ``per_output`` each output's row is then fitted at the larger of that and its own
    evidence's peak: an output whose targets hold nothing the features predict (the heading of a
    ship whose nominal heading equation is exact, under process noise) has its evidence rise to
    the grid's top and its row shrunk to about zero, where one penalty for every output left it
    fitting the noise. ``esn.ridge``, which the online RLS continues from, stays the shared
    penalty. Not the default: over thirteen plants it helped some and cost others
    (docs/benchmarks.md). Returns the
    statistics and ``{"ridge", "evidence_ridge", "evidence_ridges", "log_evidence",
    "output_ridges"}``."""
    from esn_torch.ridge import EVIDENCE_RIDGES, log_evidence
    stats = esn.statistics(Z, Y, **kw)
    penalty = getattr(esn, "penalty", lambda ridge: ridge)               # the MLP's: the ridge on every feature
    shape = penalty(1.0)
    logev = torch.nan_to_num(log_evidence(stats, EVIDENCE_RIDGES, shape if isinstance(shape, torch.Tensor) else None,
                                          per_output=True), nan=-float("inf"))          # (R, n_d)
    best = float(EVIDENCE_RIDGES[int(torch.argmax(logev.sum(1)))])
    esn.ridge = max(float(esn.ridge), best)
    rows = [esn.ridge if not per_output or float(stats.target_sq[o]) == 0.0
            else max(esn.ridge, float(EVIDENCE_RIDGES[int(i)]))
            for o, i in enumerate(torch.argmax(logev, 0).tolist())]       # an output of zeros has a row of zeros
    W = torch.empty_like(esn.w_out)
    for ridge in sorted(set(rows)):                                      # one solve per distinct penalty
        which = [o for o, r in enumerate(rows) if r == ridge]
        W[which] = ridge_solve(stats, penalty(ridge))[which]
    esn.w_out.copy_(W)
    return stats, {"ridge": esn.ridge, "evidence_ridge": best, "evidence_ridges": list(EVIDENCE_RIDGES),
                   "log_evidence": logev.sum(1).tolist(), "output_ridges": rows}


#: Penalties the horizon criterion scores: 1e-6 to 1e3, one per decade (each is a batch of
#: open-loop rollouts, so fewer than the one-step criterion's two a decade).
HORIZON_RIDGES = tuple(10.0 ** e for e in range(-6, 4))


@dataclass
class HeldOutWindows:
    """What the N-step held-out criterion needs, computed once for any number of readouts: the
    folds' statistics (:meth:`ESN.fold_statistics`), their merged total, and per fold the
    held-out windows' start states ``x0 (B, n_x)``, reservoir states ``s0 (B, N_r)``, recorded
    inputs ``U (B, N, n_u)`` and states ``X (B, N, n_x)``, with the mask of the steps that lie in
    the data ``(B, N)``; ``scale (n_x,)`` each state's standard deviation."""

    parts: list
    total: Statistics
    model: CompensatedModel
    windows: list
    scale: torch.Tensor

    @classmethod
    @torch.no_grad()
    def build(cls, cfg: ExperimentConfig, sc: Scenario, esn: ESN, Zs, Ys, xus, *, starts=None, folds="auto"):
        from esn_torch.fitting import fold_layout
        Zs, Ys = list(Zs), list(Ys)
        fc, N = cfg.fitting, sc.settings.horizon
        parts = esn.fold_statistics(Zs, Ys, washout=fc.washout, folds=folds, starts=starts)
        by_sequence, k_folds = fold_layout(len(Zs), folds)
        model = CompensatedModel(sc.nominal, esn, sc.B_n, sc.B_z, residual_bound=residual_bound(cfg, Ys))   # an ESN
        seqs = esn.sequences(Zs, Ys, starts)
        X = [torch.as_tensor(x, dtype=torch.float64) for x, _ in xus]
        U = [torch.as_tensor(u, dtype=torch.float64) for _, u in xus]
        scale = torch.cat(X).std(0).clamp_min(MIN_INPUT_STD)
        # reservoir states s_k at every step k of every sequence, driven by the recorded data
        S = [torch.cat([s0, esn.run_reservoir(z, s0)[:-1, 0]]) for z, _, s0 in seqs]
        held: list[list[tuple[int, int]]] = [[] for _ in range(k_folds)]     # (sequence, start) held out by fold
        for i, (z, _, _) in enumerate(seqs):
            T = z.shape[0]
            if by_sequence:
                held[i] += [(i, k) for k in range(fc.washout, T)]
            else:
                for j, block in enumerate(torch.tensor_split(torch.arange(fc.washout, T), k_folds)):
                    held[j] += [(i, int(k)) for k in block]
        windows = []
        for wins in held:
            n = [min(N, U[i].shape[0] - k) for i, k in wins]                 # windows end with the data
            windows.append((
                torch.stack([X[i][k] for i, k in wins]), torch.stack([S[i][k] for i, k in wins]),
                torch.stack([torch.cat([U[i][k:k + m], U[i][-1:].expand(N - m, -1)]) for (i, k), m in zip(wins, n)]),
                torch.stack([torch.cat([X[i][k + 1:k + 1 + m], X[i][-1:].expand(N - m, -1)])
                             for (i, k), m in zip(wins, n)]),
                (torch.arange(N)[None, :] < torch.tensor(n)[:, None]).to(torch.float64)))
        return cls(parts, Statistics.merged(parts), model, windows, scale)

    @torch.no_grad()
    def mse(self, readouts) -> torch.Tensor:
        """The held-out N-step mean squared error (each state scaled by ``scale``) of ``R`` readouts,
        ``(R,)``: ``readouts(train, held_out)`` gives a fold's ``W (R, n_d, F)`` from the statistics of
        its training folds and of itself."""
        err, count = 0.0, 0
        for part, (x0, s0, U, X, mask) in zip(self.parts, self.windows):
            W = readouts(self.total, part)
            pred = self.model.predict(x0, U, s0, w_out=W)[..., 1:, :]       # (R, B, N, n_x)
            err = err + ((((pred - X) / self.scale) ** 2).mean(-1) * mask).sum((1, 2))
            count += int(mask.sum())
        return err / count


@torch.no_grad()
def horizon_cv(cfg: ExperimentConfig, sc: Scenario, esn: ESN, Zs, Ys, xus, *, starts=None, ridges=HORIZON_RIDGES,
               folds="auto") -> tuple[Statistics, dict]:
    r"""The ridge penalty by the held-out **N-step open-loop** prediction error of the compensated model.

    The folds are :meth:`ESN.fold_statistics`'s (one per sequence for 3 or more, else 5 time
    blocks). For each fold and penalty the readout is fitted on the other folds (closed form,
    one eigendecomposition a fold); then, from every step ``k`` of the held-out fold, the
    compensated model (guard included) predicts ``N`` steps open loop under the recorded inputs,
    from the recorded state ``x_k`` and the reservoir state the recorded data drove it to; the
    score is the mean squared error of those predictions, each state scaled by its standard
    deviation in the data (:class:`HeldOutWindows`). This is the error MPC plans with, where the
    one-step criterion of :meth:`ESN.fit_cv` only sees the first step. Fits on all samples with
    the best penalty and sets ``esn.ridge``; returns the statistics and ``{"ridge", "ridges",
    "horizon_mse", "folds"}``.
    """
    from esn_torch.ridge import scaled
    held = HeldOutWindows.build(cfg, sc, esn, Zs, Ys, xus, starts=starts, folds=folds)
    unscaled = held.total
    shape = esn.penalty(1.0)                                             # a penalty per feature: scaled features
    d = shape.rsqrt() if isinstance(shape, torch.Tensor) else None
    betas = torch.as_tensor(list(ridges), dtype=torch.float64)

    def readouts(total, part):
        if d is not None:
            total, part = scaled(total, d), scaled(part, d)
        lam, V = torch.linalg.eigh(total.gram - part.gram)
        A = V.T @ (total.cross - part.cross)                              # (F, n_d)
        W = torch.einsum("fg,rg,gd->rdf", V, 1.0 / (lam.clamp_min(0)[None] + betas[:, None]), A)   # (R, n_d, F)
        return W if d is None else W * d                                 # back to the features' own scale

    mse = held.mse(readouts)
    best = float(betas[int(torch.argmin(torch.nan_to_num(mse, nan=float("inf"))))])
    esn.ridge = best
    esn.w_out.copy_(ridge_solve(unscaled, esn.penalty(best)))
    return unscaled, {"ridge": best, "ridges": [float(b) for b in betas], "horizon_mse": mse.tolist(),
                   "cv_mse": mse.tolist(), "folds": len(held.parts)}


#: Reservoir settings ``--reservoir-select cv`` chooses from: the configured ones, and
#: less memory (leak 1), a shorter echo (spectral radius 0.5) and gentler inputs (0.5).
RESERVOIR_GRID = tuple({"leak_rate": a, "spectral_radius": r, "input_scaling": s}
                       for a in (0.4, 1.0) for r in (1.0, 0.5) for s in (1.0, 0.5))

#: The settings that selection may choose, so a config records them from the network.
CHOSEN_SETTINGS = ("ridge", "leak_rate", "spectral_radius", "input_scaling", "input_ridge_factor")

#: Input ridge factors ``input_ridge_select="horizon"`` chooses from: the ridge itself, and a half
#: and a whole decade lighter on the direct input weights (the affine part of the residual).
INPUT_RIDGE_FACTORS = (1.0, 10.0 ** -0.5, 0.1)

#: Fewest training sequences for which the input ridge factor is chosen: each is held out in turn.
MIN_SELECTION_SEQUENCES = 3


def select_input_ridge(cfg: ExperimentConfig, sc: Scenario, esn: ESN, Zs, Ys, xus, *, starts=None) -> dict:
    """With ``cfg.fitting.input_ridge_select == "horizon"``: the input ridge factor of
    :data:`INPUT_RIDGE_FACTORS` whose readout (at the configured ridge) predicts held-out training
    sequences best ``N`` steps ahead (:func:`horizon_cv`, one fold per sequence), set as
    ``esn.input_ridge_factor``; returns ``{"input_ridge_factor", "input_ridge_factors",
    "input_ridge_horizon_mse"}``, or ``{}`` where the configured factor stays: a fixed rule, no
    reservoir or no direct input weights, fewer than :data:`MIN_SELECTION_SEQUENCES` sequences
    (time blocks of one closed loop are not new starts: on this package's scenarios choosing by
    them lost), or no recorded states and inputs ``xus``."""
    Zs = list(Zs)
    if (cfg.fitting.input_ridge_select != InputRidgeSelect.HORIZON or not isinstance(esn, ESN)
            or not esn.reservoir_size or not esn.input_to_readout or len(Zs) < MIN_SELECTION_SEQUENCES
            or xus is None):
        return {}
    configured, penalties = esn.input_ridge_factor, []
    try:
        for factor in INPUT_RIDGE_FACTORS:                                # each factor's penalty per feature
            esn.input_ridge_factor = factor
            p = esn.penalty(esn.ridge)
            penalties.append(p if isinstance(p, torch.Tensor) else torch.full((esn.n_features,), float(p),
                                                                               dtype=torch.float64))
    finally:
        esn.input_ridge_factor = configured
    held = HeldOutWindows.build(cfg, sc, esn, Zs, Ys, xus, starts=starts, folds="sequences")
    # one readout per factor and fold, fitted on the other folds: all factors in one batched rollout
    mse = held.mse(lambda total, part: torch.stack([
        ridge_solve(Statistics(total.gram - part.gram, total.cross - part.cross), p) for p in penalties])).tolist()
    finite = np.isfinite(np.asarray(mse, dtype=float))
    if not finite.any():
        warnings.warn(f"no input ridge factor predicted the held-out sequences finitely ({mse}); keeping "
                      f"{configured:g}", ResultWarning, stacklevel=2)
        return {}
    best = INPUT_RIDGE_FACTORS[int(np.argmin(np.where(finite, mse, np.inf)))]
    esn.input_ridge_factor = best
    return {"input_ridge_factor": best, "input_ridge_factors": list(INPUT_RIDGE_FACTORS), "input_ridge_horizon_mse": mse}


@dataclass(frozen=True)
class Fitted:
    """Phase 2 whole: the fitted learner, its ridge statistics, the config that rebuilds it (with
    the chosen ridge and reservoir settings) and the selections' tables (the readout's, and with
    several reservoir candidates ``"reservoir_cv"``: one row per candidate)."""

    net: ResidualNet
    stats: Statistics
    config: ExperimentConfig
    selection: dict


def fit_esn(cfg: ExperimentConfig, sc: Scenario, Zs, Ys, *, trajs=None, x0s=None, xus=None) -> Fitted:
    """Phase 2 whole: build and fit the residual learner on the sequences ``Zs, Ys``.
    ``trajs``: the closed loops the sequences came from (:func:`collect_all`), which give what the
    settings may need: each sequence's first measured state, where a warm-started reservoir
    (``esn.start == "warm"``) settles (:func:`first_states`, or pass ``x0s``), and its measured
    states and inputs, which ``ridge_select == "horizon"`` scores along (:func:`recorded`, or
    pass ``xus``).

    With ``cfg.fitting.reservoir_select == "cv"`` every setting of :data:`RESERVOIR_GRID`
    (with the rest of ``cfg``) is built and scored by the held-out error of
    :meth:`ESN.fit_cv`, and the best is kept: the returned config carries its leak rate,
    spectral radius, input scaling and ridge, so that a checkpoint of it rebuilds the same
    network.
    """
    if trajs is not None:
        x0s = first_states(trajs) if x0s is None else x0s
        xus = recorded(trajs) if xus is None else xus
    candidates = [cfg]
    if cfg.fitting.reservoir_select == ReservoirSelect.CV:
        candidates = [replace(cfg, esn=replace(cfg.esn, **g)) for g in RESERVOIR_GRID]
    if cfg.esn.start == Start.WARM and x0s is None:
        raise ConfigError("a warm-started reservoir needs each training sequence's first state (x0s)", field="start")
    starts = None if x0s is None else start_inputs(sc, x0s)
    best, rows = None, []
    for cand in candidates:
        esn = build_residual(cand, sc, Zs)
        chosen_input = select_input_ridge(cand, sc, esn, Zs, Ys, xus, starts=starts)
        fit = fit_readout(cand, esn, Zs, Ys, starts=starts, sc=sc, xus=xus)
        fit = ReadoutFit(fit.stats, fit.selection | chosen_input)
        score = min(fit.selection["cv_mse"]) if "cv_mse" in fit.selection else 0.0
        if len(candidates) > 1:
            rows.append({k: getattr(esn, k) for k in CHOSEN_SETTINGS} | {"cv_mse": score})
        if best is None or score < best[0]:
            best = (score, esn, fit, cand)
    _, esn, fit, chosen = best
    selection = dict(fit.selection) | ({"reservoir_cv": rows} if rows else {})
    chosen = config_of(chosen, esn)
    pairs = floor_pairs_of(chosen, sc, esn, Ys, xus)
    if pairs != chosen.control.input_gain_floor_pairs:
        chosen = chosen.replace(input_gain_floor_pairs=pairs)
        selection["floored_pairs"] = pairs
    return Fitted(esn, fit.stats, chosen, selection)


def config_of(cfg: ExperimentConfig, esn) -> ExperimentConfig:
    """``cfg`` with the chosen settings (ridge, reservoir) of the fitted ``esn``: the config that
    rebuilds this network and gives its RLS the same penalty."""
    if not isinstance(esn, ESN):
        return replace(cfg, esn=replace(cfg.esn, ridge=esn.ridge))
    return replace(cfg, esn=replace(cfg.esn, **{k: getattr(esn, k) for k in CHOSEN_SETTINGS}))


@torch.no_grad()
def input_gains(cfg: ExperimentConfig, sc: Scenario, esn, Y, trajs) -> dict | None:
    """The compensated model's input gains ``B_k = d x_{k+1} / d u_k`` along the phase-1 data (the
    reservoir driven by the recorded states and inputs, as in training) against the nominal
    model's ``B``: per (state, input) pair with a nominal gain, of the states whose equations the
    residual enters (a row ``B_n`` leaves out keeps the nominal gain), the median ratio, the share of
    steps with the nominal gain's sign and ``strength``, the nominal gain over the input's largest
    among those states (a ratio to a weak cross-coupling can be large and mean little). A learned model that flips an input's effect is wrong in
    what MPC relies on most, whatever its fit. ``None`` for a residual without a reservoir pass
    (the 'mlp' baseline)."""
    if esn.memoryless:
        return None
    B = gains_along(cfg, sc, esn, Y, recorded(trajs))
    B0 = sc.nominal.B
    learned = [i for i in range(sc.plant.n_x) if bool((sc.B_n[i] != 0).any())]   # the rows the residual enters
    pairs = []
    for i in learned:
        for j in range(sc.plant.n_u):
            b0 = float(B0[i, j])
            if abs(b0) <= 1e-9 * float(B0.abs().max()):
                continue
            r = B[:, i, j] / b0
            pairs.append({"state": sc.state_names[i], "input": sc.input_names[j], "index": [i, j], "nominal": b0,
                          "strength": abs(b0) / float(B0[learned, j].abs().max()),
                          "median_ratio": float(np.median(r.numpy())), "same_sign": float((r > 0).double().mean())})
    return {"pairs": pairs, "flipped": [f"{p['state']} / {p['input']}" for p in pairs if p["same_sign"] < 0.5]}


@torch.no_grad()
def gains_along(cfg: ExperimentConfig, sc: Scenario, esn: ESN, Y, xus) -> torch.Tensor:
    """The compensated model's input gains ``B_k = d x_{k+1} / d u_k`` ``(T, n_x, n_u)`` along the
    recorded ``(X (T + 1, n_x), U (T, n_u))`` of ``xus``, the reservoir driven by each from its start as
    in training (with the guard of the targets ``Y``), all records one after another."""
    model = CompensatedModel(sc.nominal, esn, sc.B_n, sc.B_z, residual_bound=residual_bound(cfg, Y),
                             u_rest=torch.as_tensor(sc.u_rest, dtype=torch.float64))
    gains = []
    for X, U in xus:
        X, U = torch.as_tensor(X, dtype=torch.float64), torch.as_tensor(U, dtype=torch.float64)
        model.reset(X[0])
        rec = model.read_out(model.stages_along(X[:U.shape[0] + 1], U))
        J, _ = ClosedFormJacobians()(model, rec)
        gains.append(J[..., sc.plant.n_x:])                                # (T, n_x, n_u)
    return torch.cat(gains)


def floor_pairs_of(cfg: ExperimentConfig, sc: Scenario, esn, Y, xus) -> str:
    """``cfg``'s ``input_gain_floor_pairs`` as phase 2 resolves it: with 'data', a floor and a
    reservoir, the pairs :func:`mpc.models.floored_pairs` finds along the records ``xus``
    (:func:`floor_pairs_text`); as configured otherwise (also without records: 'data' then holds
    every pair, as 'all')."""
    c = cfg.control
    if (floor_pairs(c.input_gain_floor_pairs) != FloorPairs.DATA or c.input_gain_floor is None or esn.memoryless
            or xus is None):
        return c.input_gain_floor_pairs
    B = gains_along(cfg, sc, esn, Y, xus)
    return floor_pairs_text(floored_pairs(B, sc.nominal.B.to(B.dtype), c.input_gain_floor))


def floor_mask(cfg: ExperimentConfig, sc: Scenario) -> torch.Tensor | None:
    """The ``(n_x, n_u)`` bool mask of ``cfg``'s ``input_gain_floor_pairs`` (``None``: every pair, for
    'all' and for 'data' not resolved by phase 2); :class:`ConfigError` for a pair out of range."""
    pairs = floor_pairs(cfg.control.input_gain_floor_pairs)
    if isinstance(pairs, FloorPairs):
        return None
    n_x, n_u = sc.plant.n_x, sc.plant.n_u
    bad = [f"{i}:{j}" for i, j in pairs if i >= n_x or j >= n_u]
    if bad:
        raise ConfigError(f"input_gain_floor_pairs names (state, input) pairs of a plant with {n_x} states and {n_u} "
                          f"inputs; got {', '.join(bad)}", field="input_gain_floor_pairs")
    mask = torch.zeros(n_x, n_u, dtype=torch.bool)
    for i, j in pairs:
        mask[i, j] = True
    return mask


def residual_bound(cfg: ExperimentConfig, Y) -> torch.Tensor | None:
    """The guard's soft bound: ``guard_factor`` times the largest training residual, per output."""
    if cfg.fitting.guard_factor is None or Y is None:
        return None
    Y = torch.cat(list(Y)) if isinstance(Y, (list, tuple)) else Y
    return cfg.fitting.guard_factor * Y.abs().amax(0).clamp_min(MIN_INPUT_STD)


@dataclass
class Baselines:
    """The controllers that need no ESN: MPC on the nominal model and on the true plant (the oracle)."""

    nominal: MPCController
    oracle: MPCController


def make_baselines(cfg: ExperimentConfig, sc: Scenario) -> Baselines:
    """The nominal controller (``cfg.control.sqp_iters``) and the oracle (SQP to convergence on the
    true plant), with the same settings and terminal weight."""
    c = cfg.control
    return Baselines(
        nominal=nominal_controller(sc, sqp_iters=c.sqp_iters, sqp_tol=c.sqp_tol, sqp_rel_tol=c.sqp_rel_tol,
                                   prepare_ahead=c.prepares),
        oracle=MPCController(sc.plant, sc.settings, sc.reference, terminal_model=sc.nominal,
                             input_reference=sc.input_reference,
                             sqp_iters=c.oracle_sqp_iters, sqp_tol=c.oracle_sqp_tol, prepare_ahead=c.prepares,
                             line_search=c.oracle_line_search,
                             name="oracle"),
    )


def make_compensated(cfg: ExperimentConfig, sc: Scenario, esn: ESN, stats: Statistics | None = None,
                     Y=None, windows=None) -> MPCController:
    """MPC on the compensated model of ``esn``, falling back on the nominal controller.

    The model learns online (RLS from ``stats``, which continues the offline fit) when
    ``cfg.control.online``; it updates ``esn``'s readout in place, so pass a copy to keep
    the fitted one. ``Y`` (the training targets) sets the residual guard. ``windows``
    (:func:`smoothing_windows`) are what a learner of smoothed measurements smooths with.
    """
    c = cfg.control
    learner = esn.make_rls(stats, forgetting=c.forgetting) if c.online else None
    trust = make_trust(c.trust, init=c.trust_init, memory=c.trust_memory, horizon=sc.settings.horizon,
                       shared=c.trust_shared, leverage=trust_leverage(cfg, sc), gain=c.trust_gain, weight=sc.settings.Q,
                       tolerance=c.trust_tolerance, prior=c.trust_prior)
    if esn.memoryless:
        model = ResidualModel(sc.nominal, esn, sc.B_n, sc.B_z, residual_bound=residual_bound(cfg, Y), learner=learner,
                              trust=trust)
    else:
        model = CompensatedModel(sc.nominal, esn, sc.B_n, sc.B_z, residual_bound=residual_bound(cfg, Y),
                                 jacobians=c.jacobians, shooting=c.shooting, learner=learner,
                                 u_rest=torch.as_tensor(sc.u_rest, dtype=torch.float64), trust=trust,
                                 input_gain_floor=c.input_gain_floor, floored_pairs=floor_mask(cfg, sc))
    if sc.measurement_noise:                                                # what the one-step trust weighs against:
        model.expect_noise(sensor_noise(sc), at=(sc.x0, sc.u_rest))        # the sensors' noise (docs/benchmarks.md)
    if learner is not None and online_data(cfg, sc) == OnlineData.SMOOTHED:
        check_leverage(cfg, sc)                                             # scenario_for refused it already
        if windows is None and cfg.control.online_data is not None:
            raise ConfigError("online_data 'smoothed' needs the smoothing windows of the phase-1 records: pass "
                              "windows=smoothing_windows(cfg, sc, trajs)", field="online_data")
        if windows is None:
            warnings.warn(f"scenario {sc.name}: under measurement noise the online learner learns from smoothed "
                          "targets, which needs the phase-1 records' smoothing windows; without them it learns from "
                          "the raw measurements (pass windows=smoothing_windows(cfg, sc, trajs))", ResultWarning,
                          stacklevel=2)
        else:
            model.learn_from_smoothed(windows, input_response(sc), sensor_noise(sc), cfg.fitting.denoise_gain_prior)
    return MPCController(model, sc.settings, sc.reference, sqp_iters=c.sqp_iters, sqp_tol=c.sqp_tol,
                         input_reference=sc.input_reference,
                         sqp_rel_tol=c.sqp_rel_tol, terminal_model=sc.nominal, line_search=c.sqp_line_search,
                         fallback=nominal_controller(sc, name="compensated's fallback"), prepare_ahead=c.prepares,
                         learn_after_input=c.learn_after_input, jacobians_ahead=c.jacobians_ahead,
                         fold_ahead=c.folds_ahead and cfg.fitting.residual == Residual.ESN, name="compensated")


def recovered_fraction(nominal: float, compensated: float, oracle: float) -> float | None:
    """``(J_nom - J_comp) / (J_nom - J_oracle)`` as it is: 1 = the whole gap closed, 0 = none; ``None``
    when a loop diverged (an infinite cost) or there is no gap (the two baselines' costs the same to
    :data:`~mpc.metrics.COST_RTOL`, rounding). The yardstick is judged apart
    (:func:`~mpc.metrics.missing_yardstick`), over a test set's starts; :func:`mpc.recovered_fraction`
    is the one that warns of it."""
    if not all(np.isfinite([nominal, compensated, oracle])) or same_cost(nominal, oracle):
        return None
    return (nominal - compensated) / (nominal - oracle)


def _why_the_oracle_lost(ctrl) -> str:
    """What the oracle controller ``ctrl``'s counters say of its run: its QP failures, and the steps
    whose SQP stopped at its cap without settling."""
    st = getattr(ctrl, "stats", None)
    if st is None:
        return "look for QP failures in the log"
    iters, cap = list(st.sqp_iterations), getattr(ctrl, "sqp_iters", None)
    capped = sum(i >= cap for i in iters) if cap and cap > 1 else 0
    parts = [f"{st.solver_failures} QP failure{'s' * (st.solver_failures != 1)}"]
    if iters and capped:
        parts.append(f"its SQP stopped at its cap of {cap} iterations without settling on {capped} of "
                     f"{len(iters)} steps (a plant whose input has no effect somewhere, such as a^1.5 at a = 0, "
                     "makes the plans swing between iterations)")
    return "; ".join(parts)


def warn_if_no_gap(nominal: float, oracle: float, what: str = "", oracle_ctrl=None) -> None:
    """A :class:`ResultWarning` when the nominal controller is within :data:`MIN_RELATIVE_GAP` of the
    oracle, or when the oracle costs more than the nominal controller by more than that: MPC on the
    true plant then did not work (its QPs failed, its SQP did not settle, or it lost the plant), so
    neither can the recovered fraction, whose yardstick it is (:func:`missing_yardstick`). With the
    oracle's controller ``oracle_ctrl`` the warning says which of those its counters show."""
    why = missing_yardstick(nominal, oracle)
    if why == "close":
        warnings.warn(f"{what}the nominal controller is within {100 * MIN_RELATIVE_GAP:g} % of the oracle "
                      f"({nominal:.4g} against {oracle:.4g}): there is no gap to close, and the recovered "
                      "fraction is mostly noise", ResultWarning, stacklevel=2)
    elif why == "lost":
        warnings.warn(f"{what}the oracle (MPC on the true plant) costs more than the nominal controller "
                      f"({oracle:.4g} against {nominal:.4g}): it did not work here ({_why_the_oracle_lost(oracle_ctrl)}; "
                      "a plant whose dynamics are singular or unbounded near the states the plans visit "
                      "defeats its linearisations), so the recovered fraction has no yardstick",
                      ResultWarning, stacklevel=2)


@dataclass
class Evaluation:
    """The closed loops of :func:`evaluate` (``trajectories[name]`` for each of :data:`CONTROLLERS`)
    and ``adapted``, the copy of the ESN that the compensated loop's online updates changed."""

    trajectories: dict[str, Trajectory]
    adapted: ESN

    def __getitem__(self, name: str) -> Trajectory:
        return self.trajectories[name]

    @property
    def costs(self) -> dict[str, float]:
        return {n: t.cost for n, t in self.trajectories.items()}

    @property
    def recovered_fraction(self) -> float | None:
        J = self.costs
        return recovered_fraction(J["nominal"], J["compensated"], J["oracle"])


def baseline_gap(sc: Scenario, cfg: ExperimentConfig | None = None, x0=None) -> dict:
    """The nominal and the oracle controller in closed loop from ``x0`` (default the scenario's):
    their costs and ``ratio = nominal / oracle`` (``None`` where the oracle costs nothing, a start at
    the reference), before any ESN exists. Warns when there is no gap."""
    cfg = cfg or ExperimentConfig(scenario=sc.name)
    b = make_baselines(cfg, sc)
    x0 = sc.x0 if x0 is None else np.asarray(x0, float)
    out = {}
    for name in ("nominal", "oracle"):
        out[name] = run_closed_loop(sc.plant, getattr(b, name), x0, sc.steps, **noise(sc, evaluation_noise_seed(cfg.seed)))
    J = {n: t.cost for n, t in out.items()}
    warn_if_no_gap(J["nominal"], J["oracle"], f"scenario {sc.name}: ", b.oracle)
    ratio = J["nominal"] / J["oracle"] if J["oracle"] > 0 else None         # None: an oracle at no cost at all
    return {"nominal": J["nominal"], "oracle": J["oracle"], "ratio": ratio, "trajectories": out}


def evaluate(cfg: ExperimentConfig, sc: Scenario, esn: ESN, stats: Statistics | None, Y=None, *, x0=None,
             callbacks: dict | None = None, progress=None, windows=None) -> Evaluation:
    """Phase 3: the nominal, compensated and oracle closed loops from ``x0`` (default: the
    scenario's initial state), with the same noise draws. Warns (:class:`WorseThanNominal`) when the
    compensated loop cost more than the nominal one, and (:class:`ResultWarning`) when the
    recovered fraction has no yardstick.

    ``esn`` is not changed: the compensated loop adapts a copy online, returned as
    ``Evaluation.adapted``. ``stats`` (from phase 2) starts the online updates where the
    offline fit ended; ``Y`` (the training targets) sets the residual guard; ``windows`` as for
    :func:`make_compensated`. ``callbacks``
    maps a controller name to ``callback(k, record)`` of :func:`run_closed_loop`.
    """
    adapted = copy.deepcopy(esn)
    ctrls = {"compensated": make_compensated(cfg, sc, adapted, stats, Y, windows)}
    b = make_baselines(cfg, sc)
    ctrls["nominal"], ctrls["oracle"] = b.nominal, b.oracle
    x0 = sc.x0 if x0 is None else np.asarray(x0, float)
    out = {}
    for name in CONTROLLERS:
        if progress is not None:
            progress.set_description(name)
        out[name] = run_closed_loop(sc.plant, ctrls[name], x0, sc.steps, callback=(callbacks or {}).get(name),
                                    **noise(sc, evaluation_noise_seed(cfg.seed)))   # the same noise for all three
        if progress is not None:
            progress.update(1)
    warn_if_no_gap(out["nominal"].cost, out["oracle"].cost, f"scenario {sc.name}: ", b.oracle)
    nom, comp = out["nominal"], out["compensated"]
    if not (nom.diverged or comp.diverged) and costs_more(comp.cost, nom.cost):
        warnings.warn(f"scenario {sc.name}: the compensated controller cost {comp.cost:.2f}, more than the nominal "
                      f"controller's {nom.cost:.2f}: the learned model made control worse on this run",
                      WorseThanNominal, stacklevel=2)
    return Evaluation(out, adapted)


@dataclass(frozen=True)
class Episodes:
    """What :func:`learn_over_episodes` gives: the per-episode records (total closed-loop cost over
    the starts, each start's cost, samples the fit used), the final refit on all data (``net``,
    ``stats``, and ``config``, what it chose) and that data (``Zs``, ``Ys``, each sequence's first
    state ``x0s``)."""

    records: list[dict]
    net: ResidualNet
    stats: Statistics
    Zs: list
    Ys: list
    x0s: list
    config: ExperimentConfig | None = None


def learn_over_episodes(cfg: ExperimentConfig, sc: Scenario, episodes: int, progress=None) -> Episodes:
    """Train, run the compensated controller, add its data, refit; ``episodes`` times.

    Episode 0 is phase 1 (nominal MPC from every training start). Episode
    ``e >= 1`` fits the readout on all data gathered so far, runs the
    compensated controller (readout fixed within the episode: the refit is
    the learning) from every training start, and adds those transitions.
    """
    check_int("episodes", episodes, 1)
    whole: list = []
    trajs, Zs, Ys = collect_all(cfg, sc, whole=whole)
    trajs = list(trajs)
    starts = sc.training_states(cfg.train_states)
    records = [{"episode": 0, "controller": "nominal", "cost": float(sum(t.cost for t in whole)),
                "costs": [t.cost for t in whole], "samples": int(sum(z.shape[0] for z in Zs))}]
    for ep in range(1, episodes + 1):
        fitted = fit_esn(cfg, sc, Zs, Ys, trajs=trajs)
        ctrl = make_compensated(fitted.config.replace(online=False), sc, fitted.net, fitted.stats, Ys)   # its choices
        costs, fitted_on = [], int(sum(z.shape[0] for z in Zs))
        for i, x0 in enumerate(starts):
            tr = run_closed_loop(sc.plant, ctrl, x0, sc.steps, **noise(sc, training_noise_seed(cfg.seed, i, ep)))
            costs.append(tr.cost)
            if tr.diverged:
                continue
            tr = for_learning(cfg, sc, tr)
            Z, Y = residual_data(sc, tr)
            Zs.append(Z)
            Ys.append(Y)
            trajs.append(tr)
        records.append({"episode": ep, "controller": "compensated", "cost": float(sum(costs)), "costs": costs,
                        "samples": fitted_on})
        if progress is not None:
            progress.update(1)
    fitted = fit_esn(cfg, sc, Zs, Ys, trajs=trajs)
    return Episodes(records, fitted.net, fitted.stats, Zs, Ys, first_states(trajs), fitted.config)
