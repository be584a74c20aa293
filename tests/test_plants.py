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
