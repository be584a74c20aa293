"""The experiment harness: scenarios and their registry, settings, the phases, Monte Carlo."""
import concurrent.futures as cf
import copy
import dataclasses
import multiprocessing as mp
import textwrap
import warnings
from dataclasses import dataclass, fields, replace

import numpy as np
import pytest
import torch

from esn_torch import ConfigError, ShapeError
from esn_torch.fitting import DEFAULT_RIDGES
from mpc import LinearModel, MPCController, MPCSettings, UnknownNameError, run_closed_loop
from mpc.experiment import ExperimentConfig, ResultWarning, Scenario, scenario_names
from mpc.experiment.montecarlo import jobs_for_test_set, run_jobs, summarise
from mpc.experiment.pipeline import (
    RESERVOIR_GRID,
    baseline_gap,
    build_residual,
    collect_all,
    evaluate,
    first_states,
    fit_esn,
    fit_readout,
    learn_over_episodes,
    make_baselines,
    make_compensated,
    noise,
    nominal_controller,
    residual_data,
    scenario_for,
    warn_if_no_gap,
)
from mpc.experiment.plants import Actuated, Pendulum, SpringDamper, Switching, TwoMass
from mpc.experiment.scenarios import get_scenario, physical, register_scenario, scenario_ref, unregister_scenario

f64 = torch.float64
TINY = dict(steps=10, horizon=4, reservoir_size=20, washout=2, oracle_sqp_iters=3, backend="osqp")


def tiny(**kw) -> ExperimentConfig:
    return ExperimentConfig().replace(**{**TINY, **kw})


@pytest.mark.parametrize("name", ["physical", "paper", "pendulum", "two_mass", "deadzone"])
def test_scenario_builds_and_runs(name):
    assert name in scenario_names()
    sc = get_scenario(name, horizon=5, steps=6, backend="osqp")
    assert len(sc.test_x0) >= 8 or name == "paper"
    assert len(sc.state_names) == sc.plant.n_x and len(sc.input_names) == sc.plant.n_u
    ctrl = MPCController(sc.nominal, sc.settings, sc.reference, terminal_model=sc.nominal)
    traj = run_closed_loop(sc.plant, ctrl, sc.x0, 6)
    assert np.all(np.isfinite(traj.x)) and traj.stats["solver_failures"] == 0


@pytest.mark.parametrize("name, rows", [("benchmarks.residual_rows:ship_rates", [1, 2]),
                                        ("benchmarks.residual_rows:two_mass_velocities", [2, 3])])
def test_residual_on_some_states_learns_their_rows_alone(name, rows):
    sc = get_scenario(name)
    ctrl = MPCController(sc.nominal, sc.settings, sc.reference, terminal_model=sc.nominal)
    traj = run_closed_loop(sc.plant, ctrl, sc.x0, 5)
    Z, Y = residual_data(sc, traj)
    X, U = torch.as_tensor(traj.x), torch.as_tensor(traj.u)
    mu = X[1:] - sc.nominal.stage(X[:-1], U)                             # every state's residual
    assert Y.shape == (5, len(rows))
    torch.testing.assert_close(Y, mu[:, rows])
    assert float((sc.B_n @ Y.T).T[:, [i for i in range(sc.plant.n_x) if i not in rows]].abs().max()) == 0.0


@pytest.mark.parametrize("plant", [Pendulum(), TwoMass(), Actuated(SpringDamper())], ids=["pendulum", "two_mass", "deadzone"])
def test_plant_jacobians_match_finite_differences(plant):
    g = torch.Generator().manual_seed(3)
    x = torch.randn(plant.n_x, generator=g, dtype=f64)
    U = 3 * torch.randn(4, plant.n_u, generator=g, dtype=f64)
    lin = plant.linearize(x, U)
    eps = 1e-6
    for k in range(4):
        for j in range(plant.n_x):
            e = torch.zeros(plant.n_x, dtype=f64)
            e[j] = eps
            fd = (plant.stage(lin.x[k] + e, U[k]) - plant.stage(lin.x[k] - e, U[k])) / (2 * eps)
            torch.testing.assert_close(lin.A[k][:, j], fd, rtol=1e-5, atol=1e-6)
        for j in range(plant.n_u):
            e = torch.zeros(plant.n_u, dtype=f64)
            e[j] = eps
            fd = (plant.stage(lin.x[k], U[k] + e) - plant.stage(lin.x[k], U[k] - e)) / (2 * eps)
            torch.testing.assert_close(lin.B[k][:, j], fd, rtol=1e-5, atol=1e-6)


def test_affine_nominal_model_linearises_to_its_offset():
    sc = get_scenario("pendulum")
    assert isinstance(sc.nominal, LinearModel) and torch.any(sc.nominal.c != 0)
    lin = sc.nominal.linearize(torch.zeros(2, dtype=f64), torch.zeros(3, 1, dtype=f64))
    torch.testing.assert_close(lin.c, sc.nominal.c.expand(3, -1))
    # the linearisation is exact at the operating point: f_true(th_ref, 0, u_hold) ~ f_nom (same gravity term)
    x = torch.tensor([np.pi / 4, 0.0], dtype=f64)
    u = torch.tensor([9.81 * np.sin(np.pi / 4) * 1.6], dtype=f64)
    torch.testing.assert_close(sc.nominal.stage(x, u), x, atol=1e-12, rtol=0)


def test_paper_nominal_is_the_printed_matrix():
    sc = get_scenario("paper")
    np.testing.assert_allclose(sc.nominal.A.numpy(), [[1.0, 0.1], [0.0, 0.95]])
    true_A = torch.tensor([[1.0, 0.1], [-1.0, 0.95]], dtype=f64)      # forward Euler with the spring
    x = torch.tensor([2.0, -1.0], dtype=f64)
    u = torch.tensor([0.5], dtype=f64)
    torch.testing.assert_close(sc.plant.stage(x, u), true_A @ x + sc.nominal.B @ u)


def test_the_residual_outputs_are_named_by_the_states_their_columns_of_b_n_select():
    sc = physical()
    assert sc.output_names == tuple(sc.state_names)                                   # B_n = I
    rates = replace(sc, B_n=torch.tensor([[0.0], [1.0]], dtype=torch.float64))        # the velocity's row alone
    assert rates.output_names == (sc.state_names[1],)
    mixed = replace(sc, B_n=torch.tensor([[1.0], [0.5]], dtype=torch.float64))        # enters both rows
    assert mixed.output_names == ("output 0",)


def test_scenario_settings_are_checked_and_kept_unless_given():
    with pytest.raises(ConfigError, match="measurement_noise"):
        get_scenario("physical", measurement_noise=-0.1)
    with pytest.raises(ConfigError, match="state_range"):
        get_scenario("paper", measurement_noise=0.01)
    with pytest.raises(UnknownNameError, match="physical"):
        get_scenario("nope")

    @register_scenario("long_horizon")
    def long_horizon() -> Scenario:
        sc = physical()
        return replace(sc, name="long_horizon", settings=replace(sc.settings, horizon=30), steps=40)

    try:
        sc = scenario_for(ExperimentConfig(scenario="long_horizon"))
        assert sc.settings.horizon == 30 and sc.steps == 40             # the scenario's own, not a default 20
        sc = scenario_for(ExperimentConfig(scenario="long_horizon").replace(horizon=12))
        assert sc.settings.horizon == 12 and sc.steps == 40             # a flag overrides only when given
    finally:
        unregister_scenario("long_horizon")
    bad = physical()
    with pytest.raises(Exception, match=r"x0 must be finite of shape \(2,\)"):
        replace(bad, x0=np.zeros(3))


def test_a_scenario_takes_its_matrices_in_any_float_form_and_checks_its_weights_when_made():
    sc = physical()
    for B_n in (torch.eye(2), np.eye(2), [[1, 0], [0, 1]]):             # float32, an array, a list
        made = replace(sc, B_n=B_n)
        assert made.B_n.dtype == f64 and torch.equal(made.B_n, torch.eye(2, dtype=f64))
    with pytest.raises(ShapeError, match="B_z must be a matrix of numbers, got str"):
        replace(sc, B_z="eye")
    assert np.array_equal(replace(sc, state_range=3.0).state_range, [3.0, 3.0])   # one number for every state
    assert np.array_equal(replace(sc, state_range=[0.0, 1.0]).state_range, [0.0, 1.0])   # a state measured exactly
    for bad in ([1.0], [0.0, 0.0], [-1.0, 1.0], "wide"):
        with pytest.raises(ShapeError, match=r"state_range must be one finite number >= 0 per state, not all 0, "
                                             r"shape \(2,\)"):
            replace(sc, state_range=bad)
    with pytest.raises(ShapeError, match="B_n must be finite"):
        replace(sc, B_n=torch.full((2, 2), float("nan")))
    for dependent in (torch.zeros(2, 2), torch.ones(2, 2)):              # the residual would not reach the model
        with pytest.raises(ShapeError, match=r"B_n must have independent columns \(rank n_d = 2, .*got rank [01]"):
            replace(sc, B_n=dependent)
    for bad in (0.0, -0.1, float("inf"), "0.1", True):
        with pytest.raises(ConfigError, match="dt must be a finite number of seconds > 0"):
            replace(sc, dt=bad)
    with pytest.raises(ConfigError, match=r"dt is 0.05 but the plant steps 0.1 s; set dt=0.1"):
        replace(sc, dt=0.05)                                            # the plant's own step disagrees
    assert replace(sc, dt=np.float32(0.1)).dt == pytest.approx(0.1)     # numpy's numbers are numbers
    for wrapped in (Actuated(sc.plant), Switching(sc.plant, sc.plant, 5)):  # wrappers say their plant's step
        assert wrapped.dt == 0.1
        with pytest.raises(ConfigError, match=r"dt is 0.05 but the plant steps 0.1 s"):
            replace(sc, plant=wrapped, dt=0.05)
    with pytest.raises(ValueError, match="the two plants step different times: 0.1 s and 0.05 s"):
        Switching(sc.plant, SpringDamper(dt=0.05), 5)
    assert Switching(sc.nominal, sc.plant, 5).dt == 0.1                 # whichever of the two says its step
    with pytest.raises(ShapeError, match=r"scenario 'physical': Q must be \(2, 2\)"):   # before phase 1
        replace(sc, settings=replace(sc.settings, Q=np.eye(3)))
    with pytest.raises(ConfigError, match=r"^u_min 5.0 exceeds u_max -5.0$"):           # by the settings themselves
        replace(sc.settings, u_min=5.0, u_max=-5.0)
    with pytest.raises(ConfigError, match=r"^R and u_min disagree on the number of inputs \(R 1 \(the default value\), "
                                          r"u_min 2\)$"):                                   # by the settings too
        replace(sc.settings, u_min=[1.0, 2.0])
    with pytest.raises(ConfigError, match=r"Q and x_max disagree on the number of states \(Q 3, x_max 2\)"):
        MPCSettings(Q=np.eye(3), x_max=[1.0, 2.0])
    with pytest.raises((ConfigError, ShapeError), match="scenario 'physical': "):          # by the sizes
        replace(sc, settings=replace(sc.settings, u_min=[1.0, 2.0], R=np.eye(2)))


class _Truncating(SpringDamper):
    """A user's plant with a bug: its step drops the last state from step ``bad_from`` on."""

    bad_from = 0

    def __init__(self):
        super().__init__()
        self.k = 0

    def at_step(self, k):
        self.k = k

    def stage(self, x, u, ctx=None):
        out = super().stage(x, u)
        return out[..., :1] if self.k >= self.bad_from else out


def test_a_plant_whose_step_has_the_wrong_shape_is_named_when_the_scenario_is_made_and_in_the_loop():
    sc = physical()
    with pytest.raises(ShapeError, match=r"scenario 'physical': _Truncating.stage\(x, u\) must return the next "
                                         r"state, a tensor of shape \(2,\) and dtype torch.float64 \(that of x\), "
                                         r"got shape \(1,\), torch.float64$"):
        replace(sc, plant=_Truncating())
    late = _Truncating()
    late.bad_from = 3                                                   # passes the scenario's one-step probe
    made = replace(sc, plant=late, steps=6)
    ctrl = MPCController(made.nominal, made.settings, made.reference)
    with pytest.raises(ShapeError, match=r"_Truncating.stage\(x, u\) must return the next state, a tensor of "
                                         r"shape \(2,\) and dtype torch.float64 \(that of x\), got shape \(1,\), "
                                         r"torch.float64$"):
        run_closed_loop(made.plant, ctrl, made.x0, 6)


class _FirstAxis(SpringDamper):
    """Steps one state right but indexes the first axis (``x[0]`` for ``x[..., 0]``): a batch goes wrong."""

    def stage(self, x, u, ctx=None):
        return torch.stack([x[0] + 0.1 * x[1], x[1] + 0.1 * (u[0] - x[0])])


def test_a_plant_that_cannot_step_a_batch_is_named_when_the_scenario_is_made():
    sc = physical()
    with pytest.raises(ShapeError, match=r"scenario 'physical': the plant's step \(_FirstAxis.stage\) must step a "
                                         r"batch of states \(\.\.\., 2\) -> \(\.\.\., 2\), indexing the last axis .*"
                                         r"on a batch of 2 states its row 0 is"):
        replace(sc, plant=_FirstAxis())
    with pytest.raises(ShapeError, match=r"the nominal model's step \(_FirstAxis.stage\) must step a batch"):
        replace(sc, nominal=_FirstAxis())


class _Short(SpringDamper):
    def stage(self, x, u, ctx=None):
        return x[..., :1] + u


def test_a_model_of_the_wrong_shape_is_named_when_a_controller_linearises_it():
    sc = physical()
    ctrl = MPCController(_Short(), sc.settings, sc.reference)           # as the oracle plans with the plant
    with pytest.raises(ShapeError, match=r"_Short.stage\(x, u\) must return the next state, a tensor of shape "
                                         r"\(2,\) and dtype torch.float64 \(that of x\), got shape \(1,\), "
                                         r"torch.float64$"):
        ctrl(torch.as_tensor(sc.x0, dtype=torch.float64))
    ctrl = MPCController(_Numpy(), sc.settings, sc.reference)           # numpy out: its next stage gets numpy
    with pytest.raises(ShapeError, match=r"_Numpy.stage\(x, u\) must return the next state, a tensor of shape "
                                         r"\(2,\) and dtype torch.float64 \(that of x\), got ndarray$"):
        ctrl(torch.as_tensor(sc.x0, dtype=torch.float64))


class _Numpy(SpringDamper):
    def stage(self, x, u, ctx=None):
        x = torch.as_tensor(x)
        return (x + 0.1 * torch.cat([x[..., 1:], u], dim=-1).sin()).detach().numpy()


def test_a_field_set_after_the_scenario_is_made_is_checked_and_a_refused_value_changes_nothing():
    sc = physical()
    with pytest.raises(ConfigError, match=r"scenario 'physical': dt is 0.05 but the plant steps 0.1 s"):
        sc.dt = 0.05
    with pytest.raises(ShapeError, match=r"scenario 'physical': x0 must be finite of shape \(2,\), "
                                         r"got \[0.0, nan\]$"):      # the values, where the shape is right
        sc.x0 = np.array([0.0, np.nan])
    with pytest.raises(ConfigError, match="steps must be an int >= 1"):
        sc.steps = 0
    assert sc.dt == 0.1 and np.array_equal(sc.x0, physical().x0) and sc.steps == physical().steps
    sc.B_n = [[1, 0], [0, 1]]                                           # kept as the check stores it
    sc.steps = 7
    assert sc.B_n.dtype == f64 and sc.steps == 7


@dataclass
class _Labelled(Scenario):
    """A user's subclass that sets fields in its own ``__post_init__``."""

    label: str = "a"
    shown: str = dataclasses.field(init=False, default="")

    def __post_init__(self):
        super().__post_init__()
        self.description = self.description + " [labelled]"
        self.shown = self.label.upper()


def test_a_subclass_may_set_fields_in_its_post_init_and_its_fields_are_set_freely():
    base = physical()
    sub = _Labelled(**{f.name: getattr(base, f.name) for f in fields(Scenario)}, label="b")
    assert sub.description.endswith(" [labelled]") and sub.shown == "B"
    sub.shown, sub.steps = "C", 9                                       # its own field, then a checked one
    assert (sub.shown, sub.steps) == ("C", 9)
    with pytest.raises(ConfigError, match="steps must be an int >= 1"):
        sub.steps = -1
    assert sub.steps == 9 and replace(sub, steps=4).steps == 4


class _Narrow(SpringDamper):
    """A plant defined only for inputs in [1, 2]."""

    def stage(self, x, u, ctx=None):
        if bool(((u < 1.0) | (u > 2.0)).any()):
            raise ValueError(f"input {u.tolist()} outside [1, 2]")
        return super().stage(x, u)


def test_the_scenarios_probe_step_takes_an_input_inside_the_bounds():
    sc = physical()
    made = replace(sc, plant=_Narrow(), settings=replace(sc.settings, u_min=1.0, u_max=2.0))   # u_ref unset: 0
    assert made.plant.stage(torch.zeros(2, dtype=f64), torch.ones(1, dtype=f64)).shape == (2,)


def test_starts_outside_the_state_bounds_are_named_and_the_scripts_warn_of_them():
    from mpc.experiment.pipeline import outside_bounds_line
    sc = physical()
    assert sc.starts_outside_bounds() == [] and outside_bounds_line(sc) is None      # no state bounds
    sc = replace(sc, settings=replace(sc.settings, x_min=np.array([-9.0, -np.inf]), x_max=np.array([9.0, 20.0])),
                 test_x0=[np.array([0.0, 25.0]), np.array([1.0, 1.0])])
    assert sc.starts_outside_bounds() == ["x0: position s = 10 > x_max 9", "test_x0[0]: velocity v = 25 > x_max 20"]
    line = outside_bounds_line(sc)
    assert line.startswith("warning: scenario physical: 2 starts outside the MPC's (soft) state bounds")
    assert "test_x0[0]: velocity v = 25 > x_max 20" in line


def test_a_scenario_factory_that_needs_arguments_is_named_so(tmp_path, monkeypatch):
    (tmp_path / "needs_args_mod.py").write_text("def held(y):\n    return y\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(UnknownNameError, match=r"held\(y\) needs arguments, but a scenario factory is called with none"):
        get_scenario("needs_args_mod:held")


def test_a_scenario_module_or_factory_that_fails_is_named_in_one_line(tmp_path, monkeypatch):
    """A user's own code that raises (a syntax error, a missing import, a bug in the factory) gets one
    line naming the exception and the place, not a traceback through the library."""
    from mpc.errors import UserCodeError
    (tmp_path / "syntax_mod.py").write_text("def f(:\n    pass\n")
    (tmp_path / "dep_mod.py").write_text("import not_a_package_anywhere\n")
    (tmp_path / "bug_mod.py").write_text("def f():\n    return undefined_name\n")
    (tmp_path / "np_mod.py").write_text("import numpy as np\n\n\ndef f():\n    return np.zeros(3).reshape(7)\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    for name, match in (("syntax_mod:f", r"importing module 'syntax_mod' raised SyntaxError: .* \(at \S*syntax_mod.py:1\)"),
                        ("dep_mod:f", r"raised ModuleNotFoundError: No module named 'not_a_package_anywhere' "
                                      r"\(at \S*dep_mod.py:1\)"),
                        ("bug_mod:f", r"the factory raised NameError: name 'undefined_name' is not defined "
                                      r"\(at \S*bug_mod.py:2\)"),
                        ("np_mod:f", r"ValueError: cannot reshape .* \(at \S*np_mod.py:5\)")):   # the user's line,
        with pytest.raises(UserCodeError, match=match):                 # not numpy's
            get_scenario(name)
    (tmp_path / "horizon_mod.py").write_text("from mpc import MPCSettings\n\n\ndef f():\n    return MPCSettings(horizon=0)\n")
    with pytest.raises(ConfigError, match=r"^scenario 'horizon_mod:f': horizon must be an int >= 1, got 0$") as info:
        get_scenario("horizon_mod:f")                                   # the scenario's setting, not the flag's
    assert info.value.field is None
    (tmp_path / "named_mod.py").write_text("from dataclasses import replace\nimport numpy as np\n"
                                           "from mpc.experiment.scenarios import physical\n\n\n"
                                           "def f():\n    return replace(physical(), x0=np.array([0.0, np.nan]))\n")
    with pytest.raises(ShapeError, match=r"^scenario 'physical' \(from 'named_mod:f'\): x0 must be finite"):
        get_scenario("named_mod:f")                                     # its own name, and what was typed
    with pytest.raises(UnknownNameError, match="cannot import module 'no_such_mod_here'"):
        get_scenario("no_such_mod_here:f")                              # the module itself is missing
    for bad in (":f", ".rel:f", "mod:"):
        with pytest.raises(UnknownNameError, match="name a factory as 'module:function'"):
            get_scenario(bad)
    with pytest.raises(UnknownNameError, match="registered: .*; 'named_mod' is a module: name the function in it that "
                                               "makes your scenario, as 'named_mod:function'"):
        get_scenario("named_mod")                                       # the module without its function


def test_registering_a_name_again_replaces_it_with_a_warning():
    make = lambda: replace(physical(), name="again")
    register_scenario("again")(make)
    try:
        other = lambda: replace(physical(), name="again", steps=7)
        with pytest.warns(UserWarning, match="registered already"):
            register_scenario("again")(other)
        assert get_scenario("again").steps == 7
    finally:
        unregister_scenario("again")


USER_MODULE = textwrap.dedent('''
    from dataclasses import replace
    from mpc.experiment.scenarios import Scenario, physical, register_scenario

    @register_scenario("user_spring")
    def user_spring() -> Scenario:
        return replace(physical(), name="user_spring", steps=10)
''')


def test_a_scenario_of_a_user_module_reaches_spawned_workers(tmp_path, monkeypatch):
    """Registered in a module the workers never import: it travels as ``module:function``."""
    (tmp_path / "my_plants_for_test.py").write_text(USER_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    import importlib
    importlib.import_module("my_plants_for_test")
    try:
        assert scenario_ref("user_spring") == "my_plants_for_test:user_spring"
        assert get_scenario("my_plants_for_test:user_spring").steps == 10
        cfg = tiny(scenario="user_spring")
        jobs = jobs_for_test_set(cfg, seeds=[0], states=[1])
        with cf.ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn")) as ex:
            results = run_jobs(jobs, executor=ex, progress=False)
        assert {r["scenario"] for r in results} == {"my_plants_for_test:user_spring"}
        assert all(r[k] is not None for r in results for k in ("nominal", "oracle", "compensated") if k in r)
    finally:
        unregister_scenario("user_spring")
    with pytest.raises(UnknownNameError, match="cannot import module"):
        get_scenario("no_such_module_xyz:f")
    with pytest.raises(UnknownNameError, match="has no function"):
        get_scenario("my_plants_for_test:nothing")


def test_monte_carlo_runs_on_any_executor():
    jobs = jobs_for_test_set(tiny(steps=8, train_states="all"), seeds=[0, 1], states=[0, 2])
    with cf.ThreadPoolExecutor(max_workers=2) as ex:                     # any concurrent.futures executor
        results = run_jobs(jobs, executor=ex, progress=False)
    assert len(results) == len(jobs) == 2 + 4
    t = summarise(results)
    assert len(t["states"]) == 2 and t["seeds"] == 2 and t["diverged"] == 0
    assert np.isfinite(t["recovered_fraction_mean"]) and np.isfinite(t["recovered_fraction_std"])
    again = run_jobs(jobs, executor=cf.ThreadPoolExecutor(max_workers=1), progress=False)
    assert [r.get("compensated") for r in again] == [r.get("compensated") for r in results]


@pytest.mark.parametrize("residual", ["mlp", "linear"])
def test_the_test_set_runs_with_a_residual_that_has_no_reservoir(residual):
    jobs = jobs_for_test_set(tiny(steps=8, train_states="all", residual=residual, mlp_width=8, mlp_epochs=20),
                             seeds=[0], states=[0])
    results = run_jobs(jobs, executor=cf.ThreadPoolExecutor(max_workers=1), progress=False)
    comp = [r for r in results if r["kind"] == "compensated"]
    assert len(comp) == 1 and comp[0]["compensated"] > 0
    with warnings.catch_warnings():                                     # 8 steps: a gap within 1 % is no yardstick
        warnings.simplefilter("ignore", ResultWarning)
        assert summarise(results)["states"][0]["recovered_fraction_mean"] is not None


def test_monte_carlo_on_a_dask_cluster_equals_the_process_pool():
    distributed = pytest.importorskip("distributed")
    jobs = jobs_for_test_set(tiny(steps=8, train_states="all"), seeds=[0], states=[0, 1])
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cl, \
            distributed.Client(cl) as client:
        on_dask = run_jobs(jobs, executor=client.get_executor(), progress=False)
    local = run_jobs(jobs, executor=cf.ThreadPoolExecutor(max_workers=1), progress=False)
    assert len(on_dask) == len(jobs)
    for a, b in zip(on_dask, local):
        for key in ("nominal", "oracle", "compensated"):
            if key in b:
                assert a[key] == pytest.approx(b[key], rel=1e-9)


def test_measurement_and_process_noise_are_applied_and_reproducible():
    sc = get_scenario("physical", horizon=4, steps=10, measurement_noise=0.01, process_noise=0.001, backend="osqp")
    ctrl = MPCController(sc.nominal, sc.settings, sc.reference)
    a = run_closed_loop(sc.plant, ctrl, sc.x0, 10, **noise(sc, 3))
    b = run_closed_loop(sc.plant, ctrl, sc.x0, 10, **noise(sc, 3))
    clean = run_closed_loop(sc.plant, ctrl, sc.x0, 10)
    assert np.array_equal(a.x, b.x) and np.array_equal(a.measured, b.measured)
    err = a.measured - a.x
    assert 0.3 * 0.01 * 20.0 < np.std(err[:, 0]) < 3 * 0.01 * 20.0          # 1 % of the position range
    assert not np.array_equal(a.x, clean.x)
    assert np.array_equal(clean.measured, clean.x)


def test_learning_over_episodes_adds_data_each_episode():
    cfg = tiny(train_states="all")
    ep = learn_over_episodes(cfg, scenario_for(cfg), 2)
    records, stats, Zs, x0s = ep.records, ep.stats, ep.Zs, ep.x0s
    assert [r["episode"] for r in records] == [0, 1, 2]
    assert records[0]["samples"] == 30 and records[1]["samples"] == 30 and records[2]["samples"] == 60
    assert len(Zs) == len(x0s) == 9 and all(np.isfinite(r["cost"]) for r in records)
    assert all(len(r["costs"]) == 3 for r in records)
    assert stats.count == 9 * (10 - 2)


def test_cross_validated_ridge_reaches_the_online_learner():
    cfg = tiny(steps=20, reservoir_size=30, train_states="all", ridge_select="cv", measurement_noise=0.02,
               online_data="measured")
    sc = scenario_for(cfg)
    trajs, Zs, Ys = collect_all(cfg, sc)
    esn = build_residual(cfg, sc, Zs)
    fit = fit_readout(cfg, esn, Zs, Ys)
    report, stats = fit.selection, fit.stats
    assert report["folds"] == 3 and report["ridge"] == esn.ridge and esn.ridge in DEFAULT_RIDGES
    assert len(report["cv_mse"]) == len(DEFAULT_RIDGES) and stats.count == 3 * (20 - 2)
    assert make_compensated(cfg, sc, esn, stats, Ys).model.learner.ridge == esn.ridge


def test_a_ridge_at_the_edge_of_its_grid_warns():
    """Targets that are pure noise: the held-out error falls with the penalty all the way to the
    grid's end, so the chosen ridge is its largest, and the harness says so."""
    cfg = tiny(steps=60, ridge_select="cv")
    sc = scenario_for(cfg)
    _, Zs, Ys = collect_all(cfg, sc)
    noise_y = [torch.randn(y.shape, generator=torch.Generator().manual_seed(1), dtype=f64) for y in Ys]
    esn = build_residual(cfg, sc, Zs)
    with pytest.warns(ResultWarning, match="edge of its grid"):
        fit_readout(cfg, esn, Zs, noise_y)
    assert esn.ridge == max(DEFAULT_RIDGES)


def test_config_round_trip_and_rules():
    cfg = ExperimentConfig().replace(reservoir_size=50, ridge_select="fixed", horizon=12, seed=3)
    assert ExperimentConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.esn.seed == 3 and cfg.control.horizon == 12 and cfg.fitting.ridge_select == "fixed"
    with pytest.raises(ConfigError, match="unknown setting") as info:
        ExperimentConfig.from_dict({**cfg.to_dict(), "resevoir_size": 1})
    assert info.value.field == "resevoir_size"
    for bad, field in ((dict(leak_rate=-1.0), "leak_rate"), (dict(reservoir_size=0, input_to_readout=False),
                                                              "input_to_readout"),
                       (dict(horizon=-5), "horizon"), (dict(ridge=float("nan")), "ridge"),
                       (dict(shooting="single", prepare_ahead=True), "prepare_ahead"), (dict(reservoir_select="cv", ridge_select="fixed"),
                                                                     "reservoir_select"),
                       (dict(qp_time_limit=0.0), "qp_time_limit"), (dict(episodes=0), "episodes"),
                       (dict(guard_factor=-1.0), "guard_factor"), (dict(steps=0), "steps")):
        with pytest.raises(ConfigError) as info:
            ExperimentConfig().replace(**bad)
        assert info.value.field == field, bad


def test_modes_are_parsed_once_where_settings_come_in():
    import json

    from esn_torch import Start
    from mpc.experiment.config import RidgeSelect
    from mpc.models.trust import TrustRule
    cfg = ExperimentConfig().replace(ridge_select="cv", trust="off", start="zero")
    assert cfg.fitting.ridge_select is RidgeSelect.CV and cfg.control.trust is TrustRule.OFF
    assert cfg.esn.start is Start.ZERO
    plain = cfg.to_dict()                                                 # plain data for JSON and checkpoints
    assert type(plain["fitting"]["ridge_select"]) is str and type(plain["esn"]["start"]) is str
    assert ExperimentConfig.from_dict(json.loads(json.dumps(plain))) == cfg
    with pytest.raises(ConfigError, match="ridge_select must be one of 'cv', 'horizon', 'fixed', 'evidence', 'evidence_rows'; got 'best'"):
        ExperimentConfig().replace(ridge_select="best")
    # the run's seed is the reservoir's: set where the config is built, refused where it disagrees
    assert ExperimentConfig().replace(seed=4).esn.seed == 4
    with pytest.raises(ConfigError, match="esn.seed is the run's seed") as info:
        ExperimentConfig(seed=4)
    assert info.value.field == "seed"


def test_a_setting_name_in_two_groups_is_refused(monkeypatch):
    from dataclasses import dataclass

    from mpc.experiment import config as config_module

    @dataclass(frozen=True)
    class Clash:
        ridge: float = 1.0                                                # also an ESN setting

    monkeypatch.setitem(config_module.GROUPS, "clash", Clash)
    with pytest.raises(TypeError, match="setting 'ridge' is in both esn and clash"):
        config_module._field_groups()


def test_baseline_gap_needs_no_esn_and_warns_when_there_is_none():
    cfg = tiny(horizon=20, steps=30, oracle_sqp_iters=10)
    sc = scenario_for(cfg)
    g = baseline_gap(sc, cfg)
    assert g["nominal"] > g["oracle"] > 0 and g["ratio"] == pytest.approx(g["nominal"] / g["oracle"])
    exact = replace(sc, nominal=LinearModel(torch.tensor([[1.0, 0.1], [-1.0, 0.95]], dtype=f64), sc.nominal.B),
                    plant=sc.nominal)                                   # the nominal model is the plant
    with pytest.warns(ResultWarning, match="no gap to close"):
        baseline_gap(exact, cfg)


def test_an_oracle_that_costs_more_than_the_nominal_controller_is_reported():
    with pytest.warns(ResultWarning, match=r"the oracle \(MPC on the true plant\) costs more than the nominal"):
        warn_if_no_gap(100.0, 3e11, "scenario s: ")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warn_if_no_gap(100.0, 60.0)                                     # a gap: nothing to say


def test_evaluate_leaves_the_esn_alone_and_returns_the_adapted_copy():
    cfg = tiny(steps=15, horizon=5)
    sc = scenario_for(cfg)
    trajs, Zs, Ys = collect_all(cfg, sc)
    fitted = fit_esn(cfg, sc, Zs, Ys, x0s=first_states(trajs))
    esn, stats, cfg = fitted.net, fitted.stats, fitted.config
    before = copy.deepcopy(esn.state_dict())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ResultWarning)
        ev = evaluate(cfg, sc, esn, stats, Ys, x0=[-4.0, 2.0])
    for k, v in esn.state_dict().items():
        assert (torch.equal(v, before[k]) if torch.is_tensor(v) else v == before[k]), k
    assert not torch.equal(ev.adapted.w_out, esn.w_out)                  # the copy learned online
    np.testing.assert_allclose(ev["nominal"].x[0], [-4.0, 2.0])
    assert set(ev.costs) == {"nominal", "compensated", "oracle"}


def test_reservoir_selection_keeps_the_best_held_out_setting_and_its_config_rebuilds_it():
    cfg = tiny(steps=20, reservoir_size=30, train_states="all", reservoir_select="cv", ridge_select="cv")
    sc = scenario_for(cfg)
    trajs, Zs, Ys = collect_all(cfg, sc)
    fitted = fit_esn(cfg, sc, Zs, Ys, x0s=first_states(trajs))
    report = fitted.selection
    esn, chosen = fitted.net, fitted.config
    scores = [r["cv_mse"] for r in report["reservoir_cv"]]
    assert len(scores) == len(RESERVOIR_GRID)
    best = report["reservoir_cv"][scores.index(min(scores))]
    e = chosen.esn
    assert (e.leak_rate, e.spectral_radius, e.input_scaling, e.ridge) == (
        best["leak_rate"], best["spectral_radius"], best["input_scaling"], best["ridge"])
    rebuilt = build_residual(chosen, sc, Zs)
    for name in ("cols", "vals", "w_in", "bias"):
        assert torch.equal(getattr(rebuilt, name), getattr(esn, name))


def test_compensation_beats_the_nominal_controller_end_to_end():
    """A short run of the three phases on the default scenario: the compensated controller
    recovers a clear part of the nominal controller's gap to the oracle."""
    cfg = ExperimentConfig().replace(steps=60, reservoir_size=100, backend="osqp", oracle_sqp_iters=10)
    sc = scenario_for(cfg)
    trajs, Zs, Ys = collect_all(cfg, sc)
    fitted = fit_esn(cfg, sc, Zs, Ys, x0s=first_states(trajs))
    esn, stats, cfg = fitted.net, fitted.stats, fitted.config
    ev = evaluate(cfg, sc, esn, stats, Ys)
    J = ev.costs
    assert J["nominal"] > 1.05 * J["oracle"], "a gap to close"
    assert ev.recovered_fraction > 0.3, J


def test_evaluate_warns_in_python_when_the_compensated_loop_cost_more_than_the_nominal_one(monkeypatch):
    """What evaluate.py prints as a line, a Python caller hears as a WorseThanNominal warning."""
    import mpc.experiment.pipeline as pipeline
    from mpc.experiment import WorseThanNominal
    cfg = tiny(steps=8)
    sc = scenario_for(cfg)
    trajs, Zs, Ys = collect_all(cfg, sc)
    fitted = fit_esn(cfg, sc, Zs, Ys, trajs=trajs)
    real = pipeline.run_closed_loop

    def scaled(factor):                                                 # the compensated loop's cost scaled
        def run(plant, ctrl, *a, **kw):
            tr = real(plant, ctrl, *a, **kw)
            if ctrl.name == "compensated":
                tr.stage_cost = tr.stage_cost * factor
            return tr
        return run
    monkeypatch.setattr(pipeline, "run_closed_loop", scaled(1e3))
    with pytest.warns(WorseThanNominal, match="the compensated controller cost .* more than the nominal"):
        ev = pipeline.evaluate(fitted.config, sc, fitted.net, fitted.stats, Ys)
    assert ev.costs["compensated"] > ev.costs["nominal"]
    monkeypatch.setattr(pipeline, "run_closed_loop", scaled(1e-3))
    with warnings.catch_warnings():
        warnings.simplefilter("error", WorseThanNominal)                # cheaper than nominal: no warning
        ev = pipeline.evaluate(fitted.config, sc, fitted.net, fitted.stats, Ys)
    assert ev.costs["compensated"] < ev.costs["nominal"]


@pytest.mark.parametrize("factor", [1.0, 0.1])
def test_horizon_criterion_equals_explicit_refits_and_rollouts(factor):
    """The N-step open-loop criterion against a direct computation: for each time block and
    penalty, a readout refitted by least squares without the block (the penalty per feature of
    ``input_ridge_factor``), and predictions by stepping the model's definition (``ESN.step``,
    features, readout, guard) from each held-out step."""
    from mpc.experiment.pipeline import horizon_cv, recorded
    cfg = tiny(steps=30, reservoir_size=25, washout=0, start="warm", horizon=5, input_ridge_factor=factor)
    sc = scenario_for(cfg)
    trajs, Zs, Ys = collect_all(cfg, sc)
    xus = recorded(trajs)
    from mpc.experiment.pipeline import start_inputs
    starts = start_inputs(sc, first_states(trajs))
    esn = build_residual(cfg, sc, Zs)
    ridges = [1e-3, 1.0]
    _, info = horizon_cv(cfg, sc, esn, Zs, Ys, xus, starts=starts, ridges=ridges)
    # the reference
    X, U = (torch.as_tensor(a) for a in xus[0])
    Z, Y = Zs[0], Ys[0]
    s = esn.initial_state(z=starts[0])
    S = []
    for k in range(30):
        S.append(s)
        s = esn.step(Z[k], s)
    Phi = torch.stack([esn.features(esn.step(Z[k], S[k]), Z[k]) for k in range(30)])
    blocks = torch.tensor_split(torch.arange(30), 5)
    from mpc.experiment.pipeline import residual_bound
    b = residual_bound(cfg, Ys)
    scale = X.std(0)
    ref = []
    for beta in ridges:
        err, count = 0.0, 0
        for block in blocks:
            keep = torch.tensor([k for k in range(30) if k not in set(block.tolist())])
            shape = torch.ones(Phi.shape[1], dtype=f64)
            shape[-Z.shape[1]:] = factor                                 # the direct input weights
            A = torch.cat([Phi[keep], torch.diag((beta * shape) ** 0.5)])
            W = torch.linalg.lstsq(A, torch.cat([Y[keep], torch.zeros(Phi.shape[1], 2, dtype=f64)])).solution.T
            for k in block.tolist():
                x, s = X[k], S[k]
                for i in range(min(5, 30 - k)):
                    z = torch.cat([x, U[k + i]]) @ sc.B_z.T
                    s = esn.step(z, s)
                    d = esn.features(s, z) @ W.T
                    x = sc.nominal.stage(x, U[k + i]) + (b * torch.tanh(d / b)) @ sc.B_n.T
                    err += float((((x - X[k + i + 1]) / scale) ** 2).mean())
                    count += 1
        ref.append(err / count)
    np.testing.assert_allclose(info["horizon_mse"], ref, rtol=1e-6)
    assert esn.ridge == ridges[int(np.argmin(ref))]


def test_the_input_ridge_factor_is_the_one_whose_readout_predicts_held_out_sequences_best():
    from mpc.experiment.pipeline import INPUT_RIDGE_FACTORS, horizon_cv, recorded, select_input_ridge, start_inputs
    cfg = tiny(steps=30, reservoir_size=25, washout=0, start="warm", horizon=5, train_states="all",
               input_ridge_select="horizon")
    sc = scenario_for(cfg)
    trajs, Zs, Ys = collect_all(cfg, sc)
    assert len(Zs) >= 3
    starts, xus = start_inputs(sc, first_states(trajs)), recorded(trajs)
    ref = []
    for factor in INPUT_RIDGE_FACTORS:                                  # horizon_cv is tested against refits
        esn = build_residual(cfg.replace(input_ridge_factor=factor), sc, Zs)
        ref.append(horizon_cv(cfg, sc, esn, Zs, Ys, xus, starts=starts, ridges=[cfg.esn.ridge],
                              folds="sequences")[1]["horizon_mse"][0])
    esn = build_residual(cfg, sc, Zs)
    info = select_input_ridge(cfg, sc, esn, Zs, Ys, xus, starts=starts)
    np.testing.assert_allclose(info["input_ridge_horizon_mse"], ref, rtol=1e-12)
    assert esn.input_ridge_factor == INPUT_RIDGE_FACTORS[int(np.argmin(ref))] == info["input_ridge_factor"]
    assert esn.ridge == cfg.esn.ridge
    fitted = fit_esn(cfg, sc, Zs, Ys, trajs=trajs)                      # what a run records and rebuilds
    assert fitted.config.esn.input_ridge_factor == fitted.net.input_ridge_factor == info["input_ridge_factor"]
    assert fitted.selection["input_ridge_factor"] == info["input_ridge_factor"]
    # one sequence (its time blocks are no new starts), or a fixed rule: the configured factor stays
    for kw in (dict(train_states="x0"), dict(input_ridge_select="fixed")):
        c = cfg.replace(input_ridge_factor=0.5, **kw)
        t, Z1, Y1 = collect_all(c, sc)
        net = build_residual(c, sc, Z1)
        assert select_input_ridge(c, sc, net, Z1, Y1, recorded(t), starts=start_inputs(sc, first_states(t))) == {}
        assert net.input_ridge_factor == 0.5
    with pytest.raises(ConfigError, match="input_ridge_select must be one of 'horizon', 'fixed'; got 'cv'"):
        cfg.replace(input_ridge_select="cv")


def test_the_memoryless_baselines_fit_and_learn_like_the_esn():
    from mpc.models import ResidualModel
    cfg = tiny(steps=40, residual="mlp", mlp_width=16, mlp_epochs=200)
    sc = scenario_for(cfg)
    trajs, Zs, Ys = collect_all(cfg, sc)
    fitted = fit_esn(cfg, sc, Zs, Ys, x0s=first_states(trajs))
    mlp, stats, cfg = fitted.net, fitted.stats, fitted.config
    phi = mlp.features(torch.cat(Zs))
    ref = torch.linalg.solve(phi.T @ phi + mlp.ridge * torch.eye(phi.shape[1], dtype=f64), phi.T @ torch.cat(Ys)).T
    torch.testing.assert_close(mlp.w_out, ref, rtol=1e-7, atol=1e-9)      # the readout: ridge on the features
    ctrl = make_compensated(cfg, sc, mlp, stats, Ys)
    assert isinstance(ctrl.model, ResidualModel) and ctrl.model.learns
    tr = run_closed_loop(sc.plant, ctrl, sc.x0, 20)
    assert tr.status == "ok" and tr.stats["rls_updates"] == 20
    lin = ctrl.model.linearize(torch.as_tensor(sc.x0), torch.ones(4, 1, dtype=f64))
    x, u = lin.x[1], torch.ones(1, dtype=f64)
    eps = 1e-6
    fd = torch.stack([(ctrl.model.stage(x + eps * e, u) - ctrl.model.stage(x - eps * e, u)) / (2 * eps)
                      for e in torch.eye(2, dtype=f64)], 1)
    torch.testing.assert_close(lin.A[1], fd, rtol=1e-6, atol=1e-7)
    lin_cfg = tiny(residual="linear")
    esn = build_residual(lin_cfg, sc, Zs)
    assert esn.reservoir_size == 0 and esn.n_features == 1 + sc.n_z


def test_compensation_beats_nominal_on_seeded_unseen_starts():
    """On ``physical``, trained from its training starts, the compensated controller costs less than
    the nominal one from unseen test starts (two starts, one seed, in this process), and the summary
    of those runs gives a recovered fraction above a half."""
    cfg = ExperimentConfig(scenario="physical").replace(train_states="all")
    results = run_jobs(jobs_for_test_set(cfg, seeds=[0], states=[0, 3]), executor=cf.ThreadPoolExecutor(1),
                       progress=False)
    base = {r["state"]: r for r in results if r["kind"] == "baseline"}
    for r in results:
        if r["kind"] == "compensated":
            assert r["compensated"] < base[r["state"]]["nominal"], r
    assert summarise(results)["recovered_fraction_min"] > 0.5


def test_both_residual_learners_implement_one_interface():
    """The ESN and the MLP baseline answer the same protocol the scripts call (``ResidualNet``), and
    ``predict_sequence`` is each one's own forward pass."""
    from esn_torch import ESN, MLPFeatures, ResidualNet
    z = torch.randn(30, 3, dtype=torch.float64)
    esn, mlp = ESN(3, 2, 20, dtype=torch.float64), MLPFeatures(3, 2, (8,), dtype=torch.float64)
    for net in (esn, mlp):
        assert isinstance(net, ResidualNet)
    assert not esn.memoryless and mlp.memoryless and mlp.start == "zero" and mlp.seeded_buffers == ()
    assert set(esn.seeded_buffers) <= set(esn.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(esn.predict_sequence(z), esn(z)[0], rtol=0, atol=0)
        torch.testing.assert_close(esn.predict_sequence(z, z[0]), esn(z, esn.initial_state(z=z[0]))[0], rtol=0, atol=0)
        torch.testing.assert_close(mlp.predict_sequence(z), mlp(z), rtol=0, atol=0)


def test_a_scenario_module_in_the_working_directory_is_found_from_a_script_run_elsewhere(tmp_path, monkeypatch):
    """``python path/to/train.py --scenario my_module:f`` run from the folder holding ``my_module.py``:
    the script's own folder is on ``sys.path``, the working directory is not, and the module is
    found there all the same."""
    import sys

    from mpc.experiment.scenarios import get_scenario
    (tmp_path / "cwd_scenario_mod.py").write_text(textwrap.dedent("""
        from mpc.experiment.scenarios import physical
        def mine():
            return physical()
    """))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", str(tmp_path))])
    monkeypatch.delitem(sys.modules, "cwd_scenario_mod", raising=False)
    assert get_scenario("cwd_scenario_mod:mine").name == "physical"
    with pytest.raises(UnknownNameError, match="cannot import module 'no_such_mod_here'"):
        get_scenario("no_such_mod_here:mine")
    sys.modules.pop("cwd_scenario_mod", None)


@pytest.mark.parametrize("bad", [1.0, -0.1, float("nan"), "1%"])
def test_a_scenarios_noise_is_a_fraction_checked_when_it_is_made_and_set(bad):
    """A scenario's noise levels are fractions of each state's range in [0, 1), as the flags take them: a
    percent given as 1, a negative or a non-number is refused at once, on the field and when set later."""
    from dataclasses import replace

    from mpc.experiment.scenarios import get_scenario
    sc = get_scenario("physical")
    for key in ("measurement_noise", "process_noise"):
        with pytest.raises(ConfigError, match=rf"{key} must be a number in \[0, 1\)"):
            replace(sc, **{key: bad})
        with pytest.raises(ConfigError, match=key):
            setattr(sc, key, bad)
        assert getattr(sc, key) == 0.0                                   # the old value kept
    with pytest.raises(ConfigError, match="has no state_range"):
        replace(get_scenario("paper"), measurement_noise=0.01)


def test_the_warning_of_an_oracle_that_lost_says_what_its_counters_show():
    from types import SimpleNamespace

    from mpc.experiment import ResultWarning
    from mpc.experiment.pipeline import warn_if_no_gap
    oracle = SimpleNamespace(sqp_iters=30, stats=SimpleNamespace(sqp_iterations=[30, 30, 4], solver_failures=0))
    with pytest.warns(ResultWarning, match=r"\(0 QP failures; its SQP stopped at its cap of 30 iterations without "
                                           r"settling on 2 of 3 steps"):
        warn_if_no_gap(663.5, 707.0, "scenario s: ", oracle)
    with pytest.warns(ResultWarning, match=r"\(look for QP failures in the log;"):
        warn_if_no_gap(663.5, 707.0, "scenario s: ")


def test_a_scenarios_input_reference_reaches_every_controller_and_is_checked():
    """``Scenario(input_reference=...)``: the nominal, compensated and oracle controllers all charge
    ``R`` against it (their loops' costs too), the warm start takes its first row as the input at
    rest, and a wrong shape, a non-finite value or a value outside the input bounds is refused."""
    base = physical()
    u = np.linspace(-2.0, 2.0, base.steps + 25)[:, None]
    sc = replace(base, input_reference=u)
    cfg = tiny(steps=6, horizon=5)
    b = make_baselines(cfg, sc)
    trajs, Zs, Ys = collect_all(cfg, sc)
    fitted = fit_esn(cfg, sc, Zs, Ys, trajs=trajs)
    comp = make_compensated(fitted.config, sc, fitted.net, fitted.stats, Ys)
    for ctrl in (b.nominal, b.oracle, nominal_controller(sc), comp):
        np.testing.assert_array_equal(ctrl.input_reference_at(np.arange(3)), u[:3])
    tr = run_closed_loop(sc.plant, b.nominal, sc.x0, 6)
    du = tr.u - u[:6]
    np.testing.assert_allclose(tr.stage_cost, np.einsum("ti,ij,tj->t", tr.x[:6] - sc.reference, sc.settings.Q,
                                                        tr.x[:6] - sc.reference) + 0.1 * du[:, 0] ** 2, rtol=1e-12)
    np.testing.assert_array_equal(sc.u_rest, u[0])
    with pytest.raises(ShapeError, match=r"scenario 'physical': input_reference must be \(1,\) or \(T, 1\), got \(4, 2\)"):
        replace(base, input_reference=np.zeros((4, 2)))
    with pytest.raises(ShapeError, match=r"^scenario 'physical': input_reference must be finite, got nan at index "
                                         r"\(1, 0\)$"):
        replace(base, input_reference=np.array([[0.0], [np.nan]]))
    with pytest.raises(ConfigError, match=r"scenario 'physical': input_reference 99.0 at index \(0, 0\) lies outside "
                                          r"the input bounds"):
        replace(base, input_reference=np.array([[99.0]]))


def test_the_scenario_probe_sees_a_changed_plant_and_not_a_switching_plant_left_switched():
    from mpc.experiment.pipeline import probe_changes, scenario_probe
    from mpc.experiment.scenarios import get_scenario
    sc = replace(get_scenario("drift"), x0=np.array([1.0, 0.5]))
    stored = scenario_probe(sc)
    sc.plant.at_step(200)                                              # as phase 1 leaves it: after the change
    assert probe_changes(stored, sc) == ([], [])
    other = replace(sc, plant=SpringDamper(1.0, 12.0, 0.5, k3=0.05, fc=2.0, v_c=0.1, dt=0.1, substeps=10))
    assert probe_changes(stored, other) == ([], ["the plant's step from x0"])
    bigger = replace(get_scenario("two_mass"))
    sizes, _ = probe_changes(stored, bigger)
    assert sizes and sizes[0] == "n_x 2 then, 4 now"


def test_a_phase1_record_that_lost_the_plant_is_learned_from_until_it_was_lost():
    """An unstable plant whose bounded input can hold it only near the origin: from one training start
    the nominal controller loses it (the state runs away), and that record is learned from only up to
    the step where it was three times as far from the reference as it started; ``keep_lost_records``
    learns from all of it; a record that recovers is kept whole."""
    from mpc import LinearModel
    from mpc.experiment import ResultWarning, Scenario
    from mpc.experiment.pipeline import LOST_CUT, lost_the_plant

    plant = LinearModel(torch.tensor([[1.1]], dtype=torch.float64), torch.tensor([[0.05]], dtype=torch.float64))
    sc = Scenario(name="runaway", description="x+ = 1.1 x + 0.05 u, |u| <= 1", plant=plant, nominal=plant,
                  settings=MPCSettings(horizon=5, Q=np.eye(1), R=np.eye(1) * 0.01, u_min=-1.0, u_max=1.0),
                  x0=np.array([0.3]), reference=np.zeros(1), steps=40, B_n=torch.eye(1, dtype=torch.float64),
                  B_z=torch.eye(2, dtype=torch.float64), train_x0=[np.array([2.0])])
    cfg = ExperimentConfig(scenario="runaway", train_states="all")
    with pytest.warns(ResultWarning, match=r"lost the plant in phase 1 from start 1 \[2.0\] \(its state went .* times "
                                           r"as far .*: the residual is learned from its first (\d+) steps"):
        trajs, Zs, Ys = collect_all(cfg, sc)
    kept, head = trajs[1], len(Zs[1])
    assert len(Zs[0]) == 40 and lost_the_plant(sc, trajs[0]) is None and 2 <= head < 40
    assert len(kept.u) == head and np.abs(kept.x[:head]).max() <= LOST_CUT * 2.0 < abs(kept.x[head, 0])
    with warnings.catch_warnings():
        warnings.simplefilter("error", ResultWarning)
        trajs, Zs, Ys = collect_all(cfg.replace(keep_lost_records=True), sc)
    assert [len(Z) for Z in Zs] == [40, 40]
    with pytest.raises(ConfigError, match="keep_lost_records must be true or false, got 'yes'"):
        cfg.replace(keep_lost_records="yes")


def test_a_plant_whose_step_is_not_finite_is_named_when_the_scenario_is_made():
    """A plant stepping to NaN from x0: one line saying so, not an error from inside a batch check."""
    from dataclasses import replace

    from mpc import DynamicsModel, NonFiniteError

    class NanPlant(DynamicsModel):
        n_x, n_u = 2, 1

        def stage(self, x, u, ctx=None):
            return x * float("nan")

    with pytest.raises(NonFiniteError, match=r"^scenario 'physical': the plant's step from x0 at the input at rest "
                                              r"\[0.0\] is not finite, got \[nan, nan\]$"):
        replace(get_scenario("physical"), plant=NanPlant())


def _runaway(train_x0, horizon=5, **kw):
    from mpc import LinearModel
    from mpc.experiment import Scenario

    plant = LinearModel(torch.tensor([[1.1]], dtype=torch.float64), torch.tensor([[0.05]], dtype=torch.float64))
    return Scenario(name="runaway", description="x+ = 1.1 x + 0.05 u, |u| <= 1", plant=plant, nominal=plant,
                    settings=MPCSettings(horizon=horizon, Q=np.eye(1), R=np.eye(1) * 0.01, u_min=-1.0, u_max=1.0),
                    reference=np.zeros(1), steps=40, B_n=torch.eye(1, dtype=torch.float64),
                    B_z=torch.eye(2, dtype=torch.float64), train_x0=train_x0, **{"x0": np.array([0.3]), **kw})


def test_lost_records_x0_kept_whole_a_start_on_the_reference_is_not_lost_and_a_short_head_is_left_out():
    """x0's record is the protocol's: kept whole, with a warning, where it lost the plant (so the
    summary's cost and held-out split stay its own); records that start on the reference and only
    wander are not lost (the calmest record sets the scale); a record lost within a horizon of its
    start is left out."""
    from mpc.experiment import ResultWarning

    cfg = ExperimentConfig(scenario="runaway", train_states="all")
    whole = []
    with pytest.warns(ResultWarning, match=r"from x0 \[2.0\] \(.*\): the protocol's record, learned from whole"):
        trajs, Zs, Ys = collect_all(cfg, _runaway([np.array([0.3])], x0=np.array([2.0])), whole=whole)
    assert [len(Z) for Z in Zs] == [40, 40] and whole[0].cost == trajs[0].cost
    with warnings.catch_warnings():
        warnings.simplefilter("error", ResultWarning)
        sc = replace(_runaway([np.array([0.0])], x0=np.array([0.0])), process_noise=0.01, state_range=np.ones(1))
        _, Zs, _ = collect_all(cfg, sc)
    assert [len(Z) for Z in Zs] == [40, 40]
    with pytest.warns(ResultWarning, match=r"start 1 \[40.0\] \(.*\): left out, lost within a horizon of its start"):
        trajs, Zs, Ys = collect_all(cfg, _runaway([np.array([40.0])], horizon=20), whole=whole)
    assert len(Zs) == 1 and len(whole) == 4                             # lost by step 12, within 20


def test_a_phase1_record_that_diverged_is_learned_from_up_to_its_last_finite_state():
    from mpc import DynamicsModel
    from mpc.experiment import ResultWarning

    class Blowup(DynamicsModel):                                           # x+ = x^2: finite, then inf
        n_x, n_u = 1, 1

        def stage(self, x, u, ctx=None):
            return x * x + 0.0 * u

    base = _runaway([np.array([30.0])])
    sc = replace(base, plant=Blowup())
    cfg = ExperimentConfig(scenario="runaway", train_states="all")
    with pytest.warns(ResultWarning, match=r"start 1 \[30.0\] \(the loop diverged at step \d+\)"):
        trajs, Zs, Ys = collect_all(cfg, sc)
    assert all(t.status == "ok" and len(t.x) == len(t.u) + 1 for t in trajs)
    assert all(bool(torch.isfinite(Y).all()) for Y in Ys)


def test_the_test_set_figure_goes_symmetric_log_where_one_start_is_far_below_zero():
    from mpc.experiment import plotting

    state = lambda m: {"x0": [0.0, 1.0], "recovered_fraction_mean": m, "recovered_fraction_std": 0.01}
    calm = plotting.test_set({"states": [state(0.9), state(0.8), state(None)], "recovered_fraction_mean": 0.85})
    assert calm.axes[0].get_yscale() == "linear"
    wild = plotting.test_set({"states": [state(0.9), state(-786.0)], "recovered_fraction_mean": None})
    assert wild.axes[0].get_yscale() == "symlog" and "symmetric log" in wild.axes[0].get_ylabel()


def test_the_networks_inputs_are_named_by_the_states_and_inputs_that_b_z_picks():
    sc = get_scenario("cstr")
    assert sc.z_names == ("concentration C_A", "temperature T", "coolant T_c")
    mixed = replace(sc, B_z=torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.5, 0.5], [0.0, 0.0, 2.0]], dtype=torch.float64))
    assert mixed.z_names == ("concentration C_A", "z1", "2 coolant T_c")
