"""The SQP iterations' line search and the problem's cost it judges them by."""
import numpy as np
import pytest
import torch

from mpc import ConfigError, DynamicsModel, LinearModel, MPCController, MPCSettings
from mpc.experiment.plants import euler_spring_damper
from mpc.qp import CvxpyQP, terminal_weight
from mpc.qp.cost import plan_cost

f64 = torch.float64


def test_the_plan_cost_is_the_qps_optimal_value_with_soft_bounds_that_bind():
    """On a linear model the QP's own plan costs what CVXPY says the problem's optimum is, every term
    in (a moving reference, u_ref, R_delta from the last input, a terminal weight, slack that binds)."""
    lin = euler_spring_damper(1.0, 10.0, 0.5, 0.1)
    settings = MPCSettings(horizon=12, Q=np.diag([1.0, 0.3]), R=np.array([[0.2]]), u_min=-15.0, u_max=15.0,
                           x_min=[-np.inf, -2.0], x_max=[np.inf, 2.0], u_ref=[1.5], R_delta=np.array([[0.4]]),
                           terminal="dare", backend="cvxpy", solver="CLARABEL")
    P_f = terminal_weight(settings, lin.A.numpy(), lin.B.numpy())
    qp = CvxpyQP(2, 1, settings, P_f)
    N = settings.horizon
    A = np.broadcast_to(lin.A.numpy(), (N, 2, 2)).copy()
    B = np.broadcast_to(lin.B.numpy(), (N, 2, 1)).copy()
    c = np.zeros((N, 2))
    r = np.stack([np.linspace(0.0, 1.0, N + 1), np.zeros(N + 1)], axis=1)
    x0, u_prev = np.array([6.0, 1.0]), np.array([-3.0])
    qp.load(A, B, c, r)
    sol = qp.solve_from(x0, u_prev)
    assert sol.max_slack > 1e-3, "the velocity bound must bind for the slack terms to be tested"
    u_ref = np.broadcast_to(qp.weights.u_ref, (N, 1))
    J = plan_cost(qp.weights, sol.x, sol.u, r, u_ref, u_prev, settings.slack_l1, settings.slack_l2)
    assert J == pytest.approx(qp.problem.value, rel=1e-6)
    assert plan_cost(qp.weights, np.full_like(sol.x, np.nan), sol.u, r, u_ref, u_prev, 1.0, 1.0) == np.inf


class SineInput(DynamicsModel):
    """``x_next = x + sin(u)``: the input's effect turns over, so a linearisation far from the plan
    points the wrong way, and full SQP steps between the bounds raise the cost."""

    n_x, n_u = 1, 1

    def stage(self, x, u, ctx=None):
        return x + torch.sin(u)


def _plan_costs(line_search: bool) -> tuple[list[float], MPCController]:
    """The rollout cost of each SQP iterate of one step from ``x = 0`` toward ``r = 2``."""
    settings = MPCSettings(horizon=3, Q=np.array([[1.0]]), R=np.array([[0.01]]), u_min=-3.0, u_max=3.0)
    model = SineInput()
    ctrl = MPCController(model, settings, np.array([2.0]), sqp_iters=8,
                         terminal_model=LinearModel(torch.eye(1, dtype=f64), torch.eye(1, dtype=f64)),
                         line_search=line_search)
    x = torch.zeros(1, dtype=f64)
    costs, solve = [], ctrl._solve_qp

    def recorded(x0, lin):
        U, X = solve(x0, lin)
        costs.append(ctrl._rollout_costs(x, U[None])[0][0])
        return U, X

    ctrl._solve_qp = recorded
    ctrl(x)
    return costs, ctrl


def test_the_line_search_keeps_the_cost_from_rising_where_full_steps_raise_it():
    full, _ = _plan_costs(False)
    assert max(full[1:]) > full[0] * 1.5, "full steps must raise the cost for the test to mean anything"
    searched, ctrl = _plan_costs(True)
    kept = ctrl._rollout_costs(torch.zeros(1, dtype=f64), ctrl.plan.numpy()[None])[0][0]
    assert kept <= searched[0] and kept < min(full[1:])


def test_a_step_that_lowers_the_cost_gives_the_same_plan_with_or_without_the_search():
    """Where every iteration lowers the cost (a mild nonlinearity), the search changes nothing, to the bit."""
    lin = euler_spring_damper(1.0, 10.0, 0.5, 0.1)

    class Stiff(DynamicsModel):
        n_x, n_u = 2, 1

        def stage(self, x, u, ctx=None):
            return lin.stage(x, u) - 0.1 * torch.stack([torch.zeros_like(x[..., 0]), 0.05 * x[..., 0] ** 3], -1)

    settings = MPCSettings(horizon=10, u_min=-20.0, u_max=20.0)
    plans = []
    for line_search in (False, True):
        ctrl = MPCController(Stiff(), settings, np.zeros(2), sqp_iters=5, terminal_model=lin, line_search=line_search)
        for x in ([3.0, 0.0], [2.0, -1.0], [0.5, 0.3]):
            ctrl(torch.tensor(x, dtype=f64))
        plans.append((ctrl.plan.numpy().copy(), list(ctrl.stats.sqp_iterations)))
    assert np.array_equal(plans[0][0], plans[1][0]) and plans[0][1] == plans[1][1] == [5, 5, 5]
    with pytest.raises(ConfigError, match="line_search must be a bool"):
        MPCController(Stiff(), settings, np.zeros(2), line_search="yes")


def test_plans_rolled_out_together_cost_what_each_costs_alone():
    """The line search's batched rollout (a memoryless model's stages over every candidate at once)
    gives each plan the states and the cost of its own rollout, and a model that rolls out by a
    method of its own is rolled out plan by plan, to the same figures."""
    class OwnRollout(SineInput):
        def rollout(self, x0, U):
            return DynamicsModel.rollout(self, x0, U)

    settings = MPCSettings(horizon=4, Q=np.array([[1.0]]), R=np.array([[0.1]]), u_min=-3.0, u_max=3.0,
                           x_min=[-1.0], x_max=[2.5], R_delta=np.array([[0.2]]))
    x = torch.tensor([0.3], dtype=f64)
    plans = np.random.default_rng(0).uniform(-3.0, 3.0, (5, 4, 1))
    figures = []
    for model in (SineInput(), OwnRollout()):
        ctrl = MPCController(model, settings, np.array([2.0]), line_search=True,
                             terminal_model=LinearModel(torch.eye(1, dtype=f64), torch.eye(1, dtype=f64)))
        costs, X = ctrl._rollout_costs(x, plans)
        assert ((X > 2.5) | (X < -1.0)).any(), "some rollout must leave the bounds for the slack to count"
        figures.append((costs, X))
        for U, c, Xp in zip(plans, costs, X):
            alone = [x]
            for u in torch.from_numpy(U):
                alone.append(model.stage(alone[-1], u))
            alone = torch.stack(alone).numpy()
            assert np.allclose(Xp, alone, rtol=1e-14, atol=1e-14)
            u_ref = np.zeros((4, 1))
            r = np.full((5, 1), 2.0)
            assert c == pytest.approx(plan_cost(ctrl.qp.weights, alone, U, r, u_ref, ctrl.u_last,
                                                settings.slack_l1, settings.slack_l2), rel=1e-12)
    assert np.allclose(figures[0][1], figures[1][1], rtol=1e-14) and np.allclose(figures[0][0], figures[1][0], rtol=1e-12)
