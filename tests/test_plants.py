"""The scenarios' plants against independent references."""
import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from mpc.experiment.plants import CSTR, SpringDamper, Switching

f64 = torch.float64


def cstr_rhs(t, y, Tc):
    """The CSTR's equations written out again in numpy (textbook constants)."""
    ca, T = y
    rate = 7.2e10 * np.exp(-8750.0 / T) * ca
    return [1.0 * (1.0 - ca) - rate, 1.0 * (350.0 - T) + 209.2 * rate + 2.092 * (Tc - T)]


def exact(x, Tc, dt=0.05):
    return solve_ivp(cstr_rhs, (0.0, dt), x, args=(Tc,), method="Radau", rtol=1e-11, atol=1e-12).y[:, -1]


@pytest.mark.parametrize("x, Tc", [((0.495, 395.2), 280.0), ((0.3, 420.0), 280.0), ((0.8772, 324.48), 330.0),
                                   ((0.5, 350.0), 300.0)])
def test_cstr_step_through_ignition_matches_a_stiff_reference(x, Tc):
    """One step, including from states where the reaction runs away (a fixed 5-substep RK4 returned
    about 3e106 from the first)."""
    got = CSTR().stage(torch.tensor(x, dtype=f64), torch.tensor([Tc], dtype=f64)).numpy()
    assert np.abs(got - exact(np.array(x), Tc)).max() < 1e-3


def test_cstr_held_at_full_heating_stays_on_the_reference():
    """100 steps with the coolant held at 330 K from the start: the reactor ignites and settles hot."""
    plant, x, xe = CSTR(), torch.tensor([0.8772, 324.48], dtype=f64), np.array([0.8772, 324.48])
    worst = 0.0
    for _ in range(100):
        x = plant.stage(x, torch.tensor([330.0], dtype=f64))
        xe = exact(xe, 330.0)
        worst = max(worst, float(np.abs(x.numpy() - xe).max()))
    assert worst < 1e-3 and xe[1] > 390.0                                   # it did ignite


def test_cstr_batched_step_equals_single_steps():
    plant = CSTR()
    X = torch.tensor([[0.495, 395.2], [0.5, 350.0]], dtype=f64)
    U = torch.tensor([[280.0], [300.0]], dtype=f64)
    single = torch.stack([plant.stage(X[i], U[i]) for i in range(2)])
    assert torch.allclose(plant.stage(X, U), single, atol=1e-6)


def test_switching_plant_follows_the_loop_step():
    a, b = SpringDamper(), SpringDamper(b=1.0, fc=4.0)
    p = Switching(a, b, at=3)
    x, u = torch.tensor([1.0, 2.0], dtype=f64), torch.tensor([0.5], dtype=f64)
    p.at_step(2)
    assert torch.equal(p.stage(x, u), a.stage(x, u))
    p.at_step(3)
    assert torch.equal(p.stage(x, u), b.stage(x, u))


def test_compiled_spring_damper_jacobians_equal_autograd_through_the_stage(monkeypatch):
    """The oracle's linearisation of the spring-damper (RK4 tangents, compiled) against autograd
    through the plant's torch stage, also through a plant that switches mid-run."""
    from mpc.experiment import plant_kernels
    from mpc.experiment.plants import SpringDamper, Switching
    from mpc.models import DynamicsModel
    g = torch.Generator().manual_seed(3)
    X = torch.randn(12, 2, generator=g, dtype=torch.float64) * 4
    U = torch.randn(12, 1, generator=g, dtype=torch.float64) * 30
    before = SpringDamper(1.0, 10.0, 0.5, k3=0.05, fc=2.0, v_c=0.1, dt=0.1, substeps=10)
    after = SpringDamper(1.3, 7.0, 1.0, k3=0.2, fc=4.0, v_c=0.05, dt=0.1, substeps=7)
    plant = Switching(before, after, at=5)
    for k, ref in ((0, before), (6, after)):
        plant.at_step(k)
        got = plant.stage_jacobians(X, U, None)
        want = DynamicsModel.stage_jacobians(ref, X, U, None)
        for a, b in zip(got, want):
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    monkeypatch.setattr(plant_kernels, "ENABLED", False)                 # the fallback is autograd itself
    torch.testing.assert_close(before.stage_jacobians(X, U, None)[0], DynamicsModel.stage_jacobians(before, X, U, None)[0])


def test_drift_track_follows_its_set_points_where_drift_stays_near_rest():
    """``drift`` weighs the absolute force by R = 0.1, so its nominal controller holds the spring
    below ``r / 11`` (it creeps there through the friction); ``drift_track`` (R = 0.01) at about ``r / 2`` (the static optimum of
    ``(s - r)^2 + R (k s)^2``): the mean position over steps 15-29 of the first set point (r = 4),
    before the next one (at step 50) comes into the 20-step horizon."""
    from mpc import run_closed_loop
    from mpc.experiment.pipeline import nominal_controller
    from mpc.experiment.scenarios import get_scenario
    ends = {}
    for name in ("drift", "drift_track"):
        sc = get_scenario(name, backend="daqp")
        traj = run_closed_loop(sc.plant, nominal_controller(sc), sc.x0, 30)
        ends[name] = float(traj.x[15:30, 0].mean())
    assert ends["drift"] < 4 / 11 + 0.1, ends
    assert abs(ends["drift_track"] - 4 / 2) < 0.3, ends
