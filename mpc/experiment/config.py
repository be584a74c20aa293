"""The settings of an experiment: small nested dataclasses, each validated once, and the command line built from them.

:class:`ExperimentConfig` holds what the harness itself decides (scenario, seed,
training starts, noise, episodes) and three groups: ``esn`` (an
:class:`esn_torch.ESNConfig`), ``fitting`` (:class:`FitConfig`, phase 2) and
``control`` (:class:`ControlConfig`, the controllers and phase 3). Every rule on one
field lives in its group's ``__post_init__``; every rule across groups in
``ExperimentConfig.__post_init__``. A field whose default is ``None`` means "not
set": the scenario's own value (``horizon``, ``steps``, ``backend``) or off
(``qp_time_limit``, ``guard_factor``, ``episodes``).

On the command line every field is one ``--kebab-name`` flag (the groups share one
namespace, so a name is in one group only); :func:`parse_config` turns a bad value into one
line naming the flag. A setting that takes one of a few names is a
:class:`~esn_torch.validate.Mode`; :meth:`ExperimentConfig.from_dict` (the path of the command
line, JSON files and checkpoints) turns each into its member.
"""
from __future__ import annotations

import argparse
import difflib
import json
import math
import re
import sys
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path

import numpy as np

from esn_torch import ConfigError, ESNConfig
from esn_torch.validate import Mode, check_choice, check_int, check_number, check_positive, mode_of, plain
from esn_torch.validate import setting as _f

from ..models import JACOBIANS, SHOOTINGS
from ..models.trust import DEFAULT_GAIN, ONE_STEP_RULES, TRUST_PRIOR, TrustRule
from ..qp import Backend
from ..smoothing import GAIN_PRIOR
from .scenarios import TrainStates


class OnlineData(Mode):
    """What the online learner learns from: each transition as measured ('measured'), or with its
    target from the measurements smoothed as phase 2 smoothed them, ``lag`` steps late ('smoothed';
    needs measurement noise)."""

    MEASURED = "measured"
    SMOOTHED = "smoothed"


class FloorPairs(Mode):
    """Which input gains the input-gain floor holds, where the config does not list them: every pair
    with a nominal gain ('all'), or those phase 2 finds biased along the data ('data', see
    :func:`mpc.models.floored_pairs`)."""

    ALL = "all"
    DATA = "data"


def floor_pairs(text) -> FloorPairs | list[tuple[int, int]]:
    """``input_gain_floor_pairs`` as its mode or its list of ``(state, input)`` index pairs
    (``"0:1,2:0"`` -> ``[(0, 1), (2, 0)]``; ``""`` -> ``[]``); :class:`ConfigError` with what it takes
    otherwise."""
    if isinstance(text, FloorPairs) or text in FloorPairs.names():
        return FloorPairs(text)
    if not isinstance(text, str):
        raise ConfigError(f"input_gain_floor_pairs must be 'data', 'all' or 'state:input' index pairs separated by "
                          f"commas, got {text!r}", field="input_gain_floor_pairs")
    pairs = []
    for item in filter(None, (t.strip() for t in text.split(","))):
        m = re.fullmatch(r"(\d+):(\d+)", item)
        if m is None:
            raise ConfigError(f"input_gain_floor_pairs must be 'data', 'all' or 'state:input' index pairs separated "
                              f"by commas, such as '0:1,2:0'; got {text!r}", field="input_gain_floor_pairs")
        pairs.append((int(m[1]), int(m[2])))
    return pairs


def floor_pairs_text(mask) -> str:
    """The ``input_gain_floor_pairs`` value listing the pairs of a bool ``(n_x, n_u)`` mask."""
    return ",".join(f"{i}:{j}" for i, j in zip(*np.nonzero(np.asarray(mask))))


class RidgeSelect(Mode):
    """How phase 2 chooses the readout's ridge penalty: by cross-validation of the one-step
    error ('cv'), of the N-step open-loop prediction error of the compensated model
    ('horizon', what MPC plans with), the configured ``ridge`` ('fixed'), or the configured one
    raised to the penalty that maximises the data's evidence where that is larger ('evidence':
    noisier targets ask for more), and then each output's readout row raised to where its own
    evidence peaks ('evidence_rows')."""

    CV = "cv"
    HORIZON = "horizon"
    FIXED = "fixed"
    EVIDENCE = "evidence"
    EVIDENCE_ROWS = "evidence_rows"


class ReservoirSelect(Mode):
    """How phase 2 chooses the reservoir settings: as configured ('fixed'), or the best of a
    small grid by the same held-out error as the ridge ('cv')."""

    FIXED = "fixed"
    CV = "cv"


class Fit(Mode):
    """How the readout is fitted: in closed form ('ridge') or by Adam ('sgd')."""

    RIDGE = "ridge"
    SGD = "sgd"


class Residual(Mode):
    """What learns the residual: the ESN; the readout on [1; z~] alone (no reservoir, the same
    code); a small MLP's features with the same readout (both memoryless baselines)."""

    ESN = "esn"
    LINEAR = "linear"
    MLP = "mlp"


def _optional(name: str, value, check) -> None:
    if value is not None:
        check(name, value)


class InputRidgeSelect(Mode):
    """How phase 2 chooses the readout's input ridge factor: by the held-out N-step open-loop
    prediction error over held-out training sequences ('horizon'), or the configured one ('fixed')."""

    HORIZON = "horizon"
    FIXED = "fixed"


@dataclass(frozen=True)
class FitConfig:
    """Phase 2: how the readout is fitted."""

    ridge_select: RidgeSelect = _f(RidgeSelect.EVIDENCE, "readout penalty: 'evidence' (--ridge, raised to the penalty that "
                                 "maximises the data's marginal likelihood where that is larger: noisy targets, as under "
                                 "process noise, ask for more; noise-free data leave --ridge), 'evidence_rows' (that, then each output's row at "
                                 "the larger penalty where its own targets' evidence peaks), 'fixed' (--ridge), 'cv' (chosen from 1e-6 to 1e3 by the held-out one-step error "
                                 "of the training sequences, or of time blocks for fewer than 3), 'horizon' (by "
                                 "the held-out N-step open-loop prediction error of the compensated model, what "
                                 "MPC plans with)", choices=RidgeSelect)
    reservoir_select: ReservoirSelect = _f(ReservoirSelect.FIXED, "reservoir settings: 'fixed' (--leak-rate, --spectral-radius, "
                                        "--input-scaling) or 'cv' (the best of a small grid by the same "
                                        "held-out error as the ridge)", choices=ReservoirSelect)
    input_ridge_select: InputRidgeSelect = _f(
        InputRidgeSelect.HORIZON, "the input ridge factor: 'fixed' (--input-ridge-factor) or 'horizon' (of 1, 0.32 "
        "and 0.1, the one whose readout predicts held-out training sequences best N steps ahead under their "
        "recorded inputs; with fewer than 3 sequences the configured one, since time blocks of one closed loop "
        "do not test a new start). A light input ridge wants --trust checked: with the one-step trust alone a "
        "four-tank plant planned one start with one tank's residual dropped and ended far worse than nominal "
        "(docs/benchmarks.md)",
        choices=InputRidgeSelect)
    washout: int = _f(0, "steps dropped at the start of each training sequence (the paper: 10, for a reservoir "
                         "started from zero; a warm start needs none)")
    denoise: bool | None = _f(None, "learn the residual's targets from the phase-1 measurements smoothed "
                                    "(mpc.smoothing: each state, less the nominal model's response to the inputs, "
                                    "by the widest Savitzky-Golay window that removes no more than its sensor noise; "
                                    "the inputs stay as measured), against the bias that noisy measurements give a "
                                    "learned residual (default: on where the scenario has measurement noise, which "
                                    "it needs)", type=bool)
    denoise_gain_prior: float | None = _f(GAIN_PRIOR, "the smoothing fits, in each window, the gain of the "
                                                      "nominal model's input response, with this prior std around "
                                                      "1 (a plant that moves less than the model says, as through "
                                                      "a dead zone, keeps that in its smoothed record); 'none' = "
                                                      "the nominal response as it is", type=float)
    fit: Fit = _f(Fit.RIDGE, "readout fit: 'ridge' (closed form) or 'sgd' (Adam)", choices=Fit)
    sgd_epochs: int = _f(2000, "epochs of the SGD fit")
    sgd_lr: float = _f(1e-2, "Adam learning rate of the SGD fit")
    train_fraction: float = _f(0.7, "fraction of phase-1 steps fitted for the held-out check of Fig. 5")
    guard_factor: float | None = _f(5.0, "residual guard: soft bound at this many times the largest training "
                                         "residual ('none' = off)", type=float)
    residual: Residual = _f(Residual.ESN, "what learns the residual: 'esn', or the memoryless baselines 'linear' (the readout "
                              "on [1; z~] alone, no reservoir) and 'mlp' (a small MLP's features, trained by "
                              "Adam, under the same readout and online learning)", choices=Residual)
    mlp_width: int = _f(64, "hidden units per layer of the 'mlp' residual")
    mlp_layers: int = _f(2, "hidden layers of the 'mlp' residual")
    mlp_epochs: int = _f(1500, "Adam epochs of the 'mlp' residual's features")

    def __post_init__(self) -> None:
        RidgeSelect.parse("ridge_select", self.ridge_select)
        ReservoirSelect.parse("reservoir_select", self.reservoir_select)
        InputRidgeSelect.parse("input_ridge_select", self.input_ridge_select)
        check_int("washout", self.washout, 0)
        _optional("denoise", self.denoise, _bool)
        _optional("denoise_gain_prior", self.denoise_gain_prior, check_positive)
        Fit.parse("fit", self.fit)
        check_int("sgd_epochs", self.sgd_epochs, 1)
        check_positive("sgd_lr", self.sgd_lr)
        check_number("train_fraction", self.train_fraction, low=0.0, high=1.0, low_open=True, high_open=True)
        _optional("guard_factor", self.guard_factor, check_positive)
        Residual.parse("residual", self.residual)
        check_int("mlp_width", self.mlp_width, 1)
        check_int("mlp_layers", self.mlp_layers, 1)
        check_int("mlp_epochs", self.mlp_epochs, 1)
        if self.residual == Residual.MLP and (self.ridge_select == RidgeSelect.HORIZON
                                              or self.reservoir_select == ReservoirSelect.CV):
            raise ConfigError("the 'mlp' residual has no reservoir and is fitted with ridge_select 'cv', 'fixed', "
                              "'evidence' or 'evidence_rows'",
                              field="residual")
        if self.residual == Residual.MLP and self.fit == Fit.SGD:
            raise ConfigError("the 'mlp' residual trains its features by Adam and fits its readout in closed form "
                              "(fit 'ridge')", field="fit")
        if self.reservoir_select == ReservoirSelect.CV and self.ridge_select not in (RidgeSelect.CV, RidgeSelect.HORIZON):
            raise ConfigError("reservoir_select 'cv' compares held-out errors, so it needs ridge_select 'cv' or "
                              "'horizon'", field="reservoir_select")


@dataclass(frozen=True)
class ControlConfig:
    """The controllers: MPC settings over the scenario's, the compensated model's linearisation,
    online learning and the oracle."""

    horizon: int | None = _f(None, "MPC prediction horizon N (default: the scenario's)", type=int)
    steps: int | None = _f(None, "closed-loop steps (default: the scenario's)", type=int)
    backend: Backend | None = _f(None, "QP backend: 'daqp' (the QP condensed in the inputs, DAQP's dense active-set "
                                   "method; fastest), 'osqp' (OSQP's own interface on the sparse QP) or 'cvxpy' "
                                   "(the CVXPY problem, the reference) (default: the scenario's, 'daqp' for the "
                                   "built-in ones)", type=str, choices=Backend)
    jacobians: str = _f("autograd", "compensated model's stage Jacobians: 'autograd' (the reservoir's slopes by autograd "
                                    "before the measurement, the readout folded in after it), "
                                    "'analytic' (the same sensitivities in closed form), 'memory' (that plus the exact "
                                    "sensitivities through the reservoir's memory), 'fused' (autograd through the fused "
                                    "stage written as a torch.autograd.Function with a closed-form backward) or 'graph' "
                                    "(autograd through the stage's plain torch graph, the reference)",
                        choices=tuple(JACOBIANS))
    shooting: str = _f("multiple", "compensated model's linearisation points: 'multiple' (the shifted previous "
                                   "plan; the QP closes the defects) or 'single' (its rollout from the measured "
                                   "state)", choices=tuple(SHOOTINGS))
    prepare_ahead: bool | None = _f(None, "real-time split of each control step: do what does not need the "
                                          "measurement (linearisation at the predicted state; the compensated "
                                          "model's reservoir pass) before it; needs --shooting multiple (default: "
                                          "on where the shooting allows it)", type=bool)
    learn_after_input: bool = _f(False, "with the real-time split: fold the compensated model's readout in before "
                                        "the measurement too, so that from the measurement to the input is the QP "
                                        "solve alone (in a step's first SQP iteration); the model learns from each measurement once the input is "
                                        "out, so each plan uses the readout of one transition before")
    jacobians_ahead: bool = _f(False, "with the real-time split: fold the compensated model's readout into the stage "
                                      "Jacobians before the measurement and load the QP; after it the model learns "
                                      "and only the stages' offsets take the new readout, so that from the "
                                      "measurement to the input is the update, the offsets and the QP solve (the "
                                      "slopes of each plan are those of the readout one transition before)")
    fold_ahead: bool | None = _f(None, "with the real-time split: prepare each step before the model learns from "
                                       "the measurement, with the readout's products over the features formed for the "
                                       "readout that the RLS update will give (W + s g', g known before the "
                                       "measurement), so that after the measurement no product over the features is left; "
                                       "the plans are those without it, to rounding (default: on where it serves: the "
                                       "real-time split, an ESN residual, 'autograd' or 'analytic' Jacobians, neither "
                                       "--learn-after-input nor --jacobians-ahead)", type=bool)
    qp_time_limit: float | None = _f(None, "wall-clock limit of each QP solve in seconds, OSQP's or DAQP's time_limit "
                                           "('none' = no limit); a solve cut short counts as failed and the "
                                           "controller falls back, so results then depend on the machine",
                                     type=float)
    hard_state_bounds: bool = _f(False, "keep the scenario's state bounds as hard constraints (a safety limit: a state "
                                        "from which the plan cannot keep them is a failed solve and the controller "
                                        "falls back) instead of soft ones with a large penalty")
    sqp_iters: int = _f(3, "most QP solves per control step of the compensated MPC (1 = real-time iteration; "
                           "the nominal MPC plans with one, its model being linear); a step iterates while its "
                           "plan moves by more than --sqp-tol or --sqp-rel-tol")
    sqp_tol: float = _f(0.0, "the compensated MPC stops iterating within a step once the planned inputs move less "
                             "than this (with --sqp-iters > 1; 0 = no such test)")
    sqp_rel_tol: float = _f(0.05, "as --sqp-tol, in units of each input's range (u_max - u_min): stop iterating "
                                  "once the planned inputs move less than this fraction of it (0 = no such test)")
    sqp_line_search: bool = _f(False, "the compensated MPC judges a step's further SQP iterations by the problem's "
                                      "cost along its model's rollout, halving a step that raises it "
                                      "(mpc.MPCController's line_search); off by default: judged by the learned "
                                      "model, it took cstr's unseen starts from 0.790 to 0.772 (docs/benchmarks.md)")
    online: bool = _f(True, "update the readout online (RLS) in the compensated closed loop (under measurement "
                            "noise see --online-data)")
    online_data: OnlineData | None = _f(None, "what the online RLS learns from: 'measured' (each transition as "
                                        "measured) or 'smoothed' (each transition's target from the measurements "
                                        "smoothed online as --denoise smooths phase 1, half the widest window late; "
                                        "needs measurement noise). Default: 'smoothed' where the scenario has "
                                        "measurement noise, 'measured' elsewhere", choices=OnlineData)
    forgetting: float = _f(1.0, "RLS forgetting factor in (0, 1] for the online updates")
    trust: TrustRule = _f(TrustRule.CHECKED, "how far the compensated model's plan leans on the residual, a weight per "
                               "output in [0, 1] earned online: 'horizon' (the weight whose open-loop predictions "
                               "over the last N measured steps erred least), 'one_step' (the least-squares weight "
                               "of the measured residual on the predicted one), 'both' (the smaller of the two), "
                               "'checked' (the one-step weights; where two outputs' weights differ by more than 0.3, "
                               "as where one output's residual is dropped beside another's kept, kept only while over the last N steps "
                               "they predict within --trust-tolerance of one weight for every output, their "
                               "largest or smallest, in the state weight Q; that one otherwise) or 'off' (always "
                               "the full residual)",
                    choices=TrustRule)
    trust_shared: bool = _f(False, "one trust weight for every output, the smallest of theirs (no output's residual "
                                   "dropped while the outputs it was fitted with keep theirs)")
    trust_init: float = _f(1.0, "the trust weight before anything is measured, in [0, 1]")
    trust_memory: float = _f(20.0, "steps the trust's averages remember (>= 1)")
    trust_gain: float = _f(DEFAULT_GAIN, "'one_step' trust: the weight is this times the least-squares coefficient of the "
                                 "measured residual on the predicted one, clipped to [0, 1] (1: the best one-step "
                                 "weight, which the predicted residual's own error biases low; 2: the largest weight "
                                 "that predicts no worse than the nominal model one step ahead)")
    trust_prior: float | None = _f(TRUST_PRIOR, "'one_step' trust under sensor or process noise: the width of the prior "
                                                "beta ~ N(1, this^2) on its coefficient at the run's start, weighed "
                                                "against the noise the measured residual carries and forgotten with "
                                                "the transitions, so that the first noisy ones do not drop the residual "
                                                "('none' = no prior; no effect without noise)", type=float)
    trust_tolerance: float = _f(0.1, "'checked' trust: keep one-step weights that drop an output while their "
                                     "open-loop error over the last N steps is at most 1 + this times that of the "
                                     "better of one weight for every output, their largest or their smallest (>= 0)")
    trust_leverage: float | None = _f(None, "'one_step' trust: divide the weight by 1 + this x phi' P phi, the "
                                           "readout's covariance at the live features (needs --online; 0 = off; "
                                           "'none', the default: 0.001 where the online learner learns from the "
                                           "measured transitions, off where it learns from smoothed ones)", type=float)
    input_gain_floor: float | None = _f(0.7, "keep each input gain of the compensated model's linearisation at "
                                              "least this times the nominal model's, in its direction, so the plan "
                                              "never believes an input acts against the nominal model's sign, nor "
                                              "that it is so weak that MPC must push far harder than the nominal "
                                              "controller did (a car's saturating tyres: docs/benchmarks.md) "
                                              "('none' = as learned)", type=float)
    input_gain_floor_pairs: str = _f(FloorPairs.DATA.value, "the (state, input) pairs --input-gain-floor holds: "
                                     "'data' (phase 2 keeps those whose learned gain lies below the floor on more "
                                     "than half of phase 1's steps, a bias in the input's whole effect, and writes "
                                     "them here; a gain below it on part of the data only is the state-dependent "
                                     "gain the residual learns: vandevusse, docs/benchmarks.md), 'all' (every pair "
                                     "with a nominal gain), or the pairs as 'state:input' indices, comma-separated "
                                     "('' for none). Every other pair keeps the nominal model's sign")
    oracle_sqp_iters: int = _f(30, "most SQP iterations per step of the oracle")
    oracle_sqp_tol: float = _f(1e-6, "the oracle iterates until its plan moves less than this")
    oracle_line_search: bool = _f(True, "the oracle judges its SQP iterations by the problem's cost along the true "
                                        "plant's rollout, halving a step that raises it and stopping where no part "
                                        "lowers it (without it, full steps cycled on pendulum, drift and drift_track)")

    def __post_init__(self) -> None:
        _optional("horizon", self.horizon, lambda n, v: check_int(n, v, 1))
        _optional("steps", self.steps, lambda n, v: check_int(n, v, 1))
        _optional("backend", self.backend, Backend.parse)
        check_choice("jacobians", self.jacobians, tuple(JACOBIANS))
        check_choice("shooting", self.shooting, tuple(SHOOTINGS))
        _optional("prepare_ahead", self.prepare_ahead, _bool)
        _bool("learn_after_input", self.learn_after_input)
        _bool("jacobians_ahead", self.jacobians_ahead)
        _optional("fold_ahead", self.fold_ahead, _bool)
        _optional("qp_time_limit", self.qp_time_limit, check_positive)
        check_int("sqp_iters", self.sqp_iters, 1)
        check_positive("sqp_tol", self.sqp_tol, allow_zero=True)
        check_positive("sqp_rel_tol", self.sqp_rel_tol, allow_zero=True)
        _bool("sqp_line_search", self.sqp_line_search)
        _bool("online", self.online)
        _optional("online_data", self.online_data, OnlineData.parse)
        if self.online_data == OnlineData.SMOOTHED and not self.online:
            raise ConfigError("online_data 'smoothed' is what the online learner learns from, so it needs --online",
                              field="online_data")
        _bool("hard_state_bounds", self.hard_state_bounds)
        check_number("forgetting", self.forgetting, low=0.0, high=1.0, low_open=True)
        TrustRule.parse("trust", self.trust)
        _bool("trust_shared", self.trust_shared)
        check_number("trust_init", self.trust_init, low=0.0, high=1.0)
        check_number("trust_memory", self.trust_memory, low=1.0)
        if self.trust_leverage is not None:
            check_positive("trust_leverage", self.trust_leverage, allow_zero=True)
        check_positive("trust_gain", self.trust_gain)
        _optional("trust_prior", self.trust_prior, check_positive)
        check_positive("trust_tolerance", self.trust_tolerance, allow_zero=True)
        _optional("input_gain_floor", self.input_gain_floor, lambda n, v: check_positive(n, v, allow_zero=True))
        floor_pairs(self.input_gain_floor_pairs)
        if self.trust_leverage and self.trust not in ONE_STEP_RULES:
            raise ConfigError("trust_leverage weighs the 'one_step' trust; got trust "
                              f"{self.trust!r}", field="trust_leverage")
        check_int("oracle_sqp_iters", self.oracle_sqp_iters, 1)
        check_positive("oracle_sqp_tol", self.oracle_sqp_tol, allow_zero=True)
        _bool("oracle_line_search", self.oracle_line_search)
        if self.prepare_ahead is True and not SHOOTINGS[self.shooting].preparable:
            raise ConfigError("prepare_ahead needs shooting 'multiple': a single-shooting rollout of the compensated "
                              "model depends on the readout, which the update after each measurement changes",
                              field="prepare_ahead")
        if self.learn_after_input and not self.prepares:
            raise ConfigError("learn_after_input moves the readout's part of each step into its preparation, so it "
                              "needs the real-time split: prepare_ahead with shooting 'multiple'",
                              field="learn_after_input")
        if self.jacobians_ahead and not self.prepares:
            raise ConfigError("jacobians_ahead folds the readout into the Jacobians in each step's preparation, so it "
                              "needs the real-time split: prepare_ahead with shooting 'multiple'",
                              field="jacobians_ahead")
        if self.jacobians_ahead and JACOBIANS[self.jacobians].memory:
            raise ConfigError(f"jacobians_ahead forms each stage's offset apart from the others'; the "
                              f"{self.jacobians!r} Jacobians couple the stages through the reservoir's memory",
                              field="jacobians_ahead")
        if self.jacobians_ahead and self.learn_after_input:
            raise ConfigError("jacobians_ahead and learn_after_input exclude each other (the model learns from the "
                              "measurement before the input or after it)", field="jacobians_ahead")
        if self.fold_ahead is True and not self.prepares:
            raise ConfigError("fold_ahead forms the readout's products in each step's preparation, so it needs the "
                              "real-time split: prepare_ahead with shooting 'multiple'", field="fold_ahead")
        if self.fold_ahead is True and (self.learn_after_input or self.jacobians_ahead):
            other = "learn_after_input" if self.learn_after_input else "jacobians_ahead"
            raise ConfigError(f"fold_ahead and {other} exclude each other (each folds the readout in its own way)",
                              field="fold_ahead")
        if self.fold_ahead is True and not JACOBIANS[self.jacobians].folds_readout:
            raise ConfigError(f"fold_ahead forms the products that a strategy folding the readout into prepared "
                              f"sensitivities uses ('autograd' or 'analytic'); the {self.jacobians!r} Jacobians read "
                              "out at the measurement", field="fold_ahead")


    @property
    def prepares(self) -> bool:
        """Whether the controllers prepare each step ahead (``prepare_ahead``, or by default
        wherever the compensated model's shooting allows it)."""
        return SHOOTINGS[self.shooting].preparable if self.prepare_ahead is None else self.prepare_ahead

    @property
    def folds_ahead(self) -> bool:
        """Whether the compensated controller forms the readout's products ahead (``fold_ahead``, or by
        default wherever the real-time split serves it), given an ESN residual (the residual's kind is
        the fitting's: :func:`~mpc.experiment.pipeline.make_compensated` asks both)."""
        if self.fold_ahead is not None:
            return self.fold_ahead
        return (self.prepares and not self.learn_after_input and not self.jacobians_ahead
                and JACOBIANS[self.jacobians].folds_readout)


def _bool(name: str, value) -> None:
    if not isinstance(value, bool):
        quoted = " (in a JSON file: true or false, without quotes)" if isinstance(value, str) else ""
        raise ConfigError(f"{name} must be true or false, got {value!r}{quoted}", field=name)


def _unknown(name: str, known) -> str:
    """``unknown setting 'name'``, the nearest known one where there is one."""
    near = difflib.get_close_matches(name, list(known), n=1)
    return f"unknown setting {name!r}" + (f" (did you mean {near[0]!r}?)" if near else "")


GROUPS = {"esn": ESNConfig, "fitting": FitConfig, "control": ControlConfig}


@dataclass(frozen=True)
class ExperimentConfig:
    """Everything that defines a training run; stored whole in the checkpoint.

    ``seed`` is the ESN's seed and the root of the noise seeds: ``esn.seed`` must equal it, and
    :meth:`from_dict` and :meth:`replace` set it so (``ExperimentConfig().replace(seed=3)``).
    """

    scenario: str = _f("physical", "scenario: a registered name (see --list-scenarios) or 'module:function' "
                                   "for a factory in your own module")
    seed: int = _f(0, "seed of the reservoir weights, the noise and SGD")
    train_states: TrainStates = _f(TrainStates.X0, "phase-1 starts: 'x0' (the paper's) or 'all' (x0 and the scenario's "
                                 "further training starts)", choices=TrainStates)
    measurement_noise: float | None = _f(None, "Gaussian sensor noise, std as a fraction in [0, 1) of each "
                                               "state's range, 0.01 for one percent (default: the scenario's, none for the built-in ones)", type=float)
    process_noise: float | None = _f(None, "Gaussian process noise per step, std as a fraction in [0, 1) of "
                                           "each state's range (default: the scenario's)", type=float)
    excitation: float = _f(0.0, "phase-1 identification experiment: a random-sign dither added to the nominal "
                                "controller's input, this fraction of each input's range (u_max - u_min), held "
                                "--excitation-hold steps, clipped into the bounds (0 = the paper's protocol)")
    excitation_hold: int = _f(3, "steps each sign of the phase-1 dither is held")
    keep_lost_records: bool = _f(False, "fit the residual on phase-1 records in which the nominal controller lost "
                                        "the plant too (by default they are left out, with a warning: "
                                        "mpc.experiment.pipeline.lost_the_plant)")
    episodes: int | None = _f(None, "learning over episodes after phase 2: run, add data, refit, this many "
                                    "times ('none' = off)", type=int)
    esn: ESNConfig = field(default_factory=ESNConfig)
    fitting: FitConfig = field(default_factory=FitConfig)
    control: ControlConfig = field(default_factory=ControlConfig)

    def __post_init__(self) -> None:
        if not isinstance(self.scenario, str) or not self.scenario:
            raise ConfigError(f"scenario must be a non-empty name, got {self.scenario!r}", field="scenario")
        check_int("seed", self.seed, 0)
        TrainStates.parse("train_states", self.train_states)
        for name in ("measurement_noise", "process_noise"):                # a fraction: 0.01 is 1 %
            _optional(name, getattr(self, name), lambda n, v: check_number(n, v, low=0.0, high=1.0, high_open=True))
        _optional("episodes", self.episodes, lambda n, v: check_int(n, v, 1))
        check_number("excitation", self.excitation, low=0.0, high=1.0)
        check_int("excitation_hold", self.excitation_hold, 1)
        if not isinstance(self.keep_lost_records, bool):
            raise ConfigError(f"keep_lost_records must be true or false, got {self.keep_lost_records!r}",
                              field="keep_lost_records")
        for name, cls in GROUPS.items():
            if not isinstance(getattr(self, name), cls):
                raise ConfigError(f"{name} must be a {cls.__name__}, got {type(getattr(self, name)).__name__}",
                                  field=name)
        if self.control.fold_ahead is True and self.fitting.residual != Residual.ESN:
            raise ConfigError(f"fold_ahead forms the ESN readout's products ahead; the "
                              f"{Residual(self.fitting.residual).value!r} residual is linearised at the measurement",
                              field="fold_ahead")
        if self.control.jacobians_ahead and self.fitting.residual != Residual.ESN:
            raise ConfigError(f"jacobians_ahead folds the ESN's readout into its Jacobians ahead; the "
                              f"{Residual(self.fitting.residual).value!r} residual is linearised at the measurement",
                              field="jacobians_ahead")
        for (group, name), source in DERIVED.items():
            if getattr(getattr(self, group), name) != getattr(self, source):
                raise ConfigError(f"{group}.{name} is the run's {source} ({getattr(self, source)!r}), got "
                                  f"{getattr(getattr(self, group), name)!r}: set {source} alone, for example "
                                  f"ExperimentConfig().replace({source}=...)", field=source)

    def to_dict(self) -> dict:
        """Plain data (modes as their names): what JSON files and checkpoints hold."""
        return asdict(self, dict_factory=plain)

    @classmethod
    def from_dict(cls, d: dict) -> ExperimentConfig:
        """Rebuild from :meth:`to_dict` (or a partial dict); unknown keys raise :class:`ConfigError`."""
        return _build(cls, d, "")

    def changed(self) -> dict:
        """The settings that differ from the defaults, by their flat names (plain data: what a
        ``--config`` file needs to give these settings)."""
        mine, default = _flat(self.to_dict()), _flat(ExperimentConfig().to_dict())
        return {k: v for k, v in mine.items() if v != default[k]}

    def replace(self, **changes) -> ExperimentConfig:
        """A copy with fields changed by their names (flat: ``ridge_select="fixed"`` finds ``fitting``)."""
        return self.from_dict(_merge(self.to_dict(), _nest(changes)))

    def __getattr__(self, name: str):
        """A group's setting read by its flat name, as :meth:`replace` takes it: ``cfg.ridge`` is
        ``cfg.esn.ridge``, ``cfg.sqp_iters`` is ``cfg.control.sqp_iters``."""
        group = None if name.startswith("_") else FIELD_GROUP.get(name)
        if group is None:                                                  # not a group's (or not a setting)
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        return getattr(object.__getattribute__(self, group), name)


def _build(cls, d: dict, where: str):
    """``cls`` from the mapping ``d``: each mode's name parsed into its member, each group built
    from its own mapping, and each derived field (:data:`DERIVED`) set from its source."""
    if not isinstance(d, dict):
        raise ConfigError(f"{where or 'config'} must be a mapping, got {type(d).__name__}", field=where or None)
    names = {f.name: f for f in fields(cls)}
    unknown = sorted(set(d) - set(names))
    if unknown:
        near = [difflib.get_close_matches(k, list(names), n=1) for k in unknown]
        hint = "; ".join(f"did you mean {where + m[0]!r} for {where + k!r}?" for k, m in zip(unknown, near) if m)
        raise ConfigError(f"unknown setting(s) {', '.join(where + k for k in unknown)}"
                          + (f" ({hint})" if hint else "") + f"; expected some of {', '.join(sorted(names))}",
                          field=unknown[0])
    kw = {}
    for k, v in d.items():
        mode = mode_of(names[k])
        if mode is not None and v is not None:
            v = mode.parse(k, v)
        kw[k] = v
    if cls is ExperimentConfig:
        for group, sub in GROUPS.items():
            given = kw.get(group, {})
            if isinstance(given, dict):
                derived = {name: kw.get(source, names[source].default)
                           for (g, name), source in DERIVED.items() if g == group}
                kw[group] = _build(sub, {**given, **derived}, f"{group}.")
    return cls(**kw)


#: Fields of a group that a top-level setting sets (``esn.seed`` is the run's ``seed``): no flag.
DERIVED = {("esn", "seed"): "seed"}


def _field_groups() -> dict:
    """Flat field name -> the group that holds it (``None``: the top level); a name in two places
    (the command line has one namespace) is refused."""
    out = {f.name: None for f in fields(ExperimentConfig) if f.name not in GROUPS}
    for group, cls in GROUPS.items():
        for f in fields(cls):
            if (group, f.name) in DERIVED:
                continue
            if f.name in out:
                raise TypeError(f"setting {f.name!r} is in both {out[f.name] or 'the top level'} and {group}")
            out[f.name] = group
    return out


FIELD_GROUP = _field_groups()


def _nest(flat: dict) -> dict:
    """``{"ridge_select": "cv", "seed": 1}`` -> ``{"fitting": {"ridge_select": "cv"}, "seed": 1}``."""
    out: dict = {}
    for k, v in flat.items():
        if k in GROUPS and isinstance(v, dict):
            out.setdefault(k, {}).update(v)
            continue
        if k not in FIELD_GROUP:
            raise ConfigError(f"{_unknown(k, FIELD_GROUP)}; expected one of {', '.join(sorted(FIELD_GROUP))}", field=k)
        g = FIELD_GROUP[k]
        (out if g is None else out.setdefault(g, {}))[k] = v
    return out


def _merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _flat(d: dict) -> dict:
    """:meth:`ExperimentConfig.to_dict`'s groups merged into one level (the fields derived from
    another, such as the ESN's seed, left out)."""
    out = {k: v for k, v in d.items() if k not in GROUPS}
    for g in GROUPS:
        out.update({k: v for k, v in d[g].items() if (g, k) not in DERIVED})
    return out


def _all_fields():
    """``(name, dataclasses.Field)`` of every settable field, top level first."""
    for f in fields(ExperimentConfig):
        if f.name not in GROUPS:
            yield f.name, f
    for g, cls in GROUPS.items():
        for f in fields(cls):
            if (g, f.name) not in DERIVED:
                yield f.name, f


def _default(f):
    return f.default_factory() if f.default is MISSING else f.default


def parse_value(name: str, text: str):
    """A command-line (or ``--set``) string as the value of field ``name``."""
    f = dict(_all_fields()).get(name)
    if f is None:
        raise ConfigError(f"{_unknown(name, FIELD_GROUP)}; expected one of {', '.join(sorted(FIELD_GROUP))}",
                          field=name)
    default = _default(f)
    kind = f.metadata.get("type", type(default))
    optional = default is None or "None" in str(f.type)                 # a field typed ``X | None``
    if optional and text.strip().lower() == "none":
        return None
    mode = mode_of(f)
    if mode is not None:
        return mode.parse(name, text)
    if kind is bool:
        if text.lower() not in ("true", "false", "1", "0", "yes", "no"):
            raise ConfigError(f"{name} must be true or false, got {text!r}", field=name)
        return text.lower() in ("true", "1", "yes")
    try:
        value = kind(text)
    except ValueError:
        what = {int: "an int", float: "a number", str: "a string"}.get(kind, f"a {kind.__name__}")
        raise ConfigError(f"{name} must be {what}{' or none' if optional else ''}, "
                          f"got {text!r}", field=name) from None
    if isinstance(value, float) and math.isnan(value):
        raise ConfigError(f"{name} must be a finite number, got {text!r}", field=name)
    return value


def int_arg(value: str) -> int:
    """An argparse ``type`` for an int flag whose refusal reads as the settings' do."""
    try:
        return int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an int, got {value!r}") from None


class OneLineParser(argparse.ArgumentParser):
    """An argument parser whose errors are one line (``prog: error: ...``) and exit code 2, and which
    takes flags only as spelt in full (``--worker`` is refused, not read as ``--workers``: a
    shortened flag could come to mean another one when flags are added). ``reads_run``: the script
    reads the training settings from a run, so a training flag given to it says so."""

    def __init__(self, *args, reads_run: bool = False, **kwargs) -> None:
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)
        self.reads_run = reads_run                     # a script that takes the training settings from a run

    def error(self, message: str):
        if message.startswith("unrecognized arguments:"):                 # a misspelt flag: the nearest one
            known = [o for a in self._actions for o in a.option_strings if o.startswith("--")]
            typed = [w.split("=")[0] for w in message.split(":", 1)[1].split() if w.startswith("--")]
            near = [(t, difflib.get_close_matches(t, known, n=1, cutoff=0.75))
                    for t in typed if t not in known]                  # a known one came after "--"
            hints = [f"{m[0]}" if len(near) == 1 else f"{m[0]} (for {t})" for t, m in near if m]
            settings = {flag(name) for name, _ in _all_fields()} - set(known)
            trained = [t for t in typed if t in settings] if self.reads_run else []
            if trained:                                                    # evaluate.py: the run holds them
                message += (f"; {trained[0]} is a training setting, which {self.prog} reads from the run (set it "
                            "with train.py)")
            elif hints:
                message += f"; did you mean {' and '.join(hints)}?"
        message = re.sub(r"^argument (--[\w-]+)(?:/-\w)?: ", r"\1 ", message)   # "--steps must be an int, ..."
        self.exit(2, f"{self.prog}: error: {message}\n")


def add_config_args(parser: argparse.ArgumentParser) -> None:
    """One ``--kebab-name`` flag per field (help from its metadata, values parsed by
    :func:`parse_value` later, so that every bad value is reported the same way), and
    ``--config FILE`` for settings from a JSON file (the flags override it)."""
    parser.add_argument("--config", default=None, metavar="FILE",
                        help="JSON file of settings (flat names or the groups esn / fitting / control), such as "
                             "the best settings tune.py writes; the flags below override it")
    for name, f in _all_fields():
        default = _default(f)
        shown = "none" if default is None else default
        help = f.metadata.get("help", "")
        if "(default:" not in help and "Default:" not in help:            # the field's help may say it already
            help += f" (default: {shown})"
        if "choices" in f.metadata:
            help += f"; one of {', '.join(f.metadata['choices'])}"
        if isinstance(default, bool) or f.metadata.get("type") is bool:
            parser.add_argument(flag(name), dest=name, action=argparse.BooleanOptionalAction, default=None,
                                help=help)
        else:
            parser.add_argument(flag(name), dest=name, default=None, metavar="VALUE", help=help)


def config_from_args(ns: argparse.Namespace) -> ExperimentConfig:
    """The config of parsed flags: the ``--config`` file, then every flag given. Raises
    :class:`ConfigError` (with ``field``) for a bad value or combination."""
    base: dict = {}
    if getattr(ns, "config", None):
        base = load_config_file(ns.config)
    given = {}
    for name, _field in _all_fields():
        v = getattr(ns, name, None)
        if v is not None:
            given[name] = v if isinstance(v, bool) else parse_value(name, v)
    try:
        return ExperimentConfig.from_dict(_merge(_nest(base), _nest(given)))
    except ConfigError as err:
        if base and err.field not in given:                            # the file's value, not a flag's
            try:
                ExperimentConfig.from_dict(_nest(base))
            except ConfigError as own:
                raise ConfigError(f"--config {ns.config}: {own}", field="config") from None
        raise


def load_config_file(path) -> dict:
    """Settings from a JSON file: an object of flat names or of the groups (``{"esn": {...}}``)."""
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except OSError as err:
        raise ConfigError(f"cannot read --config {p}: {err.strerror}", field="config") from None
    except json.JSONDecodeError as err:
        raise ConfigError(f"--config {p} is not JSON: {err}", field="config") from None
    if not isinstance(data, dict):
        raise ConfigError(f"--config {p} must hold a JSON object, got {type(data).__name__}", field="config")
    return data.get("config", data) if isinstance(data.get("config"), dict) else data


def overrides_from_strings(items: list[str]) -> dict:
    """``["ridge_select=cv", "ridge=0.1"]`` -> ``{"ridge_select": "cv", "ridge": 0.1}``, typed by the fields."""
    out = {}
    for item in items:
        key, sep, val = item.partition("=")
        if not sep:
            raise ConfigError(f"expected FIELD=VALUE, got {item!r}", field="set")
        out[key] = parse_value(key, val)
    return out


def cli_message(prog: str, err: ConfigError) -> str:
    """One line for a :class:`ConfigError`: the field's flag in place of its name."""
    msg = str(err)
    name = getattr(err, "field", None)
    if name and name in FIELD_GROUP and msg.startswith(name):
        msg = flag(name) + msg[len(name):]
    elif name and name in FIELD_GROUP:
        msg = f"{flag(name)}: {msg}"
    return f"{prog}: error: {msg}"


def parse_config(parser: argparse.ArgumentParser, argv=None) -> tuple[ExperimentConfig, argparse.Namespace]:
    """Parse ``argv`` into a config; a bad setting exits with one line and code 2, before any work."""
    ns = parser.parse_args(argv)
    try:
        return config_from_args(ns), ns
    except ConfigError as err:
        sys.stderr.write(cli_message(parser.prog, err) + "\n")
        raise SystemExit(2) from None
