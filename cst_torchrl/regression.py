"""Bayesian linear regression: sufficient statistics and the segment evidence (paper eq. 3, 4).

Model of one segment of ``n`` points with ``m`` features ``phi`` and target ``y`` (the return):
``y = w . phi + eps``, ``eps ~ N(0, sigma^2)``, ``w ~ N(0, sigma^2 s2 I)``,
``sigma^2 ~ InvGamma(v/2, u/2)``. With ``A = sum phi phi^T``, ``b = sum y phi``, ``S = sum y^2``,
``P = A + I / s2`` and ``Y = S - b^T P^{-1} b``::

    log P(data) = -(n/2) log pi - (m/2) log s2 - (1/2) log|P| + (v/2) log u
                  - ((n+v)/2) log(Y + u) + lnGamma((n+v)/2) - lnGamma(v/2)

The paper writes ``s2`` as ``delta`` with ``D = delta^-1 I``; its PinBall value ``delta = 1e-4`` is
read here as a ridge of ``1e-4`` on ``A``, i.e. ``weight_var = s2 = 1e4`` (docs/algorithm.md, "Segment evidence").

Return target (paper Figure 9): ``R_i`` is the discounted return from step ``i`` to the segment's
end, updated incrementally from rewards with the traces ``z``, ``c``, ``e``. A direct target
``y_t`` is the special case ``gamma = 0`` with ``r_t = y_t``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["EvidencePrior", "SufficientStats", "discounted_returns"]


@dataclass(frozen=True)
class EvidencePrior:
    """Conjugate prior of the segment model.

    Args:
        weight_var: ``s2``, prior variance of each weight in units of the noise variance
            (the paper's ``delta``; default ``1e4`` = the paper's ``delta = 1e-4`` read as a ridge).
        u, v: inverse-gamma prior of the noise variance, ``InvGamma(v/2, u/2)``. ``u`` floors the
            residual: a segment's residual sum of squares well below ``u`` is not told apart from
            a perfect fit. Defaults ``u = 1``, ``v = 1`` suit targets of unit-ish noise; for PinBall
            returns (|R| up to 1e4, noise from bounces) the configs set their own.
    """

    weight_var: float = 1e4
    u: float = 1.0
    v: float = 1.0

    def __post_init__(self) -> None:
        if not (self.weight_var > 0 and self.u > 0 and self.v > 0):
            raise ValueError("EvidencePrior: weight_var, u and v must be positive")

    @classmethod
    def from_rewards(cls, rewards, gamma: float = 1.0) -> "EvidencePrior":
        """The data-set prior: scales set from the rewards being segmented (a sequence of ``[T_k]``
        tensors, one per trajectory). With ``r`` the smallest nonzero absolute reward (the reward's
        unit: PinBall's -1 of a step without thrust, not its -5 with) and ``R`` the largest
        absolute return: ``u = (10 r)^2`` (a residual floor of ten steps' rewards) and
        ``weight_var = max((R / r)^2, 1)`` (weights as large as the returns, in noise units),
        ``v = 1``. Rewards scaled by ``c`` scale ``u`` by ``c^2`` and leave ``weight_var``, so the
        segmentation does not depend on the rewards' unit (docs/deviations.md, "data-set prior")."""
        rewards = [torch.as_tensor(r).reshape(-1).double() for r in rewards]
        if not rewards or not sum(len(r) for r in rewards):
            raise ValueError("EvidencePrior.from_rewards needs at least one reward")
        r = torch.cat(rewards).abs()
        scale = float(r[r > 0].min()) if (r > 0).any() else 0.0
        if not scale > 0 or not math.isfinite(scale):
            raise ValueError(f"EvidencePrior.from_rewards: the rewards' scale is {scale}; give a prior")
        big = max(float(discounted_returns(x, gamma).abs().max()) for x in rewards if len(x))
        return cls(max((big / scale) ** 2, 1.0), (10.0 * scale) ** 2, 1.0)

    def log_evidence(self, logdet_p: Tensor, resid: Tensor, n: Tensor, m: int | Tensor) -> Tensor:
        """Eq. 3 in log form from ``log|P|``, ``Y`` and ``n`` (all broadcastable)."""
        n = n.to(logdet_p.dtype)
        m = torch.as_tensor(m, dtype=logdet_p.dtype, device=logdet_p.device)
        half_nv = 0.5 * (n + self.v)
        return (
            -0.5 * n * math.log(math.pi)
            - 0.5 * m * math.log(self.weight_var)
            - 0.5 * logdet_p
            + 0.5 * self.v * math.log(self.u)
            - half_nv * torch.log(resid.clamp_min(0.0) + self.u)
            + torch.lgamma(half_nv)
            - math.lgamma(0.5 * self.v)
        )


def discounted_returns(reward: Tensor, gamma: float, block: int = 256) -> Tensor:
    """``R_i = sum_{k >= i} gamma^(k-i) r_k`` over the last dimension (``[..., n] -> [..., n]``).

    Blocks of ``block`` steps are done as one triangular matrix product each, the carry between
    blocks by a short loop (``n / block`` iterations), so ``gamma^k`` never under- or overflows.
    """
    n = reward.shape[-1]
    if gamma == 1.0:
        return reward.flip(-1).cumsum(-1).flip(-1)
    idx = torch.arange(min(block, max(n, 1)), device=reward.device)
    lag = (idx.unsqueeze(0) - idx.unsqueeze(1)).to(reward.dtype)  # [i, k] = k - i
    tri = torch.where(lag >= 0, torch.as_tensor(gamma, dtype=reward.dtype) ** lag.clamp_min(0), 0.0)
    out = torch.empty_like(reward)
    carry = torch.zeros_like(reward[..., :1])  # return from the start of the next block
    for hi in range(n, 0, -block):
        lo = max(0, hi - block)
        w = hi - lo
        t = tri[:w, :w]
        out[..., lo:hi] = reward[..., lo:hi] @ t.T + carry * (gamma ** (w - idx[:w]).to(reward.dtype))
        carry = out[..., lo:lo + 1]
    return out


@dataclass
class SufficientStats:
    """Sufficient statistics of one (or a batch of) segment(s): ``A [..., m, m]``, ``b [..., m]``,
    ``S [...]`` (sum of squared targets), ``n [...]`` (number of points)."""

    A: Tensor
    b: Tensor
    S: Tensor
    n: Tensor

    @property
    def num_features(self) -> int:
        return self.b.shape[-1]

    @classmethod
    def from_targets(cls, phi: Tensor, y: Tensor) -> "SufficientStats":
        """Statistics of explicit data ``phi [n, m]``, ``y [n]``."""
        return cls(phi.T @ phi, phi.T @ y, (y * y).sum(), torch.tensor(phi.shape[0], dtype=torch.long))

    @classmethod
    def from_rewards(cls, phi: Tensor, reward: Tensor, gamma: float) -> "SufficientStats":
        """Statistics with the return target ``R_i`` (to the segment's end) built from rewards."""
        return cls.from_targets(phi, discounted_returns(reward, gamma))

    def __add__(self, other: "SufficientStats") -> "SufficientStats":
        """The statistics of the union of two segments under one model (merging)."""
        return SufficientStats(self.A + other.A, self.b + other.b, self.S + other.S, self.n + other.n)

    def block_diag(self, other: "SufficientStats") -> "SufficientStats":
        """Two segments as separate models: ``2m`` features, each group zero on the other's data."""
        return SufficientStats(
            torch.block_diag(self.A, other.A),
            torch.cat([self.b, other.b]),
            self.S + other.S,
            self.n + other.n,
        )

    def log_evidence(self, prior: EvidencePrior) -> Tensor:
        """Eq. 3 by a Cholesky factorisation of ``P = A + I / s2`` (batched over leading dims)."""
        return prior.log_evidence(*self.terms(prior), self.n, self.num_features)

    def terms(self, prior: EvidencePrior) -> tuple[Tensor, Tensor]:
        """``(log|P|, resid)`` with ``P = A + I / s2`` and ``resid = S - b^T P^-1 b``: what eq. 3
        needs of the data. Two groups of features that are zero on each other's data (the
        block-diagonal model of :meth:`block_diag`) have the sums of their groups' terms."""
        m = self.num_features
        eye = torch.eye(m, dtype=self.A.dtype, device=self.A.device)
        chol = torch.linalg.cholesky(self.A + eye / prior.weight_var)
        logdet = 2.0 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)
        sol = torch.cholesky_solve(self.b.unsqueeze(-1), chol).squeeze(-1)
        return logdet, self.S - (self.b * sol).sum(-1)

    def weights(self, prior: EvidencePrior) -> Tensor:
        """Posterior mean weights ``P^{-1} b`` (a least-squares value fit of the segment), ``[..., m]``."""
        m = self.num_features
        eye = torch.eye(m, dtype=self.A.dtype, device=self.A.device)
        return torch.linalg.solve(self.A + eye / prior.weight_var, self.b.unsqueeze(-1)).squeeze(-1)

    def to_dict(self) -> dict[str, Tensor]:
        return {"A": self.A, "b": self.b, "S": self.S, "n": self.n}
