"""A nominal model compensated by a memoryless learned residual (the baselines of the ESN)."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..errors import ConfigError, ShapeError
from .base import DynamicsModel, Linearization, affine_stages, check_xu
from .learning import LearnsResidual, ModelStats
from .linear import LinearModel


@dataclass
class PreparedFeatures:
    """What :meth:`ResidualModel.prepare_linearization` computes before the readout is known: the
    points ``X (N+1, n_x)``, ``U (N, n_u)``, ``xu (N, n_xu)``, the features ``phi (N, F)`` and
    their Jacobians ``dphi (N, F, n_xu)``."""

    X: torch.Tensor
    U: torch.Tensor
    xu: torch.Tensor
    phi: torch.Tensor
    dphi: torch.Tensor


class ResidualModel(LearnsResidual, DynamicsModel):
    r"""``x_next = f_nom(x, u) + B_n g(W_out phi(z))``, ``z = B_z [x; u]``, with a memoryless feature
    map ``phi`` (an :class:`~esn_torch.mlp.MLPFeatures`: anything with ``features(z)``, ``w_out``,
    ``input_size``, ``output_size`` and ``n_features``).

    Memoryless, so it is linearised at its rollout or at a guess (multiple shooting), and learns
    like :class:`~mpc.CompensatedModel` (``learner`` updates ``w_out``); ``residual_bound`` is the
    same soft guard. The features and their Jacobians (forward-mode autograd, ``n_x + n_u``
    tangents) do not depend on the readout, so at a guess they are prepared before the
    measurement, and the call applies the readout as it then is:

        J_k = [A, B] + B_n diag(g'_k) W_out dphi/dxu (xu_k)
    """

    memoryless = True
    one_pass_jacobians = False

    def __init__(self, nominal: LinearModel, features, B_n: torch.Tensor, B_z: torch.Tensor,
                 residual_bound: torch.Tensor | None = None, *, learner=None, trust=None) -> None:
        check_feature_map(features)
        self.features = features
        self._set_residual(nominal, B_n, B_z, residual_bound, learner, n_in=features.input_size,
                           n_out=features.output_size, n_features=features.n_features, dtype=features.w_out.dtype,
                           trust=trust)
        self.reset()

    @property
    def dtype(self) -> torch.dtype:
        return self.features.w_out.dtype

    def stage(self, x, u, ctx=None):
        d = self.features.features(self.z(x, u)) @ self.features.w_out.T
        return self.nominal.stage(x, u) + self._planned_residual(d, None)

    @torch.no_grad()
    def prepare_linearization(self, x0, U, X_guess) -> PreparedFeatures:
        """The features and their Jacobians at ``[x0, X_guess[1:]]`` (or, without a guess, at the
        rollout from ``x0``, which needs the readout)."""
        check_xu(self, x0, U)
        X = self.rollout(x0, U)[0] if X_guess is None else torch.cat([x0[None], X_guess[1:].to(x0.dtype)])
        xu = torch.cat([X[:-1], U], dim=1)
        feat = lambda v: self.features.features(v @ self.B_z.T)
        with torch.enable_grad():
            dphi = torch.func.vmap(torch.func.jacfwd(feat))(xu)             # (N, F, n_xu)
        return PreparedFeatures(X, U, xu, feat(xu), dphi)

    @torch.no_grad()
    def finish_linearization(self, p: PreparedFeatures) -> Linearization:
        W, b = self.features.w_out, self.residual_bound
        d = p.phi @ W.T                                                     # (N, n_d)
        jd = W @ p.dphi                                                     # (N, n_d, n_xu)
        if b is not None:
            h = torch.tanh(d / b)
            d, jd = b * h, jd * (1 - h * h)[:, :, None]
        M = torch.cat([self.nominal.A, self.nominal.B], dim=1)
        J = torch.matmul(self.B_n, jd) + M
        fx = p.xu @ M.T + self.nominal.c + d @ self.B_n.T
        return affine_stages(p.X, p.U, J[..., :self.n_x], J[..., self.n_x:], fx)

    def linearize(self, x0, U, X_guess=None):
        """Closed form from the features' Jacobians (see the class docstring), at the guess or the rollout."""
        return self.finish_linearization(self.prepare_linearization(x0, U, X_guess))

    @torch.no_grad()
    def predict(self, x0: torch.Tensor, U: torch.Tensor, s0=None, w_out: torch.Tensor | None = None,
                scale: torch.Tensor | None = None) -> torch.Tensor:
        """Open-loop predictions ``x0 (B, n_x)``, ``U (B, N, n_u)`` -> ``X (B, N+1, n_x)`` (``s0`` unused:
        no memory); with ``w_out (R, n_d, F)`` for ``R`` readouts at once -> ``(R, B, N+1, n_x)``, with
        ``scale (R, n_d)`` for ``R`` weights of the residual -> the same."""
        W = self.features.w_out if w_out is None else w_out
        lead, scale = self._prediction_batch(x0, w_out, scale)
        x = x0.expand(*lead, *x0.shape)
        xs = [x]
        for k in range(U.shape[-2]):
            u = U[..., k, :].expand(*lead, *U.shape[:-2], U.shape[-1])
            phi = self.features.features(self.z(x, u))
            d = phi @ W.transpose(-1, -2) if w_out is None else torch.einsum("rbf,rdf->rbd", phi, W)
            x = self.nominal.stage(x, u) + self._planned_residual(d, scale)
            xs.append(x)
        return torch.stack(xs, dim=-2)

    def reset(self, x0=None) -> None:
        self._expected = None
        self.stats = ModelStats()
        self._start_run()

    def advance(self, x, u):
        return self.features.features(self.z(x, u))

    def _readout(self):
        return self.features.w_out


def check_feature_map(fm) -> None:
    """What :class:`ResidualModel` asks of a feature map ``fm``, checked with one call of its
    ``features`` on a batch of two zero inputs: ``input_size``, ``output_size`` and ``n_features``
    ints, ``w_out`` a float64 tensor ``(output_size, n_features)``, and ``features(z)`` mapping
    ``(..., input_size) -> (..., n_features)`` in ``w_out``'s dtype by torch operations, so that
    autograd gives its Jacobian (a detached or numpy result would plan with the nominal slopes)."""
    name = type(fm).__name__
    need = ("features", "w_out", "input_size", "output_size", "n_features")
    missing = [a for a in need if not hasattr(fm, a)]
    if missing:
        raise ConfigError(f"a residual for ResidualModel needs {', '.join(need)}; {name} has no {', '.join(missing)}")
    sizes = {a: getattr(fm, a) for a in need[2:]}
    bad = {a: v for a, v in sizes.items() if isinstance(v, bool) or not isinstance(v, int) or v < 1}
    if bad:
        raise ConfigError(f"{name}: input_size, output_size and n_features must be ints >= 1, got {bad}")
    W, n_in, n_out, F = fm.w_out, sizes["input_size"], sizes["output_size"], sizes["n_features"]
    if not isinstance(W, torch.Tensor) or W.shape != (n_out, F):
        got = f"shape {tuple(W.shape)}" if isinstance(W, torch.Tensor) else type(W).__name__
        raise ShapeError(f"{name}.w_out must be a tensor (output_size, n_features) = ({n_out}, {F}), got {got}")
    if W.dtype != torch.float64:
        raise ShapeError(f"{name}.w_out must be float64, as the plant, the nominal model and the QP are; got {W.dtype}")
    z = torch.zeros(2, n_in, dtype=W.dtype, device=W.device, requires_grad=True)
    with torch.enable_grad():
        phi = fm.features(z)
    if not isinstance(phi, torch.Tensor) or phi.shape != (2, F):
        got = f"shape {tuple(phi.shape)}" if isinstance(phi, torch.Tensor) else type(phi).__name__
        raise ShapeError(f"{name}.features(z) must map (..., {n_in}) to (..., {F}) (n_features); for z of shape "
                         f"(2, {n_in}) it gave {got}")
    if phi.dtype != W.dtype:
        raise ShapeError(f"{name}.features(z) must return {W.dtype}, as w_out is; got {phi.dtype}")
    if not phi.requires_grad:
        raise ConfigError(f"{name}.features(z) carries no gradient to z: it must be torch operations on z (no "
                          ".detach(), numpy or torch.no_grad), or the plan is made with the nominal slopes")
