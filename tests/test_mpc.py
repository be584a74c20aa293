"""The controller and the closed loop: references, fallbacks, divergence, learning through the model."""
import warnings
from dataclasses import replace

import numpy as np
import pytest
import torch
from conftest import compensated_model

from esn_torch import ESN
from mpc import (
    CompensatedModel,
    ConfigError,
    DynamicsModel,
    LinearModel,
    MPCController,
    MPCSettings,
    ShapeError,
    SolverFailure,
    run_closed_loop,
)
from mpc.experiment.plants import euler_spring_damper
from mpc.experiment.scenarios import get_scenario
from mpc.loop import bound_violation, state_violations, violation_scale, violation_summary, worst_bound_state
from mpc.models import MultipleShooting, SingleShooting

f64 = torch.float64


def test_oracle_on_linear_plant_matches_nominal():
    """The generic autograd linearisation with SQP on a linear plant plans what the linear model does."""
    lin = euler_spring_damper(1.0, 10.0, 0.5, 0.1)
    settings = MPCSettings(horizon=10, u_min=-20, u_max=20)
    a = run_closed_loop(lin, MPCController(lin, settings, np.zeros(2)), [10.0, 0.0], 20)

    class Memoryless(LinearModel):  # the generic autograd path on a linear model
        linearize = DynamicsModel.linearize

    b = run_closed_loop(lin, MPCController(Memoryless(lin.A, lin.B), settings, np.zeros(2), sqp_iters=3,
                                           terminal_model=lin), [10.0, 0.0], 20)
    np.testing.assert_allclose(a.u, b.u, atol=1e-6)
    assert a.prediction_rmse < 1e-12 and np.abs(a.u).max() > 1.0


def test_solver_failure_falls_back_and_loop_goes_on(monkeypatch):
    sc = get_scenario("physical", horizon=8, steps=12)
    ctrl = MPCController(sc.nominal, sc.settings, sc.reference)
    real = ctrl.qp.solve_from
    calls = {"n": 0}

    def flaky(*args):
        calls["n"] += 1
        if calls["n"] in (3, 4, 9):
            raise SolverFailure("injected")
        return real(*args)

    monkeypatch.setattr(ctrl.qp, "solve_from", flaky)
    traj = run_closed_loop(sc.plant, ctrl, sc.x0, 12)
    assert traj.stats["solver_failures"] == 3 and traj.stats["fallbacks"] == 3
    assert np.all(np.isfinite(traj.x)) and len(traj.u) == 12 and traj.status == "ok"


def test_osqp_backend_in_the_closed_loop_matches_cvxpy():
    sc = get_scenario("physical", horizon=10, steps=15)
    model = compensated_model(40)
    trajs = []
    for backend in ("cvxpy", "osqp"):
        settings = MPCSettings(horizon=10, u_min=-20.0, u_max=20.0, backend=backend)
        trajs.append(run_closed_loop(sc.plant, MPCController(model, settings, sc.reference), sc.x0, 15))
    np.testing.assert_allclose(trajs[0].u, trajs[1].u, atol=1e-5)


def test_multiple_shooting_sqp_converges_to_the_single_shooting_plan():
    """Where SQP converges the defects are closed, so both reach the same plan."""
    bound = torch.tensor([0.4, 0.6], dtype=f64)
    settings = MPCSettings(horizon=8, u_min=-20.0, u_max=20.0, backend="osqp")
    model = compensated_model(40, residual_bound=bound, jacobians="analytic")
    model.esn.w_out.mul_(0.03)                    # mild enough for full-step SQP to converge
    plans = []
    for shooting in (SingleShooting(), MultipleShooting()):
        model.shooting = shooting
        ctrl = MPCController(model, settings, np.zeros(2), sqp_iters=60, sqp_tol=1e-10)
        ctrl(torch.tensor([3.0, -1.0], dtype=f64))
        assert ctrl.stats.sqp_iterations[-1] < 60, "SQP must converge for the comparison to mean anything"
        plans.append(ctrl.plan)
    np.testing.assert_allclose(plans[1].numpy(), plans[0].numpy(), atol=1e-6)


def test_relative_sqp_tolerance_is_the_absolute_one_in_units_of_the_input_range():
    """``sqp_rel_tol = t`` on inputs of range 40 stops each step where ``sqp_tol = 40 t`` does (the
    same SQP iterations, step by step), and iterates less than with no tolerance."""
    sc = get_scenario("physical", horizon=8)
    settings = MPCSettings(horizon=8, u_min=-20.0, u_max=20.0, backend="daqp")
    runs = {}
    for name, tols in (("rel", dict(sqp_rel_tol=0.005)), ("abs", dict(sqp_tol=0.2)), ("none", {})):
        ctrl = MPCController(sc.plant, settings, sc.reference, sqp_iters=4, terminal_model=sc.nominal, **tols)
        run_closed_loop(sc.plant, ctrl, sc.x0, 25)
        runs[name] = ctrl.stats.sqp_iterations
    assert ctrl.input_range.tolist() == [40.0]
    assert runs["rel"] == runs["abs"]
    assert sum(runs["rel"]) < sum(runs["none"]) == 4 * 25 and max(runs["rel"]) > 1
    with pytest.raises(ConfigError, match="sqp_rel_tol must be a finite number >= 0"):
        MPCController(sc.plant, settings, sc.reference, sqp_rel_tol=-0.1)


class Runaway(DynamicsModel):
    """x_next = 3 x + u: unstable, and the input cannot hold it beyond |x| > 1/2 (|u| <= 1)."""

    n_x, n_u = 1, 1

    def stage(self, x, u, ctx=None):
        return 3.0 * x + u


def test_the_loop_runs_on_one_thread_and_gives_the_threads_back():
    """The per-step work is small: by default BLAS and torch run on one thread inside the loop
    (where a busy machine's other processes would stall a parallel region), as they were after it."""
    from threadpoolctl import threadpool_info

    sc = get_scenario("physical", horizon=5, steps=3)
    seen = []

    def record(k, rec):
        seen.append((torch.get_num_threads(), {i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}))

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        run_closed_loop(sc.plant, MPCController(sc.nominal, sc.settings, sc.reference), sc.x0, 3, callback=record)
        assert seen and all(t == 1 and b <= {1} for t, b in seen)
        assert torch.get_num_threads() == 2
        seen.clear()
        run_closed_loop(sc.plant, MPCController(sc.nominal, sc.settings, sc.reference), sc.x0, 3, callback=record,
                        threads=None)
        assert all(t == 2 for t, _ in seen)
        for bad in (0, 1.5, True, "2"):
            with pytest.raises(ConfigError, match=r"threads must be an int >= 1 or None, got"):
                run_closed_loop(sc.plant, MPCController(sc.nominal, sc.settings, sc.reference), sc.x0, 3, threads=bad)
    finally:
        torch.set_num_threads(before)


def test_a_diverging_loop_stops_and_says_so():
    settings = MPCSettings(horizon=5, Q=np.eye(1), R=np.eye(1), u_min=-1.0, u_max=1.0)
    ctrl = MPCController(Runaway(), settings, np.zeros(1))
    traj = run_closed_loop(Runaway(), ctrl, [2.0], 1000)
    assert traj.status == "diverged" and traj.diverged and 0 < traj.diverged_at < 1000
    assert len(traj.u) == traj.diverged_at and np.all(np.isfinite(traj.x))
    assert traj.cost == float("inf")
    summary = traj.summary()
    assert summary["status"] == "diverged" and summary["cost"] is None and summary["diverged_at"] == traj.diverged_at


def test_bound_violation_against_values_worked_out_by_hand():
    x = np.array([[0.0, 0.0], [1.5, -0.2], [0.5, -3.0], [-2.5, 9.0]])
    lo, hi = np.array([-1.0, -2.0]), np.array([1.0, np.inf])            # the second state has no upper bound
    np.testing.assert_allclose(bound_violation(x, lo, hi), [0.0, 0.5, 1.0, 1.5])
    np.testing.assert_allclose(bound_violation(x, None, np.array([np.inf, 0.0])), [0.0, 0.0, 0.0, 9.0])
    assert bound_violation(x, None, None) is None and bound_violation(x, np.full(2, -np.inf), None) is None
    worst = lambda x, lo, hi: worst_bound_state(state_violations(x, lo, hi), violation_scale(lo, hi, 2))
    np.testing.assert_allclose(state_violations(x, lo, hi), [1.5, 1.0])   # each state's largest, after the start
    assert worst(x, lo, hi) == 0                                         # 1.5 of a width 2 before 1.0 of a bound 2
    assert worst(x, None, np.array([np.inf, 0.0])) == 1 and worst(x, None, None) is None
    assert worst(x[:2], np.array([-1.0, -2.0]), np.array([2.0, 1.0])) is None   # only the start


def test_states_in_other_units_are_compared_for_their_bounds_scale():
    """A position 0.05 m past a bound +-0.1 m is named before a pressure 2,000 Pa past +-9 MPa, and the
    largest violation is the position's, in metres (by raw size the pressure hid it)."""
    x = np.array([[0.0, 0.0], [0.15, 9.002e6], [0.0, 0.0]])
    lo, hi = np.array([-0.1, -9e6]), np.array([0.1, 9e6])
    by = state_violations(x, lo, hi)
    np.testing.assert_allclose(by, [0.05, 2000.0], rtol=1e-9)
    state = worst_bound_state(by, violation_scale(lo, hi, 2))
    assert state == 0
    s = violation_summary(bound_violation(x, lo, hi), state, by)
    assert s["state_bound_violation_max"] == pytest.approx(0.05) and s["state_bound_violation_state"] == 0
    assert s["state_bound_violation_by_state"] == pytest.approx([0.05, 2000.0])
    np.testing.assert_allclose(violation_scale(np.array([-1.0, 0.0, -np.inf]), np.array([3.0, np.inf, np.inf]), 3,
                                               [np.nan, 5.0, 0.0]), [4.0, 5.0, 0.0])   # width, range, none


def test_a_violation_within_rounding_is_none():
    """A state that sits on its bound to rounding (3.6e-15 over it) has left it by 0 on 0 steps, not by
    3.6e-15."""
    assert violation_summary(np.array([0.0, 3.6e-15, 0.0])) == {"state_bound_violation_max": 0.0,
                                                                "state_bound_violation_steps": 0}
    assert violation_summary(np.array([0.0, 0.3]), 1)["state_bound_violation_state"] == 1
    x = np.array([[0.0, 0.0], [0.1 + 1e-12, 9e6 + 1e-4], [0.0, 9e6 + 1.0]])   # rounding at 9 MPa is 1e-4 Pa
    lo, hi = np.array([-0.1, -9e6]), np.array([0.1, 9e6])
    np.testing.assert_allclose(bound_violation(x, lo, hi), [0.0, 0.0, 1.0])    # within 1e-9 of the bound's size
    np.testing.assert_allclose(state_violations(x, lo, hi), [0.0, 1.0])


def test_a_loop_records_how_far_the_true_state_left_the_state_bounds():
    lin = euler_spring_damper(1.0, 10.0, 0.5, 0.1)
    soft = MPCSettings(horizon=10, u_min=-5, u_max=5, x_min=[-np.inf, -4.0], x_max=[np.inf, 4.0])
    traj = run_closed_loop(lin, MPCController(lin, soft, np.zeros(2)), [10.0, 0.0], 30)
    speed_over = np.maximum(np.abs(traj.x[:, 1]) - 4.0, 0.0)            # |v| <= 4 cannot hold from x0 = 10
    np.testing.assert_allclose(traj.bound_violation, speed_over)
    s = traj.summary()
    assert speed_over.max() > 0 and s["state_bound_violation_max"] == pytest.approx(speed_over[1:].max())
    assert s["state_bound_violation_steps"] == int((speed_over[1:] > 1e-9).sum())
    assert s["state_bound_violation_state"] == 1                         # the speed, not the position
    assert violation_summary(np.array([5.0, 0.0, 0.2, 0.0])) == {"state_bound_violation_max": 0.2,
                                                                 "state_bound_violation_steps": 1}   # not the start
    free = run_closed_loop(lin, MPCController(lin, MPCSettings(horizon=10), np.zeros(2)), [10.0, 0.0], 5)
    assert free.bound_violation is None and "state_bound_violation_max" not in free.summary()


def test_online_learning_in_the_loop_equals_ridge_on_all_the_data():
    """The model learns by itself: after the loop its readout is the ridge fit on the training data
    and every transition of the loop together (RLS with forgetting 1 continues the fit exactly)."""
    sc = get_scenario("physical", horizon=8, steps=30)
    esn = ESN(3, 2, 40, seed=1, dtype=f64, ridge=0.5, start="zero")
    g = torch.Generator().manual_seed(0)
    Z0, Y0 = torch.randn(50, 3, generator=g, dtype=f64), 0.1 * torch.randn(50, 2, generator=g, dtype=f64)
    stats = esn.fit(Z0, Y0)
    model = CompensatedModel(sc.nominal, esn, sc.B_n, sc.B_z, learner=esn.make_rls(stats))
    traj = run_closed_loop(sc.plant, MPCController(model, sc.settings, sc.reference), sc.x0, 30)
    assert traj.stats["rls_updates"] == 30 and model.learns
    X = torch.as_tensor(traj.x)
    U = torch.as_tensor(traj.u)
    Z1 = torch.cat([X[:-1], U], 1) @ sc.B_z.T
    Y1 = X[1:] - sc.nominal.stage(X[:-1], U)
    ref = ESN(3, 2, 40, seed=1, dtype=f64, ridge=0.5, start="zero")                   # the same draw, fitted from scratch
    phi0 = ref.features(ref.run_reservoir(Z0), Z0)
    phi1 = ref.features(ref.run_reservoir(Z1), Z1)                      # the loop's reservoir started at zero too
    Phi, Y = torch.cat([phi0, phi1]), torch.cat([Y0, Y1])
    W = torch.linalg.solve(Phi.T @ Phi + 0.5 * torch.eye(Phi.shape[1], dtype=f64), Phi.T @ Y).T
    torch.testing.assert_close(esn.w_out, W, rtol=1e-7, atol=1e-9)
    assert (W - ridge_of(phi0, Y0, 0.5)).abs().max() > 1e-3, "the loop's data must have changed the readout"


def ridge_of(phi, y, beta):
    return torch.linalg.solve(phi.T @ phi + beta * torch.eye(phi.shape[1], dtype=f64), phi.T @ y).T


def test_reset_of_a_warm_started_model_needs_the_initial_state():
    model = compensated_model(20)
    warm = CompensatedModel(model.nominal, ESN(3, 2, 20, dtype=f64, start="warm"), model.B_n, model.B_z,
                            u_rest=torch.tensor([1.0], dtype=f64))
    with pytest.raises(Exception, match="needs the run's initial state"):
        warm.reset()
    x0 = torch.tensor([2.0, -1.0], dtype=f64)
    warm.reset(x0)
    z = torch.cat([x0, torch.tensor([1.0], dtype=f64)])                 # B_z = I: z = [x0; u_rest]
    torch.testing.assert_close(warm.state, warm.esn.step(z, warm.state), rtol=0, atol=1e-9)


def test_the_closed_loop_figure_labels_the_trust_weights_by_the_names_given():
    from mpc.experiment import plotting
    from mpc.loop import Trajectory
    T = 4
    tr = Trajectory(np.zeros((T + 1, 2)), np.zeros((T, 1)), np.zeros((T, 2)), np.zeros(T), np.zeros(T), np.zeros(0),
                    trust=np.ones((T, 2)))
    fig = plotting.fig4({"compensated": tr}, 0.1, ("angle", "rate"), ("torque",), output_names=("angle", "rate"))
    labels = [t.get_text() for t in fig.axes[-1].get_legend().get_texts()]
    assert labels == ["compensated: angle", "compensated: rate"]
    fig = plotting.fig4({"compensated": tr}, 0.1)
    assert [t.get_text() for t in fig.axes[-1].get_legend().get_texts()] == ["compensated: output 0", "compensated: output 1"]


def test_the_closed_loop_figure_draws_the_reference_and_the_finite_bounds():
    from mpc.experiment import plotting
    from mpc.loop import Trajectory
    T = 4
    tr = Trajectory(np.zeros((T + 1, 2)), np.zeros((T, 1)), np.zeros((T, 2)), np.zeros(T), np.zeros(T), np.zeros(0))
    ref = np.array([[1.0, 0.0], [2.0, 0.5]])                              # time-varying, held after its end
    fig = plotting.fig4({"compensated": tr}, 0.1, reference=ref,
                        bounds={"x_min": [-3.0, -np.inf], "x_max": None, "u_min": -5.0, "u_max": 5.0})
    x0_ax, x1_ax, u_ax = fig.axes[:3]
    line = next(ln for ln in x0_ax.get_lines() if ln.get_label() == "reference")
    assert line.get_ydata().tolist() == [1.0, 2.0, 2.0, 2.0, 2.0]
    bound_lines = lambda ax: sorted(float(ln.get_ydata()[0]) for ln in ax.get_lines() if ln.get_label() == "bound")
    assert bound_lines(x0_ax) == [-3.0] and bound_lines(x1_ax) == [] and bound_lines(u_ax) == [-5.0, 5.0]
    assert "reference" in [t.get_text() for t in x0_ax.get_legend().get_texts()]


def test_a_reference_trajectory_pairs_row_k_with_step_k_and_holds_its_last_row():
    sc = get_scenario("physical", horizon=5)
    ref = np.stack([np.arange(8.0), -np.arange(8.0)], axis=1)             # (8, 2): shorter than 3 + 5 + 1 rows
    ctrl = MPCController(sc.nominal, sc.settings, ref)
    for k in range(4):
        want = ref[np.minimum(np.arange(k, k + 6), 7)]                     # x_k .. x_k+N, the last row held
        np.testing.assert_array_equal(ctrl._ref_window(), want)
        ctrl(torch.zeros(2, dtype=torch.float64))
    bad = ref.copy()
    bad[5, 1] = np.nan
    with pytest.raises(ShapeError, match=r"reference must be finite, got nan at index \(5, 1\)"):
        MPCController(sc.nominal, sc.settings, bad)
    with pytest.raises(ShapeError, match=r"scenario 'physical': reference must be finite, .* at index \(5, 1\)"):
        replace(sc, reference=bad)
    with pytest.raises(ShapeError, match=r"x0 must be finite of shape \(2,\), got shape \(8, 2\)$"):
        run_closed_loop(sc.plant, ctrl, ref, 3)                            # a trajectory where a state goes


def test_a_run_that_outlasts_its_reference_trajectory_says_so():
    sc = get_scenario("physical", horizon=5)
    ref = np.zeros((4, 2))
    with pytest.warns(UserWarning, match=r"the reference trajectory has 4 rows for a run of 6 steps: from step 3 on "
                                         r"it is held at its last row"):
        run_closed_loop(sc.nominal, MPCController(sc.nominal, sc.settings, ref), sc.x0, 6)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        run_closed_loop(sc.nominal, MPCController(sc.nominal, sc.settings, np.zeros((7, 2))), sc.x0, 6)


def test_an_input_reference_trajectory_holds_a_moving_set_point_without_offset():
    """``input_reference (T, n_u)``: on ``x+ = 0.5 x + 0.5 u`` the input that holds ``x = r`` is ``u = r``;
    charged against the held ``u_ref = 0``, each set point is missed by the offset the weights trade,
    against a trajectory of the holding inputs it is met. The loop's cost charges row ``k`` at step
    ``k`` (worked out again here), the QP gets the window of each step (held past the last row), a
    trajectory equal to ``u_ref`` gives the same loop as none, and bad ones are refused in one line."""
    f64 = torch.float64
    lin = LinearModel(torch.tensor([[0.5]], dtype=f64), torch.tensor([[0.5]], dtype=f64))
    settings = MPCSettings(horizon=10, Q=np.array([[1.0]]), R=np.array([[0.5]]), terminal="Q", u_min=-5.0, u_max=5.0,
                           R_delta=np.array([[0.1]]))
    T = 80
    ref = np.where(np.arange(T + 10) < 40, 1.0, 2.0)[:, None]
    held = run_closed_loop(lin, MPCController(lin, settings, ref), [0.0], T)
    ctrl = MPCController(lin, settings, ref, input_reference=ref[:T - 5])   # the last row held past it
    moving = run_closed_loop(lin, ctrl, [0.0], T)
    assert abs(held.x[29, 0] - 1.0) > 0.05 and abs(held.x[-1, 0] - 2.0) > 0.05   # offset under u_ref = 0
    assert abs(moving.x[29, 0] - 1.0) < 1e-6 and abs(moving.x[-1, 0] - 2.0) < 1e-6   # (29: before the preview)
    U, X = moving.u, moving.x[:T]
    du = np.diff(U, axis=0, prepend=ref[:1])                          # the first step's rate from u_ref's row 0
    want = (X - ref[:T]) ** 2 + 0.5 * (U - ref[np.minimum(np.arange(T), T - 6)]) ** 2 + 0.1 * du ** 2
    np.testing.assert_allclose(moving.stage_cost, want[:, 0], rtol=1e-12)
    np.testing.assert_array_equal(ctrl.input_reference_at(np.arange(T - 7, T)), ref[[T - 7, T - 6] + [T - 6] * 5])
    same = run_closed_loop(lin, MPCController(lin, settings, ref, input_reference=np.zeros(1)), [0.0], T)
    np.testing.assert_allclose(same.u, held.u, atol=1e-9)
    assert same.cost == pytest.approx(held.cost, rel=1e-12)
    with pytest.raises(ShapeError, match=r"^input_reference must be \(1,\) or \(T, 1\), got \(80, 2\)$"):
        MPCController(lin, settings, ref, input_reference=np.zeros((80, 2)))
    with pytest.raises(ConfigError, match=r"^input_reference 6.0 at index \(3, 0\) lies outside the input bounds"):
        MPCController(lin, settings, ref, input_reference=np.where(np.arange(10) == 3, 6.0, 1.0)[:, None])
    with pytest.raises(ShapeError, match=r"input_reference must be finite, got nan at index \(2, 0\)"):
        MPCController(lin, settings, ref, input_reference=np.where(np.arange(10) == 2, np.nan, 1.0)[:, None])


def test_what_a_new_user_gets_wrong_first_is_named_in_one_line():
    """A model of matrices, a float32 model, an empty reference, u_ref outside the bounds, a mixed
    float32 residual, a numpy f: each refused before any step, naming what was expected."""
    from mpc.experiment.plants import SpringDamper
    from mpc.models import linearize_at
    nom = euler_spring_damper(1.0, 10.0, 0.5, 0.1)
    s = MPCSettings(horizon=5, Q=np.eye(2), R=np.eye(1) * 0.1, u_min=-1, u_max=1)
    with pytest.raises(ConfigError, match="model must be a mpc.models.DynamicsModel .*got tuple"):
        MPCController((nom.A, nom.B), s, reference=np.zeros(2))
    with pytest.raises(ConfigError, match="plans in float64.*torch.float32"):
        MPCController(LinearModel(nom.A.float(), nom.B.float()), s, reference=np.zeros(2))
    with pytest.raises(ShapeError, match="share one floating dtype"):
        LinearModel(nom.A.float(), nom.B)
    with pytest.raises(ShapeError, match=r"with T >= 1, got \(0, 2\)"):
        MPCController(nom, s, reference=np.zeros((0, 2)))
    with pytest.raises(ConfigError, match=r"u_ref \[5.0\] lies outside the input bounds"):
        MPCSettings(horizon=5, Q=np.eye(2), R=np.eye(1), u_min=-1, u_max=1, u_ref=[5.0])
    with pytest.raises(ShapeError, match="the nominal model is torch.float64, the residual torch.float32"):
        CompensatedModel(nom, ESN(3, 2, 10, dtype=torch.float32), torch.eye(2, dtype=torch.float64),
                         torch.eye(3, dtype=torch.float64))
    with pytest.raises(ConfigError, match="nominal model must be a mpc.models.LinearModel"):
        CompensatedModel(SpringDamper(), ESN(3, 2, 10, dtype=torch.float64), torch.eye(2, dtype=torch.float64),
                         torch.eye(3, dtype=torch.float64))
    with pytest.raises(ShapeError, match="must return a torch tensor .*got ndarray"):
        linearize_at(lambda x, u: np.zeros(2), [0.0, 0.0], [0.0])


def test_the_applied_input_keeps_its_bounds_exactly_and_a_short_input_reference_is_warned():
    nom = euler_spring_damper(1.0, 10.0, 0.5, 0.1)
    s = MPCSettings(horizon=5, Q=np.eye(2), R=np.eye(1) * 0.1, u_min=-1, u_max=1)
    ctrl = MPCController(nom, s, reference=np.zeros(2))
    for _ in range(3):                                                   # saturated: the solver's rounding past 1
        assert -1.0 <= float(ctrl(torch.tensor([50.0, 0.0], dtype=torch.float64))) <= 1.0
    ctrl = MPCController(nom, s, reference=np.zeros(2), input_reference=np.zeros((2, 1)))
    with pytest.warns(UserWarning, match="the input reference trajectory has 2 rows for a run of 10 steps"):
        run_closed_loop(nom, ctrl, [1.0, 0.0], 10)


def test_a_controller_that_cannot_compensate_is_warned():
    """An unfitted readout with nothing to learn it is the nominal model in disguise: the controller
    built on it says so (the model alone, as the library builds it for predictions, does not)."""
    from esn_torch import DataWarning
    nom = euler_spring_damper(1.0, 10.0, 0.5, 0.1)
    s = MPCSettings(horizon=5, Q=np.eye(2), R=np.eye(1) * 0.1)
    I2, I3 = torch.eye(2, dtype=torch.float64), torch.eye(3, dtype=torch.float64)
    esn = ESN(3, 2, 10, dtype=torch.float64, start="zero")
    with warnings.catch_warnings():
        warnings.simplefilter("error", DataWarning)
        model = CompensatedModel(nom, esn, I2, I3)
        MPCController(CompensatedModel(nom, esn, I2, I3, learner=esn.make_rls()), s, np.zeros(2))   # learns online
    with pytest.warns(DataWarning, match="readout is zero .* plans with the nominal model"):
        MPCController(model, s, np.zeros(2))


def test_a_plant_stepped_in_numpy_is_refused_as_an_oracle_in_one_line():
    """The oracle's MPC linearises the plant by autograd: a step through numpy is named, not a torch
    traceback from inside autograd."""

    class NumpyPlant(DynamicsModel):
        n_x, n_u = 2, 1

        def stage(self, x, u, ctx=None):
            a, b = x.detach().numpy(), u.detach().numpy()
            return torch.as_tensor(np.stack([a[..., 0] + 0.1 * a[..., 1], a[..., 1] + 0.1 * (b[..., 0] - a[..., 0])], -1))

    plant = NumpyPlant()
    ctrl = MPCController(plant, MPCSettings(horizon=5, u_min=-1, u_max=1), np.zeros(2), sqp_iters=3)
    with pytest.raises(ShapeError, match=r"^NumpyPlant.stage\(x, u\) must be written in torch, .* does not depend on x"):
        run_closed_loop(plant, ctrl, [1.0, 0.0], 3)


def test_rk4_refuses_substeps_that_are_not_a_positive_int():
    from mpc import rk4

    x, u = torch.ones(2, dtype=f64), torch.zeros(1, dtype=f64)
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ConfigError, match=r"rk4's substeps must be an int >= 1, got"):
            rk4(lambda x, u: -x, x, u, 0.1, bad)
    torch.testing.assert_close(rk4(lambda x, u: -x, x, u, 0.1, np.int64(4)), x * np.exp(-0.1), rtol=1e-8, atol=0)


def test_recovered_fraction_by_hand_and_its_warnings():
    """The formula on costs and on trajectories; ``None`` with a warning where the oracle lost or
    there is no gap; a warning where the gap is under 1 %, and where a fraction above 1 was bought
    by leaving the state bounds farther than the oracle."""
    from types import SimpleNamespace

    from mpc import ResultWarning, recovered_fraction

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert recovered_fraction(100.0, 60.0, 50.0) == pytest.approx(0.8)
        assert recovered_fraction(100.0, float("inf"), 50.0) is None     # a loop that diverged
    with pytest.warns(ResultWarning, match=r"the oracle \(MPC on the true plant\) costs more .* no yardstick"):
        assert recovered_fraction(100.0, 90.0, 120.0) is None
    with pytest.warns(ResultWarning, match=r"within 1 % of the oracle .* mostly noise"):
        assert recovered_fraction(100.0, 99.9, 99.5) == pytest.approx(0.2)
    with pytest.warns(ResultWarning, match="no gap to close"):
        assert recovered_fraction(100.0, 90.0, 100.0) is None
    with pytest.warns(ResultWarning, match=r"the oracle .* costs more"):    # by less than 1 %: still no yardstick
        assert recovered_fraction(100.0, 110.0, 100.5) is None
    J = 67071.37                                                         # three loops held at one bound, whose
    with pytest.warns(ResultWarning, match="no gap to close"):           # costs differ by rounding alone
        assert recovered_fraction(J, J * (1 + 2e-14), J * (1 + 3e-14)) is None
    x = np.array([[0.0, 0.0], [1.0, 2.0], [2.0, 4.0]])
    loop = lambda cost, viol: SimpleNamespace(cost=cost, x=x, bound_violation_by_state=np.array(viol))
    with pytest.warns(ResultWarning, match=r"recovered 1.500, more than the oracle, and left the state bounds farther "
                                           r"than it \(state 1: 0.5 against 0\)"):
        assert recovered_fraction(loop(100.0, [0, 0]), loop(25.0, [0.0, 0.5]), loop(50.0, [0, 0])) == 1.5
    with warnings.catch_warnings():
        warnings.simplefilter("error")                                   # 0.01 of state 1's span of 4: none
        assert recovered_fraction(loop(100.0, [0, 0]), loop(25.0, [0.0, 0.03]), loop(50.0, [0, 0])) == 1.5


def test_thread_limits_nest_across_python_threads_and_the_outermost_one_rules():
    """Loops in two Python threads at once (a thread pool of Monte Carlo jobs): the libraries' threads
    come back as they were when both are done; inside a script's ``limited_threads(2)`` a loop keeps 2."""
    import threading

    from threadpoolctl import threadpool_info

    from mpc.threads import limited_threads

    blas = lambda: {i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}
    before, torch_before = blas(), torch.get_num_threads()
    entered, go = threading.Barrier(2), threading.Event()

    def hold():
        with limited_threads(1):
            entered.wait()
            go.wait()

    t = threading.Thread(target=hold)
    t.start()
    with limited_threads(1):
        entered.wait()
        go.set()
        t.join()
    assert blas() == before and torch.get_num_threads() == torch_before
    sc = get_scenario("physical", horizon=5, steps=2)
    seen = []
    with limited_threads(2):
        run_closed_loop(sc.plant, MPCController(sc.nominal, sc.settings, sc.reference), sc.x0, 2,
                        callback=lambda k, rec: seen.append(torch.get_num_threads()))
    assert seen == [2, 2] and torch.get_num_threads() == torch_before


def test_a_failing_closed_form_jacobian_is_not_blamed_on_autograd():
    """A model whose own ``stage_jacobians`` raises: its error, not the advice to write the step in torch."""

    class OwnJacobians(LinearModel):
        linearize = DynamicsModel.linearize

        def stage_jacobians(self, X, U, ctx):
            raise RuntimeError("a bug in my closed-form Jacobians")

    model = OwnJacobians(torch.eye(2, dtype=f64), torch.ones(2, 1, dtype=f64))
    with pytest.raises(RuntimeError, match="a bug in my closed-form Jacobians"):
        model.linearize(torch.zeros(2, dtype=f64), torch.zeros(3, 1, dtype=f64))


def test_a_non_finite_start_or_reference_is_a_non_finite_error_and_still_a_shape_error():
    """NaN where a finite value is needed raises :class:`NonFiniteError` (a kind of ``ShapeError``, so
    code catching a bad argument as one still does); a wrong shape stays a plain ``ShapeError``."""
    from mpc import NonFiniteError, ShapeError
    from mpc.experiment.scenarios import get_scenario
    sc = get_scenario("physical", steps=5)
    ctrl = MPCController(sc.nominal, sc.settings, sc.reference)
    with pytest.raises(NonFiniteError, match=r"x0 must be finite of shape \(2,\), got \[nan, 0.0\]"):
        run_closed_loop(sc.plant, ctrl, [float("nan"), 0.0], 5)
    with pytest.raises(ShapeError) as err:
        run_closed_loop(sc.plant, ctrl, [0.0, 0.0, 0.0], 5)
    assert type(err.value) is ShapeError
    with pytest.raises(NonFiniteError, match="reference must be finite"):
        MPCController(sc.nominal, sc.settings, [0.0, float("inf")])
    with pytest.raises(NonFiniteError, match="warm_up needs a finite state"):
        ctrl.warm_up([float("nan"), 0.0])
    assert issubclass(NonFiniteError, ShapeError) and issubclass(NonFiniteError, ValueError)


def test_a_compensated_loop_without_a_learner_reports_the_same_stats_keys():
    """A model that learns a residual reports ``rls_updates`` / ``rls_skipped`` whether it has a
    learner or not (0 without one), so that two runs' stats line up in one table."""
    sc = get_scenario("physical", horizon=8, steps=5)
    esn = ESN(3, 2, 20, seed=1, dtype=f64, ridge=0.5, start="zero")
    g = torch.Generator().manual_seed(0)
    esn.fit(torch.randn(30, 3, generator=g, dtype=f64), 0.1 * torch.randn(30, 2, generator=g, dtype=f64))
    runs = [run_closed_loop(sc.plant, MPCController(CompensatedModel(sc.nominal, esn, sc.B_n, sc.B_z, learner=lrn),
                                                    sc.settings, sc.reference), sc.x0, 5)
            for lrn in (None, esn.make_rls(None))]
    assert runs[0].stats.keys() == runs[1].stats.keys()
    assert (runs[0].stats["rls_updates"], runs[0].stats["rls_skipped"]) == (0, 0) and runs[1].stats["rls_updates"] == 5


def test_a_reference_outside_the_state_bounds_is_warned_of():
    """The soft state bounds and a reference beyond them pull each plan apart: said once, naming the
    row, the state and its bounds; a reference inside them, or no bounds, says nothing."""
    from esn_torch import DataWarning
    sc = get_scenario("physical")
    bounded = replace(sc.settings, x_min=[-5.0, -np.inf], x_max=[12.0, np.inf])
    with pytest.warns(DataWarning, match=r"reference leaves the state bounds \(its row 3 has state 0 = 13, "
                                         r"bounds \[-5, 12\]\)"):
        MPCController(sc.nominal, bounded, np.array([[0.0, 0.0]] * 3 + [[13.0, 0.0]]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        MPCController(sc.nominal, bounded, [11.0, 0.0])
        MPCController(sc.nominal, sc.settings, [13.0, 0.0])


class _UserQP:
    """A QP of a user's own around the built-in one, returning its plans as float32 (``"f32"``) or in
    two buffers it writes again at every solve (``"reuse"``)."""

    def __init__(self, inner, mode):
        self.inner, self.mode, self.bu, self.bx = inner, mode, None, None
        for k in ("n_x", "n_u", "N", "settings", "weights", "memory", "u_min", "u_max"):
            setattr(self, k, getattr(inner, k))

    def load(self, *a, **k):
        return self.inner.load(*a, **k)

    def load_input_reference(self, u):
        return self.inner.load_input_reference(u)

    def solve(self, *a, **k):
        raise NotImplementedError

    def solve_from(self, x0, u_prev=None):
        from mpc.qp.protocol import QPSolution
        s = self.inner.solve_from(x0, u_prev)
        if self.mode == "f32":
            return QPSolution(s.u.astype(np.float32), s.x.astype(np.float32), s.status, s.solve_time)
        if self.bu is None:
            self.bu, self.bx = np.empty_like(s.u), np.empty_like(s.x)
        self.bu[:], self.bx[:] = s.u, s.x
        return QPSolution(self.bu, self.bx, s.status, s.solve_time)


def test_a_users_qp_returning_float32_plans_gives_float64_inputs_and_the_loop_runs():
    """The controller plans in float64 whatever dtype a QP's plan comes in; a QP writing its plans
    into the same buffers each solve takes the SQP's first stopping test against the points it was
    linearised at, as a QP returning new arrays does (with at most two iterations, the only test)."""
    from mpc.experiment.plants import euler_spring_damper
    from mpc.qp import make_qp
    plant = euler_spring_damper(1.3, 10, 0.7, 0.1)
    st = MPCSettings(horizon=10, u_min=-2.0, u_max=2.0)
    runs = {}
    for mode in ("plain", "f32", "reuse"):
        torch.manual_seed(0)
        model = compensated_model(30)
        inner = make_qp(model.n_x, model.n_u, st)
        ctrl = MPCController(model, st, np.array([1.0, 0.0]), qp=inner if mode == "plain" else _UserQP(inner, mode),
                             sqp_iters=2, sqp_tol=1.5)
        runs[mode] = run_closed_loop(plant, ctrl, [0.0, 0.0], 8)
        assert runs[mode].u.dtype == np.float64 and ctrl.u_last.dtype == np.float64
    assert runs["reuse"].stats["sqp_iterations"] == runs["plain"].stats["sqp_iterations"]
    assert 1 in runs["plain"].stats["sqp_iterations"] and 2 in runs["plain"].stats["sqp_iterations"]
    np.testing.assert_array_equal(runs["reuse"].u, runs["plain"].u)
    np.testing.assert_allclose(runs["f32"].u, runs["plain"].u, atol=1e-5)


def test_a_float32_state_is_planned_in_the_models_dtype_and_a_bad_start_is_named():
    """``controller(x)`` with torch's default float32 plans in float64 and answers in float32 (the
    same input, rounded); ``run_closed_loop`` names a start that is not numbers."""
    from mpc import ShapeError
    sc = get_scenario("physical")
    ctrl = MPCController(sc.nominal, sc.settings, sc.reference)
    u32 = ctrl(torch.tensor([10.0, 0.0]))
    ctrl.reset()
    u64 = ctrl(torch.tensor([10.0, 0.0], dtype=f64))
    assert u32.dtype == torch.float32 and u64.dtype == f64 and float(u32) == pytest.approx(float(u64), rel=1e-6)
    with pytest.raises(ShapeError, match="x0 must be a state of 2 numbers, got 'abc'"):
        run_closed_loop(sc.plant, ctrl, "abc", 5)
