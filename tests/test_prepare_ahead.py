"""Steps prepared ahead of their measurement (``prepare_ahead=True``): the QP's two phases, the
controller's preparation against an independent linearisation and solve, the loop's order."""
import copy

import numpy as np
import pytest
import torch
from conftest import compensated_model, ltv_problem

from mpc import (
    ConfigError,
    DynamicsModel,
    MPCController,
    MPCSettings,
    ShapeError,
    SolverFailure,
    make_qp,
    run_closed_loop,
)
from mpc.experiment.scenarios import get_scenario

f64 = torch.float64


def _compensated(**kw):
    return compensated_model(40, residual_bound=torch.tensor([0.5, 2.0], dtype=f64), **kw)


@pytest.mark.parametrize("backend", ["cvxpy", "osqp", "daqp"])
def test_load_then_solve_from_equals_solve(backend):
    """One load serves several initial states, each solved as a fresh QP object would."""
    settings = MPCSettings(horizon=10, u_min=-1.0, u_max=2.0, backend=backend)
    split, whole = make_qp(2, 1, settings), make_qp(2, 1, settings)
    A, B, c, _, r = ltv_problem(0)
    split.load(A, B, c, r)
    for seed in range(1, 4):
        x0 = ltv_problem(seed)[3]
        a, b = split.solve_from(x0), whole.solve(A, B, c, x0, r)
        np.testing.assert_allclose(a.u, b.u, atol=1e-7)
        np.testing.assert_allclose(a.x, b.x, atol=1e-7)
        np.testing.assert_allclose(a.x[0], x0, atol=1e-7)


@pytest.mark.parametrize("backend", ["cvxpy", "osqp", "daqp"])
def test_solve_from_refuses_what_it_cannot_solve(backend):
    qp = make_qp(2, 1, MPCSettings(horizon=10, backend=backend))
    A, B, c, x0, r = ltv_problem(0)
    with pytest.raises(SolverFailure, match="before any load"):
        qp.solve_from(x0)
    qp.load(A, B, c, r)
    with pytest.raises(ShapeError, match=r"x0 \(2,\)"):
        qp.solve_from(np.zeros(3))
    with pytest.raises(SolverFailure, match="x0 holds non-finite"):
        qp.solve_from(np.array([np.nan, 0.0]))
    bad = A.copy()
    bad[3, 0, 1] = np.inf
    with pytest.raises(SolverFailure, match="A holds non-finite"):
        qp.load(bad, B, c, r)
    with pytest.raises(SolverFailure, match="before any load"):       # a failed load leaves nothing to solve
        qp.solve_from(x0)


@pytest.mark.parametrize("jacobians", ["autograd", "analytic"])
def test_prepared_step_solves_the_linearisation_at_the_guess_with_the_readout_of_the_call(jacobians):
    """The prepared call's input is the QP of ``linearize(guess, shifted plan)`` solved from the
    measurement, with the readout as it is at the call (changed after the preparation, as an
    RLS update would), computed here by a second QP object; guess and measurement differ."""
    sc = get_scenario("physical", horizon=10)
    settings = MPCSettings(horizon=10, u_min=-20.0, u_max=20.0)
    model = _compensated(shooting="multiple", jacobians=jacobians)
    ctrl = MPCController(model, settings, sc.reference, terminal_model=sc.nominal, prepare_ahead=True)
    x = torch.tensor([3.0, -1.0], dtype=f64)
    ctrl(x)                                                            # a plan to prepare from
    U = torch.cat([ctrl.plan[1:], ctrl.plan[-1:]])
    X = torch.cat([ctrl.states[1:], ctrl.states[-1:]])
    guess, measured = torch.tensor([2.5, -1.6], dtype=f64), torch.tensor([2.6, -1.5], dtype=f64)
    assert ctrl.prepare(guess)
    model.esn.w_out.add_(0.05 * torch.randn(model.esn.w_out.shape, generator=torch.Generator().manual_seed(5),
                                            dtype=f64))
    lin = model.linearize(guess, U, X)
    ref = make_qp(2, 1, settings, ctrl.qp.P_f).solve(lin.A.numpy(), lin.B.numpy(), lin.c.numpy(),
                                                     measured.numpy(), sc.reference)
    u = ctrl(measured)
    np.testing.assert_allclose(u.numpy(), ref.u[0], atol=1e-6)
    assert ctrl.stats.prepared_steps == 1 and ctrl.stats.qp_solves == 2
    lin_x = model.linearize(measured, U, X)                            # at the measurement: another input
    other = make_qp(2, 1, settings, ctrl.qp.P_f).solve(lin_x.A.numpy(), lin_x.B.numpy(), lin_x.c.numpy(),
                                                       measured.numpy(), sc.reference)
    assert not np.allclose(other.u[0], ref.u[0], atol=1e-4)


@pytest.mark.parametrize("jacobians", ["autograd", "analytic"])
def test_prepare_then_finish_is_the_multiple_shooting_linearisation(jacobians):
    model = _compensated(shooting="multiple", jacobians=jacobians)
    model.state = 0.3 * torch.randn(40, generator=torch.Generator().manual_seed(2), dtype=f64)
    g = torch.Generator().manual_seed(3)
    x0, U, X = (torch.randn(*s, generator=g, dtype=f64) for s in ((2,), (7, 1), (8, 2)))
    with pytest.raises(ShapeError, match=r"X_guess must be \(8, 2\)"):
        model.prepare_linearization(x0, U, X[:-1])
    part = model.prepare_linearization(x0, U, X)
    a, b = model.finish_linearization(part), model.linearize(x0, U, X)
    for name in ("x", "u", "A", "B", "c"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name), rtol=0, atol=0)


def test_single_shooting_cannot_be_prepared():
    sc = get_scenario("physical", horizon=8)
    model = _compensated()                                             # shooting="single"
    assert not model.preparable
    with pytest.raises(ConfigError, match="shooting='multiple'"):
        MPCController(model, MPCSettings(horizon=8), sc.reference, prepare_ahead=True)
    with pytest.raises(ConfigError, match="shooting='multiple'"):
        model.prepare_linearization(torch.zeros(2, dtype=f64), torch.zeros(8, 1, dtype=f64),
                                    torch.zeros(9, 2, dtype=f64))


def test_linear_and_noise_free_memoryless_loops_are_unchanged():
    """Linear model: the linearisation does not depend on the point. The exact plant as its own
    model: the guess is the next state exactly. Either way the loop is the plain one."""
    sc = get_scenario("physical", horizon=10, steps=25)
    settings = MPCSettings(horizon=10, u_min=-20.0, u_max=20.0)
    for model, iters in ((sc.nominal, 1), (sc.plant, 2)):
        runs = [run_closed_loop(sc.plant, MPCController(model, settings, sc.reference, sqp_iters=iters,
                                                        terminal_model=sc.nominal, prepare_ahead=ahead),
                                sc.x0, 25) for ahead in (False, True)]
        np.testing.assert_allclose(runs[1].u, runs[0].u, atol=1e-9)
        assert runs[1].stats["prepared_steps"] == 24 and len(runs[1].prepare_ms) == 24
        assert runs[0].stats["prepared_steps"] == 0 and len(runs[0].prepare_ms) == 0


def test_compensated_loop_prepares_every_step_after_the_first_and_learns_in_order():
    """The RLS update of transition k -> k+1 still comes before step k+1; each later step is prepared."""
    sc = get_scenario("physical", horizon=8, steps=6)
    settings = MPCSettings(horizon=8, u_min=-20.0, u_max=20.0)
    for ahead in (False, True):
        model = _compensated(shooting="multiple", jacobians="analytic")
        model.learner = rls = model.esn.make_rls(None)
        ctrl = MPCController(model, settings, sc.reference, terminal_model=sc.nominal, prepare_ahead=ahead)
        seen = []

        def counted(real, ctrl=ctrl, seen=seen):
            def call(*args):
                seen.append(ctrl.k)                                     # steps made before this update
                return real(*args)
            return call

        rls.correct, rls.corrected = counted(rls.correct), counted(rls.corrected)   # the numpy path, the compiled one
        traj = run_closed_loop(sc.plant, ctrl, sc.x0, 6)
        assert seen == [1, 2, 3, 4, 5, 6] and traj.stats["rls_updates"] == 6
        assert traj.stats["prepared_steps"] == (5 if ahead else 0) and len(traj.prepare_ms) == 5


def test_failed_preparation_falls_back_to_the_whole_step():
    sc = get_scenario("physical", horizon=8)
    ctrl = MPCController(sc.nominal, MPCSettings(horizon=8), sc.reference, prepare_ahead=True)
    x = torch.tensor([1.0, 0.0], dtype=f64)
    assert not ctrl.prepare()                                          # no plan yet
    ctrl(x)
    assert not ctrl.prepare(torch.tensor([np.nan, 0.0], dtype=f64))
    assert ctrl.stats.preparation_failures == 1
    u = ctrl(x)
    assert torch.isfinite(u).all() and ctrl.stats.prepared_steps == 0 and ctrl.stats.qp_solves == 2
    with pytest.raises(ShapeError, match="x_guess"):
        ctrl.prepare(torch.zeros(3, dtype=f64))
    assert ctrl.prepare()
    ctrl.reset()                                                       # a reset forgets the preparation
    ctrl(x)
    assert ctrl.stats.prepared_steps == 0


def test_nonfinite_linearisation_in_preparation_is_counted(monkeypatch):
    sc = get_scenario("physical", horizon=8)
    ctrl = MPCController(sc.nominal, MPCSettings(horizon=8), sc.reference, prepare_ahead=True)
    x = torch.tensor([1.0, 0.0], dtype=f64)
    ctrl(x)
    real = sc.nominal.linearize

    def broken(*args):
        lin = real(*args)
        lin.A = lin.A.clone()
        lin.A[2, 0, 0] = np.nan
        return lin

    monkeypatch.setattr(sc.nominal, "linearize", broken)
    assert not ctrl.prepare() and ctrl.stats.preparation_failures == 1
    monkeypatch.setattr(sc.nominal, "linearize", real)
    ctrl(x)
    assert ctrl.stats.prepared_steps == 0 and ctrl.stats.solver_failures == 0


def test_prepare_ahead_settings_are_checked():
    sc = get_scenario("physical", horizon=8)
    with pytest.raises(ConfigError, match="prepare_ahead must be a bool"):
        MPCController(sc.nominal, MPCSettings(horizon=8), sc.reference, prepare_ahead=1)

    class SolveOnly:
        Q, R, u_min, u_max = np.eye(2), np.eye(1), None, None

        def solve(self, *args):
            raise AssertionError

    with pytest.raises(ConfigError, match="must implement mpc.qp.QP"):
        MPCController(sc.nominal, MPCSettings(horizon=8), sc.reference, qp=SolveOnly())
    ctrl = MPCController(sc.nominal, MPCSettings(horizon=8), sc.reference)
    ctrl(torch.tensor([1.0, 0.0], dtype=f64))
    assert not ctrl.prepare()                                          # not asked to prepare ahead


def test_shifted_plan_fallback_shifts_the_predicted_states_too():
    """After a step without a new plan, the next linearisation guess is the plan's states shifted
    twice, aligned with the twice-shifted inputs (a memoryless model uses it as its points)."""
    sc = get_scenario("physical", horizon=8)
    guesses = []

    class Recording(DynamicsModel):
        n_x, n_u = 2, 1

        def stage(self, x, u, ctx=None):
            return sc.nominal.stage(x, u)

        def linearize(self, x0, U, X_guess=None):
            guesses.append(None if X_guess is None else X_guess.clone())
            return DynamicsModel.linearize(self, x0, U, X_guess)

    ctrl = MPCController(Recording(), MPCSettings(horizon=8), sc.reference, terminal_model=sc.nominal)
    x = torch.tensor([4.0, 1.0], dtype=f64)
    ctrl(x)
    states = ctrl.states.clone()
    ctrl(torch.tensor([np.nan, 0.0], dtype=f64))                       # no plan: the shifted one applies
    ctrl(x)
    np.testing.assert_array_equal(guesses[-1][:-2].numpy(), states[2:].numpy())


def test_nonfinite_measurement_in_a_prepared_loop_falls_back_and_recovers():
    """A NaN measurement: that step falls back, the preparation after it (from a NaN
    prediction) is refused and counted, and the loop prepares again once measurements are
    finite."""
    sc = get_scenario("physical", horizon=8, steps=12)
    settings = MPCSettings(horizon=8, u_min=-20.0, u_max=20.0)
    model = _compensated(shooting="multiple", jacobians="analytic")
    model.learner = model.esn.make_rls(None)
    ctrl = MPCController(model, settings, sc.reference, terminal_model=sc.nominal, prepare_ahead=True)
    measure = lambda k, x: torch.full_like(x, np.nan) if k == 4 else x
    traj = run_closed_loop(sc.plant, ctrl, sc.x0, 12, measure=measure)
    assert np.all(np.isfinite(traj.x)) and np.all(np.isfinite(traj.u))
    st = traj.stats
    assert st["nonfinite_measurements"] == 1 and st["preparation_failures"] == 1
    assert st["skipped_observations"] == 2 and st["held_states"] == 1   # two transitions spoilt, one held
    assert st["rls_updates"] == 12 - 2 and st["rls_skipped"] == 1
    assert st["prepared_steps"] == 12 - 1 - 2                          # not the first, nor after the NaN


def test_a_warm_up_leaves_the_controller_and_the_model_as_they_were():
    """``warm_up`` runs a plain, a prepared and a learning step and forgets them: the model's readout,
    covariance, reservoir state and counters are unchanged, the controller is as reset leaves it, and
    the loop that follows is the loop without it; a bad state is refused."""
    import copy

    from mpc.experiment import ExperimentConfig
    from mpc.experiment.pipeline import collect_all, fit_esn, make_compensated, scenario_for
    cfg = ExperimentConfig(scenario="physical").replace(reservoir_size=40, steps=25, horizon=8)
    sc = scenario_for(cfg)
    trajs, Zs, Ys = collect_all(cfg, sc)
    f = fit_esn(cfg, sc, Zs, Ys, trajs=trajs)
    runs = []
    for warm in (False, True):
        ctrl = make_compensated(f.config, sc, copy.deepcopy(f.net), f.stats, torch.cat(Ys))
        model = ctrl.model
        model.reset(torch.as_tensor(sc.x0))
        before = (model.esn.w_out.clone(), model.learner.covariance().clone(), model.state.clone(),
                  copy.deepcopy(model.stats))
        if warm:
            ctrl.warm_up(torch.as_tensor(sc.x0))
            assert torch.equal(model.esn.w_out, before[0]) and torch.equal(model.learner.covariance(), before[1])
            assert torch.equal(model.state, before[2]) and model.stats == before[3]
            assert ctrl.k == 0 and ctrl.stats.qp_solves == 0 and ctrl.states is None
        runs.append(run_closed_loop(sc.plant, ctrl, sc.x0, sc.steps))
    np.testing.assert_allclose(runs[1].x, runs[0].x, rtol=1e-7, atol=1e-9)
    with pytest.raises(ShapeError, match=r"warm_up needs a finite state of shape \(2,\)"):
        ctrl.warm_up(torch.tensor([float("nan"), 0.0]))


@pytest.mark.parametrize("trust", [None, "checked"])
def test_learning_after_the_input_leaves_the_feedback_the_qp_solve_alone(trust):
    """With ``learn_after_input`` a prepared call does no model work (the readout is folded in by the
    preparation), each transition is learned once the next input is out (the last one after the
    loop), and what is learned is what the measured data give: a copy of the model fed the
    run's measurements and inputs in order ends with the same readout (and trust weights)."""
    import copy

    from mpc.models.trust import make_trust
    sc = get_scenario("physical", horizon=8, steps=6)
    settings = MPCSettings(horizon=8, u_min=-20.0, u_max=20.0)
    model = _compensated(shooting="multiple", jacobians="analytic", trust=make_trust(trust, horizon=8))
    model.learner = rls = model.esn.make_rls(None)
    twin = copy.deepcopy(model)
    ctrl = MPCController(model, settings, sc.reference, terminal_model=sc.nominal, prepare_ahead=True,
                         learn_after_input=True)
    seen, inside, work = [], [False], []

    def counted(real):
        def call(*args):
            seen.append(ctrl.k)                                         # steps made before this update
            return real(*args)
        return call

    def flagged(real):
        def call(*args):
            inside[0] = True
            try:
                return real(*args)
            finally:
                inside[0] = False
        return call

    def watched(real, name):
        def call(*args):
            work.append((name, inside[0], len(seen)))                  # transitions learned before it
            return real(*args)
        return call

    rls.correct, rls.corrected = counted(rls.correct), counted(rls.corrected)
    ctrl._step = flagged(ctrl._step)
    model.finish_linearization = watched(model.finish_linearization, "finish")
    model.linearize = watched(model.linearize, "linearize")
    traj = run_closed_loop(sc.plant, ctrl, sc.x0, 6)
    assert seen == [2, 3, 4, 5, 6, 6] and traj.stats["rls_updates"] == 6 and len(traj.update_ms) == 6
    assert traj.stats["prepared_steps"] == 5
    # the first step is whole; each later one is finished before the measurement, with every
    # transition but the last one learned (one transition old, not two)
    assert work == [("linearize", True, 0)] + [("finish", False, k) for k in range(5)]
    twin.reset(torch.as_tensor(traj.measured[0]))
    with torch.no_grad():
        for k in range(6):
            y, u = torch.as_tensor(traj.measured[k]), torch.as_tensor(traj.u[k])
            twin.expect(y, u)
            twin.observe(y, u, torch.as_tensor(traj.measured[k + 1]))
    torch.testing.assert_close(twin.esn.w_out, model.esn.w_out, rtol=0, atol=1e-12)
    if trust is not None:
        assert traj.trust is not None
        torch.testing.assert_close(twin.trust_weights, model.trust_weights, rtol=0, atol=1e-12)


def test_learning_after_the_input_changes_nothing_for_a_model_that_does_not_learn():
    sc = get_scenario("physical", horizon=8, steps=12)
    settings = MPCSettings(horizon=8, u_min=-20.0, u_max=20.0)
    import copy
    model = _compensated(shooting="multiple", jacobians="analytic")   # a random readout, held
    runs = [run_closed_loop(sc.plant, MPCController(copy.deepcopy(model), settings, sc.reference,
                                                    terminal_model=sc.nominal, prepare_ahead=True,
                                                    learn_after_input=late), sc.x0, 12) for late in (False, True)]
    np.testing.assert_allclose(runs[1].u, runs[0].u, rtol=0, atol=1e-12)


def test_learning_after_the_input_needs_the_preparation():
    sc = get_scenario("physical", horizon=8)
    with pytest.raises(ConfigError, match="learn_after_input moves the readout's part of a step into its "
                                          "preparation, so it needs prepare_ahead=True"):
        MPCController(sc.nominal, MPCSettings(horizon=8), sc.reference, learn_after_input=True)
    with pytest.raises(ConfigError, match="learn_after_input must be a bool, got 1"):
        MPCController(sc.nominal, MPCSettings(horizon=8), sc.reference, prepare_ahead=True, learn_after_input=1)
    from mpc.experiment import ExperimentConfig
    with pytest.raises(ConfigError, match="learn_after_input .* needs the real-time split"):
        ExperimentConfig().replace(learn_after_input=True, shooting="single")


@pytest.mark.parametrize("backend, change", [("daqp", "readout"), ("osqp", "readout"), ("daqp", "trust")])
def test_jacobians_ahead_solves_the_prepared_slopes_with_the_offsets_of_the_readout_of_the_call(backend, change):
    """With ``jacobians_ahead`` the prepared call's input is the QP of the Jacobians at the guess with
    the readout of the preparation, and offsets such that each stage predicts what the readout of
    the call predicts at its point, solved from the measurement (by a second QP object here)."""
    sc = get_scenario("physical", horizon=10)
    settings = MPCSettings(horizon=10, u_min=-20.0, u_max=20.0, backend=backend)
    model = _compensated(shooting="multiple", jacobians="analytic")
    ctrl = MPCController(model, settings, sc.reference, terminal_model=sc.nominal, prepare_ahead=True,
                         jacobians_ahead=True)
    assert hasattr(ctrl.qp, "load_offsets") == (backend == "daqp")
    x = torch.tensor([3.0, -1.0], dtype=f64)
    ctrl(x)
    U = torch.cat([ctrl.plan[1:], ctrl.plan[-1:]])
    X = torch.cat([ctrl.states[1:], ctrl.states[-1:]])
    guess, measured = torch.tensor([2.5, -1.6], dtype=f64), torch.tensor([2.6, -1.5], dtype=f64)
    assert ctrl.prepare(guess)
    before = model.linearize(guess, U, X)                              # the preparation's readout
    if change == "readout":                                            # as an RLS update would, in place
        model.esn.w_out.add_(0.05 * torch.randn(model.esn.w_out.shape, generator=torch.Generator().manual_seed(5),
                                                dtype=f64))
    else:                                                              # new trust weights: a new B_n
        model._set_tau(torch.tensor([0.3, 0.8], dtype=f64))
    after = model.linearize(guess, U, X)                               # the call's readout
    xu = torch.cat([after.x[:-1], after.u], dim=1)
    J0, J1 = torch.cat([before.A, before.B], -1), torch.cat([after.A, after.B], -1)
    c = after.c + torch.matmul(J1 - J0, xu[:, :, None])[:, :, 0]         # fx of the call's readout - J0 xu
    qp = make_qp(2, 1, settings, ctrl.qp.P_f)
    ref = qp.solve(before.A.numpy(), before.B.numpy(), c.numpy(), measured.numpy(), sc.reference)
    full = make_qp(2, 1, settings, ctrl.qp.P_f).solve(after.A.numpy(), after.B.numpy(), after.c.numpy(),
                                                      measured.numpy(), sc.reference)
    u = ctrl(measured)
    np.testing.assert_allclose(u.numpy(), ref.u[0], atol=1e-6)
    assert not np.allclose(full.u[0], ref.u[0], atol=1e-4)              # the call's own slopes plan otherwise
    assert ctrl.stats.prepared_steps == 1 and ctrl.stats.qp_solves == 2


def test_fresh_offsets_compiled_and_by_the_readout_agree(monkeypatch):
    from mpc.models import kernels
    model = _compensated(shooting="multiple", jacobians="analytic")
    g = torch.Generator().manual_seed(3)
    x0, U, X = (torch.randn(*s, generator=g, dtype=f64) for s in ((2,), (7, 1), (8, 2)))
    lin = model.finish_linearization(model.prepare_linearization(x0, U, X))
    compiled = model.fresh_offsets(model.prepare_linearization(x0, U, X), lin)
    monkeypatch.setattr(kernels, "ENABLED", False)
    reference = model.fresh_offsets(model.prepare_linearization(x0, U, X), lin)
    np.testing.assert_allclose(compiled(), lin.c.numpy(), rtol=0, atol=1e-12)   # the same readout: the same offsets
    model.esn.w_out.mul_(1.5)
    np.testing.assert_allclose(compiled(), reference(), rtol=0, atol=1e-12)
    assert not np.allclose(compiled(), lin.c.numpy(), atol=1e-6)


def test_jacobians_ahead_loop_prepares_before_the_model_learns():
    """In the loop a controller with ``jacobians_ahead`` is prepared before each update and called after
    it: every transition is learned before the next call, as without it."""
    sc = get_scenario("physical", horizon=8, steps=6)
    settings = MPCSettings(horizon=8, u_min=-20.0, u_max=20.0, backend="daqp")
    model = _compensated(shooting="multiple", jacobians="analytic")
    model.learner = rls = model.esn.make_rls(None)
    ctrl = MPCController(model, settings, sc.reference, terminal_model=sc.nominal, prepare_ahead=True,
                         jacobians_ahead=True)
    order = []
    real_prepare, real_correct = ctrl.prepare, rls.corrected
    ctrl.prepare = lambda *a: (order.append("prepare"), real_prepare(*a))[1]
    rls.corrected = lambda: (order.append("learn"), real_correct())[1]
    traj = run_closed_loop(sc.plant, ctrl, sc.x0, 6)
    assert order == ["prepare", "learn"] * 5 + ["learn"]
    assert traj.stats["prepared_steps"] == 5 and traj.stats["rls_updates"] == 6


def test_jacobians_ahead_settings_are_checked():
    from mpc.experiment import ExperimentConfig
    sc = get_scenario("physical", horizon=8)
    with pytest.raises(ConfigError, match="jacobians_ahead folds the readout .* needs prepare_ahead=True"):
        MPCController(_compensated(shooting="multiple"), MPCSettings(horizon=8), sc.reference, jacobians_ahead=True)
    with pytest.raises(ConfigError, match="jacobians_ahead and learn_after_input exclude each other"):
        MPCController(_compensated(shooting="multiple"), MPCSettings(horizon=8), sc.reference, prepare_ahead=True,
                      learn_after_input=True, jacobians_ahead=True)
    with pytest.raises(ConfigError, match="needs a model that forms the offsets again .* LinearModel does not"):
        MPCController(sc.nominal, MPCSettings(horizon=8), sc.reference, prepare_ahead=True, jacobians_ahead=True)
    memory = _compensated(shooting="multiple", jacobians="memory")
    with pytest.raises(ConfigError, match="a model linearised through its memory couples the stages"):
        MPCController(memory, MPCSettings(horizon=8), sc.reference, prepare_ahead=True, jacobians_ahead=True,
                      qp=make_qp(2, 1, MPCSettings(horizon=8), memory=True))
    for bad, match in (({"shooting": "single"}, "needs the real-time split"),
                       ({"jacobians": "memory"}, "couple the stages"),
                       ({"residual": "linear"}, "is linearised at the measurement"),
                       ({"learn_after_input": True}, "exclude each other")):
        with pytest.raises(ConfigError, match=match):
            ExperimentConfig().replace(jacobians_ahead=True, **bad)


@pytest.mark.parametrize("compiled", [True, False])
def test_condensed_load_offsets_is_a_load_with_the_new_offsets(compiled, monkeypatch):
    from mpc.qp import kernels
    monkeypatch.setattr(kernels, "ENABLED", compiled)
    settings = MPCSettings(horizon=10, u_min=-1.0, u_max=2.0, backend="daqp")
    qp, fresh = make_qp(2, 1, settings), make_qp(2, 1, settings)
    with pytest.raises(SolverFailure, match="load_offsets needs stage models loaded first"):
        qp.load_offsets(np.zeros((10, 2)))
    A, B, c, x0, r = ltv_problem(0)
    c1 = ltv_problem(1)[2]
    qp.load(A, B, c, r)
    qp.load_offsets(c1)
    a, b = qp.solve_from(x0), fresh.solve(A, B, c1, x0, r)
    np.testing.assert_allclose(a.u, b.u, atol=1e-9)
    np.testing.assert_allclose(a.x, b.x, atol=1e-9)
    with pytest.raises(ShapeError, match=r"c must have shape \(10, 2\)"):
        qp.load_offsets(np.zeros((9, 2)))
    bad = A.copy()
    bad[3, 0, 1] = np.inf
    with pytest.raises(SolverFailure):
        qp.load(bad, B, c, r)
    with pytest.raises(SolverFailure, match="load_offsets needs stage models loaded first"):   # not the stale A
        qp.load_offsets(c1)


def test_the_products_formed_ahead_give_the_updated_readouts_finishing():
    """``W0 + s g'``'s finishing from the products of ``[W0; g]`` formed before ``s`` is known equals the
    finishing of the updated readout itself (the reference, :func:`~mpc.models.kernels.finish`), and the
    bitwise check of the update tells that readout from any other."""
    from mpc.models import kernels
    model = _compensated(shooting="multiple", jacobians="analytic")
    gen = torch.Generator().manual_seed(11)
    x0, U, X = (torch.randn(*s, generator=gen, dtype=f64) for s in ((2,), (7, 1), (8, 2)))
    rec = model.prepare_linearization(x0, U, X)
    W0 = model.esn.w_out.numpy().copy()
    g = torch.randn(W0.shape[1], generator=gen, dtype=f64).numpy()
    s = np.array([0.3, -0.7])
    W1 = W0.copy()
    W1 += np.multiply.outer(s, g)                                     # as the RLS correction forms it
    assert kernels.updated_by(W1, W0, s, g) and not kernels.updated_by(W1, W0, 1.001 * s, g)
    assert not kernels.updated_by(W0, W0, s, g) and kernels.updated_by(W0, W0, np.zeros(2), g)
    d0, inner0 = kernels.ahead_products(rec.Phi.numpy(), W0, g, rec.dphi.numpy())
    b = model.residual_bound.numpy()
    sign, floor = (t.numpy() for t in model._gain_floor) if model.input_gain_floor is not None else (None, None)
    rest = (rec.nom.numpy(), model.B_n.numpy(), b)
    tail = (rec.f.M.numpy(), rec.xu.numpy(), sign, floor)
    after = kernels.finish_after(d0, inner0, s, *rest, *tail)
    ref = kernels.finish(rec.Phi.numpy(), W1, *rest, rec.dphi.numpy(), *tail)
    for a, r in zip(after[:4], ref[:4]):
        np.testing.assert_allclose(a, r, rtol=1e-12, atol=1e-12)
    assert after[4] == ref[4]
    still = kernels.finish_after(*kernels.ahead_products(rec.Phi.numpy(), W0, np.zeros_like(g), rec.dphi.numpy()),
                                 np.zeros(2), *rest, *tail)                          # no update pending
    for a, r in zip(still[:4], kernels.finish(rec.Phi.numpy(), W0, *rest, rec.dphi.numpy(), *tail)[:4]):
        np.testing.assert_allclose(a, r, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("jacobians, floor", [("autograd", None), ("analytic", None), ("autograd", 0.7)])
def test_fold_ahead_plans_as_the_default_and_finishes_from_the_products_formed_ahead(jacobians, floor):
    """A learning loop with ``fold_ahead``: prepared before each update, called after it, every call
    finished from the products formed ahead (the readout checked to be the prepared one plus the
    update), and the inputs those of the default controller to rounding."""
    from mpc.models import kernels
    from mpc.models.compensated import CompensatedModel
    sc = get_scenario("physical", horizon=8, steps=12)
    settings = MPCSettings(horizon=8, u_min=-20.0, u_max=20.0, backend="daqp")
    runs, used = {}, {False: [], True: []}
    real = kernels.finish_after_from
    for ahead in (False, True):
        torch.manual_seed(4)                                            # the same readout and live state
        model = _compensated(shooting="multiple", jacobians=jacobians, input_gain_floor=floor)
        model.learner = model.esn.make_rls(None)
        ctrl = MPCController(model, settings, sc.reference, terminal_model=sc.nominal, prepare_ahead=True,
                             fold_ahead=ahead)
        assert ctrl.prepares_before_learning == ahead

        def spy(W, s, B_n, args, ahead=ahead):
            kept = real(W, s, B_n, args)
            used[ahead].append(kept != kernels.NOT_THE_UPDATE and bool(np.any(s != 0)))   # an update taken
            return kept
        kernels.finish_after_from = spy
        try:
            runs[ahead] = run_closed_loop(sc.plant, ctrl, sc.x0, 12)
        finally:
            kernels.finish_after_from = real
        assert runs[ahead].stats["prepared_steps"] == 11 and runs[ahead].stats["rls_updates"] == 12
    assert isinstance(model, CompensatedModel)
    assert used == {False: [], True: [True] * 11}                        # the default forms nothing ahead
    if floor is not None:
        assert model.stats.input_gains_kept > 0                              # the floor's branch ran
    np.testing.assert_allclose(runs[True].u, runs[False].u, rtol=0, atol=1e-10)
    np.testing.assert_allclose(runs[True].x, runs[False].x, rtol=0, atol=1e-10)


def test_fold_ahead_falls_back_to_the_whole_fold_when_the_readout_changed_otherwise():
    """A readout changed after the preparation by anything but the pending update is folded in whole."""
    sc = get_scenario("physical", horizon=8)
    settings = MPCSettings(horizon=8, u_min=-20.0, u_max=20.0, backend="daqp")
    model = _compensated(shooting="multiple", jacobians="analytic")
    ctrl = MPCController(model, settings, sc.reference, terminal_model=sc.nominal, prepare_ahead=True,
                         fold_ahead=True)
    ctrl(torch.tensor([3.0, -1.0], dtype=f64))
    U = torch.cat([ctrl.plan[1:], ctrl.plan[-1:]])
    X = torch.cat([ctrl.states[1:], ctrl.states[-1:]])
    guess = torch.tensor([2.5, -1.6], dtype=f64)
    rec = model.prepare_linearization(guess, U, X, ahead=True)
    assert rec.ahead is not None and not rec.ahead[1].any()              # no update pending: a gain of 0
    model.esn.w_out.mul_(1.2)                                            # not an RLS update
    assert model._ahead_s(rec, model.esn.w_out.numpy()) is None
    assert model.finish_arrays(rec) is None                              # nor in the compiled finishing's check
    assert copy.deepcopy(rec).finishing is None                          # views of this model: a copy drops them
    lin = model.finish_linearization(rec)
    ref = model.linearize(guess, U, X)
    for a, r in ((lin.A, ref.A), (lin.B, ref.B), (lin.c, ref.c)):
        np.testing.assert_allclose(a.numpy(), r.numpy(), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("model, kw, match", [
    ("compensated", {}, "fold_ahead forms the readout's products in the preparation, so it needs prepare_ahead"),
    ("compensated", {"prepare_ahead": True, "jacobians_ahead": True}, "fold_ahead and jacobians_ahead exclude"),
    ("compensated", {"prepare_ahead": True, "learn_after_input": True}, "fold_ahead and learn_after_input exclude"),
    ("nominal", {"prepare_ahead": True}, "fold_ahead needs a model whose preparation .* LinearModel does not"),
    ("compensated", {"prepare_ahead": True, "fold_ahead": 1}, "fold_ahead must be a bool, got 1"),
    ("graph", {"prepare_ahead": True}, "the 'graph' Jacobians read out at the measurement"),
])
def test_fold_ahead_controllers_are_checked(model, kw, match):
    sc = get_scenario("physical", horizon=8)
    m = sc.nominal if model == "nominal" else _compensated(shooting="multiple", **(
        {"jacobians": model} if model != "compensated" else {}))
    with pytest.raises(ConfigError, match=match):
        MPCController(m, MPCSettings(horizon=8), sc.reference, **({"fold_ahead": True} | kw))


@pytest.mark.parametrize("bad, match", [({"shooting": "single"}, "needs the real-time split"),
                                        ({"jacobians": "memory"}, "read out at the measurement"),
                                        ({"residual": "linear"}, "is linearised at the measurement"),
                                        ({"learn_after_input": True}, "exclude each other"),
                                        ({"fold_ahead": 1}, "fold_ahead must be true or false")])
def test_fold_ahead_settings_are_checked(bad, match):
    from mpc.experiment import ExperimentConfig
    with pytest.raises(ConfigError, match=match):
        ExperimentConfig().replace(**({"fold_ahead": True} | bad))


@pytest.mark.parametrize("floor", [None, 0.7])
def test_the_finishing_as_arrays_is_the_linearisation_to_the_bit(floor):
    """``finish_arrays`` gives ``finish_linearization``'s ``A, B, c`` with the same bits, for a pass prepared
    ahead and its pending update taken; ``None`` where the products were not formed ahead or the
    readout changed otherwise (the controller then loads the linearisation)."""
    import copy
    sc = get_scenario("physical", horizon=8)
    model = _compensated(shooting="multiple", jacobians="analytic", input_gain_floor=floor)
    model.learner = model.esn.make_rls(None)
    gen = torch.Generator().manual_seed(5)
    x0, U, X = (torch.randn(*s, generator=gen, dtype=f64) for s in ((2,), (8, 1), (9, 2)))
    model.reset(x0)
    u = torch.tensor([0.4], dtype=f64)
    model.expect(x0, u)                                                  # an update pending: its gain ahead
    rec = model.prepare_linearization(x0, U, X, ahead=True)
    twin = copy.deepcopy(model), copy.deepcopy(rec)
    model.observe(x0, u, sc.plant.stage(x0, u))
    twin[0].observe(x0, u, sc.plant.stage(x0, u))
    A, B, c = model.finish_arrays(rec)
    lin = twin[0].finish_linearization(twin[1])
    for a, r in ((A, lin.A), (B, lin.B), (c, lin.c)):
        assert np.array_equal(a, r.numpy())
    assert model.stats.input_gains_kept == twin[0].stats.input_gains_kept
    assert model.finish_arrays(rec) is None                              # its buffers served one call
    assert model.finish_arrays(model.prepare_linearization(x0, U, X)) is None   # nothing formed ahead
    again = model.prepare_linearization(x0, U, X, ahead=True)
    model.esn.w_out.mul_(1.1)                                            # not the update: the whole fold
    assert model.finish_arrays(again) is None


def test_trust_weights_that_did_not_move_keep_the_planning_input_matrix():
    """Along a learning loop with the checked trust, the model plans with ``B_n_full diag(tau)`` of the
    weights it reports at every step, whether or not they moved (unmoved weights keep ``B_n``)."""
    from mpc.models.trust import make_trust
    sc = get_scenario("physical", horizon=8, steps=30)
    settings = MPCSettings(horizon=8, u_min=-20.0, u_max=20.0, backend="daqp")
    model = _compensated(shooting="multiple", jacobians="analytic", trust=make_trust("checked"))
    model.learner = model.esn.make_rls(None)
    ctrl = MPCController(model, settings, sc.reference, terminal_model=sc.nominal, prepare_ahead=True,
                         fold_ahead=True)
    seen = []

    def check(k, rec):
        assert torch.equal(model.B_n, model.B_n_full * model.trust_weights)
        seen.append(rec["trust"].tolist())
    run_closed_loop(sc.plant, ctrl, sc.x0, 30, callback=check)
    assert any(a == b for a, b in zip(seen, seen[1:])) and any(a != b for a, b in zip(seen, seen[1:]))
