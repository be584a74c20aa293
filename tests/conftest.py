import numpy as np
import pytest
import torch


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
