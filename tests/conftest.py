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
