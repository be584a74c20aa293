"""MPC against independent references: Riccati, finite differences, a fresh QP, a second solver."""
import numpy as np
import pytest
import torch
from conftest import compensated_model, ltv_problem

from esn_torch import ESN
from mpc import (
    MPCQP,
    CompensatedModel,
    DynamicsModel,
    LinearModel,
    MPCConfigError,
    MPCController,
    MPCSettings,
    MPCShapeError,
    SolverFailure,
    get_scenario,
    run_closed_loop,
)
from mpc.plants import SpringDamper, euler_spring_damper

f64 = torch.float64
Q = np.diag([1.0, 0.1])
R = np.array([[0.1]])


def riccati_first_gain(A, B, Q, R, P_f, N):
    """Finite-horizon LQR: u_0 = -K_0 x_0 from the backward Riccati recursion."""
    P = P_f
    for _ in range(N):
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P = Q + A.T @ P @ (A - B @ K)
    return K


@pytest.mark.parametrize("solver", ["OSQP", "CLARABEL"])
@pytest.mark.parametrize("terminal", ["Q", "dare"])
def test_unconstrained_mpc_equals_riccati(solver, terminal):
    lin = euler_spring_damper(1.0, 10.0, 0.5, 0.1)
    A, B = lin.A.numpy(), lin.B.numpy()
    settings = MPCSettings(horizon=15, Q=Q, R=R, terminal=terminal, solver=solver)
    ctrl = MPCController(lin, settings, np.zeros(2))
    P_f = ctrl.qp.P_f
    K = riccati_first_gain(A, B, Q, R, P_f, 15)
    for x0 in ([10.0, 0.0], [-3.0, 4.0], [0.5, -7.0]):
        ctrl.reset()
        u = ctrl(torch.tensor(x0, dtype=f64)).numpy()
        np.testing.assert_allclose(u, -K @ np.array(x0), atol=1e-6, rtol=1e-6)


def test_reused_qp_matches_freshly_built_one():
    rng = np.random.default_rng(0)
    N, nx, nu = 8, 3, 2
    settings = MPCSettings(horizon=N, Q=np.eye(3), R=0.5 * np.eye(2), u_min=-1.0, u_max=1.0,
                           x_min=-2.0, x_max=2.0, solver="CLARABEL")
    reused = MPCQP(nx, nu, settings)
    for _ in range(4):
        A = np.eye(nx) + 0.1 * rng.standard_normal((N, nx, nx))
        B = rng.standard_normal((N, nx, nu))
        c = 0.1 * rng.standard_normal((N, nx))
        x0, r = rng.standard_normal(nx), 0.3 * rng.standard_normal((N + 1, nx))
        a = reused.solve(A, B, c, x0, r)
        b = MPCQP(nx, nu, settings).solve(A, B, c, x0, r)
        np.testing.assert_allclose(a.u, b.u, atol=1e-6)
        np.testing.assert_allclose(a.x, b.x, atol=1e-6)


def test_osqp_and_clarabel_agree_with_active_bounds():
    lin = euler_spring_damper(1.0, 10.0, 0.5, 0.1)
    N = 20
    A = np.tile(lin.A.numpy(), (N, 1, 1))
    B = np.tile(lin.B.numpy(), (N, 1, 1))
    sols = {}
    for solver in ("OSQP", "CLARABEL"):
        s = MPCSettings(horizon=N, Q=Q, R=R, u_min=-15.0, u_max=15.0, x_min=[-np.inf, -4.0], x_max=[np.inf, 4.0],
                        solver=solver)
        sols[solver] = MPCQP(2, 1, s).solve(A, B, np.zeros((N, 2)), np.array([10.0, 0.0]), np.zeros(2))
    np.testing.assert_allclose(sols["OSQP"].u, sols["CLARABEL"].u, atol=1e-4)
    np.testing.assert_allclose(sols["OSQP"].x, sols["CLARABEL"].x, atol=1e-4)


def test_input_bound_is_active_and_respected():
    lin = euler_spring_damper(1.0, 10.0, 0.5, 0.1)
    free = MPCController(lin, MPCSettings(horizon=20), np.zeros(2))
    u_free = free.qp.solve(*_lti(lin, 20), np.array([10.0, 0.0]), np.zeros(2)).u
    bound = 0.5 * np.abs(u_free).max()
    tight = MPCQP(2, 1, MPCSettings(horizon=20, u_min=-bound, u_max=bound, solver="CLARABEL"))
    u = tight.solve(*_lti(lin, 20), np.array([10.0, 0.0]), np.zeros(2)).u
    assert np.abs(u_free).max() > bound * 1.5, "the unconstrained plan must violate the bound"
    assert np.abs(u).max() <= bound + 1e-7
    assert np.isclose(np.abs(u).max(), bound, atol=1e-6), "the bound must be active"


def test_soft_state_bound_is_active_and_slack_zero_when_feasible():
    lin = euler_spring_damper(1.0, 10.0, 0.5, 0.1)
    A, B, c = _lti(lin, 20)
    free = MPCQP(2, 1, MPCSettings(horizon=20, solver="CLARABEL")).solve(A, B, c, np.array([10.0, 0.0]), np.zeros(2))
    vmax = 0.6 * np.abs(free.x[:, 1]).max()
    soft = MPCQP(2, 1, MPCSettings(horizon=20, x_min=[-np.inf, -vmax], x_max=[np.inf, vmax], solver="CLARABEL"))
    sol = soft.solve(A, B, c, np.array([10.0, 0.0]), np.zeros(2))
    assert np.abs(free.x[:, 1]).max() > vmax * 1.5
    assert np.abs(sol.x[1:, 1]).max() <= vmax + 1e-6 and sol.max_slack < 1e-6
    assert np.isclose(np.abs(sol.x[1:, 1]).max(), vmax, atol=1e-5), "the state bound must be active"
    # infeasible as a hard bound (velocity bound far below what the input can hold): slack, no failure
    strict = MPCQP(2, 1, MPCSettings(horizon=20, u_min=-1, u_max=1, x_min=[-np.inf, -0.01], x_max=[np.inf, 0.01]))
    sol = strict.solve(A, B, c, np.array([10.0, 0.0]), np.zeros(2))
    assert sol.max_slack > 0.1


def _lti(lin, N):
    return np.tile(lin.A.numpy(), (N, 1, 1)), np.tile(lin.B.numpy(), (N, 1, 1)), np.zeros((N, 2))


def finite_difference_jacobians(f, x, u, eps=1e-6):
    A = torch.stack([(f(x + eps * e, u) - f(x - eps * e, u)) / (2 * eps) for e in torch.eye(len(x), dtype=f64)], 1)
    B = torch.stack([(f(x, u + eps * e) - f(x, u - eps * e)) / (2 * eps) for e in torch.eye(len(u), dtype=f64)], 1)
    return A, B


@pytest.mark.parametrize("which", ["plant", "compensated", "analytic"])
def test_jacobians_match_finite_differences(which):
    if which == "plant":
        model = SpringDamper()
    else:
        model = compensated_model(jacobians="autograd" if which == "compensated" else "analytic",
                                  residual_bound=torch.tensor([0.3, 2.0], dtype=f64))
    g = torch.Generator().manual_seed(1)
    x0 = torch.randn(2, generator=g, dtype=f64) * 3
    U = torch.randn(6, 1, generator=g, dtype=f64) * 5
    lin = model.linearize(x0, U)
    X, ctx = model.rollout(x0, U)
    torch.testing.assert_close(lin.x, X)
    for k in range(6):
        s = None if ctx is None else ctx[k]
        f = lambda x, u: model.stage(x, u, s)
        A_fd, B_fd = finite_difference_jacobians(f, X[k], U[k])
        torch.testing.assert_close(lin.A[k], A_fd, rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(lin.B[k], B_fd, rtol=1e-6, atol=1e-6)
        # the affine model is exact at the linearisation point
        torch.testing.assert_close(lin.A[k] @ X[k] + lin.B[k] @ U[k] + lin.c[k], f(X[k], U[k]))


@pytest.mark.parametrize("guard, activation", [(False, "tanh"), (True, "tanh"), (True, "sigmoid")])
def test_rollout_matches_stepping_the_esn_and_the_stage(guard, activation):
    """The buffered rollout against the ESN's own ``step`` and the model's ``stage``, one stage at a time."""
    esn = ESN(3, 2, 50, seed=3, dtype=f64, activation=activation)
    esn.w_out.copy_(0.2 * torch.randn(esn.w_out.shape, dtype=f64))
    esn.set_input_normalisation(torch.tensor([1.0, -2.0, 0.5], dtype=f64), torch.tensor([2.0, 5.0, 3.0], dtype=f64))
    bound = torch.tensor([0.05, 0.3], dtype=f64) if guard else None
    model = CompensatedModel(euler_spring_damper(1, 10, 0.5, 0.1), esn, torch.eye(2, dtype=f64),
                             torch.eye(3, dtype=f64), residual_bound=bound)
    model.state = 0.3 * torch.randn(50, dtype=f64)
    g = torch.Generator().manual_seed(2)
    x0, U = torch.randn(2, generator=g, dtype=f64) * 3, torch.randn(7, 1, generator=g, dtype=f64) * 5
    X, ctx = model.rollout(x0, U)
    x, s = x0, model.state
    for k in range(7):
        torch.testing.assert_close(ctx[k], torch.cat([s, esn.recurrent(s)]), rtol=1e-12, atol=1e-13)
        x_next = model.stage(x, U[k], torch.cat([s, esn.recurrent(s)]))
        torch.testing.assert_close(X[k + 1], x_next, rtol=1e-12, atol=1e-12)
        s = esn.step(model.z(x, U[k]), s)
        x = x_next
    if guard:                                     # the guard binds somewhere, so it was exercised
        raw = CompensatedModel(model.nominal, esn, model.B_n, model.B_z)
        raw.state = model.state
        assert (raw.rollout(x0, U)[0] - X).abs().max() > 1e-3
    Xg, ctxg = model.rollout(x0.clone().requires_grad_(), U)      # the autograd-friendly loop
    torch.testing.assert_close(Xg.detach(), X, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("guard, activation", [(False, "tanh"), (True, "tanh"), (True, "sigmoid"),
                                               (False, "identity")])
def test_analytic_jacobians_match_autograd(guard, activation):
    """The closed form of ``jacobians="analytic"`` against the batched autograd pass, stage by stage."""
    esn = ESN(3, 2, 80, seed=4, dtype=f64, activation=activation)
    esn.w_out.copy_(0.2 * torch.randn(esn.w_out.shape, dtype=f64, generator=torch.Generator().manual_seed(5)))
    esn.set_input_normalisation(torch.tensor([1.0, -2.0, 0.5], dtype=f64), torch.tensor([2.0, 5.0, 3.0], dtype=f64))
    bound = torch.tensor([0.4, 0.6], dtype=f64) if guard else None
    B_n, B_z = torch.tensor([[0.0], [1.0]], dtype=f64), torch.eye(3, dtype=f64)[[0, 2]]
    models = [CompensatedModel(euler_spring_damper(1, 10, 0.5, 0.1), esn, torch.eye(2, dtype=f64), torch.eye(3, dtype=f64),
                               residual_bound=bound, jacobians=j) for j in ("autograd", "analytic")]
    small = ESN(2, 1, 40, seed=6, dtype=f64, activation=activation,          # n_d < n_x and a reduced z
                input_to_readout=not guard)
    small.w_out.copy_(0.3 * torch.randn(small.w_out.shape, dtype=f64, generator=torch.Generator().manual_seed(7)))
    bound1 = bound[1:] if guard else None
    models += [CompensatedModel(euler_spring_damper(1, 10, 0.5, 0.1), small, B_n, B_z, residual_bound=bound1,
                                jacobians=j) for j in ("autograd", "analytic")]
    g = torch.Generator().manual_seed(8)
    x0, U = torch.randn(2, generator=g, dtype=f64) * 3, torch.randn(9, 1, generator=g, dtype=f64) * 5
    for ref, fast in (models[:2], models[2:]):
        ref.state = fast.state = 0.4 * torch.randn(ref.esn.reservoir_size, generator=g, dtype=f64)
        a, b = ref.linearize(x0, U), fast.linearize(x0, U)
        for name in ("x", "A", "B", "c"):
            torch.testing.assert_close(getattr(b, name), getattr(a, name), rtol=1e-12, atol=1e-12, msg=name)
        assert (a.A - ref.nominal.A).abs().max() > 1e-4, "the residual's Jacobian must not vanish"
        guess = a.x + 0.3 * torch.randn(a.x.shape, generator=g, dtype=f64)   # multiple shooting's own closed form
        ms = [CompensatedModel(m.nominal, m.esn, m.B_n, m.B_z, residual_bound=m.residual_bound, jacobians=m.jacobians,
                               shooting="multiple") for m in (ref, fast)]
        for m in ms:
            m.state = ref.state
        a, b = (m.linearize(x0, U, guess) for m in ms)
        for name in ("x", "A", "B", "c"):
            torch.testing.assert_close(getattr(b, name), getattr(a, name), rtol=1e-12, atol=1e-12, msg=name)


@pytest.mark.parametrize("which", ["plant", "compensated"])
def test_one_pass_jacobians_equal_the_per_output_passes(which):
    from mpc.models import stage_jacobians
    g = torch.Generator().manual_seed(9)
    X, U = torch.randn(7, 2, generator=g, dtype=f64) * 3, torch.randn(7, 1, generator=g, dtype=f64) * 5
    if which == "plant":
        stage, ctx = SpringDamper().stage, None
    else:
        model = compensated_model(30)
        _, ctx = model.rollout(X[0], U)
        stage = model.stage
    rows, one = stage_jacobians(stage, X, U, ctx), stage_jacobians(stage, X, U, ctx, one_pass=True)
    for a, b in zip(rows, one):
        torch.testing.assert_close(b, a, rtol=1e-14, atol=1e-14)


def test_bad_jacobians_setting_raises():
    with pytest.raises(MPCConfigError, match="jacobians must be one of"):
        compensated_model(jacobians="fd")
    with pytest.raises(MPCConfigError, match="shooting must be one of"):
        compensated_model(shooting="double")


@pytest.mark.parametrize("jacobians", ["autograd", "analytic"])
def test_multiple_shooting_linearises_at_the_guess(jacobians):
    """At its own rollout the guess gives single shooting's model; elsewhere the stages are
    evaluated at the guessed states (reservoir driven by them) and ``c_k`` holds the defects."""
    bound = torch.tensor([0.4, 0.6], dtype=f64)
    single = compensated_model(50, residual_bound=bound, jacobians=jacobians)
    multi = CompensatedModel(single.nominal, single.esn, single.B_n, single.B_z, residual_bound=bound,
                             jacobians=jacobians, shooting="multiple")
    multi.state = single.state
    g = torch.Generator().manual_seed(11)
    x0, U = torch.randn(2, generator=g, dtype=f64) * 3, torch.randn(8, 1, generator=g, dtype=f64) * 5
    X, _ = single.rollout(x0, U)
    a, b = single.linearize(x0, U), multi.linearize(x0, U, X)
    for name in ("x", "A", "B", "c"):
        torch.testing.assert_close(getattr(b, name), getattr(a, name), rtol=1e-12, atol=1e-12, msg=name)
    torch.testing.assert_close(multi.linearize(x0, U).A, a.A, rtol=1e-12, atol=1e-12)   # no guess: single
    guess = X + 0.3 * torch.randn(X.shape, generator=g, dtype=f64)
    lin = multi.linearize(x0, U, guess)
    torch.testing.assert_close(lin.x, torch.cat([x0[None], guess[1:]]))
    s = multi.state                                                    # reference: step the ESN along the guess
    for k in range(8):
        ctx = torch.cat([s, multi.esn.recurrent(s)])
        f = lambda x, u: multi.stage(x, u, ctx)
        x_k = lin.x[k]
        torch.testing.assert_close(lin.A[k] @ x_k + lin.B[k] @ U[k] + lin.c[k], f(x_k, U[k]), rtol=1e-12, atol=1e-12)
        A_fd, B_fd = finite_difference_jacobians(f, x_k, U[k])
        torch.testing.assert_close(lin.A[k], A_fd, rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(lin.B[k], B_fd, rtol=1e-6, atol=1e-6)
        s = multi.esn.step(multi.z(x_k, U[k]), s)
    assert (lin.c - a.c).abs().max() > 1e-3, "the defects must show in the offsets"


def test_multiple_shooting_sqp_converges_to_the_single_shooting_plan():
    """Where SQP converges the defects are closed, so both reach the same plan."""
    bound = torch.tensor([0.4, 0.6], dtype=f64)
    settings = MPCSettings(horizon=8, u_min=-20.0, u_max=20.0, backend="osqp")
    model = compensated_model(40, residual_bound=bound, jacobians="analytic")
    model.esn.w_out.mul_(0.03)                    # mild enough for full-step SQP to converge
    plans = []
    for shooting in ("single", "multiple"):
        model.shooting = shooting
        ctrl = MPCController(model, settings, np.zeros(2), sqp_iters=60, sqp_tol=1e-10)
        ctrl(torch.tensor([3.0, -1.0], dtype=f64))
        assert ctrl.stats["sqp_iterations"][-1] < 60, "SQP must converge for the comparison to mean anything"
        plans.append(ctrl.plan)
    np.testing.assert_allclose(plans[1].numpy(), plans[0].numpy(), atol=1e-6)


def test_linear_rollout_matches_the_generic_loop_and_keeps_gradients():
    lin = euler_spring_damper(1.0, 10.0, 0.5, 0.1)
    lin = LinearModel(lin.A, lin.B, torch.tensor([0.3, -0.1], dtype=f64))
    g = torch.Generator().manual_seed(3)
    x0, U = torch.randn(2, generator=g, dtype=f64), torch.randn(12, 1, generator=g, dtype=f64)
    X, _ = lin.rollout(x0, U)
    X_ref, _ = DynamicsModel.rollout(lin, x0, U)
    torch.testing.assert_close(X, X_ref, rtol=1e-14, atol=1e-14)
    Ug = U.clone().requires_grad_(True)
    Xg, _ = lin.rollout(x0, Ug)
    Xg[-1].sum().backward()
    assert Ug.grad is not None and float(Ug.grad.abs().max()) > 0


def test_compensated_stage_gradcheck():
    model = compensated_model(30)
    x = torch.randn(2, dtype=f64, requires_grad=True)
    u = torch.randn(1, dtype=f64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, u: model.stage(x, u), (x, u))     # from the live state


def test_oracle_on_linear_plant_matches_nominal():
    lin = euler_spring_damper(1.0, 10.0, 0.5, 0.1)
    settings = MPCSettings(horizon=10, u_min=-20, u_max=20)
    a = run_closed_loop(lin, MPCController(lin, settings, np.zeros(2)), [10.0, 0.0], 20)

    class Memoryless(LinearModel):  # the generic autograd path on a linear model
        linearize = DynamicsModel.linearize

    b = run_closed_loop(lin, MPCController(Memoryless(lin.A, lin.B), settings, np.zeros(2), sqp_iters=3,
                                           terminal_model=lin), [10.0, 0.0], 20)
    np.testing.assert_allclose(a.u, b.u, atol=1e-6)
    assert a.prediction_rmse < 1e-12


def test_solver_failure_falls_back_and_loop_goes_on(monkeypatch):
    sc = get_scenario("physical", horizon=8, steps=12)
    ctrl = MPCController(sc.nominal, sc.settings, sc.reference)
    real = ctrl.qp.solve
    calls = {"n": 0}

    def flaky(*args):
        calls["n"] += 1
        if calls["n"] in (3, 4, 9):
            raise SolverFailure("injected")
        return real(*args)

    monkeypatch.setattr(ctrl.qp, "solve", flaky)
    traj = run_closed_loop(sc.plant, ctrl, sc.x0, 12)
    assert traj.stats["solver_failures"] == 3 and traj.stats["fallbacks"] == 3
    assert np.all(np.isfinite(traj.x)) and len(traj.u) == 12


def test_bad_mpc_settings_raise():
    with pytest.raises(MPCConfigError, match="horizon"):
        MPCQP(2, 1, MPCSettings(horizon=0))
    with pytest.raises(MPCConfigError, match="positive semidefinite"):
        MPCQP(2, 1, MPCSettings(Q=np.diag([1.0, -0.1])))
    with pytest.raises(MPCConfigError, match="positive definite"):
        MPCQP(2, 1, MPCSettings(R=np.array([[0.0]])))
    with pytest.raises(MPCShapeError, match="Q must be"):
        MPCQP(3, 1, MPCSettings())
    with pytest.raises(MPCConfigError, match="u_min"):
        MPCQP(2, 1, MPCSettings(u_min=1.0, u_max=-1.0))
    qp = MPCQP(2, 1, MPCSettings(horizon=5))
    with pytest.raises(MPCShapeError, match="expected A"):
        qp.solve(np.zeros((4, 2, 2)), np.zeros((5, 2, 1)), np.zeros((5, 2)), np.zeros(2), np.zeros(2))


def test_unknown_scenario_lists_the_registered_ones():
    with pytest.raises(KeyError, match="physical"):
        get_scenario("nope")


def test_paper_nominal_is_the_printed_matrix():
    sc = get_scenario("paper")
    np.testing.assert_allclose(sc.nominal.A.numpy(), [[1.0, 0.1], [0.0, 0.95]])
    true_A = euler_spring_damper(1, 10, 0.5, 0.1).A
    x = torch.tensor([2.0, -1.0], dtype=f64)
    u = torch.tensor([0.5], dtype=f64)
    torch.testing.assert_close(sc.plant.stage(x, u), true_A @ x + sc.nominal.B @ u)


@pytest.mark.parametrize("bounds", ["none", "input", "input+soft-state"])
def test_osqp_fast_path_matches_cvxpy(bounds):
    from mpc.osqp_qp import OSQPQP
    kw = {"none": {}, "input": dict(u_min=-1.0, u_max=2.0),
          "input+soft-state": dict(u_min=-1.0, u_max=2.0, x_min=[-np.inf, -1.5], x_max=[3.0, 1.5])}[bounds]
    tight = dict(tol_gap_abs=1e-11, tol_gap_rel=1e-11, tol_feas=1e-11, tol_ktratio=1e-9)
    s_ref = MPCSettings(horizon=10, Q=np.diag([2.0, 0.5]), R=np.array([[0.3]]), terminal="Q", solver="CLARABEL",
                        solver_options=tight, **kw)
    s_fast = MPCSettings(horizon=10, Q=np.diag([2.0, 0.5]), R=np.array([[0.3]]), terminal="Q", backend="osqp", **kw)
    ref, fast = MPCQP(2, 1, s_ref), OSQPQP(2, 1, s_fast)
    active = 0
    for seed in range(5):                                               # reused: new values every solve
        prob = ltv_problem(seed)
        a, b = ref.solve(*prob), fast.solve(*prob)
        np.testing.assert_allclose(b.u, a.u, atol=1e-6)
        np.testing.assert_allclose(b.x, a.x, atol=1e-6)
        active += int(np.any(np.isclose(a.u, -1.0, atol=1e-7) | np.isclose(a.u, 2.0, atol=1e-7)))
    if bounds != "none":
        assert active > 0, "some input bound must be active for the comparison to mean anything"


@pytest.mark.parametrize("backend", ["cvxpy", "osqp"])
def test_non_finite_qp_data_raise_solver_failure(backend):
    from mpc.controller import make_qp
    qp = make_qp(2, 1, MPCSettings(horizon=10, u_min=-1.0, u_max=2.0, backend=backend))
    prob = ltv_problem(0)
    qp.solve(*prob)
    for i, name in enumerate(("A", "B", "c", "x0", "reference")):
        bad = [np.array(a, dtype=float, copy=True) for a in prob]
        bad[i].flat[0] = np.nan
        with pytest.raises(SolverFailure, match=f"{name} holds non-finite"):
            qp.solve(*bad)
    np.testing.assert_allclose(qp.solve(*prob).u, qp.solve(*prob).u)    # still usable afterwards


def test_cvxpy_parameters_hold_the_assigned_values():
    """The assignment that skips CVXPY's validation stores what ``.value`` would."""
    qp = MPCQP(2, 1, MPCSettings(horizon=10))
    A, B, c, x0, r = ltv_problem(3)
    qp.assign(A, B, c, x0, r)
    for k in range(10):
        np.testing.assert_array_equal(qp.A.value[:, 2 * k:2 * k + 2], A[k])
        np.testing.assert_array_equal(qp.B.value[:, k:k + 1], B[k])
    np.testing.assert_array_equal(qp.c.value, c.T)
    np.testing.assert_array_equal(qp.x0.value, x0)
    np.testing.assert_array_equal(qp.r.value, np.broadcast_to(r, (11, 2)).T)


def test_osqp_backend_in_the_closed_loop_matches_cvxpy():
    sc = get_scenario("physical", horizon=10, steps=15)
    model = compensated_model(40)
    trajs = []
    for backend in ("cvxpy", "osqp"):
        settings = MPCSettings(horizon=10, u_min=-20.0, u_max=20.0, backend=backend)
        trajs.append(run_closed_loop(sc.plant, MPCController(model, settings, sc.reference), sc.x0, 15))
    np.testing.assert_allclose(trajs[0].u, trajs[1].u, atol=1e-5)
