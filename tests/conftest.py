import numpy as np
import pytest
import torch

from esn_torch import ESN
from mpc import CompensatedModel
from mpc.experiment.plants import euler_spring_damper


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    np.random.seed(0)


def lti_data(T=200, n_in=2, n_out=2, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    z = torch.randn(T, n_in, generator=g, dtype=dtype)
    y = torch.sin(z.cumsum(0) * 0.1)[:, :n_out] + 0.1 * torch.randn(T, n_out, generator=g, dtype=dtype)
    return z, y


def ltv_problem(seed, N=10, nx=2, nu=1):
    """Random time-varying stage models and data of one MPC QP: ``A, B, c, x0, r``."""
    rng = np.random.default_rng(seed)
    A = np.eye(nx) + 0.1 * rng.standard_normal((N, nx, nx))
    B = 0.3 * rng.standard_normal((N, nx, nu))
    c = 0.2 * rng.standard_normal((N, nx))
    return A, B, c, 5 * rng.standard_normal(nx), 0.5 * rng.standard_normal((N + 1, nx))


def compensated_model(n=60, seed=0, **kw):
    """A spring-damper compensated by an ``n``-unit ESN with a random readout and live state."""
    f64 = torch.float64
    esn = ESN(3, 2, n, seed=seed, dtype=f64)
    esn.w_out.copy_(0.1 * torch.randn(esn.w_out.shape, dtype=f64))
    model = CompensatedModel(euler_spring_damper(1, 10, 0.5, 0.1), esn, torch.eye(2, dtype=f64), torch.eye(3, dtype=f64),
                             **kw)
    model.state = 0.3 * torch.randn(n, dtype=f64)
    return model
