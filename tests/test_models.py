"""Dynamics models against independent references: the ESN's own step, finite differences, hand-derived matrices."""
from dataclasses import replace

import numpy as np
import pytest
import scipy.linalg
import torch
from conftest import compensated_model

from esn_torch import ESN
from mpc import CompensatedModel, ConfigError, DynamicsModel, LinearModel, ShapeError, UnknownNameError, linearize_at
from mpc.experiment.plants import Pendulum, SpringDamper, euler_spring_damper
from mpc.experiment.scenarios import get_scenario
from mpc.models import FusedStage, stage_jacobians

f64 = torch.float64


def finite_difference_jacobians(f, x, u, eps=1e-6):
    A = torch.stack([(f(x + eps * e, u) - f(x - eps * e, u)) / (2 * eps) for e in torch.eye(len(x), dtype=f64)], 1)
    B = torch.stack([(f(x, u + eps * e) - f(x, u - eps * e)) / (2 * eps) for e in torch.eye(len(u), dtype=f64)], 1)
    return A, B


def definition(model: CompensatedModel, x, u, s):
    """``f_nom(x, u) + B_n g(W_out [1; s'; z~])`` with ``s' = ESN.step(z, s)``, ``z = B_z [x; u]``:
    the model's definition from the ESN's own ``step``, ``features`` and ``readout`` (no folding)."""
    z = torch.cat([x, u]) @ model.B_z.T
    s_next = model.esn.step(z, s)
    d = model.esn.readout(model.esn.features(s_next, z))
    if model.residual_bound is not None:
        d = model.residual_bound * torch.tanh(d / model.residual_bound)
    return model.nominal.A @ x + model.nominal.B @ u + model.nominal.c + model.B_n @ d, s_next


def _model(kind, activation="tanh"):
    """Compensated models that exercise every part of the folding: a guard, a reduced z,
    n_d < n_x, no input to the readout, an affine nominal model."""
    g = torch.Generator().manual_seed(5)
    nominal = euler_spring_damper(1, 10, 0.5, 0.1)
    if kind in ("full", "fast"):                                        # fast: a fifth of the units at leak 1
        esn = ESN(3, 2, 50, seed=3, dtype=f64, activation=activation,
                  **({"fast_units": 0.2, "leak_rate": 0.3} if kind == "fast" else {}))
        B_n, B_z, bound = torch.eye(2, dtype=f64), torch.eye(3, dtype=f64), torch.tensor([0.05, 0.3], dtype=f64)
        nominal = LinearModel(nominal.A, nominal.B, torch.tensor([0.2, -0.1], dtype=f64))
    else:
        esn = ESN(2, 1, 40, seed=6, dtype=f64, activation=activation, input_to_readout=False)
        B_n, B_z, bound = torch.tensor([[0.0], [1.0]], dtype=f64), torch.eye(3, dtype=f64)[[0, 2]], None
    esn.w_out.copy_(0.2 * torch.randn(esn.w_out.shape, dtype=f64, generator=g))
    esn.set_input_normalisation(torch.linspace(-1.0, 1.0, esn.input_size, dtype=f64),
                                torch.linspace(2.0, 5.0, esn.input_size, dtype=f64))
    model = CompensatedModel(nominal, esn, B_n, B_z, residual_bound=bound)
    model.state = 0.3 * torch.randn(esn.reservoir_size, dtype=f64, generator=g)
    return model


@pytest.mark.parametrize("kind", ["full", "reduced", "fast"])
@pytest.mark.parametrize("activation", ["tanh", "sigmoid"])
def test_compensated_stage_and_rollout_equal_the_definition(kind, activation):
    """The folded stage, the buffered rollout and the differentiable rollout against the model's
    definition computed from the ESN's own step, features and readout, stage by stage."""
    model = _model(kind, activation)
    g = torch.Generator().manual_seed(2)
    x0, U = torch.randn(2, generator=g, dtype=f64) * 3, torch.randn(7, 1, generator=g, dtype=f64) * 5
    X, (S, Rs) = model.rollout(x0, U)
    Xg, _ = model.rollout(x0.clone().requires_grad_(), U)                  # the differentiable loop
    x, s = x0, model.state
    for k in range(7):
        ref, s_next = definition(model, x, U[k], s)
        torch.testing.assert_close(S[k], s, rtol=1e-12, atol=1e-13)
        torch.testing.assert_close(Rs[k], model.esn.recurrent(s), rtol=1e-12, atol=1e-13)
        torch.testing.assert_close(model.stage(x, U[k], (s, model.esn.recurrent(s))), ref, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(X[k + 1], ref, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(Xg[k + 1].detach(), ref, rtol=1e-12, atol=1e-12)
        x, s = ref, s_next
    if model.residual_bound is not None:            # the guard binds somewhere, so it was exercised
        raw = CompensatedModel(model.nominal, model.esn, model.B_n, model.B_z)
        raw.state = model.state
        assert (raw.rollout(x0, U)[0] - X).abs().max() > 1e-3


def test_the_input_part_is_formed_again_when_what_it_is_made_of_changes():
    """The cached input part against ESN.affine_input computed afresh, after in-place changes of the
    input weights, a new normalisation and a replaced nominal offset; under autograd it is not kept."""
    model = _model("full")

    def fresh():
        W_xu, b_pre = model.esn.affine_input(model.B_z)
        return W_xu, b_pre, torch.cat([model.nominal.A, model.nominal.B], dim=1), model.nominal.c

    def check():
        f = model.input_part()
        for got, want in zip((f.W_xu, f.b_pre, f.M, f.m0), fresh()):
            torch.testing.assert_close(got, want, rtol=0, atol=0)
        return f

    f0 = check()
    assert model.input_part() is f0                                      # nothing changed: kept
    with torch.no_grad():
        model.esn.w_in.mul_(1.5)                                         # in place
    check()
    model.esn.set_input_normalisation(torch.zeros(3, dtype=f64), torch.full((3,), 4.0, dtype=f64))
    check()
    model.nominal.c = torch.tensor([0.5, 0.25], dtype=f64)               # replaced
    f1 = check()
    model.B_z = model.B_z.clone().requires_grad_()
    with torch.enable_grad():
        f2 = model.input_part()
        assert f2.W_xu.requires_grad and model.input_part() is not f2    # a graph is never reused
    assert f1 is not f2


@pytest.mark.parametrize("which", ["plant", "autograd", "analytic", "fused", "graph"])
def test_jacobians_match_finite_differences(which):
    model = SpringDamper() if which == "plant" else compensated_model(
        jacobians=which, residual_bound=torch.tensor([0.3, 2.0], dtype=f64))
    g = torch.Generator().manual_seed(1)
    x0 = torch.randn(2, generator=g, dtype=f64) * 3
    U = torch.randn(6, 1, generator=g, dtype=f64) * 5
    lin = model.linearize(x0, U)
    X, ctx = model.rollout(x0, U)
    torch.testing.assert_close(lin.x, X)
    for k in range(6):
        s = None if ctx is None else (ctx[0][k], ctx[1][k])
        f = lambda x, u: model.stage(x, u, s)
        A_fd, B_fd = finite_difference_jacobians(f, X[k], U[k])
        torch.testing.assert_close(lin.A[k], A_fd, rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(lin.B[k], B_fd, rtol=1e-6, atol=1e-6)
        # the affine model is exact at the linearisation point
        torch.testing.assert_close(lin.A[k] @ X[k] + lin.B[k] @ U[k] + lin.c[k], f(X[k], U[k]))


@pytest.mark.parametrize("kind", ["full", "reduced", "fast"])
@pytest.mark.parametrize("activation", ["tanh", "sigmoid", "identity"])
def test_analytic_and_function_jacobians_match_autograd_through_the_graph(kind, activation):
    """The closed form, forward-mode autograd of the reservoir with the readout folded in, and autograd
    through the fused stage's Function against autograd through the stage's plain torch graph, in both
    shootings."""
    base = _model(kind, activation)
    g = torch.Generator().manual_seed(8)
    x0, U = torch.randn(2, generator=g, dtype=f64) * 3, torch.randn(9, 1, generator=g, dtype=f64) * 5
    guess = base.rollout(x0, U)[0] + 0.3 * torch.randn(10, 2, generator=g, dtype=f64)
    for shooting, X_guess in (("single", None), ("multiple", guess)):
        lins = []
        for j in ("graph", "analytic", "autograd", "fused"):
            m = CompensatedModel(base.nominal, base.esn, base.B_n, base.B_z, residual_bound=base.residual_bound,
                                 jacobians=j, shooting=shooting)
            m.state = base.state
            lins.append(m.linearize(x0, U, X_guess))
        for lin, j in zip(lins[1:], ("analytic", "autograd", "fused")):
            for name in ("x", "A", "B", "c"):
                torch.testing.assert_close(getattr(lin, name), getattr(lins[0], name), rtol=1e-12, atol=1e-12,
                                           msg=f"{j} {shooting} {name}")
        assert (lins[0].A - base.nominal.A).abs().max() > 1e-4, "the residual's Jacobian must not vanish"


@pytest.mark.parametrize("which", ["plant", "compensated"])
def test_one_pass_jacobians_equal_the_per_output_passes(which):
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


def test_unknown_linearisation_choices_are_refused():
    with pytest.raises(UnknownNameError, match="jacobians must be one of"):
        compensated_model(jacobians="fd")
    with pytest.raises(UnknownNameError, match="shooting must be one of"):
        compensated_model(shooting="double")


@pytest.mark.parametrize("jacobians", ["autograd", "analytic", "graph"])
def test_multiple_shooting_linearises_at_the_guess(jacobians):
    """At its own rollout the guess gives single shooting's model; elsewhere the stages are
    evaluated at the guessed states (the reservoir driven by them) and ``c_k`` holds the defects."""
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
    s = multi.state                                                    # reference: the definition along the guess
    for k in range(8):
        x_k = lin.x[k]
        ref, s_next = definition(multi, x_k, U[k], s)
        torch.testing.assert_close(lin.A[k] @ x_k + lin.B[k] @ U[k] + lin.c[k], ref, rtol=1e-12, atol=1e-12)
        f = lambda x, u: definition(multi, x, u, s)[0]
        A_fd, B_fd = finite_difference_jacobians(f, x_k, U[k])
        torch.testing.assert_close(lin.A[k], A_fd, rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(lin.B[k], B_fd, rtol=1e-6, atol=1e-6)
        s = s_next
    assert (lin.c - a.c).abs().max() > 1e-3, "the defects must show in the offsets"


def test_linear_rollout_matches_the_generic_loop_and_keeps_gradients():
    lin = euler_spring_damper(1.0, 10.0, 0.5, 0.1)
    lin = LinearModel(lin.A, lin.B, torch.tensor([0.3, -0.1], dtype=f64))
    g = torch.Generator().manual_seed(3)
    x0, U = torch.randn(2, generator=g, dtype=f64), torch.randn(12, 1, generator=g, dtype=f64)
    X, _ = lin.rollout(x0, U)
    x, ref = x0, [x0]
    for k in range(12):                                                 # x_{k+1} = A x_k + B u_k + c by hand
        x = lin.A @ x + lin.B @ U[k] + lin.c
        ref.append(x)
    torch.testing.assert_close(X, torch.stack(ref), rtol=1e-14, atol=1e-14)
    Ug = U.clone().requires_grad_(True)
    Xg, _ = lin.rollout(x0, Ug)
    Xg[-1].sum().backward()
    assert Ug.grad is not None and float(Ug.grad.abs().max()) > 0


def test_compensated_stage_gradcheck():
    model = compensated_model(30, residual_bound=torch.tensor([0.3, 2.0], dtype=f64))
    x = torch.randn(2, dtype=f64, requires_grad=True)
    u = torch.randn(1, dtype=f64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, u: model.stage(x, u), (x, u))     # from the live state


def _pendulum_rhs(m=1.0, l=1.0, g=9.81, c=0.5):
    return lambda x, u: torch.stack([x[1], (u[0] - m * g * l * torch.sin(x[0]) - c * x[1]) / (m * l * l)])


def test_linearize_at_matches_the_hand_derived_linearisation():
    """Pendulum ``m l^2 th'' = u - m g l sin th - c th'`` at 45 degrees, holding torque applied:
    A_c = [[0, 1], [-g/l cos th, -c/(m l^2)]], B_c = [[0], [1/(m l^2)]], offset from f = 0 there."""
    m, l, g, c, dt = 1.3, 0.8, 9.81, 0.5, 0.05
    th = np.pi / 4
    u_op = m * g * l * np.sin(th)                                        # an equilibrium: f(x_op, u_op) = 0
    f = _pendulum_rhs(m, l, g, c)
    Ac = np.array([[0.0, 1.0], [-g / l * np.cos(th), -c / (m * l * l)]])
    Bc = np.array([[0.0], [1 / (m * l * l)]])
    x_op = np.array([th, 0.0])
    e = -Ac @ x_op - Bc @ [u_op]                                          # f0 = 0
    eul = linearize_at(f, x_op, [u_op], dt=dt, method="euler")
    np.testing.assert_allclose(eul.A.numpy(), np.eye(2) + dt * Ac, atol=1e-12)
    np.testing.assert_allclose(eul.B.numpy(), dt * Bc, atol=1e-12)
    np.testing.assert_allclose(eul.c.numpy(), dt * e, atol=1e-12)
    ex = linearize_at(f, x_op, [u_op], dt=dt)
    Ad = scipy.linalg.expm(Ac * dt)
    Gam = np.linalg.solve(Ac, Ad - np.eye(2))                           # int_0^dt exp(A_c t) dt (A_c invertible)
    np.testing.assert_allclose(ex.A.numpy(), Ad, atol=1e-12)
    np.testing.assert_allclose(ex.B.numpy(), Gam @ Bc, atol=1e-12)
    np.testing.assert_allclose(ex.c.numpy(), Gam @ e, atol=1e-12)
    # the operating point is a fixed point of both discrete models
    for lin in (eul, ex):
        np.testing.assert_allclose(lin.A.numpy() @ x_op + lin.B.numpy() @ [u_op] + lin.c.numpy(), x_op, atol=1e-12)


def test_linearize_at_a_discrete_step_is_its_jacobian():
    plant = Pendulum(dt=0.05, substeps=4)
    x_op, u_op = np.array([0.7, 0.3]), np.array([2.0])
    lin = linearize_at(plant.stage, x_op, u_op)
    x, u = torch.as_tensor(x_op), torch.as_tensor(u_op)
    A_fd, B_fd = finite_difference_jacobians(plant.stage, x, u)
    torch.testing.assert_close(lin.A, A_fd, rtol=1e-7, atol=1e-8)
    torch.testing.assert_close(lin.B, B_fd, rtol=1e-7, atol=1e-8)
    torch.testing.assert_close(lin.stage(x, u), plant.stage(x, u), rtol=1e-12, atol=1e-12)


def test_an_operating_point_of_the_wrong_size_is_refused_with_both_sizes():
    f = lambda x, u: torch.stack([x[1], -x[0] + u[0] - 0.5 * u[1]])      # two states, two inputs
    with pytest.raises(ShapeError, match=r"f\(x_op, u_op\) failed with x_op of 2 states and u_op of 1 inputs "
                                         r"\(do they match f\?\): IndexError"):
        linearize_at(f, [1.0, 0.0], [0.5], dt=0.1)
    assert linearize_at(f, [1.0, 0.0], [0.5, 0.2], dt=0.1).B.shape == (2, 2)


def test_a_step_written_through_numpy_is_refused_where_mpc_would_lose_its_gradient():
    def f(x, u):                                                        # the input's term through numpy: detached
        heat = torch.as_tensor(np.tanh(u.detach().numpy()[..., 0] / 15.0))
        return torch.stack([-x[..., 0] + heat, x[..., 0] - x[..., 1]], dim=-1)

    with pytest.raises(ConfigError, match=r"f does not pass gradients in u_op\[0\]: autograd gives it no effect "
                                          r"where a finite difference gives 0\.0\d+; write f in torch"):
        linearize_at(f, [1.0, 1.0], [2.0], dt=0.1)
    flat = lambda x, u: torch.stack([-x[..., 0] + torch.clamp(u[..., 0], max=1.0), -x[..., 1]], dim=-1)
    assert linearize_at(flat, [1.0, 1.0], [2.0], dt=0.1).B.abs().max() == 0     # saturated: no effect, rightly

    class Detached(DynamicsModel):
        n_x, n_u = 2, 1

        def stage(self, x, u, ctx=None):
            return x + 0.1 * f(x, u)

    sc = get_scenario("physical")
    with pytest.raises(ConfigError, match=r"scenario 'physical': the plant's step does not pass gradients in "
                                          r"'force F' at x0: autograd gives it no effect where a finite difference"):
        replace(sc, plant=Detached())


def test_generic_linearisation_of_a_linear_model_is_exact():
    lin = euler_spring_damper(1.0, 10.0, 0.5, 0.1)
    generic = DynamicsModel.linearize(lin, torch.tensor([1.0, 2.0], dtype=f64), torch.ones(5, 1, dtype=f64))
    torch.testing.assert_close(generic.A, lin.A.expand(5, 2, 2))
    torch.testing.assert_close(generic.B, lin.B.expand(5, 2, 1))
    torch.testing.assert_close(generic.c, torch.zeros(5, 2, dtype=f64), atol=1e-14, rtol=0)


def _total_sensitivities(lin, nx, nu):
    """``d x_{k+1} / d xu_j`` implied by ``(A, B, H)`` for the QP's variables (single shooting:
    only ``u`` free, ``x_0`` fixed): the recursion ``dx_{k+1} = A_k dx_k + B_k du_k + sum H_{k,j} dxu_j``."""
    N, nxu = lin.A.shape[0], nx + nu
    S = torch.zeros(N + 1, nx, N, nu, dtype=f64)
    for k in range(N):
        for j in range(N):
            v = lin.A[k] @ S[k, :, j] + (lin.B[k] if j == k else 0)
            for i in range(k if lin.H is not None else 0):
                Hij = lin.H[k][:, i * nxu:(i + 1) * nxu]
                v = v + Hij[:, :nx] @ S[i, :, j] + (Hij[:, nx:] if i == j else 0)
            S[k + 1, :, j] = v
    return S


@pytest.mark.parametrize("kind", ["full", "reduced", "fast"])
def test_memory_jacobians_are_the_exact_sensitivities_of_the_rollout(kind):
    """Single shooting: (A, B, H) give the total derivatives of the whole rollout through the
    reservoir's memory, against autograd of the differentiable rollout; the stage-wise form
    alone does not."""
    base = _model(kind)
    model = CompensatedModel(base.nominal, base.esn, base.B_n, base.B_z, residual_bound=base.residual_bound,
                             jacobians="memory")
    model.state = base.state
    g = torch.Generator().manual_seed(4)
    x0, U = torch.randn(2, generator=g, dtype=f64) * 3, torch.randn(7, 1, generator=g, dtype=f64) * 5
    lin = model.linearize(x0, U)
    J = torch.autograd.functional.jacobian(lambda U: model.rollout(x0, U)[0], U)      # (N+1, n_x, N, n_u)
    torch.testing.assert_close(_total_sensitivities(lin, 2, 1), J, rtol=1e-9, atol=1e-11)
    stage_wise = replace(lin, H=None)
    assert (_total_sensitivities(stage_wise, 2, 1) - J).abs().max() > 1e-4, "memory must matter here"
    # the affine model reproduces the rollout at its points, memory terms included
    xu = torch.cat([lin.x[:-1], U], 1).reshape(-1)
    pred = torch.einsum("kij,kj->ki", lin.A, lin.x[:-1]) + torch.einsum("kij,kj->ki", lin.B, U) + lin.c + lin.H @ xu
    torch.testing.assert_close(pred, lin.x[1:], rtol=1e-12, atol=1e-12)


def test_memory_jacobians_at_a_guess_are_the_derivatives_through_the_guessed_states():
    """Multiple shooting: ``H_{k,j}`` is the derivative of stage ``k``'s output with respect to
    ``[x_j; u_j]`` through the reservoir driven along the guess (autograd of that function)."""
    base = _model("full")
    model = CompensatedModel(base.nominal, base.esn, base.B_n, base.B_z, residual_bound=base.residual_bound,
                             jacobians="memory", shooting="multiple")
    model.state = base.state
    g = torch.Generator().manual_seed(6)
    N = 6
    x0, U = torch.randn(2, generator=g, dtype=f64) * 3, torch.randn(N, 1, generator=g, dtype=f64) * 5
    guess = torch.randn(N + 1, 2, generator=g, dtype=f64) * 2
    lin = model.linearize(x0, U, guess)

    def outputs(XU):                                     # stage outputs as a function of all [x_j; u_j]
        s, out = model.state, []
        for k in range(N):
            x, u = XU[k, :2], XU[k, 2:]
            ref, s = definition(model, x, u, s)
            out.append(ref)
        return torch.stack(out)

    XU = torch.cat([lin.x[:-1], U], 1)
    J = torch.autograd.functional.jacobian(outputs, XU)                   # (N, n_x, N, n_xu)
    for k in range(N):
        torch.testing.assert_close(J[k, :, k, :2], lin.A[k], rtol=1e-9, atol=1e-11)
        torch.testing.assert_close(J[k, :, k, 2:], lin.B[k], rtol=1e-9, atol=1e-11)
        for j in range(k):
            torch.testing.assert_close(J[k, :, j], lin.H[k][:, 3 * j:3 * j + 3], rtol=1e-9, atol=1e-11)
        assert torch.all(lin.H[k][:, 3 * k:] == 0)


@pytest.mark.parametrize("activation", ["tanh", "sigmoid", "identity"])
@pytest.mark.parametrize("guarded", [True, False])
def test_the_fused_stage_function_passes_gradcheck_and_is_the_stage(activation, guarded):
    """``FusedStage``'s closed-form backward against finite differences (``gradcheck``, in all of its
    inputs, batched), and its forward against the model's stage on the same folded matrices."""
    model = _model("full", activation)
    if not guarded:
        model = CompensatedModel(model.nominal, model.esn, model.B_n, model.B_z)
        model.state = _model("full", activation).state
    f = model.folded()
    g = torch.Generator().manual_seed(12)
    nr = model.esn.reservoir_size
    xu = torch.randn(2, 3, 3, generator=g, dtype=f64, requires_grad=True)
    s = (0.5 * torch.randn(3, nr, generator=g, dtype=f64)).requires_grad_(True)
    p = torch.randn(3, nr, generator=g, dtype=f64, requires_grad=True)
    fn = lambda xu, s, p: FusedStage.apply(xu, s, p, f, model.B_n, model.residual_bound, model.esn.act,
                                            model.esn.leak_rate)
    assert torch.autograd.gradcheck(fn, (xu, s, p))
    recur = (p - f.b_pre).detach()
    torch.testing.assert_close(fn(xu, s, p).detach(), model.fused_stage(f, xu.detach(), s.detach(), recur),
                               rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("kind", ["full", "reduced"])
@pytest.mark.parametrize("jacobians", ["autograd", "analytic"])
@pytest.mark.parametrize("floor", [None, 1.5])
def test_compiled_finishing_equals_read_out_fold_floor_and_offsets(monkeypatch, kind, jacobians, floor):
    """mpc.models.kernels.finish against the numpy path it replaces after the measurement: the
    read-out, the readout folded into the prepared sensitivities, the input-gain floor (which binds
    here) and the offsets, with a guard, a trust weight and a readout changed after the preparation."""
    from mpc.models import kernels
    base = _model(kind)
    model = CompensatedModel(base.nominal, base.esn, base.B_n, base.B_z, residual_bound=base.residual_bound,
                             jacobians=jacobians, shooting="multiple", input_gain_floor=floor)
    model._set_tau(torch.full((base.esn.output_size,), 0.7, dtype=f64))
    g = torch.Generator().manual_seed(2)
    x0, U = torch.randn(2, generator=g, dtype=f64), torch.randn(8, 1, generator=g, dtype=f64) * 3
    X = model.rollout(x0, U)[0] + 0.2 * torch.randn(9, 2, generator=g, dtype=f64)
    out = {}
    for compiled in (True, False):
        monkeypatch.setattr(kernels, "ENABLED", compiled)
        model.state = base.state.clone()
        model.stats.input_gains_kept = 0
        rec = model.prepare_linearization(x0, U, X)
        w = model.esn.w_out.clone()
        model.esn.w_out.mul_(-30.0)                                     # RLS changed the readout since
        lin = model.finish_linearization(rec)
        model.esn.w_out.copy_(w)
        out[compiled] = (lin, rec.h.clone(), rec.fx.clone(), model.stats.input_gains_kept)
    (a, ha, fa, ka), (b, hb, fb, kb) = out[True], out[False]
    for name in ("A", "B", "c"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name), rtol=1e-12, atol=1e-12, msg=name)
    torch.testing.assert_close(ha, hb, rtol=1e-12, atol=1e-13)
    torch.testing.assert_close(fa, fb, rtol=1e-12, atol=1e-12)
    assert ka == kb and (floor is None or ka > 0)
    assert a.finite and not b.finite                                    # the kernel checked; numpy leaves it


@pytest.mark.parametrize("kind", ["full", "reduced", "fast"])
@pytest.mark.parametrize("activation", ["tanh", "sigmoid"])
def test_compiled_predict_equals_the_stepped_definition(monkeypatch, kind, activation):
    """mpc.models.kernels.predict (the trust check's rollouts) against ``predict``'s torch loop, the
    definition stepped as is: several starts and reservoir states, with the trust weights the model
    plans with and with a batch of residual weights, a guard and a reduced z among the cases."""
    from mpc.models import kernels
    model = _model(kind, activation)
    model._set_tau(torch.full((model.esn.output_size,), 0.6, dtype=f64))
    g = torch.Generator().manual_seed(4)
    x0, U = torch.randn(3, 2, generator=g, dtype=f64) * 2, torch.randn(3, 9, 1, generator=g, dtype=f64) * 4
    s0 = 0.4 * torch.randn(3, model.esn.reservoir_size, generator=g, dtype=f64)
    scales = torch.rand(4, model.esn.output_size, generator=g, dtype=f64)
    calls = []
    real = kernels.predict
    monkeypatch.setattr(kernels, "predict", lambda *a: calls.append(1) or real(*a))
    out = {}
    for compiled in (True, False):
        monkeypatch.setattr(kernels, "ENABLED", compiled)
        out[compiled] = model.predict(x0, U, s0), model.predict(x0, U, s0, scale=scales)
    assert len(calls) == 2                                                  # the kernel ran, once per call
    for a, b in zip(out[True], out[False]):
        assert a.shape == b.shape
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    monkeypatch.setattr(kernels, "ENABLED", True)
    one = scales[:, :1]                                                     # (R, 1): broadcast by the torch loop
    assert model.predict(x0, U, s0, scale=one).shape == out[True][1].shape  # where n_d > 1, the kernel's own
    served = len(calls) - 2                                                 # shape where n_d = 1
    assert served == (model.esn.output_size == 1)
    for bad in ((x0[:, :1], U, s0), (x0, U.expand(-1, -1, 2), s0), (x0, U, s0[:, 1:])):   # wrong widths: not
        with pytest.raises(RuntimeError):                                   # the kernel, which reads past them,
            model.predict(*bad)                                             # but the loop, which raises
    assert len(calls) == 2 + served


def test_compiled_finishing_flags_a_non_finite_linearisation_and_the_controller_refuses_it():
    """A readout gone non-finite after the preparation: the compiled finishing says the stage models
    are not finite, and the controller's check raises as it does for an unchecked linearisation."""
    from mpc.controller import stage_arrays
    from mpc.errors import SolverFailure
    base = _model("full")
    model = CompensatedModel(base.nominal, base.esn, base.B_n, base.B_z, jacobians="autograd", shooting="multiple")
    x0, U = torch.tensor([0.5, -0.2], dtype=f64), torch.ones(6, 1, dtype=f64)
    model.state = base.state.clone()
    rec = model.prepare_linearization(x0, U, model.rollout(x0, U)[0])
    model.esn.w_out[0, 3] = float("nan")
    lin = model.finish_linearization(rec)
    assert not lin.finite
    with pytest.raises(SolverFailure, match="not finite"):
        stage_arrays(lin)


def test_plan_change_against_numpy():
    from mpc.qp import kernels
    g = np.random.default_rng(3)
    new, prev, scale = g.normal(size=(7, 2)), g.normal(size=(7, 2)), np.array([4.0, 0.5])
    shifted = np.concatenate([prev[1:], prev[-1:]])
    for flag, ref in ((True, shifted), (False, prev)):
        big, rel = kernels.plan_change(new, prev, flag, scale)
        assert big == np.abs(new - ref).max() and rel == pytest.approx((np.abs(new - ref) / scale).max(), rel=1e-15)


def test_numpy_B_n_and_B_z_are_taken_as_a_scenario_takes_them():
    esn = ESN(3, 2, 20, seed=0, dtype=f64)
    model = CompensatedModel(euler_spring_damper(1, 10, 0.5, 0.1), esn, np.eye(2), np.eye(3))
    assert model.B_n.dtype == f64 and torch.equal(model.B_z, torch.eye(3, dtype=f64))
    from mpc import ShapeError
    with pytest.raises(ShapeError, match="B_n must be a matrix"):
        CompensatedModel(euler_spring_damper(1, 10, 0.5, 0.1), esn, "eye", np.eye(3))


def test_a_run_starting_far_outside_the_training_inputs_is_warned():
    """The network's input at the run's start many training standard deviations away (a ``z`` built in
    another order than for the fit): a DataWarning naming the input; a start inside the data: none."""
    import warnings

    from esn_torch import ESN, DataWarning
    from mpc import CompensatedModel
    from mpc.experiment.plants import euler_spring_damper

    f64 = torch.float64
    esn = ESN(3, 2, 20, seed=0, dtype=f64)
    Z = torch.randn(200, 3, dtype=f64, generator=torch.Generator().manual_seed(0))
    esn.set_input_normalisation_from(Z)
    m = CompensatedModel(euler_spring_damper(1, 10, 0.5, 0.1), esn, torch.eye(2, dtype=f64), torch.eye(3, dtype=f64))
    with warnings.catch_warnings():
        warnings.simplefilter("error", DataWarning)
        m.reset(torch.tensor([1.0, -1.0], dtype=f64))
    with pytest.warns(DataWarning, match=r"the network's input 1 at the run's start \(60\) lies \d+ standard deviations"):
        m.reset(torch.tensor([1.0, 60.0], dtype=f64))


def test_a_linear_stage_of_other_dtype_or_shape_is_refused_in_the_models_terms():
    """``LinearModel.stage`` with a float32 state, a state of the wrong size or a list: one
    ``ShapeError`` that names what the model takes and what came (not torch's matmul message)."""
    from mpc import ShapeError
    from mpc.models import LinearModel
    m = LinearModel(torch.eye(2, dtype=torch.float64), torch.ones(2, 1, dtype=torch.float64))
    u = torch.zeros(1, dtype=torch.float64)
    with pytest.raises(ShapeError, match=r"x \(\.\.\., 2\) and u \(\.\.\., 1\) of the model's dtype torch.float64, "
                                         r"got x torch.float32 of shape \(2,\)"):
        m.stage(torch.zeros(2), u)
    with pytest.raises(ShapeError, match=r"got x torch.float64 of shape \(3,\)"):
        m.stage(torch.zeros(3, dtype=torch.float64), u)
    with pytest.raises(ShapeError, match="got x a list"):
        m.stage([0.0, 0.0], [0.0])
    assert torch.equal(m.stage(torch.ones(2, dtype=torch.float64), u), torch.ones(2, dtype=torch.float64))
