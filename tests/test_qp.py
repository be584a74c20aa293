"""The MPC QP against independent references: Riccati, a fresh QP, a second solver, the other backend."""
import warnings

import numpy as np
import pytest
import torch
from conftest import ltv_problem

from mpc import QP, ConfigError, CvxpyQP, MPCController, MPCSettings, OsqpQP, ShapeError, SolverFailure, make_qp
from mpc.experiment.plants import euler_spring_damper
from mpc.qp import CondensedQP

f64 = torch.float64
Q = np.diag([1.0, 0.1])
R = np.array([[0.1]])
BACKENDS = ("cvxpy", "osqp", "daqp")
FAST = ("osqp", "daqp")


def riccati_first_gain(A, B, Q, R, P_f, N, S=None):
    """Finite-horizon LQR with cross term: u_0 = -K_0 x_0 from the backward Riccati recursion of
    sum x'Qx + 2 x'Su + u'Ru + x_N' P_f x_N."""
    S = np.zeros((A.shape[0], B.shape[1])) if S is None else S
    P = P_f
    for _ in range(N):
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A + S.T)
        P = Q + A.T @ P @ A - (A.T @ P @ B + S) @ K
    return K


@pytest.mark.parametrize("solver", ["OSQP", "CLARABEL"])
@pytest.mark.parametrize("terminal", ["Q", "dare"])
def test_unconstrained_mpc_equals_riccati(solver, terminal):
    lin = euler_spring_damper(1.0, 10.0, 0.5, 0.1)
    A, B = lin.A.numpy(), lin.B.numpy()
    settings = MPCSettings(horizon=15, Q=Q, R=R, terminal=terminal, solver=solver, backend="cvxpy")
    ctrl = MPCController(lin, settings, np.zeros(2))
    P_f = ctrl.qp.P_f
    if terminal == "dare":
        assert not np.allclose(P_f, Q), "the DARE terminal weight must differ from Q for the case to differ"
    K = riccati_first_gain(A, B, Q, R, P_f, 15)
    for x0 in ([10.0, 0.0], [-3.0, 4.0], [0.5, -7.0]):
        ctrl.reset()
        u = ctrl(torch.tensor(x0, dtype=f64)).numpy()
        np.testing.assert_allclose(u, -K @ np.array(x0), atol=1e-6, rtol=1e-6)


def _input_rate_riccati(A, B, Qx, Rx, Rd, P_f, N, u_prev, x0, u_ref):
    """The first input of unconstrained MPC with R (u - u_ref) and R_delta (u - u_prev) terms, from
    the Riccati recursion of the augmented system ``[x; u_prev; 1]`` with input ``v = u``:
    x+ = A x + B v, u_prev+ = v; stage cost x'Qx + (v - u_ref)'R(v - u_ref) + (v - u_prev)'Rd(v - u_prev)."""
    nx, nu = B.shape
    Aa = np.block([[A, np.zeros((nx, nu)), np.zeros((nx, 1))],
                   [np.zeros((nu, nx + nu + 1))],
                   [np.zeros((1, nx + nu)), np.ones((1, 1))]])
    Ba = np.vstack([B, np.eye(nu), np.zeros((1, nu))])
    # v'(R + Rd)v - 2 v'(R u_ref + Rd u_prev) + const: in the augmented state, the cross term S
    Qa = np.zeros((nx + nu + 1,) * 2)
    Qa[:nx, :nx] = Qx
    Qa[nx:nx + nu, nx:nx + nu] = Rd
    Qa[-1, -1] = u_ref @ Rx @ u_ref
    S = np.zeros((nx + nu + 1, nu))
    S[nx:nx + nu] = -Rd
    S[-1] = -(Rx @ u_ref)
    Pa = np.zeros_like(Qa)
    Pa[:nx, :nx] = P_f
    K = riccati_first_gain(Aa, Ba, Qa, Rx + Rd, Pa, N, S)
    return -K @ np.concatenate([x0, u_prev, [1.0]])


@pytest.mark.parametrize("backend", BACKENDS)
def test_input_reference_and_rate_penalty_equal_the_augmented_riccati_solution(backend):
    lin = euler_spring_damper(1.0, 10.0, 0.5, 0.1)
    A, B = lin.A.numpy(), lin.B.numpy()
    u_ref, Rd = np.array([1.5]), np.array([[0.7]])
    settings = MPCSettings(horizon=12, Q=Q, R=R, u_ref=u_ref, R_delta=Rd, backend=backend)
    qp = make_qp(2, 1, settings)
    As, Bs, cs = np.tile(A, (12, 1, 1)), np.tile(B, (12, 1, 1)), np.zeros((12, 2))
    for x0, u_prev in (([10.0, 0.0], [0.0]), ([-3.0, 4.0], [2.0]), ([0.5, -7.0], [-4.0])):
        x0, u_prev = np.array(x0), np.array(u_prev)
        u = qp.solve(As, Bs, cs, x0, np.zeros(2), u_prev).u[0]
        ref = _input_rate_riccati(A, B, Q, R, Rd, qp.P_f, 12, u_prev, x0, u_ref)
        np.testing.assert_allclose(u, ref, atol=1e-5, rtol=1e-5)
    # the two terms act: without them the first input differs
    plain = make_qp(2, 1, MPCSettings(horizon=12, Q=Q, R=R, backend=backend))
    x0 = np.array([0.5, -7.0])
    assert abs(plain.solve(As, Bs, cs, x0, np.zeros(2)).u[0, 0] - qp.solve(As, Bs, cs, x0, np.zeros(2), [-4.0]).u[0, 0]) > 0.1


@pytest.mark.parametrize("wide", [False, True])
@pytest.mark.parametrize("backend", FAST)
def test_input_rate_penalty_backends_agree_with_active_bounds(backend, wide):
    """With ``u_ref`` and ``R_delta``, against CVXPY/CLARABEL: with tight input bounds (some active)
    and with wide ones, where the first input is free and the last applied input moves the plan."""
    kw = dict(horizon=10, Q=np.diag([2.0, 0.5]), R=np.array([[0.3]]), u_min=-1.0, u_max=2.0, u_ref=0.4,
              R_delta=np.array([[2.0]]), x_min=[-np.inf, -1.5], x_max=[3.0, 1.5])
    if wide:
        kw.update(u_min=-50.0, u_max=50.0)
    tight = dict(tol_gap_abs=1e-11, tol_gap_rel=1e-11, tol_feas=1e-11, tol_ktratio=1e-9)
    ref = CvxpyQP(2, 1, MPCSettings(solver="CLARABEL", solver_options=tight, **kw, backend="cvxpy"))
    fast = make_qp(2, 1, MPCSettings(backend=backend, **kw))
    active = moved = 0
    for seed in range(4):
        prob = ltv_problem(seed)
        u_prev = np.array([1.5 - seed])
        a, b = ref.solve(*prob, u_prev), fast.solve(*prob, u_prev)
        np.testing.assert_allclose(b.u, a.u, atol=2e-5)                 # OSQP's own tolerance here
        active += int(np.any(np.isclose(a.u, kw["u_min"], atol=1e-7) | np.isclose(a.u, kw["u_max"], atol=1e-7)))
        if wide:                                                        # the last input matters
            moved += int(np.abs(fast.solve(*prob, u_prev + 1.0).u[0] - b.u[0]).max() > 1e-2)
    assert active > 0 or (wide and moved > 0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_an_input_reference_per_stage_enters_every_backend(backend):
    """``load_input_reference(u_ref (N, n_u))``: stage ``k``'s ``R`` charges ``u_k - u_ref_k``. Against the
    problem written out stage by stage in CVXPY and solved by CLARABEL from scratch (two inputs, a
    coupled ``R``, ``R_delta``, input bounds); the settings' ``u_ref`` at every stage gives back the plan
    of no call; a window of the wrong shape is refused."""
    import cvxpy as cp
    N, nx, nu = 8, 2, 2
    A, B, c, x0, r = ltv_problem(3, N, nx, nu)
    Q, R, Rd = np.diag([2.0, 0.5]), np.array([[0.4, 0.1], [0.1, 0.3]]), np.diag([0.5, 1.0])
    kw = dict(horizon=N, Q=Q, R=R, R_delta=Rd, u_min=[-1.0, -2.0], u_max=[1.5, 2.0], u_ref=[0.2, -0.1])
    Ur = np.stack([np.linspace(-0.5, 1.2, N), np.linspace(1.0, -1.5, N)], axis=1)
    u_prev = np.array([0.3, -0.4])
    opts = dict(solver="CLARABEL", solver_options=dict(tol_gap_abs=1e-11, tol_gap_rel=1e-11, tol_feas=1e-11)) \
        if backend == "cvxpy" else {}
    qp = make_qp(nx, nu, MPCSettings(backend=backend, **kw, **opts))
    held = qp.solve(A, B, c, x0, r, u_prev)
    qp.load_input_reference(Ur)
    got = qp.solve(A, B, c, x0, r, u_prev)
    x, u = cp.Variable((N + 1, nx)), cp.Variable((N, nu))
    cost = cp.quad_form(x[N] - r[N], Q)
    for k in range(N):
        cost += cp.quad_form(x[k] - r[k], Q) + cp.quad_form(u[k] - Ur[k], R) + \
            cp.quad_form(u[k] - (u_prev if k == 0 else u[k - 1]), Rd)
    cons = [x[0] == x0, u >= np.array(kw["u_min"]), u <= np.array(kw["u_max"])]
    cons += [x[k + 1] == A[k] @ x[k] + B[k] @ u[k] + c[k] for k in range(N)]
    with warnings.catch_warnings():                                     # the stage-by-stage form: SciPy's backend
        warnings.simplefilter("ignore", UserWarning)
        cp.Problem(cp.Minimize(cost), cons).solve(solver="CLARABEL", tol_gap_abs=1e-11, tol_gap_rel=1e-11,
                                                  tol_feas=1e-11)
    np.testing.assert_allclose(got.u, u.value, atol=2e-5)               # OSQP's own tolerance here
    assert np.abs(got.u - held.u).max() > 0.05                          # the window moved the plan
    assert np.any(np.isclose(got.u, kw["u_max"], atol=1e-6) | np.isclose(got.u, kw["u_min"], atol=1e-6))
    qp.load_input_reference(np.tile(kw["u_ref"], (N, 1)))
    np.testing.assert_allclose(qp.solve(A, B, c, x0, r, u_prev).u, held.u, atol=1e-7)
    with pytest.raises(ShapeError, match=r"^the input reference of the horizon must be \(8, 2\), got \(7, 2\)$"):
        qp.load_input_reference(Ur[:-1])


def test_reused_qp_matches_freshly_built_one():
    rng = np.random.default_rng(0)
    N, nx, nu = 8, 3, 2
    settings = MPCSettings(horizon=N, Q=np.eye(3), R=0.5 * np.eye(2), u_min=-1.0, u_max=1.0,
                           x_min=-2.0, x_max=2.0, solver="CLARABEL", backend="cvxpy")
    reused = CvxpyQP(nx, nu, settings)
    for _ in range(4):
        A = np.eye(nx) + 0.1 * rng.standard_normal((N, nx, nx))
        B = rng.standard_normal((N, nx, nu))
        c = 0.1 * rng.standard_normal((N, nx))
        x0, r = rng.standard_normal(nx), 0.3 * rng.standard_normal((N + 1, nx))
        a = reused.solve(A, B, c, x0, r)
        b = CvxpyQP(nx, nu, settings).solve(A, B, c, x0, r)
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
                        solver=solver, backend="cvxpy")
        sols[solver] = CvxpyQP(2, 1, s).solve(A, B, np.zeros((N, 2)), np.array([10.0, 0.0]), np.zeros(2))
    assert np.isclose(np.abs(sols["CLARABEL"].u).max(), 15.0, atol=1e-5), "the input bound must be active"
    np.testing.assert_allclose(sols["OSQP"].u, sols["CLARABEL"].u, atol=1e-4)
    np.testing.assert_allclose(sols["OSQP"].x, sols["CLARABEL"].x, atol=1e-4)


def _lti(lin, N):
    return np.tile(lin.A.numpy(), (N, 1, 1)), np.tile(lin.B.numpy(), (N, 1, 1)), np.zeros((N, 2))


def test_input_bound_is_active_and_respected():
    lin = euler_spring_damper(1.0, 10.0, 0.5, 0.1)
    u_free = CvxpyQP(2, 1, MPCSettings(horizon=20)).solve(*_lti(lin, 20), np.array([10.0, 0.0]), np.zeros(2)).u
    bound = 0.5 * np.abs(u_free).max()
    tight = CvxpyQP(2, 1, MPCSettings(horizon=20, u_min=-bound, u_max=bound, solver="CLARABEL", backend="cvxpy"))
    u = tight.solve(*_lti(lin, 20), np.array([10.0, 0.0]), np.zeros(2)).u
    assert np.abs(u_free).max() > bound * 1.5, "the unconstrained plan must violate the bound"
    assert np.abs(u).max() <= bound + 1e-7
    assert np.isclose(np.abs(u).max(), bound, atol=1e-6), "the bound must be active"


def test_soft_state_bound_is_active_and_slack_zero_when_feasible():
    lin = euler_spring_damper(1.0, 10.0, 0.5, 0.1)
    A, B, c = _lti(lin, 20)
    free = CvxpyQP(2, 1, MPCSettings(horizon=20, solver="CLARABEL", backend="cvxpy")).solve(
        A, B, c, np.array([10.0, 0.0]), np.zeros(2))
    vmax = 0.6 * np.abs(free.x[:, 1]).max()
    soft = CvxpyQP(2, 1, MPCSettings(horizon=20, x_min=[-np.inf, -vmax], x_max=[np.inf, vmax], solver="CLARABEL",
                                     backend="cvxpy"))
    sol = soft.solve(A, B, c, np.array([10.0, 0.0]), np.zeros(2))
    assert np.abs(free.x[:, 1]).max() > vmax * 1.5
    assert np.abs(sol.x[1:, 1]).max() <= vmax + 1e-6 and sol.max_slack < 1e-6
    assert np.isclose(np.abs(sol.x[1:, 1]).max(), vmax, atol=1e-5), "the state bound must be active"
    # infeasible as a hard bound (velocity bound far below what the input can hold): slack, no failure
    strict = CvxpyQP(2, 1, MPCSettings(horizon=20, u_min=-1, u_max=1, x_min=[-np.inf, -0.01], x_max=[np.inf, 0.01]))
    sol = strict.solve(A, B, c, np.array([10.0, 0.0]), np.zeros(2))
    assert sol.max_slack > 0.1


@pytest.mark.parametrize("backend", FAST)
@pytest.mark.parametrize("bounds", ["none", "input", "input+soft-state", "input+cheap-soft-state"])
def test_fast_backends_match_cvxpy_with_clarabel(bounds, backend):
    """Each fast backend against the CVXPY problem solved by CLARABEL to tight tolerances, on reused
    QPs with new data every solve; with bounds, some input bound is active, and with soft state
    bounds some state bound is active or violated (its slack paid)."""
    kw = {"none": {}, "input": dict(u_min=-1.0, u_max=2.0),
          "input+soft-state": dict(u_min=-1.0, u_max=2.0, x_min=[-np.inf, -1.5], x_max=[3.0, 1.5]),
          # slack cheap enough that both of its terms shape the plan
          "input+cheap-soft-state": dict(u_min=-1.0, u_max=2.0, x_min=[-np.inf, -0.5], x_max=[1.0, 0.5],
                                         slack_l1=0.5, slack_l2=2.0)}[bounds]
    tight = dict(tol_gap_abs=1e-11, tol_gap_rel=1e-11, tol_feas=1e-11, tol_ktratio=1e-9)
    s_ref = MPCSettings(horizon=10, Q=np.diag([2.0, 0.5]), R=np.array([[0.3]]), terminal="Q", solver="CLARABEL",
                        solver_options=tight, **kw, backend="cvxpy")
    s_fast = MPCSettings(horizon=10, Q=np.diag([2.0, 0.5]), R=np.array([[0.3]]), terminal="Q", backend=backend, **kw)
    ref, fast = CvxpyQP(2, 1, s_ref), make_qp(2, 1, s_fast)
    active = slack = state_active = 0
    for seed in range(5):                                               # reused: new values every solve
        prob = ltv_problem(seed)
        a, b = ref.solve(*prob), fast.solve(*prob)
        np.testing.assert_allclose(b.u, a.u, atol=1e-6)
        np.testing.assert_allclose(b.x, a.x, atol=1e-6)
        active += int(np.any(np.isclose(a.u, -1.0, atol=1e-7) | np.isclose(a.u, 2.0, atol=1e-7)))
        slack += int(a.max_slack > 1e-6)
        if "x_min" in kw:
            np.testing.assert_allclose(b.max_slack, a.max_slack, atol=1e-5)
            v = a.x[1:, 1]
            state_active += int(np.any(np.isclose(np.abs(v), 1.5, atol=1e-6)) or a.max_slack > 1e-6)
    if bounds != "none":
        assert active > 0, "some input bound must be active for the comparison to mean anything"
    if "x_min" in kw:
        assert state_active > 0, "some soft state bound must bind for the comparison to mean anything"


@pytest.mark.parametrize("backend", BACKENDS)
def test_both_backends_implement_the_protocol(backend):
    qp = make_qp(2, 1, MPCSettings(horizon=4, backend=backend))
    assert isinstance(qp, QP) and type(qp) is {"cvxpy": CvxpyQP, "osqp": OsqpQP, "daqp": CondensedQP}[backend]


@pytest.mark.parametrize("backend", BACKENDS)
def test_non_finite_qp_data_raise_solver_failure(backend):
    qp = make_qp(2, 1, MPCSettings(horizon=10, u_min=-1.0, u_max=2.0, backend=backend))
    prob = ltv_problem(0)
    qp.solve(*prob)
    for i, name in enumerate(("A", "B", "c", "x0", "reference")):
        bad = [np.array(a, dtype=float, copy=True) for a in prob]
        bad[i].flat[0] = np.nan
        with pytest.raises(SolverFailure, match=f"{name} holds non-finite"):
            qp.solve(*bad)
    fresh = make_qp(2, 1, MPCSettings(horizon=10, u_min=-1.0, u_max=2.0, backend=backend)).solve(*prob)
    np.testing.assert_allclose(qp.solve(*prob).u, fresh.u, atol=1e-6)   # still usable afterwards


def test_cvxpy_parameters_hold_the_assigned_values():
    """The assignment that skips CVXPY's validation stores what ``.value`` would."""
    qp = CvxpyQP(2, 1, MPCSettings(horizon=10))
    A, B, c, x0, r = ltv_problem(3)
    qp.load(A, B, c, r)
    for k in range(10):
        np.testing.assert_array_equal(qp.A.value[:, 2 * k:2 * k + 2], A[k])
        np.testing.assert_array_equal(qp.B.value[:, k:k + 1], B[k])
    np.testing.assert_array_equal(qp.c.value, c.T)
    np.testing.assert_array_equal(qp.r.value, np.broadcast_to(r, (11, 2)).T)


def test_bad_mpc_settings_raise():
    with pytest.raises(ConfigError, match="horizon"):
        MPCSettings(horizon=0)
    with pytest.raises(ConfigError, match="backend"):
        MPCSettings(backend="gurobi")
    with pytest.raises(ConfigError, match="needs backend='cvxpy'"):
        MPCSettings(solver="CLARABEL")                                 # a CVXPY solver, the DAQP backend
    with pytest.raises(ConfigError, match="not DAQP settings"):
        make_qp(2, 1, MPCSettings(solver_options={"eps_abs": 1e-9}))
    with pytest.raises(ConfigError, match="time_limit"):
        MPCSettings(time_limit=-1.0)
    with pytest.raises(ConfigError, match=r"^u_min 3.0 exceeds u_max 1.0$"):
        MPCSettings(u_min=3.0, u_max=1.0)                                # refused when made, before any model
    with pytest.raises(ConfigError, match=r"^x_min \[0. 2.\] exceeds x_max 1.0$"):
        MPCSettings(x_min=[0.0, 2.0], x_max=1.0)
    with pytest.raises(ConfigError, match=r"^R, u_min and u_max disagree on the number of inputs \(R 1 \(the "
                                          r"default value\), u_min 2, u_max 3\)$"):            # sizes that disagree: when made
        MPCSettings(u_min=[0.0, 0.0], u_max=[1.0, 2.0, 3.0])
    MPCSettings(R=np.eye(3), u_min=0.0, u_max=[1.0, 2.0, 3.0])          # agreeing: checked with the model's sizes
    with pytest.raises(ConfigError, match="positive semidefinite"):
        CvxpyQP(2, 1, MPCSettings(Q=np.diag([1.0, -0.1])))
    with pytest.raises(ConfigError, match="positive definite"):
        CvxpyQP(2, 1, MPCSettings(R=np.array([[0.0]])))
    with pytest.raises(ConfigError, match="R_delta must be positive semidefinite"):
        OsqpQP(2, 1, MPCSettings(R_delta=np.array([[-1.0]])))
    with pytest.raises(ShapeError, match="Q must be"):
        CvxpyQP(3, 1, MPCSettings())
    with pytest.raises(ConfigError, match="R and u_ref disagree"):      # the settings themselves refuse it
        MPCSettings(u_ref=[1.0, 2.0])
    with pytest.raises(ShapeError, match=r"R \(1, 1\), got \(2, 2\), \(2, 2\)"):   # agreeing, not the QP's size
        CvxpyQP(2, 1, MPCSettings(R=np.eye(2), u_ref=[1.0, 2.0]))
    with pytest.raises(ConfigError, match="u_min"):
        CvxpyQP(2, 1, MPCSettings(u_min=1.0, u_max=-1.0))
    with pytest.raises(ConfigError, match=r"^u_ref \[1.5\] lies outside the input bounds \(u_min \[0.05\], "
                                          r"u_max \[0.85\]\): R charges"):
        make_qp(2, 1, MPCSettings(u_ref=1.5, u_min=0.05, u_max=0.85))
    with pytest.raises(ConfigError, match=r"u_ref \[-1.0\] lies outside .* u_max \[inf\]"):     # one side bounded
        make_qp(2, 1, MPCSettings(u_ref=-1.0, u_min=0.0))
    make_qp(2, 1, MPCSettings(u_ref=0.85, u_min=0.05, u_max=0.85))     # on a bound: inside
    make_qp(2, 1, MPCSettings(u_min=0.05, u_max=0.85))                 # unset (zero, below u_min): R charges u itself
    with pytest.raises(ShapeError, match=r"got \(2, 2\), \(\) \(a weight is a matrix, np.diag"):
        make_qp(2, 1, MPCSettings(R=0.1))                               # a number: refused, saying what a weight is
    with pytest.raises(ShapeError, match=r"R_delta must be \(1, 1\), got \(\) \(a matrix"):
        make_qp(2, 1, MPCSettings(R_delta=1.0))
    qp = CvxpyQP(2, 1, MPCSettings(horizon=5))
    with pytest.raises(ShapeError, match="expected A"):
        qp.solve(np.zeros((4, 2, 2)), np.zeros((5, 2, 1)), np.zeros((5, 2)), np.zeros(2), np.zeros(2))


def _memory_problem(seed, N=8, nx=2, nu=1):
    A, B, c, x0, r = ltv_problem(seed, N, nx, nu)
    rng = np.random.default_rng(100 + seed)
    H = 0.1 * rng.standard_normal((N, nx, N * (nx + nu)))
    for k in range(N):
        H[k, :, k * (nx + nu):] = 0.0                                     # only j < k
    return A, B, c, x0, r, H


def _condensed_reference(A, B, c, x0, r, H, settings):
    """The memory QP condensed by hand: X = S U + e from the recursion, a dense QP in U alone
    (input bounds only), solved by CVXPY/CLARABEL from scratch."""
    import cvxpy as cp
    N, nx, nu = B.shape
    nxu = nx + nu
    # x_{k+1} = A_k x_k + B_k u_k + c_k + sum_j H_kj [x_j; u_j]: affine in U; build S, e column by column
    def rollout(U):
        X = [x0]
        for k in range(N):
            v = A[k] @ X[k] + B[k] @ U[k] + c[k]
            for j in range(k):
                v = v + H[k][:, j * nxu:(j + 1) * nxu] @ np.concatenate([X[j], U[j]])
            X.append(v)
        return np.array(X)
    e = rollout(np.zeros((N, nu)))
    S = np.stack([(rollout(np.eye(N * nu)[i].reshape(N, nu)) - e).ravel() for i in range(N * nu)], 1)
    u = cp.Variable(N * nu)
    X = cp.reshape(S @ u + e.ravel(), (N + 1, nx), order="C")
    Qh = np.linalg.cholesky(settings.Q)
    cost = cp.sum_squares((X[:N] - r[:N]) @ Qh) + cp.sum_squares((X[N] - r[N]) @ Qh) + \
        settings.R[0, 0] * cp.sum_squares(u)
    prob = cp.Problem(cp.Minimize(cost), [u >= settings.u_min, u <= settings.u_max])
    prob.solve(solver="CLARABEL")
    return u.value.reshape(N, nu), rollout(u.value.reshape(N, nu))


@pytest.mark.parametrize("backend", BACKENDS)
def test_memory_terms_enter_the_qp_as_the_condensed_problem(backend):
    """A QP built with memory=True solves the problem whose dynamics carry the H_{k,j} terms:
    against that problem condensed by hand and solved from scratch, with a bound active."""
    settings = MPCSettings(horizon=8, Q=np.diag([2.0, 0.5]), R=np.array([[0.3]]), u_min=-1.0, u_max=2.0,
                           backend=backend)
    qp = make_qp(2, 1, settings, memory=True)
    active = 0
    for seed in range(3):
        A, B, c, x0, r, H = _memory_problem(seed)
        sol = qp.solve(A, B, c, x0, r, None, H)
        u_ref, x_ref = _condensed_reference(A, B, c, x0, r, H, settings)
        np.testing.assert_allclose(sol.u, u_ref, atol=1e-4)                 # OSQP's accuracy, either backend
        np.testing.assert_allclose(sol.x, x_ref, atol=1e-4)
        active += int(np.any(np.isclose(u_ref, -1.0, atol=1e-6) | np.isclose(u_ref, 2.0, atol=1e-6)))
        plain = make_qp(2, 1, settings).solve(A, B, c, x0, r)
        assert np.abs(plain.u - sol.u).max() > 1e-3, "the memory terms must change the plan"
    assert active > 0
    with pytest.raises(ShapeError, match="without memory terms"):
        make_qp(2, 1, settings).load(A, B, c, r, H)
    with pytest.raises(SolverFailure, match="H holds non-finite"):
        qp.load(A, B, c, r, np.full_like(H, np.nan))


@pytest.mark.parametrize("backend", BACKENDS)
def test_hard_state_bounds_hold_and_say_when_they_cannot(backend):
    """With ``hard_state_bounds`` a bound that the soft QP violates holds exactly (against
    CVXPY/CLARABEL with the same hard bounds), and a state from which no input can keep it is a
    failed solve that says so."""
    lin = euler_spring_damper(1.0, 10.0, 0.5, 0.1)
    A, B, c = _lti(lin, 20)
    kw = dict(horizon=20, u_min=-100.0, u_max=100.0, x_min=[-np.inf, -12.0], x_max=[np.inf, 12.0])
    x0 = np.array([10.0, 0.0])
    soft = make_qp(2, 1, MPCSettings(**kw, slack_l1=1.0, slack_l2=1e-3, backend=backend)).solve(A, B, c, x0, np.zeros(2))
    assert soft.max_slack > 1e-2, "the cheap slack must be used for the comparison to mean anything"
    hard = make_qp(2, 1, MPCSettings(**kw, hard_state_bounds=True, backend=backend)).solve(A, B, c, x0, np.zeros(2))
    ref = make_qp(2, 1, MPCSettings(**kw, hard_state_bounds=True, backend="cvxpy", solver="CLARABEL")).solve(
        A, B, c, x0, np.zeros(2))
    assert np.abs(hard.x[1:, 1]).max() <= 12.0 + 1e-6 and hard.max_slack < 1e-9
    assert np.isclose(np.abs(hard.x[1:, 1]).max(), 12.0, atol=1e-5), "the hard bound must bind"
    np.testing.assert_allclose(hard.u, ref.u, atol=1e-4)
    strict = make_qp(2, 1, MPCSettings(horizon=20, u_min=-1.0, u_max=1.0, x_min=[-np.inf, -0.01],
                                       x_max=[np.inf, 0.01], hard_state_bounds=True, backend=backend))
    with pytest.raises(SolverFailure, match="hard state bounds cannot be kept"):
        strict.solve(A, B, c, x0, np.zeros(2))


def test_singular_R_needs_a_definite_rate_penalty():
    """``R`` may be singular when ``R_delta`` is positive definite (the QP stays strictly convex in
    the inputs): the plan then equals CVXPY/CLARABEL's; without ``R_delta`` it is refused."""
    kw = dict(horizon=10, R=np.array([[0.0]]), R_delta=np.array([[0.5]]), u_min=-1.0, u_max=2.0)
    prob = ltv_problem(1)
    ref = make_qp(2, 1, MPCSettings(**kw, backend="cvxpy", solver="CLARABEL")).solve(*prob)
    for backend in FAST:
        np.testing.assert_allclose(make_qp(2, 1, MPCSettings(**kw, backend=backend)).solve(*prob).u, ref.u, atol=1e-5)
    with pytest.raises(ConfigError, match="R may be singular only with a positive definite R_delta"):
        make_qp(2, 1, MPCSettings(horizon=10, R=np.array([[0.0]])))


@pytest.mark.parametrize("memory", [False, True])
@pytest.mark.parametrize("nx, nu, N", [(2, 1, 20), (4, 2, 7), (3, 2, 1)])
def test_compiled_condensing_equals_the_triangular_solve(monkeypatch, nx, nu, N, memory):
    """The daqp backend's compiled forward recursion (mpc.qp.kernels) against its numpy path, the
    block-triangular solve: the same condensed data and the same plan, with binding input bounds,
    soft state bounds and an input-rate penalty."""
    from mpc.qp import kernels
    rng = np.random.default_rng(nx * 100 + N)
    s = MPCSettings(horizon=N, Q=np.diag(rng.uniform(0.1, 2, nx)), R=0.1 * np.eye(nu), u_min=-0.5, u_max=0.5,
                    x_min=-1.0, x_max=1.0, R_delta=0.05 * np.eye(nu), u_ref=rng.normal(size=nu) * 0.1,
                    backend="daqp")
    A = rng.normal(size=(N, nx, nx)) * 0.3 + np.eye(nx)
    B, c = rng.normal(size=(N, nx, nu)), 0.1 * rng.normal(size=(N, nx))
    r, x0, u_prev = rng.normal(size=(N + 1, nx)), 2 * rng.normal(size=nx), rng.normal(size=nu)
    H = 0.05 * rng.normal(size=(N, nx, N * (nx + nu))) if memory else None
    out = {}
    for compiled in (True, False):
        monkeypatch.setattr(kernels, "ENABLED", compiled)
        qp = make_qp(nx, nu, s, memory=memory)
        sol = qp.solve(A, B, c, x0, r, u_prev, H)
        out[compiled] = (qp, sol)
    (a, sa), (b, sb) = out[True], out[False]
    for name in ("Sx", "Su", "s", "G", "P", "A_soft"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=1e-11, atol=1e-11, err_msg=name)
    np.testing.assert_allclose(sa.u, sb.u, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(sa.x, sb.x, rtol=1e-9, atol=1e-10)
    assert np.abs(sa.u).max() >= 0.5 - 1e-9 or N == 1                   # an input bound binds


def test_compiled_plan_and_data_checks_equal_the_numpy_ones(monkeypatch):
    """The one-pass compiled checks of a returned plan (finite, within the bounds to the tolerance) and
    of the stage data (finite, on strided views as the controller passes them) decide as the numpy
    expressions they replace, for every bound layout, near the tolerance's edge and for NaN/inf anywhere."""
    from mpc.qp import kernels
    from mpc.qp.protocol import BOUND_CHECK_TOL, check_plan, plan_bounds
    if not kernels.ENABLED:
        pytest.skip("numba is not installed")
    rng = np.random.default_rng(0)

    def verdict(u, bounds):
        try:
            check_plan(u, bounds, "x")
            return "ok"
        except SolverFailure as err:
            return str(err)

    def numpy_verdict(u, lo, hi):                                         # the expressions it replaces
        if not np.all(np.isfinite(u)):
            return "x returned no finite plan"
        scale = BOUND_CHECK_TOL * (1 + np.abs(u).max())
        if (lo is not None and np.any(u < lo - scale)) or (hi is not None and np.any(u > hi + scale)):
            return "x returned a plan outside the input bounds"
        return "ok"

    layouts = [(None, None), (-1.0, None), (None, np.array([2.0, 0.5])), (np.array([-1.0, -np.inf]), 1.0)]
    seen = set()
    for lo, hi in layouts:
        bounds = plan_bounds(lo, hi, 2)
        for trial in range(60):
            u = rng.uniform(-0.4, 0.4, (6, 2))                              # every bound is >= 0.5 away
            f = rng.choice([0.5, 1.5])                                          # inside / outside the slack
            if trial % 5 == 1 and lo is not None:
                b = bounds.lo[0]
                u[rng.integers(6), 0] = b - f * BOUND_CHECK_TOL * (1 + abs(b))
            if trial % 5 == 2 and hi is not None:
                b = bounds.hi[1]
                u[rng.integers(6), 1] = b + f * BOUND_CHECK_TOL * (1 + abs(b))
            if trial % 5 == 3:
                u.flat[rng.integers(12)] = rng.choice([np.nan, np.inf, -np.inf])
            want, got = numpy_verdict(u, lo, hi), verdict(u, bounds)
            assert got == want, (lo, hi, u)
            monkeypatch.setattr(kernels, "ENABLED", False)                 # check_plan's numpy path
            assert verdict(u, bounds) == want, (lo, hi, u)
            monkeypatch.setattr(kernels, "ENABLED", True)
            seen.add(want)
    assert len(seen) == 3                                                     # ok, non-finite, outside
    for part in ("none", "A", "B", "c", "r"):
        J = rng.standard_normal((5, 2, 3))                                     # [A B] of each stage, one array
        c, r = rng.standard_normal((5, 2)), rng.standard_normal((6, 2))
        A, B = J[..., :2], J[..., 2:]                                         # strided views, as passed
        if part != "none":
            bad = {"A": A, "B": B, "c": c, "r": r}[part]
            bad[tuple(rng.integers(n) for n in bad.shape)] = rng.choice([np.nan, np.inf])
        for ref in (r, r[-1]):                                                # a trajectory, a set point
            assert kernels.all_finite(A, B, c, ref) == bool(np.isfinite(A.sum() + B.sum() + c.sum() + ref.sum()))


@pytest.mark.parametrize("hard", [False, True])
def test_daqp_any_order_of_loads_and_solves_matches_a_fresh_qp(hard):
    """Loads in a row, several solves from one load, a load without a solve and a solve after a
    failed one (DAQP's working set carried over each time) each give what a QP built for that one
    problem gives."""
    kw = dict(horizon=10, u_min=-1.0, u_max=1.5, x_min=[-2.5, -3.0], x_max=[2.5, 3.0], hard_state_bounds=hard)
    qp = make_qp(2, 1, MPCSettings(backend="daqp", **kw))

    def check(problem, x0):
        A, B, c, _, r = problem
        fresh = make_qp(2, 1, MPCSettings(backend="daqp", **kw)).solve(A, B, c, x0, r)
        got = qp.solve_from(x0)
        np.testing.assert_allclose(got.u, fresh.u, atol=1e-9)
        np.testing.assert_allclose(got.x, fresh.x, atol=1e-9)

    p = [ltv_problem(s) for s in range(4)]
    x0s = [0.3 * ltv_problem(s)[3] for s in range(4)]
    qp.load(*p[0][:3], p[0][4])                                        # the first load sets DAQP up
    check(p[0], x0s[0])
    check(p[0], x0s[1])                                                # another state, the same load
    qp.load(*p[1][:3], p[1][4])
    qp.load(*p[2][:3], p[2][4])                                        # two loads in a row: the last holds
    check(p[2], x0s[2])
    qp.load(*p[3][:3], p[3][4])                                        # a load no solve follows
    qp.load(*p[1][:3], p[1][4])
    check(p[1], x0s[3])
    if hard:                                                           # a solve that fails, then others
        with pytest.raises(SolverFailure, match="hard state bounds cannot be kept"):
            qp.solve_from(np.array([40.0, 40.0]))
        check(p[1], x0s[0])
        qp.load(*p[2][:3], p[2][4])
        check(p[2], x0s[1])


def test_a_qp_of_your_own_built_as_the_protocol_says_plans_as_the_library_s():
    """A backend written from the QP docstring alone (here it hands the problem to the CVXPY backend)
    is taken by the controller; one that lacks the bounds or the checked weights is refused in one line."""
    from dataclasses import replace

    from mpc.qp.settings import checked_weights
    nom = euler_spring_damper(1.0, 10.0, 0.5, 0.1)
    s = MPCSettings(horizon=6, Q=np.eye(2), R=np.eye(1) * 0.1, u_min=-2, u_max=2)

    class Mine:
        memory = False

        def __init__(self):
            self.n_x, self.n_u, self.N, self.settings = 2, 1, s.horizon, s
            self.weights = checked_weights(2, 1, s)
            self.u_min, self.u_max = self.weights.u_min, self.weights.u_max
            self.inner = CvxpyQP(2, 1, s)

        def load(self, A, B, c, r, H=None):
            self.inner.load(A, B, c, r)

        def solve_from(self, x0, u_prev=None):
            return self.inner.solve_from(x0, u_prev)

        def solve(self, A, B, c, x0, r, u_prev=None, H=None):
            self.load(A, B, c, r)
            return self.solve_from(x0, u_prev)

    x = torch.tensor([3.0, 0.0], dtype=torch.float64)
    mine = MPCController(nom, s, reference=np.zeros(2), qp=Mine())(x)
    ref = MPCController(nom, replace(s, backend="cvxpy"), reference=np.zeros(2))(x)
    torch.testing.assert_close(mine, ref)
    bare = Mine()
    del bare.u_min
    with pytest.raises(ConfigError, match="Mine has no u_min"):
        MPCController(nom, s, reference=np.zeros(2), qp=bare)


@pytest.mark.parametrize("backend", ["osqp", "cvxpy"])
def test_a_misspelt_solver_option_is_a_setting_error_not_a_failing_plan(backend):
    """A typo in solver_options would fail every solve, each one falling back: it is refused instead."""
    nom = euler_spring_damper(1.0, 10.0, 0.5, 0.1)
    s = MPCSettings(horizon=5, Q=np.eye(2), R=np.eye(1) * 0.1, backend=backend, solver_options={"eps_abz": 1e-3})
    with pytest.raises(ConfigError, match=r"solver_options \['eps_abz'\]: OSQP says .*eps_abz"):
        MPCController(nom, s, reference=np.zeros(2))(torch.tensor([1.0, 0.0], dtype=torch.float64))
