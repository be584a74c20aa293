"""Which states the residual acts on (``B_n``): two scenarios with the residual left off the states
whose nominal equation is a kinematic one (``docs/benchmarks.md``, *Which states the residual
acts on*):

    python benchmarks/never_worse.py --seeds 0 1 --measurement-noise 0.01 --set process_noise=0.01 \
        --scenarios benchmarks.user_plants:ship benchmarks.residual_rows:ship_rates \
        two_mass benchmarks.residual_rows:two_mass_velocities

- ``ship_rates``: ``benchmarks.user_plants:ship`` with ``B_n`` on the yaw rate and the rudder
  only. The nominal model's heading row, the integral of the yaw rate over an exactly
  discretised step, is right, so a residual on it has nothing to learn but the noise.
- ``two_mass_velocities``: the built-in ``two_mass`` with ``B_n`` on the two velocities only. Its
  nominal model is a forward-Euler step, so the position rows miss the step's curvature
  (``dt^2 / 2`` times the acceleration): there the residual has something to learn.
"""
from __future__ import annotations

import dataclasses

import torch

from benchmarks.user_plants import ship
from mpc.experiment.scenarios import get_scenario


def _columns(n_x: int, rows: list[int]) -> torch.Tensor:
    """``B_n (n_x, len(rows))``: the residual's outputs act on the states ``rows``."""
    B = torch.zeros(n_x, len(rows), dtype=torch.float64)
    B[rows, range(len(rows))] = 1.0
    return B


def ship_rates():
    return dataclasses.replace(ship(), name="ship_rates", B_n=_columns(3, [1, 2]),
                               description="the ship with the residual on its yaw rate and rudder only")


def two_mass_velocities():
    return dataclasses.replace(get_scenario("two_mass"), name="two_mass_velocities", B_n=_columns(4, [2, 3]),
                               description="two_mass with the residual on its velocities only")
