"""Crossing from torch to numpy on the control step's hot path, where numpy's per-call cost on small
arrays is a fraction of torch's."""
from __future__ import annotations

import numpy as np
import torch


def on_host(*ts: torch.Tensor | None) -> bool:
    """Whether every tensor (``None`` counts as one) is float64 on the CPU and needs no gradient, so
    that ``t.numpy()`` is a view of it."""
    return all(t is None or (t.dtype == torch.float64 and t.device.type == "cpu" and not t.requires_grad)
               for t in ts)


def as_array(t: torch.Tensor) -> np.ndarray:
    """``t`` as a float64 numpy array: a view where :func:`on_host`, else a converted copy."""
    return t.numpy() if on_host(t) else t.detach().cpu().double().numpy()
