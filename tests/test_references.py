"""Pieces against references written out here: the Monte Carlo summary by hand, RK4 against the
matrix exponential, each built-in plant against its ODE solved by SciPy."""
import numpy as np
import pytest
import scipy.integrate
import scipy.linalg
import torch

from mpc.experiment import ResultWarning
from mpc.experiment.montecarlo import bounds_bought, summarise
from mpc.experiment.plants import CSTR, Pendulum, SpringDamper, TwoMass
from mpc.models import rk4

f64 = torch.float64


def test_summarise_against_hand_computed_means_and_counts():
    """Two starts, three seeds; one compensated loop diverged (``None``) and one nominal loop too."""
    results = [
        {"kind": "baseline", "scenario": "s", "state": 0, "seed": -1, "x0": [1.0], "nominal": 10.0, "oracle": 6.0},
        {"kind": "baseline", "scenario": "s", "state": 1, "seed": -1, "x0": [2.0], "nominal": 20.0, "oracle": 10.0},
    ]
    comp = {(0, 0): 7.0, (0, 1): 8.0, (0, 2): None, (1, 0): 12.0, (1, 1): 11.0, (1, 2): 15.0}
    for (state, seed), c in comp.items():
        results.append({"kind": "compensated", "scenario": "s", "state": state, "seed": seed, "compensated": c,
                        "ridge": 1e-4 if seed else 1e-2})
    out = summarise(results)
    rf0 = [(10 - 7) / 4, (10 - 8) / 4]                                    # 0.75, 0.5; the None one left out
    rf1 = [(20 - 12) / 10, (20 - 11) / 10, (20 - 15) / 10]                # 0.8, 0.9, 0.5
    assert out["diverged"] == 1 and out["compensated_diverged"] == 1
    assert out["seeds"] == 3
    s0, s1 = out["states"]
    assert s0["compensated_cost_mean"] == pytest.approx(7.5) and s0["compensated_cost_std"] == pytest.approx(0.5)
    assert s0["seeds"] == [0, 1, 2] and s0["compensated_costs"] == [7.0, 8.0, None]   # each seed's, in order
    assert s0["recovered_fraction_mean"] == pytest.approx(0.625) and s0["recovered_fraction_std"] == pytest.approx(0.125)
    assert s1["compensated_cost_mean"] == pytest.approx(38 / 3)
    assert s1["recovered_fraction_mean"] == pytest.approx(np.mean(rf1))
    every = rf0 + rf1
    assert out["recovered_fraction_mean"] == pytest.approx(np.mean(every))
    assert out["recovered_fraction_std"] == pytest.approx(np.std(every))
    assert out["recovered_fraction_min"] == pytest.approx(0.5)
    assert out["nominal_cost_mean"] == pytest.approx(15.0) and out["oracle_cost_mean"] == pytest.approx(8.0)
    assert out["recovered_fraction_pooled"] == pytest.approx((3 + 2 + 8 + 9 + 5) / (2 * 4 + 3 * 10))
    assert out["ridges"] == [1e-4, 1e-2]
    assert out["worse_than_nominal"] == 0 and out["far_above_oracle"] == []
    far = [dict(r, oracle=19.0) if r.get("state") == 1 else r for r in results]   # fractions 8, 9, 5 there
    assert summarise(far)["far_above_oracle"] == [1]
    worse = [dict(r, compensated=25.0) if r.get("state") == 1 and r.get("seed") == 2 else r for r in results]
    assert summarise(worse)["worse_than_nominal"] == 1                  # 25 against the nominal 20
    tie = [dict(r, compensated=20.0 * (1 + 3e-14)) if r.get("state") == 1 and r.get("seed") == 2 else r
           for r in results]
    assert summarise(tie)["worse_than_nominal"] == 0                    # rounding's difference is no "worse"
    lost = [dict(r, oracle=30.0) if r.get("state") == 1 else r for r in worse]   # an oracle worse than nominal:
    with pytest.warns(ResultWarning):                                   # the fractions' signs flip, the count
        assert summarise(lost)["worse_than_nominal"] == 1               # by the costs does not
    # a diverged nominal loop counts and leaves its start without fractions
    results[0] = dict(results[0], nominal=None)
    out = summarise(results)
    assert out["diverged"] == 2 and out["compensated_diverged"] == 1
    assert out["states"][0]["recovered_fraction_mean"] is None
    assert out["recovered_fraction_mean"] == pytest.approx(np.mean(rf1))


def test_summarise_counts_the_compensated_loops_that_left_the_state_bounds_more_than_the_nominal_one():
    results = [
        {"kind": "baseline", "scenario": "s", "state": 0, "nominal": 10.0, "oracle": 6.0, "x0": [1.0],
         "nominal_violation": 0.2, "oracle_violation": 0.0},
        {"kind": "baseline", "scenario": "s", "state": 1, "nominal": 20.0, "oracle": 10.0, "x0": [2.0],
         "nominal_violation": 0.0, "oracle_violation": 0.0},
    ]
    viol = {(0, 0): 0.21, (0, 1): 0.3, (1, 0): 0.0, (1, 1): 0.05}        # 0.21 is within 10 % of 0.2
    for (state, seed), v in viol.items():
        results.append({"kind": "compensated", "scenario": "s", "state": state, "seed": seed, "compensated": 8.0,
                        "compensated_violation": v})
    out = summarise(results)
    assert out["violating_more_than_nominal"] == 2                      # (0, 1) and (1, 1)
    assert out["nominal_violation_max"] == 0.2 and out["compensated_violation_max"] == 0.3
    assert out["states"][0]["compensated_violation_max"] == 0.3 and out["states"][1]["nominal_violation"] == 0.0
    results[0] = dict(results[0], nominal=None, nominal_violation=None)  # a diverged nominal loop: no yardstick
    assert summarise(results)["violating_more_than_nominal"] == 1       # (1, 1) alone
    results[1] = dict(results[1], violation_floor=0.06)                  # 1 % of the state's scale: 0.05 is none
    assert summarise(results)["violating_more_than_nominal"] == 0
    for r in results:                                                   # no bounds: nothing to say
        r.pop("compensated_violation", None)
    assert "violating_more_than_nominal" not in summarise(results)


def test_a_violation_of_one_state_does_not_hide_behind_another_states_in_larger_units():
    """Per state, in its own units: a compensated loop 0.05 m past a position bound counts as leaving
    the bounds more than a nominal loop 2,000 Pa past a pressure bound (by their largest violations
    it would not), and as buying a fraction above 1 beside an oracle that kept the position in."""
    from mpc.experiment.montecarlo import farther_out
    floors = [0.002, 1.8e5]                                              # 1 % of +-0.1 m and of +-9 MPa
    assert farther_out([0.05, 0.0], [0.0, 2000.0], floors) and not farther_out(0.05, 2000.0, 0.002)
    assert not farther_out([0.001, 1e5], [0.0, 0.0], floors)             # within each state's floor
    assert not farther_out([0.05, 0.0], None, floors) and not farther_out([0.05, 0.0], 0.0, floors)
    results = [{"kind": "baseline", "scenario": "s", "state": 0, "nominal": 10.0, "oracle": 6.0, "x0": [0.0, 0.0],
                "nominal_violation": 2000.0, "nominal_violation_state": 1, "nominal_violation_by_state": [0.0, 2000.0],
                "oracle_violation": 2000.0, "oracle_violation_state": 1, "oracle_violation_by_state": [0.0, 2000.0],
                "violation_floor": 0.002, "violation_floors": floors},
               {"kind": "compensated", "scenario": "s", "state": 0, "seed": 0, "compensated": 5.0,
                "compensated_violation": 0.05, "compensated_violation_state": 0,
                "compensated_violation_by_state": [0.05, 0.0]}]
    out = summarise(results)
    assert out["violating_more_than_nominal"] == 1 and out["above_oracle_outside_bounds"] == [0]
    assert out["compensated_violation_max"] == 0.05 and out["compensated_violation_state"] == 0
    results[1]["compensated_violation_by_state"] = [0.0, 2100.0]         # within 10 % of the nominal loop's
    results[1].update(compensated_violation=2100.0, compensated_violation_state=1)
    out = summarise(results)
    assert out["violating_more_than_nominal"] == 0 and out["above_oracle_outside_bounds"] == []


def test_summarise_names_the_starts_above_the_oracle_by_leaving_the_state_bounds():
    """A fraction above 1 whose loops left the soft bounds farther than the oracle's (10 % of it and the
    floor) is named; one above 1 within the oracle's bounds, or below 1 outside them, is not."""
    results = [
        {"kind": "baseline", "scenario": "s", "state": i, "nominal": 10.0, "oracle": 6.0, "x0": [float(i)],
         "nominal_violation": 0.0, "oracle_violation": 0.5, "violation_floor": 0.01} for i in range(3)]
    for state, cost, v in ((0, 5.0, 0.9), (1, 5.0, 0.52), (2, 7.0, 0.9)):   # above 1 out / in, below 1 out
        results.append({"kind": "compensated", "scenario": "s", "state": state, "seed": 0, "compensated": cost,
                        "compensated_violation": v})
    out = summarise(results)
    assert out["above_oracle_outside_bounds"] == [0]
    assert out["states"][0]["oracle_violation"] == 0.5
    assert bounds_bought(0.9, 0.5, 0.01) and not bounds_bought(0.55, 0.5, 0.01) and not bounds_bought(None, 0.5, 0.01)


def _beside_a_good_start(nominal: float, oracle: float, compensated: float) -> list[dict]:
    """Start 0 (nominal 10, oracle 6, compensated 7: recovers 0.75) and start 1 with these costs, one seed."""
    return [
        {"kind": "baseline", "scenario": "s", "state": 0, "x0": [1.0], "nominal": 10.0, "oracle": 6.0},
        {"kind": "baseline", "scenario": "s", "state": 1, "x0": [2.0], "nominal": nominal, "oracle": oracle},
        {"kind": "compensated", "scenario": "s", "state": 0, "seed": 0, "compensated": 7.0},
        {"kind": "compensated", "scenario": "s", "state": 1, "seed": 0, "compensated": compensated},
    ]


def test_summarise_names_the_test_states_where_the_oracle_lost():
    results = _beside_a_good_start(20.0, 3e9, 15.0)
    with pytest.warns(ResultWarning, match=r"test states \[1\] have no yardstick \(the oracle .* on \[1\]: from there MPC on the true plant does not work"):
        out = summarise(results)
    assert out["no_yardstick"] == [1] and out["no_yardstick_cost_ratio"] == pytest.approx(15.0 / 20.0)
    assert out["recovered_fraction_mean"] == pytest.approx((10 - 7) / 4)  # state 1 left out of the mean
    assert out["recovered_fraction_min"] == pytest.approx((10 - 7) / 4)
    assert [st["yardstick"] for st in out["states"]] == [True, False]


def test_summarise_gives_no_per_start_fraction_where_the_oracle_lost():
    """Nominal 450, oracle 1350, compensated 730 (62 % dearer than nominal): the fraction's formula
    gives +0.31 there, a gain that is a loss. The start gives no fraction, and its cost ratio says it."""
    results = _beside_a_good_start(450.0, 1350.0, 730.0)
    with pytest.warns(ResultWarning, match="no yardstick"):
        out = summarise(results)
    lost = out["states"][1]
    assert lost["recovered_fraction_mean"] is None and lost["recovered_fraction_std"] is None
    assert lost["compensated_over_nominal"] == pytest.approx(730.0 / 450.0)
    assert out["states"][0]["compensated_over_nominal"] == pytest.approx(0.7)
    assert out["worse_than_nominal"] == 1


def test_summarise_leaves_a_start_whose_gap_is_within_one_percent_out_of_the_mean():
    """A 0.5 % gap: one compensated loop 2 % dearer than nominal reads -4 there, a whole-unit swing
    of the mean it is left out of; the count by costs still has it."""
    results = _beside_a_good_start(100.5, 100.0, 102.5)
    with pytest.warns(ResultWarning, match=r"within 1 % of the oracle on \[1\]"):
        out = summarise(results)
    assert out["states"][1]["recovered_fraction_mean"] == pytest.approx(-4.0)   # kept per start
    assert out["recovered_fraction_mean"] == pytest.approx(0.75) and out["recovered_fraction_min"] == pytest.approx(0.75)
    assert out["worse_than_nominal"] == 1 and out["no_yardstick"] == [1]
    assert out["no_yardstick_cost_ratio"] == pytest.approx(102.5 / 100.5)


def test_summarise_takes_a_start_at_the_reference_whose_costs_are_zero():
    """A start at rest on the reference: nominal and oracle cost 0, no yardstick and no cost ratio
    (nothing to divide by); the other start's figures stand."""
    results = _beside_a_good_start(0.0, 0.0, 0.0)
    with pytest.warns(ResultWarning, match=r"no yardstick"):
        out = summarise(results)
    assert out["no_yardstick"] == [1] and out["no_yardstick_cost_ratio"] is None
    assert out["recovered_fraction_mean"] == pytest.approx(0.75) and out["recovered_fraction_pooled"] == pytest.approx(0.75)


def test_the_violation_floor_is_a_share_of_the_bounded_states_scale():
    from dataclasses import replace

    from mpc import MPCSettings
    from mpc.experiment.montecarlo import VIOLATION_FLOOR, violation_floor
    from mpc.experiment.scenarios import get_scenario
    sc = get_scenario("physical")
    assert violation_floor(sc) == 1e-6                                   # no state bounds
    st = sc.settings
    bounded = lambda **kw: replace(sc, settings=MPCSettings(horizon=st.horizon, Q=st.Q, R=st.R, u_min=st.u_min,
                                                            u_max=st.u_max, **kw))
    assert violation_floor(bounded(x_min=[-np.inf, -5.0], x_max=[np.inf, 3.0])) == pytest.approx(
        VIOLATION_FLOOR * sc.state_range[1])                             # the velocity's range, 60
    no_range = replace(bounded(x_min=[-np.inf, -5.0], x_max=[np.inf, 3.0]), state_range=None)
    assert violation_floor(no_range) == pytest.approx(VIOLATION_FLOOR * 8.0)   # the bounds' width
    one_side = replace(bounded(x_min=[-2.0, -np.inf]), state_range=None)
    assert violation_floor(one_side) == pytest.approx(VIOLATION_FLOOR * 2.0)
    from mpc.experiment.montecarlo import violation_floors
    np.testing.assert_allclose(violation_floors(no_range), [1e-6, VIOLATION_FLOOR * 8.0])   # per state
    at_zero = replace(bounded(x_min=[0.0, -np.inf]), state_range=None)    # a lone bound at 0: no scale known
    assert violation_floor(at_zero) == 1e-6


def test_rk4_against_the_matrix_exponential_and_its_order():
    """On ``x' = A x + B u`` with ``u`` held, RK4 converges to ``expm`` with order 4."""
    A = torch.tensor([[0.0, 1.0], [-10.0, -0.5]], dtype=f64)
    B = torch.tensor([[0.0], [1.0]], dtype=f64)
    x0, u, dt = torch.tensor([1.0, -2.0], dtype=f64), torch.tensor([3.0], dtype=f64), 0.5
    M = np.zeros((3, 3))
    M[:2, :2], M[:2, 2:] = A.numpy(), B.numpy()
    exact = (scipy.linalg.expm(M * dt) @ np.r_[x0.numpy(), u.numpy()])[:2]
    f = lambda x, u: x @ A.T + u @ B.T
    errs = [np.abs(rk4(f, x0, u, dt, n).numpy() - exact).max() for n in (10, 20, 40)]
    assert errs[-1] < 1e-6
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all((orders > 3.8) & (orders < 4.2)), orders


def _ode_step(rhs, x0, u, dt):
    sol = scipy.integrate.solve_ivp(lambda t, x: rhs(x, u), (0.0, dt), x0, method="DOP853", rtol=1e-12, atol=1e-12)
    return sol.y[:, -1]


def _spring(p):
    def rhs(x, u):
        s, v = x
        return [v, (u[0] - p.k * s - p.k3 * s ** 3 - p.b * v - p.fc * np.tanh(v / p.v_c)) / p.m]
    return rhs


def _pendulum(p):
    def rhs(x, u):
        th, om = x
        return [om, (u[0] - p.m * p.g * p.l * np.sin(th) - p.c * om - p.fc * np.tanh(om / p.w_c)) / (p.m * p.l ** 2)]
    return rhs


def _two_mass(p):
    def rhs(x, u):
        p1, d, v1, v2 = x
        f_c = p.kc * d + p.kc3 * d ** 3 + p.bc * (v2 - v1)
        return [v1, v2 - v1, (u[0] - p.k1 * p1 - p.b1 * v1 + f_c - p.fc1 * np.tanh(v1 / p.v_c)) / p.m1,
                (u[1] - f_c - p.fc2 * np.tanh(v2 / p.v_c)) / p.m2]
    return rhs


@pytest.mark.parametrize("plant, rhs, x0, u, tol", [
    (SpringDamper(), _spring, [1.5, -3.0], [4.0], 1e-4),
    (Pendulum(), _pendulum, [2.5, 1.0], [1.0], 1e-4),
    (TwoMass(fc1=0.3, fc2=0.2), _two_mass, [0.5, -0.4, 1.0, -1.0], [2.0, -1.0], 1e-4),
])
def test_plants_against_their_ode_solved_by_scipy(plant, rhs, x0, u, tol):
    """Each plant's step against its ODE as written in its docstring, integrated by DOP853 at 1e-12,
    over 20 steps, to 1e-4 (what the plant's RK4 substeps leave where the friction turns sharply)."""
    x = torch.tensor(x0, dtype=f64)
    ref = np.array(x0, dtype=float)
    for _ in range(20):
        x = plant.stage(x, torch.tensor(u, dtype=f64))
        ref = _ode_step(rhs(plant), ref, np.array(u, float), plant.dt)
        np.testing.assert_allclose(x.numpy(), ref, atol=tol, rtol=tol)


def test_cstr_against_the_textbook_reactor_solved_by_radau():
    """The CSTR's steps against the textbook reactor written out here with the docstring's constants,
    integrated by Radau (stiff) at 1e-11, from near the unstable steady state under full cooling and
    under the hottest jacket (through ignition)."""
    def rhs(x, u):
        ca, T = x
        r = 7.2e10 * np.exp(-8750.0 / T) * ca
        return [1.0 * (1.0 - ca) - r, 1.0 * (350.0 - T) + 209.2 * r + 2.092 * (u[0] - T)]

    p = CSTR()
    for tc in (280.0, 330.0):
        x, ref = torch.tensor([0.5, 350.0], dtype=f64), np.array([0.5, 350.0])
        for _ in range(40):
            x = p.stage(x, torch.tensor([tc], dtype=f64))
            ref = scipy.integrate.solve_ivp(lambda t, y: rhs(y, [tc]), (0.0, p.dt), ref, method="Radau",
                                            rtol=1e-11, atol=1e-11).y[:, -1]
            np.testing.assert_allclose(x.numpy(), ref, rtol=1e-5, atol=1e-3)
        assert abs(ref[1] - 350.0) > 5.0, "the run must leave the steady state for the check to mean anything"


def test_a_fraction_far_above_one_is_warned_of_as_the_oracles():
    """A compensated loop that closes far more than the whole gap says more of the oracle than of the
    model: above FAR_ABOVE_ORACLE the fraction comes with a warning; at 1.2 it does not."""
    import warnings

    from mpc import ResultWarning, recovered_fraction
    from mpc.metrics import FAR_ABOVE_ORACLE
    with pytest.warns(ResultWarning, match="far above 1: the oracle"):
        assert recovered_fraction(100.0, 60.0, 90.0) == pytest.approx(4.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rf = recovered_fraction(100.0, 88.0, 90.0)
    assert rf == pytest.approx(1.2) and rf < FAR_ABOVE_ORACLE
