"""A memoryless residual of a user's own in :class:`mpc.models.ResidualModel`: what it must provide,
checked when the model is made, and its linearisation against finite differences."""
import pytest
import torch

from esn_torch import RLS, ConfigError, ShapeError, Statistics
from esn_torch.ridge import regularised, ridge_solve
from mpc import CompensatedModel, MPCController, MPCSettings, ResidualModel, run_closed_loop
from mpc.experiment.scenarios import physical

f64 = torch.float64


class Cubic:
    """``phi(z) = [1; z; z^3]``: a feature map written as a user would, with a ridge readout."""

    def __init__(self, n_in: int, n_out: int, dtype=f64) -> None:
        self.input_size, self.output_size, self.n_features = n_in, n_out, 1 + 2 * n_in
        self.w_out = torch.zeros(n_out, self.n_features, dtype=dtype)

    def features(self, z):
        return torch.cat([torch.ones_like(z[..., :1]), z, z ** 3], dim=-1)


def _parts():
    sc = physical()
    return sc, sc.nominal, sc.B_n, sc.B_z


def test_a_feature_map_of_ones_own_is_linearised_as_finite_differences_say_and_learns_online():
    sc, nominal, B_n, B_z = _parts()
    fm = Cubic(3, 2)
    fm.w_out.copy_(torch.randn(2, fm.n_features, generator=torch.Generator().manual_seed(0), dtype=f64) * 0.1)
    model = ResidualModel(nominal, fm, B_n, B_z, torch.tensor([5.0, 5.0], dtype=f64))
    x0, U = torch.tensor([1.0, -0.5], dtype=f64), torch.full((4, 1), 0.3, dtype=f64)
    lin = model.linearize(x0, U)
    eps = 1e-6
    for k in range(4):
        xu = torch.cat([lin.x[k], lin.u[k]])
        for j in range(3):                                              # central differences of the stage
            d = torch.zeros(3, dtype=f64)
            d[j] = eps
            hi, lo = (model.stage((xu + s * d)[:2], (xu + s * d)[2:]) for s in (1, -1))
            J = torch.cat([lin.A[k], lin.B[k]], dim=1)[:, j]
            torch.testing.assert_close(J, (hi - lo) / (2 * eps), rtol=1e-6, atol=1e-8)
        torch.testing.assert_close(lin.A[k] @ lin.x[k] + lin.B[k] @ lin.u[k] + lin.c[k],
                                   model.stage(lin.x[k], lin.u[k]), rtol=0, atol=1e-12)
    # online: RLS continuing a ridge fit from the statistics of the features, as the README says
    Z, Y = torch.randn(50, 3, dtype=f64), torch.randn(50, 2, dtype=f64) * 0.1
    stats = Statistics.zeros(fm.n_features, 2, dtype=f64, device=torch.device("cpu"))
    stats.add(fm.features(Z), Y)
    fm.w_out.copy_(ridge_solve(stats, 1e-2))
    rls = RLS(fm.n_features, ridge=1e-2, dtype=f64)
    rls.reset(torch.cholesky_inverse(torch.linalg.cholesky(regularised(stats.gram, 1e-2))))
    learning = ResidualModel(nominal, fm, B_n, B_z, learner=rls)
    ctrl = MPCController(learning, MPCSettings(horizon=8, u_min=-20.0, u_max=20.0), sc.reference)
    before = fm.w_out.clone()
    traj = run_closed_loop(sc.plant, ctrl, sc.x0, 5)
    assert traj.stats["rls_updates"] == 5 and not torch.equal(before, fm.w_out)


class _Wide(Cubic):
    def features(self, z):
        return torch.cat([super().features(z), z[..., :1]], dim=-1)


class _Single(Cubic):
    def features(self, z):
        return super().features(z).float()


class _Detached(Cubic):
    def features(self, z):
        return super().features(z).detach()


class _Missing:
    input_size, output_size = 3, 2


@pytest.mark.parametrize("fm, error, message", [
    (_Wide(3, 2), ShapeError, r"_Wide.features\(z\) must map \(..., 3\) to \(..., 7\) \(n_features\); for z of shape "
                              r"\(2, 3\) it gave shape \(2, 8\)"),
    (_Single(3, 2), ShapeError, r"_Single.features\(z\) must return torch.float64, as w_out is; got torch.float32"),
    (Cubic(3, 2, dtype=torch.float32), ShapeError, r"Cubic.w_out must be float64"),
    (_Detached(3, 2), ConfigError, r"_Detached.features\(z\) carries no gradient to z"),
    (_Missing(), ConfigError, r"needs features, w_out, input_size, output_size, n_features; _Missing has no features, "
                              r"w_out, n_features"),
])
def test_a_feature_map_that_cannot_serve_is_refused_when_the_model_is_made(fm, error, message):
    _, nominal, B_n, B_z = _parts()
    with pytest.raises(error, match=message):
        ResidualModel(nominal, fm, B_n, B_z)


def test_a_readout_of_the_wrong_size_and_a_non_esn_in_the_compensated_model_are_named():
    _, nominal, B_n, B_z = _parts()
    fm = Cubic(3, 2)
    fm.output_size = 3                                                  # w_out still has 2 rows
    with pytest.raises(ShapeError, match=r"Cubic.w_out must be a tensor \(output_size, n_features\) = \(3, 7\), got "
                                         r"shape \(2, 7\)"):
        ResidualModel(nominal, fm, B_n, B_z)
    with pytest.raises(ShapeError, match=r"the learner's covariance P is torch.float32, the readout torch.float64"):
        ResidualModel(nominal, Cubic(3, 2), B_n, B_z, learner=RLS(7, ridge=1e-2))   # RLS's default dtype
    with pytest.raises(ConfigError, match="CompensatedModel takes an esn_torch.ESN .* goes into mpc.models.ResidualModel"):
        CompensatedModel(nominal, Cubic(3, 2), B_n, B_z)
