"""Run settings, one dataclass, each field with its one-line help, and the CLI parser built from it."""
from __future__ import annotations

import argparse
from dataclasses import dataclass, field, fields


def _f(default, help: str, **kw):
    return field(default=default, metadata={"help": help, **kw})


@dataclass
class ExperimentConfig:
    """Everything that defines a training run; stored whole in the checkpoint."""

    scenario: str = _f("physical", "scenario name (see mpc.scenario_names())")
    seed: int = _f(0, "seed of the reservoir weights and of SGD")
    horizon: int = _f(20, "MPC prediction horizon N")
    steps: int = _f(0, "closed-loop steps; 0 = the scenario's own (100)")
    reservoir_size: int = _f(300, "reservoir units N_r (the paper: 1500)")
    degree: int = _f(3, "incoming connections per reservoir unit (the paper's 'sparsity = 3')")
    spectral_radius: float = _f(1.0, "spectral radius of the reservoir matrix")
    leak_rate: float = _f(0.4, "leak rate a in (0, 1]")
    input_scaling: float = _f(1.0, "scale of the input weights (inputs are normalised to zero mean, unit std)")
    bias_scaling: float = _f(0.2, "scale of the reservoir bias")
    ridge: float = _f(1e-4, "ridge penalty beta of the readout with --ridge-select fixed (the paper's 1e-4)")
    ridge_select: str = _f("cv", "readout penalty: 'cv' (chosen from 1e-6 to 1e3 by the held-out error of the "
                                 "training sequences, or of time blocks for fewer than 3) or 'fixed' (--ridge)",
                           choices=("cv", "fixed"))
    reservoir_select: str = _f("fixed", "reservoir settings: 'fixed' (--leak-rate, --spectral-radius, "
                                        "--input-scaling) or 'cv' (the best of RESERVOIR_GRID by the same "
                                        "held-out error as the ridge)", choices=("fixed", "cv"))
    washout: int = _f(10, "steps dropped at the start of each training sequence")
    input_to_readout: bool = _f(True, "feed the (normalised) input straight to the readout too")
    fit: str = _f("ridge", "readout fit: 'ridge' (closed form) or 'sgd' (Adam)", choices=("ridge", "sgd"))
    sgd_epochs: int = _f(2000, "epochs of the SGD fit")
    sgd_lr: float = _f(1e-2, "Adam learning rate of the SGD fit")
    train_fraction: float = _f(0.7, "fraction of phase-1 steps fitted for the held-out check of Fig. 5")
    forgetting: float = _f(1.0, "RLS forgetting factor in (0, 1] for the online updates")
    online: bool = _f(True, "update the readout online (RLS) in the compensated closed loop")
    train_states: str = _f("x0", "phase-1 starts: 'x0' (the paper's) or 'all' (x0 and the scenario's train_x0)",
                           choices=("x0", "all"))
    backend: str = _f("cvxpy", "QP backend: 'cvxpy' (CVXPY Parameters) or 'osqp' (OSQP's own interface, faster)",
                      choices=("cvxpy", "osqp"))
    jacobians: str = _f("autograd", "compensated model's stage Jacobians: 'autograd' (batched reverse passes) or "
                                    "'analytic' (closed form from the rollout's activations, about 1 ms less "
                                    "per step at 1500 units)", choices=("autograd", "analytic"))
    shooting: str = _f("single", "compensated model's linearisation points: 'single' (its rollout from the "
                                 "measured state) or 'multiple' (the shifted previous plan; the QP closes the "
                                 "defects)", choices=("single", "multiple"))
    prepare_ahead: bool = _f(False, "real-time split of each control step: do what does not need the measurement "
                                    "(linearisation at the predicted state; the compensated model's reservoir "
                                    "pass) before it, so that a step is the readout's part and the QP solve; "
                                    "needs --shooting multiple")
    qp_time_limit: float = _f(0.0, "wall-clock limit of each QP solve in seconds, OSQP's time_limit (0 = none); "
                                   "a solve cut short counts as failed and the controller falls back, so results "
                                   "then depend on the machine")
    measurement_noise: float = _f(0.0, "Gaussian sensor noise, std as a fraction of each state's range")
    process_noise: float = _f(0.0, "Gaussian process noise per step, std as a fraction of each state's range")
    episodes: int = _f(0, "learning over episodes after phase 2: run, add data, refit, this many times (0 = off)")
    guard_factor: float = _f(5.0, "residual guard: soft bound at this many times the largest training residual "
                                  "(0 = off)")
    sqp_iters: int = _f(1, "QP solves per control step of nominal/compensated MPC (1 = real-time iteration)")
    oracle_sqp_iters: int = _f(30, "most SQP iterations per step of the oracle")
    oracle_sqp_tol: float = _f(1e-6, "the oracle iterates until its plan moves less than this")

    def esn_kwargs(self) -> dict:
        keys = ("reservoir_size", "degree", "spectral_radius", "leak_rate", "input_scaling", "bias_scaling",
                "ridge", "input_to_readout", "seed")
        return {k: getattr(self, k) for k in keys}


def add_dataclass_args(parser: argparse.ArgumentParser, cls, *, skip: tuple[str, ...] = ()) -> None:
    """One ``--kebab-name`` flag per field, typed from its default, help from its metadata."""
    for f in fields(cls):
        if f.name in skip:
            continue
        flag = "--" + f.name.replace("_", "-")
        kw = {"default": f.default, "help": f"{f.metadata.get('help', '')} (default: {f.default})"}
        if isinstance(f.default, bool):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, **kw)
        else:
            if "choices" in f.metadata:
                kw["choices"] = f.metadata["choices"]
            parser.add_argument(flag, type=type(f.default), **kw)


def from_namespace(cls, ns: argparse.Namespace):
    return cls(**{f.name: getattr(ns, f.name) for f in fields(cls) if hasattr(ns, f.name)})


def overrides_from_strings(items: list[str]) -> dict:
    """``["ridge_select=cv", "ridge=0.1"]`` -> ``{"ridge_select": "cv", "ridge": 0.1}``, typed by the fields."""
    types = {f.name: type(f.default) for f in fields(ExperimentConfig)}
    out = {}
    for item in items:
        key, sep, val = item.partition("=")
        if not sep or key not in types:
            raise ValueError(f"expected FIELD=VALUE with FIELD one of {sorted(types)}, got {item!r}")
        if types[key] is bool:
            if val.lower() not in ("true", "false", "1", "0"):
                raise ValueError(f"{key} wants true or false, got {val!r}")
            out[key] = val.lower() in ("true", "1")
        else:
            try:
                out[key] = types[key](val)
            except ValueError as err:
                raise ValueError(f"{key} wants a {types[key].__name__}, got {val!r}") from err
    return out


#: Fields added later whose default differs from what older versions did: a stored config
#: without them gets the old behaviour (0.1.0 always used the fixed ridge).
LEGACY_VALUES = {"ridge_select": "fixed"}


def config_from_dict(d: dict) -> ExperimentConfig:
    """Rebuild a config, rejecting unknown keys (a checkpoint of another version).

    Keys missing from ``d`` take :data:`LEGACY_VALUES` where listed, else the defaults.
    """
    names = {f.name for f in fields(ExperimentConfig)}
    unknown = set(d) - names
    if unknown:
        raise ValueError(f"unknown config keys {sorted(unknown)}; expected a subset of {sorted(names)}")
    return ExperimentConfig(**{**LEGACY_VALUES, **d})

