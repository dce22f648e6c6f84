"""The alignment bias: a mixture of isotropic Gaussians over earlier changepoint states.

Segmenting a second trajectory toward a merge, the paper multiplies eq. 1 at time ``t`` by this
pdf at the current state; in log space it adds ``log pdf(x_t)`` to the MAP value that starts the
next segment at ``t``, which favours changepoints near the earlier ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from cst_torchrl.basis import Abstraction

__all__ = ["AlignmentBias"]


@dataclass(frozen=True)
class AlignmentBias:
    """Mixture of isotropic Gaussians with equal weights.

    Args:
        centers: ``[K, d]`` changepoint states, in the abstraction's normalised ``[0, 1]^d``.
        variance: of each Gaussian, in normalised units (PinBall: ``0.5**2``).
        abstraction: maps raw observations into the normalised space.
    """

    centers: Tensor
    variance: float
    abstraction: Abstraction

    def __post_init__(self) -> None:
        if self.centers.ndim != 2 or self.centers.shape[1] != self.abstraction.dim:
            raise ValueError(
                f"AlignmentBias: centers must be [K, {self.abstraction.dim}], got {tuple(self.centers.shape)}"
            )
        if not self.variance > 0:
            raise ValueError("AlignmentBias: variance must be positive")

    @classmethod
    def from_changepoints(
        cls, observation: Tensor, changepoints: list[int], abstraction: Abstraction, variance: float
    ) -> "AlignmentBias":
        """Centres at ``observation[changepoints]`` (``observation [T, D]`` of the earlier trajectory)."""
        return cls(abstraction(observation[changepoints]), variance, abstraction)

    def log_pdf(self, observation: Tensor) -> Tensor:
        """``[..., D]`` -> ``[...]``; ``0`` everywhere (no bias) when there are no centres."""
        x = self.abstraction(observation)
        if self.centers.shape[0] == 0:
            return torch.zeros(x.shape[:-1], dtype=x.dtype, device=x.device)
        c = self.centers.to(dtype=x.dtype, device=x.device)
        sq = ((x.unsqueeze(-2) - c) ** 2).sum(-1)  # [..., K]
        d = self.abstraction.dim
        log_norm = -0.5 * d * math.log(2 * math.pi * self.variance) - math.log(c.shape[0])
        return torch.logsumexp(-0.5 * sq / self.variance, dim=-1) + log_norm
