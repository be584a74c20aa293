"""Scenario registry: a name -> a factory of :class:`Scenario`.

A scenario fixes everything about a control problem except the learner: the
true plant, the nominal model, where the residual acts (``B_n``) and what
the ESN sees (``B_z``), the MPC weights and bounds, the initial state, the
reference and the number of steps. Add one with :func:`register_scenario`::

    @register_scenario("my_plant")
    def my_plant() -> Scenario:
        return Scenario(name="my_plant", ...)

or name a factory in your own module as ``"my_module:my_plant"`` (what
:func:`get_scenario` imports). A registered name whose factory lives outside this
package is passed to worker processes as ``module:function`` (:func:`scenario_ref`),
so that Monte Carlo workers, which never import your script, find it.
"""
from __future__ import annotations

import importlib
import importlib.util
import inspect
import numbers
import os
import re
import sys
import traceback
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace

import numpy as np
import torch

from esn_torch.validate import Mode

from ..errors import ConfigError, EsnMpcError, NonFiniteError, ShapeError, UnknownNameError, UserCodeError
from ..models import DynamicsModel, LinearModel, linearize_at
from ..models.base import check_batched, checked_stage, undifferentiated
from ..qp import MPCSettings
from ..qp.protocol import check_input_trajectory, plan_bounds
from ..qp.settings import checked_weights, state_box
from .plants import (
    CSTR,
    Actuated,
    AffineResidualPlant,
    Pendulum,
    SpringDamper,
    Switching,
    TwoMass,
    VanDeVusse,
    euler_spring_damper,
    pendulum_linearised,
)


class TrainStates(Mode):
    """Phase 1's starts: the scenario's ``x0`` alone (the paper's) or with its further training
    starts (:meth:`Scenario.training_states`)."""

    X0 = "x0"
    ALL = "all"


@dataclass
class Scenario:
    """One control problem. ``B_n (n_x, n_d)``, ``B_z (n_z, n_x + n_u)``.

    ``train_x0`` are further initial states for phase-1 data, ``test_x0``
    initial states that training never sees; ``state_range (n_x,)`` (or one number) is each
    state's typical range, the unit of ``measurement_noise`` and
    ``process_noise`` (Gaussian standard deviations as fractions of it; 0 for a state that
    takes no noise, one measured exactly). ``dt`` is the
    sampling time (s) of the time axes; a plant with a ``dt`` of its own must agree with it.
    ``state_names`` and ``input_names`` label plots and logs (default ``x0, x1, ..``
    and ``u0, ..``). ``input_reference`` ``(T, n_u)`` (or ``(n_u,)``): the input that holds each
    row of a moving ``reference``, which every controller's ``R`` charges against in place of
    ``settings.u_ref`` (:class:`~mpc.MPCController`'s ``input_reference``; ``None``: ``u_ref``).
    The shapes are checked when it is made.
    """

    name: str
    description: str
    plant: DynamicsModel
    nominal: LinearModel
    settings: MPCSettings
    x0: np.ndarray
    reference: np.ndarray
    steps: int
    B_n: torch.Tensor
    B_z: torch.Tensor
    dt: float = 0.1
    esn_overrides: dict = field(default_factory=dict)
    train_x0: list = field(default_factory=list)
    test_x0: list = field(default_factory=list)
    state_range: np.ndarray | None = None
    measurement_noise: float = 0.0
    process_noise: float = 0.0
    state_names: tuple = ()
    input_names: tuple = ()
    input_reference: np.ndarray | None = None

    def __post_init__(self) -> None:
        nx, nu = self.plant.n_x, self.plant.n_u
        if (self.nominal.n_x, self.nominal.n_u) != (nx, nu):
            raise ShapeError(f"scenario {self.name!r}: the nominal model has (n_x, n_u) = "
                             f"({self.nominal.n_x}, {self.nominal.n_u}), the plant ({nx}, {nu})")
        self.x0 = np.asarray(self.x0, dtype=float)
        for what, v in [("x0", self.x0)] + [(f"train_x0[{i}]", x) for i, x in enumerate(self.train_x0)] + \
                [(f"test_x0[{i}]", x) for i, x in enumerate(self.test_x0)]:
            if np.shape(v) != (nx,) or not np.all(np.isfinite(np.asarray(v, dtype=float))):
                got = np.asarray(v, dtype=float).tolist() if np.shape(v) == (nx,) else f"shape {np.shape(v)}"
                kind = ShapeError if np.shape(v) != (nx,) else NonFiniteError
                raise kind(f"scenario {self.name!r}: {what} must be finite of shape ({nx},), got {got}")
        ref = np.asarray(self.reference, dtype=float)
        if ref.ndim not in (1, 2) or ref.shape[-1] != nx:
            raise ShapeError(f"scenario {self.name!r}: reference must be ({nx},) or (T, {nx}), got {ref.shape}")
        if not np.all(np.isfinite(ref)):
            raise NonFiniteError(f"scenario {self.name!r}: reference must be finite, got a non-finite value at index "
                             f"{tuple(np.argwhere(~np.isfinite(ref))[0].tolist())}")
        if self.input_reference is not None:                              # as the controllers will check it
            try:
                self.input_reference = check_input_trajectory(
                    self.input_reference, plan_bounds(self.settings.u_min, self.settings.u_max, nu), nu)
            except ShapeError as err:                                      # NonFiniteError kept as such
                raise type(err)(f"scenario {self.name!r}: {err}") from None
            except ConfigError as err:
                raise ConfigError(f"scenario {self.name!r}: {err}", field=err.field) from None
        for key in ("B_n", "B_z"):                                        # every model multiplies them in float64
            v = getattr(self, key)
            try:
                t = torch.as_tensor(v.detach().cpu() if isinstance(v, torch.Tensor) else np.asarray(v, dtype=float),
                                    dtype=torch.float64)
            except (TypeError, ValueError, RuntimeError):
                raise ShapeError(f"scenario {self.name!r}: {key} must be a matrix of numbers, got "
                                 f"{type(v).__name__}") from None
            if not bool(torch.isfinite(t).all()):
                raise NonFiniteError(f"scenario {self.name!r}: {key} must be finite")
            setattr(self, key, t)
        if self.B_n.dim() != 2 or self.B_n.shape[0] != nx:
            raise ShapeError(f"scenario {self.name!r}: B_n must be ({nx}, n_d), got {tuple(self.B_n.shape)}")
        rank = int(torch.linalg.matrix_rank(self.B_n)) if self.B_n.numel() else 0
        if rank < self.B_n.shape[1]:                                      # pinv(B_n) would lose residual
            raise ShapeError(f"scenario {self.name!r}: B_n must have independent columns (rank n_d = "
                             f"{self.B_n.shape[1]}, each a direction the residual enters by), got rank {rank}")
        if self.B_z.dim() != 2 or self.B_z.shape[1] != nx + nu:
            raise ShapeError(f"scenario {self.name!r}: B_z must be (n_z, {nx + nu}), got {tuple(self.B_z.shape)}")
        real = lambda v: isinstance(v, numbers.Real) and not isinstance(v, bool)   # numpy's numbers too
        if not real(self.dt) or not 0 < self.dt < float("inf"):
            raise ConfigError(f"scenario {self.name!r}: dt must be a finite number of seconds > 0, got {self.dt!r}",
                              field="dt")
        self.dt = float(self.dt)
        plant_dt = getattr(self.plant, "dt", None)
        if real(plant_dt) and not np.isclose(float(plant_dt), self.dt, rtol=1e-6, atol=0.0):
            raise ConfigError(f"scenario {self.name!r}: dt is {self.dt!r} but the plant steps {plant_dt!r} s; set "
                              f"dt={plant_dt!r}", field="dt")
        if isinstance(self.steps, bool) or not isinstance(self.steps, int) or self.steps < 1:
            raise ConfigError(f"scenario {self.name!r}: steps must be an int >= 1, got {self.steps!r}", field="steps")
        # Q, R, the bounds and a terminal matrix, before any work (a "dare" terminal is solved by the QP)
        try:
            w = checked_weights(nx, nu, self.settings,
                                np.zeros((nx, nx)) if isinstance(self.settings.terminal, str) else None)
        except ConfigError as err:
            raise ConfigError(f"scenario {self.name!r}: {err}", field=err.field) from None
        except ShapeError as err:                                          # NonFiniteError kept as such
            raise type(err)(f"scenario {self.name!r}: {err}") from None
        if self.state_range is not None:                                  # one number, or one per state
            try:
                r = np.asarray(self.state_range, dtype=float)
            except (TypeError, ValueError):
                r = np.full(0, np.nan)
            r = np.full(nx, float(r)) if r.ndim == 0 else r
            if r.shape != (nx,) or not np.all(np.isfinite(r)) or not np.all(r >= 0) or not np.any(r > 0):
                raise ShapeError(f"scenario {self.name!r}: state_range must be one finite number >= 0 per state, "
                                 f"not all 0, shape ({nx},), got {np.asarray(self.state_range).tolist()}")
            self.state_range = r.copy()
        for key in ("measurement_noise", "process_noise"):               # fractions of state_range, as the flags
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating)) or not 0.0 <= float(v) < 1.0:
                raise ConfigError(f"scenario {self.name!r}: {key} must be a number in [0, 1), a fraction of each "
                                  f"state's range (0.01 for one percent), got {v!r}", field=key)
            object.__setattr__(self, key, float(v))
            if v and self.state_range is None:
                raise ConfigError(f"scenario {self.name!r} has no state_range, so {key} cannot be scaled (it is a "
                                  "fraction of each state's range)", field=key)
        self.state_names = tuple(self.state_names) or tuple(f"x{i}" for i in range(nx))
        self.input_names = tuple(self.input_names) or tuple(f"u{i}" for i in range(nu))
        if len(self.state_names) != nx or len(self.input_names) != nu:
            raise ShapeError(f"scenario {self.name!r}: {nx} state names and {nu} input names needed, got "
                             f"{len(self.state_names)} and {len(self.input_names)}")
        # one step of the plant from x0 at the input at rest (inside the input bounds), so that a stage
        # of the wrong shape fails here, not after phase 1 (the plant's own exceptions pass through)
        self.plant.at_step(0)
        with torch.no_grad():
            u = np.clip(w.u_ref, -np.inf if w.u_min is None else w.u_min, np.inf if w.u_max is None else w.u_max)
            try:
                step = checked_stage(self.plant, torch.as_tensor(self.x0, dtype=torch.float64),
                                     torch.as_tensor(u, dtype=torch.float64))
            except ShapeError as err:                                      # NonFiniteError kept as such
                raise type(err)(f"scenario {self.name!r}: {err}") from None
        if not bool(torch.isfinite(step).all()):
            raise NonFiniteError(f"scenario {self.name!r}: the plant's step from x0 at the input at rest {u.tolist()} "
                                 f"is not finite, got {step.tolist()}")
        x, u = torch.as_tensor(self.x0, dtype=torch.float64), torch.as_tensor(u, dtype=torch.float64)
        for what, model in (("the plant", self.plant), ("the nominal model", self.nominal)):
            if isinstance(model, LinearModel):
                continue
            try:
                with torch.no_grad():
                    check_batched(model, x, u, f"{what}'s step ({type(model).__name__}.stage)")
            except ShapeError as err:                                      # NonFiniteError kept as such
                raise type(err)(f"scenario {self.name!r}: {err}") from None
            gaps = undifferentiated(lambda a, b, m=model: m.stage(a, b), x, u)
            if gaps:
                kind, i, fd = gaps[0]
                name = (self.state_names if kind == "x" else self.input_names)[i]
                raise ConfigError(f"scenario {self.name!r}: {what}'s step does not pass gradients in {name!r} at x0: "
                                  f"autograd gives it no effect where a finite difference gives {fd:.3g}; MPC "
                                  "linearises by autograd, so write the step in torch (no numpy, no .detach())",
                                  field="plant" if model is self.plant else "nominal")
        object.__setattr__(self, "_checked", True)

    def __setattr__(self, key: str, value) -> None:
        """A field of this class set after the scenario is made is checked as if it were made with it
        (and kept as the check stores it: ``dt`` a float, ``B_n`` a float64 tensor); a refused value
        leaves the old one. The checks are this class's own (a subclass's ``__post_init__`` is not
        run again), in place, so a subclass may set fields in its own ``__post_init__``."""
        if not self.__dict__.get("_checked") or key not in _SCENARIO_FIELDS:
            object.__setattr__(self, key, value)
            return
        old = self.__dict__[key]
        object.__setattr__(self, "_checked", False)
        object.__setattr__(self, key, value)
        try:
            Scenario.__post_init__(self)                                   # sets _checked again
        except BaseException:
            object.__setattr__(self, key, old)
            object.__setattr__(self, "_checked", True)
            raise

    @property
    def z_names(self) -> tuple[str, ...]:
        """A name for each of the network's inputs ``z = B_z [x; u]``: a row of ``B_z`` that picks one
        state or input is named by it (``"2 u"`` where it scales it by 2), any other row ``z<i>``."""
        names = self.state_names + self.input_names
        out = []
        for i, row in enumerate(self.B_z.tolist()):
            nz = [j for j, v in enumerate(row) if v != 0]
            out.append(f"z{i}" if len(nz) != 1 else names[nz[0]] if row[nz[0]] == 1 else f"{row[nz[0]]:g} {names[nz[0]]}")
        return tuple(out)

    def starts_outside_bounds(self) -> list[str]:
        """Each start (``x0``, ``train_x0[i]``, ``test_x0[i]``) outside the MPC's state bounds, with the
        states it leaves them on: ``["x0: r = 0.8 > x_max 0.5", ...]`` (empty where none is, or without
        bounds). The bounds are soft, so such a start is allowed; its loops begin by leaving them."""
        nx = self.plant.n_x
        lo, hi = state_box(self.settings, nx)
        out = []
        for what, x in [("x0", self.x0)] + [(f"train_x0[{i}]", x) for i, x in enumerate(self.train_x0)] + \
                [(f"test_x0[{i}]", x) for i, x in enumerate(self.test_x0)]:
            x = np.asarray(x, dtype=float)
            parts = [f"{self.state_names[i]} = {x[i]:.4g} {'<' if x[i] < lo[i] else '>'} "
                     f"{'x_min' if x[i] < lo[i] else 'x_max'} {lo[i] if x[i] < lo[i] else hi[i]:.4g}"
                     for i in range(nx) if x[i] < lo[i] or x[i] > hi[i]]
            if parts:
                out.append(f"{what}: {', '.join(parts)}")
        return out

    def training_states(self, which: str = "x0") -> list[np.ndarray]:
        """``"x0"``: the initial state alone (the paper's protocol); ``"all"``: ``x0`` and ``train_x0``."""
        if TrainStates.parse("train_states", which) == TrainStates.X0:
            return [np.asarray(self.x0, float)]
        return [np.asarray(self.x0, float)] + [np.asarray(x, float) for x in self.train_x0]

    @property
    def n_d(self) -> int:
        return self.B_n.shape[1]

    @property
    def n_z(self) -> int:
        return self.B_z.shape[0]

    @property
    def output_names(self) -> tuple:
        """A name for each of the residual's outputs: the state's where its column of ``B_n`` is a
        column of the identity (the output enters that state's equation alone), ``output i`` otherwise."""
        names = []
        for i, col in enumerate(self.B_n.T):
            hit = torch.nonzero(col).flatten()
            one = len(hit) == 1 and float(col[hit[0]]) == 1.0
            names.append(self.state_names[int(hit[0])] if one else f"output {i}")
        return tuple(names)

    @property
    def u_rest(self) -> np.ndarray:
        """The input at rest: the MPC's input reference (at the first step), or zero."""
        u = self.settings.u_ref if self.input_reference is None else self.input_reference[0]
        return np.zeros(self.plant.n_u) if u is None else np.broadcast_to(np.asarray(u, float), (self.plant.n_u,)).copy()


#: The fields :meth:`Scenario.__setattr__` checks when one is set after the scenario is made.
_SCENARIO_FIELDS = frozenset(f.name for f in fields(Scenario))

_REGISTRY: dict[str, Callable[[], Scenario]] = {}


def register_scenario(name: str):
    """Decorator adding a scenario factory under ``name``; registering a name again (a notebook
    cell run twice) replaces it, with a warning."""
    if not isinstance(name, str) or not name or ":" in name:
        raise ConfigError(f"a scenario name must be a non-empty string without ':', got {name!r}", field="scenario")

    def deco(fn: Callable[[], Scenario]) -> Callable[[], Scenario]:
        if name in _REGISTRY and _REGISTRY[name] is not fn:
            warnings.warn(f"scenario {name!r} was registered already; the new factory replaces it", stacklevel=2)
        _REGISTRY[name] = fn
        return fn
    return deco


def unregister_scenario(name: str) -> None:
    """Remove ``name`` from the registry (no error if it is not there)."""
    _REGISTRY.pop(name, None)


def scenario_names() -> list[str]:
    return sorted(_REGISTRY)


def _factory(name: str) -> Callable[[], Scenario]:
    if ":" in name:
        module, _, attr = name.partition(":")
        if not module or module.startswith(".") or not attr:
            raise UnknownNameError(f"scenario {name!r}: name a factory as 'module:function' (an absolute module "
                                   "name, a function in it)")
        try:
            mod = _import_here_too(module)
        except ModuleNotFoundError as err:
            if err.name != module and not module.startswith(f"{err.name}."):   # one the module itself imports
                raise UserCodeError(f"scenario {name!r}: importing module {module!r} raised "
                                    f"{_raised_at(err)}") from err
            raise UnknownNameError(f"scenario {name!r}: cannot import module {module!r} ({err}); it must be "
                                   "importable (on PYTHONPATH or in the working directory)") from None
        except EsnMpcError:
            raise
        except Exception as err:                                           # the user's code failed
            raise UserCodeError(f"scenario {name!r}: importing module {module!r} raised {_raised_at(err)}") from err
        fn = getattr(mod, attr, None)
        if not callable(fn):
            raise UnknownNameError(f"scenario {name!r}: module {module!r} has no function {attr!r}")
        _check_no_arguments(name, fn)
        return fn
    if name not in _REGISTRY:
        hint = (f"; {name!r} is a module: name the function in it that makes your scenario, as '{name}:function'"
                if _is_module(name) else " (or name a factory as 'module:function')")
        raise UnknownNameError(f"unknown scenario {name!r}; registered: {', '.join(scenario_names())}{hint}")
    return _REGISTRY[name]


def _is_module(name: str) -> bool:
    """Whether ``name`` is an importable module, also from the working directory as
    :func:`_import_here_too` imports (found, not imported; its parents are, for a dotted name)."""
    if not re.fullmatch(r"[A-Za-z_][\w.]*", name):
        return False
    try:
        if importlib.util.find_spec(name) is not None:
            return True
    except Exception:                                                      # noqa: BLE001 - a parent that fails to import
        return False
    first = name.partition(".")[0]
    return "." not in name and os.path.isfile(os.path.join(os.getcwd(), f"{first}.py"))


#: Where the library and the packages it runs on lie: a user's code is the frames outside them.
_NOT_USER = (os.path.dirname(os.path.dirname(os.path.abspath(__file__))), os.path.dirname(os.__file__), "<frozen")


def _raised_at(err: BaseException) -> str:
    """``"NameError: ... (at my_module.py:12)"``: the exception and the innermost place in the user's code
    that raised it (frames outside the library, the standard library and installed packages; the
    innermost frame where there is none; for a syntax error, the offending line), for one line on
    the command line."""
    text = f"{type(err).__name__}: {err}" if str(err) else type(err).__name__
    if isinstance(err, SyntaxError) and err.filename:
        return f"{type(err).__name__}: {err.msg} (at {_shown(err.filename)}:{err.lineno})"
    frames = traceback.extract_tb(err.__traceback__)
    mine = [f for f in frames if not f.filename.startswith(_NOT_USER) and "site-packages" not in f.filename]
    frame = (mine or frames or [None])[-1]
    return text if frame is None else f"{text} (at {_shown(frame.filename)}:{frame.lineno})"


def _shown(path: str) -> str:
    """``path`` relative to the working directory where it lies below it, else as it is."""
    rel = os.path.relpath(path) if os.path.isabs(path) else path
    return path if rel.startswith("..") else rel


def _check_no_arguments(name: str, fn: Callable) -> None:
    """A scenario factory is called with no arguments: say so where ``fn`` needs some."""
    try:
        inspect.signature(fn).bind()
    except TypeError:
        raise UnknownNameError(f"scenario {name!r}: {getattr(fn, '__name__', fn)!s}{inspect.signature(fn)} needs "
                               "arguments, but a scenario factory is called with none (name a function "
                               "that returns a Scenario)") from None
    except ValueError:                                                    # no signature to read (a builtin)
        pass


def _import_here_too(module: str):
    """``importlib.import_module(module)``, also from the working directory: a script run by its path
    from elsewhere (``python path/to/train.py``) has its own folder on ``sys.path``, not the
    working directory, where a user's ``my_module.py`` usually lies."""
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as err:
        here = os.getcwd()
        if err.name != module.partition(".")[0] or here in sys.path or "" in sys.path:
            raise
        sys.path.append(here)
        return importlib.import_module(module)


def scenario_ref(name: str) -> str:
    """A name other processes can resolve: ``module:function`` for a factory registered from a
    user module, the name itself for this package's scenarios and for ``module:function``."""
    if ":" in name or name not in _REGISTRY:
        return name
    fn = _REGISTRY[name]
    if fn.__module__ == __name__ or fn.__module__ == "__main__" or "<" in fn.__qualname__:
        return name
    return f"{fn.__module__}:{fn.__qualname__}"


def get_scenario(name: str, *, horizon: int | None = None, steps: int | None = None,
                 measurement_noise: float | None = None, process_noise: float | None = None,
                 backend: str | None = None, qp_time_limit: float | None = None,
                 hard_state_bounds: bool = False) -> Scenario:
    """Build the scenario ``name`` (registered, or ``module:function``), with the overrides that
    are given (``None`` keeps the scenario's own value): horizon, steps, noise, QP backend and
    the QP solver's time limit in seconds (OSQP or DAQP), and hard state bounds."""
    fn = _factory(name)
    try:
        sc = fn()
    except (ConfigError, ShapeError) as err:                               # a library check inside the factory:
        msg = str(err)                                                     # the scenario's, not a flag's
        own = re.match(r"scenario ('(?:[^'\\]|\\.)*'|\"(?:[^\"\\]|\\.)*\"): ", msg)   # repr's either quotes
        if own is None:
            msg = f"scenario {name!r}: {msg}"
        elif own.group(1) != repr(name):                                   # its name and what was typed
            msg = f"scenario {own.group(1)} (from {name!r}): {msg[own.end():]}"
        raise type(err)(msg) from err
    except EsnMpcError:                                                    # the library's own checks
        raise
    except Exception as err:                                               # the user's code failed
        raise UserCodeError(f"scenario {name!r}: the factory raised {_raised_at(err)}") from err
    if not isinstance(sc, Scenario):
        raise ShapeError(f"scenario {name!r}: the factory returned {type(sc).__name__}, not a Scenario")
    changes = {}
    if horizon is not None:
        changes["horizon"] = horizon
    if backend is not None:
        changes["backend"] = backend
    if qp_time_limit is not None:
        changes["time_limit"] = qp_time_limit                           # checked by MPCSettings
    if hard_state_bounds:
        changes["hard_state_bounds"] = True
    if changes:
        sc.settings = replace(sc.settings, **changes)
    if steps is not None:
        sc.steps = steps
    for key, val in (("measurement_noise", measurement_noise), ("process_noise", process_noise)):
        if val is not None:                                                # checked by the scenario, as its fields
            setattr(sc, key, val)
    return sc


# The paper's example: m=1, k=10, b=0.5, dt=0.1, N=20, Q=diag(1, 0.1), R=0.1,
# x0=[10, 0], r=[0, 0], 100 steps.
M, K, B, DT = 1.0, 10.0, 0.5, 0.1
PAPER_MPC = dict(horizon=20, Q=np.diag([1.0, 0.1]), R=np.array([[0.1]]))
#: Force bound of the spring-damper scenarios: wide enough not to bind from
#: x0 = [10, 0] (peak ``|F|`` is about 41), so the paper's unconstrained numbers hold.
FORCE_BOUND = 50.0


@register_scenario("physical")
def physical() -> Scenario:
    """Continuous nonlinear spring-damper vs. the forward-Euler model of its linear part."""
    return Scenario(
        name="physical",
        description=(
            "true plant: m s'' + b s' + k s + k3 s^3 + fc tanh(v/0.1) = F (m=1, k=10, b=0.5, k3=0.05, fc=2), "
            "RK4 with 10 substeps per dt=0.1; nominal: forward Euler of the linear part"
        ),
        plant=SpringDamper(M, K, B, k3=0.05, fc=2.0, v_c=0.1, dt=DT, substeps=10),
        nominal=euler_spring_damper(M, K, B, DT),
        settings=MPCSettings(**PAPER_MPC, u_min=-FORCE_BOUND, u_max=FORCE_BOUND),
        x0=np.array([10.0, 0.0]),
        reference=np.zeros(2),
        steps=100,
        B_n=torch.eye(2, dtype=torch.float64),
        B_z=torch.eye(3, dtype=torch.float64),
        train_x0=SPRING_TRAIN_X0,
        test_x0=SPRING_TEST_X0,
        state_range=SPRING_RANGE,
        state_names=SPRING_STATES, input_names=SPRING_INPUTS,
    )


SPRING_STATES, SPRING_INPUTS = ("position s", "velocity v"), ("force F",)
#: Further training starts and unseen test starts of the spring-damper scenarios, and the
#: states' ranges (position about +-10, velocity about +-30 from these starts).
SPRING_TRAIN_X0 = [np.array([-7.0, 4.0]), np.array([3.0, -12.0])]
SPRING_TEST_X0 = [np.array(v) for v in ([8.0, 0.0], [-10.0, 0.0], [6.0, 5.0], [-6.0, -5.0], [4.0, -10.0],
                                        [-8.0, 8.0], [9.0, 6.0], [-3.0, 12.0])]
SPRING_RANGE = np.array([20.0, 60.0])


def _missing_spring(x: torch.Tensor) -> torch.Tensor:
    """The term the printed A lacks: ``[0, -k/m dt s]`` (the spring force's velocity change)."""
    s = x[..., 0]
    return torch.stack([torch.zeros_like(s), -K / M * DT * s], dim=-1)


#: The drifting plant's run: 300 steps, the friction doubles at step 150, the position set point
#: changes every 50 steps through these values (so the plant keeps moving).
DRIFT_STEPS, DRIFT_AT, DRIFT_HOLD = 300, 150, 50
DRIFT_SETPOINTS = (4.0, -4.0, 2.0, -3.0, 5.0, -2.0)


@register_scenario("drift")
def drift() -> Scenario:
    """The ``physical`` spring-damper whose friction (viscous and Coulomb) doubles at mid-run, taken
    through six position set points; the nominal model stays the forward-Euler linear part, the
    oracle knows the plant as it is at each step."""
    base = physical()
    worn = SpringDamper(M, K, 2 * B, k3=0.05, fc=4.0, v_c=0.1, dt=DT, substeps=10)
    ref = np.zeros((DRIFT_STEPS + 1, 2))
    ref[:, 0] = np.asarray(DRIFT_SETPOINTS)[np.minimum(np.arange(DRIFT_STEPS + 1) // DRIFT_HOLD, len(DRIFT_SETPOINTS) - 1)]
    return replace(
        base, name="drift",
        description="physical spring-damper through position set points 4, -4, 2, -3, 5, -2 (50 steps each) whose "
                    "friction doubles (b 0.5 -> 1, fc 2 -> 4) at step 150 of 300; nominal as physical",
        plant=Switching(base.plant, worn, DRIFT_AT), reference=ref, steps=DRIFT_STEPS, x0=np.zeros(2),
        train_x0=[], test_x0=[],
    )


#: ``drift_track``'s input weight: with ``drift``'s ``R = 0.1`` on the absolute force, holding the
#: spring at ``s`` costs ``0.1 (k s)^2 = 10 s^2`` against ``(s - r)^2``, so the controller settles
#: at ``r / 11`` and the set points barely move the plant; at ``0.01`` it settles at ``r / 2``.
DRIFT_TRACK_R = 0.01


@register_scenario("drift_track")
def drift_track() -> Scenario:
    """``drift`` with a ten times cheaper input (``R = 0.01``), so that the controller follows the
    set points (half way at rest: ``R`` weighs the absolute force, which holds the spring) and the
    plant travels through the friction at speed, before and after it doubles."""
    base = drift()
    return replace(
        base, name="drift_track",
        description=base.description + "; R = 0.01 (drift's 0.1 keeps the plant within r / 11 of rest)",
        settings=replace(base.settings, R=np.array([[DRIFT_TRACK_R]])),
    )


@register_scenario("paper")
def paper() -> Scenario:
    """The paper's matrices as printed (erratum kept) as the nominal model.

    The true plant is that model plus the spring the printed ``A`` lost,
    ``[0, -k/m dt s]``: i.e. the correct forward-Euler spring-damper. The
    paper calls its simulated system underdamped; the printed model (no
    spring, eigenvalues 1 and 0.95) cannot oscillate, so the spring must be
    in the true plant, and it is what the nominal model leaves unmodelled.
    """
    nominal = euler_spring_damper(M, K, B, DT, paper_erratum=True)
    return Scenario(
        name="paper",
        description="nominal: the paper's printed A (no spring); true: that plus the missing spring -k/m dt s",
        plant=AffineResidualPlant(nominal, _missing_spring),
        nominal=nominal,
        settings=MPCSettings(**PAPER_MPC, u_min=-FORCE_BOUND, u_max=FORCE_BOUND),
        x0=np.array([10.0, 0.0]),
        reference=np.zeros(2),
        steps=100,
        B_n=torch.eye(2, dtype=torch.float64),
        B_z=torch.eye(3, dtype=torch.float64),
        state_names=SPRING_STATES, input_names=SPRING_INPUTS,
    )


@register_scenario("deadzone")
def deadzone() -> Scenario:
    """The ``physical`` spring-damper behind an actuator with a dead zone (2 N) and saturation (30 N).

    The dead zone is smoothed (``beta = 2``): with a sharper one the oracle's SQP stalls
    where the actuator's gradient vanishes (docs/scenarios.md).
    """
    base = physical()
    return replace(
        base, name="deadzone",
        description="physical plant behind a smooth dead zone (delta=2, beta=2) and saturation (30); "
                    "nominal as physical",
        plant=Actuated(base.plant, delta=2.0, u_sat=30.0, beta=2.0),
    )


PEND_REF = float(np.pi / 4)


@register_scenario("pendulum")
def pendulum() -> Scenario:
    """Damped pendulum held at 45 degrees; the nominal model is its frictionless linearisation there,
    with a mass 60 % too high (so the wrong input gain); torque bounded to +-10 (holding needs 6.9)."""
    dt = 0.05
    plant = Pendulum(m=1.0, l=1.0, g=9.81, c=0.5, fc=1.0, w_c=0.05, dt=dt, substeps=2)
    return Scenario(
        name="pendulum",
        description="pendulum m=1, l=1, viscous 0.5 + Coulomb 1.0 friction, to 45 deg; nominal: linearised at "
                    "45 deg, frictionless, m=1.6; |u| <= 10",
        plant=plant,
        nominal=pendulum_linearised(PEND_REF, m=1.6, l=1.0, g=9.81, dt=dt),
        settings=MPCSettings(horizon=20, Q=np.diag([10.0, 0.5]), R=np.array([[0.01]]), u_min=-10.0, u_max=10.0),
        x0=np.array([0.0, 0.0]),
        reference=np.array([PEND_REF, 0.0]),
        steps=100, dt=dt,
        B_n=torch.eye(2, dtype=torch.float64),
        B_z=torch.eye(3, dtype=torch.float64),
        train_x0=[np.array([1.4, 0.0]), np.array([0.4, -2.0])],
        test_x0=[np.array(v) for v in ([0.2, 0.0], [1.2, 0.0], [-0.3, 1.0], [0.9, -1.5], [0.5, 2.0],
                                       [1.5, -0.5], [-0.5, 0.0], [0.1, -1.0])],
        state_range=np.array([2.0, 6.0]),
        state_names=("angle th", "angular velocity w"), input_names=("torque",),
    )


@register_scenario("two_mass")
def two_mass() -> Scenario:
    """Two masses coupled by a hardening spring, lightly damped, with Coulomb friction on both;
    nominal: forward Euler of the linear part (no cubic term, no friction); ``|F| <= 6``, soft ``|d| <= 0.8``.

    The springs are stiff and the step dt = 0.1 so that the Euler model's error matters, as in
    ``physical``; with softer springs and no friction the nominal controller comes within
    1 % of the oracle and leaves nothing to learn (docs/scenarios.md).
    """
    plant = TwoMass(k1=12.0, kc=8.0, kc3=20.0, b1=0.1, bc=0.05, fc1=1.0, fc2=0.5, v_c=0.1, dt=0.1, substeps=10)
    return Scenario(
        name="two_mass",
        description="two masses (1, 0.5), wall spring 12, coupling 8 d + 20 d^3, dampers 0.1 / 0.05, Coulomb "
                    "friction 1.0 / 0.5; state [p1, d=p2-p1, v1, v2]; nominal: Euler of the linear part; "
                    "|F| <= 6, soft |d| <= 0.8",
        plant=plant,
        nominal=plant.euler_linear(),
        settings=MPCSettings(horizon=20, Q=np.diag([5.0, 5.0, 0.1, 0.1]), R=0.05 * np.eye(2),
                             u_min=-6.0, u_max=6.0, x_min=[-np.inf, -0.8, -np.inf, -np.inf],
                             x_max=[np.inf, 0.8, np.inf, np.inf]),
        x0=np.array([2.0, 0.6, 0.0, 0.0]),
        reference=np.zeros(4),
        steps=100, dt=0.1,
        B_n=torch.eye(4, dtype=torch.float64),
        B_z=torch.eye(6, dtype=torch.float64),
        # Five further training starts (six in all): four states and two inputs need more
        # coverage than the spring-damper's two states.
        train_x0=[np.array(v) for v in ([-1.5, -0.5, 0.0, 0.0], [1.0, 0.0, -2.0, 1.0], [0.5, -0.6, 1.0, 0.0],
                                        [-0.5, 0.5, -1.0, -1.0], [0.0, 0.0, 2.0, -2.0])],
        test_x0=[np.array(v) for v in ([1.5, 0.4, 0.0, 0.0], [-2.0, -0.6, 0.0, 0.0], [0.5, 0.7, 1.0, 0.0],
                                       [-1.0, 0.3, 0.0, -1.5], [2.2, -0.3, -1.0, 1.0], [0.0, 0.6, 0.0, 0.0],
                                       [-1.8, 0.0, 1.5, 1.5], [1.2, -0.7, 0.5, -0.5])],
        state_range=np.array([4.0, 1.6, 6.0, 6.0]),
        state_names=("position p1", "stretch d", "velocity v1", "velocity v2"), input_names=("force F1", "force F2"),
    )


#: The reactor's low-conversion steady state at T_c = 300 K (where it starts) and the
#: open-loop-unstable one it is to be held at, with the same coolant temperature.
CSTR_START, CSTR_TARGET, CSTR_COOLANT = np.array([0.8772, 324.48]), np.array([0.5, 350.0]), 300.0


@register_scenario("cstr")
def cstr() -> Scenario:
    """An exothermic CSTR taken from its low-conversion steady state to the unstable high-conversion
    one. Nominal: the practitioner's reactor model, whose heat of reaction is 10 % low, linearised
    at the target operating point (autograd Jacobians, exact discretisation): near the target it
    is close, but its steady state is off, so nominal MPC holds the reactor away from the target
    (an offset), and during the transition the Arrhenius nonlinearity is far from linear."""
    plant = CSTR(dt=0.05, substeps=5)
    nominal = linearize_at(CSTR(heat=0.9 * plant.heat).derivative, CSTR_TARGET, [CSTR_COOLANT], dt=plant.dt)
    return Scenario(
        name="cstr",
        description="exothermic CSTR (Arrhenius rate), from C_A = 0.88 to the unstable steady state C_A = 0.5, "
                    "T = 350 K with the coolant temperature T_c in [280, 330] K; nominal: a model with the heat of "
                    "reaction 10 % low, linearised at the target",
        plant=plant, nominal=nominal,
        settings=MPCSettings(horizon=20, Q=np.diag([100.0, 0.01]), R=np.array([[0.01]]), u_min=280.0, u_max=330.0,
                             u_ref=[CSTR_COOLANT], R_delta=np.array([[0.05]])),
        x0=CSTR_START, reference=CSTR_TARGET, steps=100, dt=plant.dt,
        B_n=torch.eye(2, dtype=torch.float64), B_z=torch.eye(3, dtype=torch.float64),
        train_x0=[np.array([0.75, 330.0]), np.array([0.95, 315.0])],
        test_x0=[np.array(v) for v in ([0.85, 326.0], [0.9, 322.0], [0.8, 328.0], [0.7, 335.0], [0.95, 318.0],
                                       [0.6, 342.0], [0.88, 330.0], [0.78, 322.0])],
        state_range=np.array([0.5, 30.0]),
        state_names=("concentration C_A", "temperature T"), input_names=("coolant T_c",),
    )


#: The van de Vusse reactor's target (the steady state at F = 18 /h, Q = -4.5 MJ/h) and its inputs.
VDV_TARGET, VDV_INPUTS = np.array([1.21405, 0.890676, 133.788, 128.597]), np.array([18.0, -4.5])


def _vdv_states(*rows) -> list[np.ndarray]:
    return [np.array(r) for r in rows]


@register_scenario("vandevusse")
def vandevusse() -> Scenario:
    """The van de Vusse reactor (four states, two inputs) taken to its steady state of highest
    ``C_B`` yield among these inputs' neighbours; the practitioner's model has the rate constants
    of the main and the side reaction 5 % off and the jacket's heat transfer 5 % low, linearised
    at the target (autograd Jacobians, exact discretisation), with an input reference and a
    penalty on input changes. The starts are steady states at other inputs."""
    plant = VanDeVusse()
    practitioner = VanDeVusse(k0_ab=0.95 * plant.k0_ab, k0_ad=1.05 * plant.k0_ad, k_w=0.95 * plant.k_w)
    nominal = linearize_at(practitioner.derivative, VDV_TARGET, VDV_INPUTS, dt=plant.dt)
    return Scenario(
        name="vandevusse",
        description="van de Vusse CSTR (A -> B -> C, 2A -> D, jacket) to C_B = 0.89 mol/L at F = 18 /h, Q = -4.5 MJ/h; "
                    "nominal: rate constants k0_ab 5 % low, k0_ad 5 % high, heat transfer 5 % low, linearised "
                    "at the target; u_ref and R_delta set",
        plant=plant, nominal=nominal,
        settings=MPCSettings(horizon=20, Q=np.diag([1.0, 100.0, 0.1, 0.01]), R=np.diag([0.01, 0.01]),
                             u_min=[5.0, -8.5], u_max=[35.0, 0.0], u_ref=VDV_INPUTS, R_delta=np.diag([0.05, 0.5])),
        x0=np.array([0.61, 0.532, 139.289, 138.135]), reference=VDV_TARGET, steps=100, dt=plant.dt,
        B_n=torch.eye(4, dtype=torch.float64), B_z=torch.eye(6, dtype=torch.float64),
        train_x0=_vdv_states([1.282, 0.921, 138.139, 134.679], [1.309, 0.93, 127.612, 120.691]),
        test_x0=_vdv_states([0.787, 0.655, 136.954, 134.647], [0.982, 0.774, 140.845, 139.691],
                            [0.967, 0.764, 125.463, 120.849], [1.621, 1.035, 134.923, 128.001],
                            [1.015, 0.792, 136.108, 132.647], [1.538, 1.01, 131.049, 122.974],
                            [0.384, 0.353, 139.812, 139.235], [1.3, 0.929, 139.772, 137.465]),
        state_range=np.array([1.5, 1.0, 20.0, 20.0]),
        state_names=("concentration C_A", "concentration C_B", "reactor temperature T_R", "jacket temperature T_K"),
        input_names=("feed rate F", "heat flow Q"),
    )
