"""Crossing from torch to numpy on the control step's hot path, where numpy's per-call cost on small
arrays is a fraction of torch's."""
from __future__ import annotations

import numpy as np
import torch


def on_host(*ts: torch.Tensor | None) -> bool:
    """Whether every tensor (``None`` counts as one) is float64 on the CPU and needs no gradient, so
    that ``t.numpy()`` is a view of it."""
    for t in ts:                                                           # a loop, not all(genexpr): this runs
        if t is not None and (t.dtype is not torch.float64 or not t.is_cpu or t.requires_grad):   # a dozen
            return False                                                   # times a step
    return True


def as_array(t: torch.Tensor) -> np.ndarray:
    """``t`` as a float64 numpy array: a view where :func:`on_host`, else a converted copy."""
    return t.numpy() if on_host(t) else t.detach().cpu().double().numpy()
