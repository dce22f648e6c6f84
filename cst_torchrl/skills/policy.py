"""Policy regression for a skill (the paper's appendix B): ridge regression over an order-5 Fourier
basis of the skill's abstraction, straight to the continuous action, lambda by 10-fold CV.

Given the observation rows ``[n, D]`` of the demonstration segments assigned to a skill and the
matching action rows ``[n, a]`` (the caller keeps only the action part of the skill's motor
abstraction), :func:`fit_policy` scales the abstraction's columns to ``[0, 1]``, takes the
``(order + 1)^d`` cosine features ``cos(pi c . x)`` and solves

    W = argmin_W ||Phi W - Y||^2 + lambda ||W||^2

with ``lambda`` chosen by K-fold cross-validation over a scale-relative grid
(:func:`cst_torchrl.learners.ridge_cv`; folds are a seeded random split of the points, so the
validation points come from the same trajectories as the fit, as in the paper).
:class:`RegressedPolicy` maps observations ``[..., D]`` to actions ``[..., a]``, optionally clipped
to the action bounds. Nothing here knows the domain.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from torch import Tensor

from cst_torchrl.basis import Abstraction, FourierBasis, abstract_features
from cst_torchrl.learners.ridge import RidgeFit, ridge_cv

__all__ = ["RegressedPolicy", "fit_policy"]


@dataclass
class RegressedPolicy:
    """A skill policy ``obs -> action`` linear in a Fourier basis of ``abstraction``.

    Attributes:
        abstraction: the skill's view of the observation.
        order: Fourier order (paper: 5).
        fit: the ridge fit (``fit.weight`` is ``[m, a]``, ``m = (order + 1)^d``; ``fit.lam``).
        low, high: optional action bounds ``[a]``; actions are clipped to them.
    """

    abstraction: Abstraction
    order: int
    fit: RidgeFit
    low: Optional[Tensor] = None
    high: Optional[Tensor] = None

    def __post_init__(self) -> None:
        self.basis = FourierBasis(self.abstraction.dim, self.order)

    @property
    def weight(self) -> Tensor:
        """``[m, a]`` (2-D even for a 1-D action)."""
        w = self.fit.weight
        return w if w.dim() == 2 else w.unsqueeze(-1)

    @property
    def action_dim(self) -> int:
        return self.weight.shape[1]

    def features(self, observation: Tensor) -> Tensor:
        """``[..., D]`` -> ``[..., m]``, in the weights' dtype."""
        return abstract_features(self.abstraction, self.basis, observation, self.weight.dtype)

    def __call__(self, observation: Tensor) -> Tensor:
        """``[..., D]`` -> ``[..., a]`` (clipped to ``[low, high]`` when given)."""
        act = self.features(observation) @ self.weight
        if self.low is not None:
            act = torch.maximum(act, self.low.to(act))
        if self.high is not None:
            act = torch.minimum(act, self.high.to(act))
        return act


def fit_policy(
    observations: Tensor,
    actions: Tensor,
    abstraction: Abstraction,
    order: int = 5,
    folds: int = 10,
    generator: Optional[torch.Generator] = None,
    lambdas: Optional[Tensor] = None,
    low: Optional[Tensor] = None,
    high: Optional[Tensor] = None,
) -> RegressedPolicy:
    """Regress a skill policy from demonstration data.

    Args:
        observations: ``[n, D]`` observation rows of the skill's segments.
        actions: ``[n, a]`` (or ``[n]``) the actions taken at those rows (the skill's motor part).
        abstraction: the skill's abstraction (its columns are read from ``observations``).
        order: Fourier order of the policy basis (paper: 5).
        folds: K of the cross-validation (paper: 10); reduced to ``n`` when fewer points.
        generator: seeds the fold assignment.
        lambdas: optional grid (default: scale-relative, see ``ridge_cv``).
        low, high: optional action bounds ``[a]`` for clipping at run time.

    Returns:
        :class:`RegressedPolicy` (weights in float64).
    """
    if observations.dim() != 2:
        raise ValueError(f"observations must be [n, D], got {tuple(observations.shape)}")
    n = observations.shape[0]
    Y = actions.double()
    if Y.dim() == 1:
        Y = Y.unsqueeze(-1)
    if Y.dim() != 2 or Y.shape[0] != n:
        raise ValueError(f"actions must be [n, a] with n = {n}, got {tuple(actions.shape)}")
    if n < 2:
        raise ValueError("need at least 2 points to cross-validate a policy")
    basis = FourierBasis(abstraction.dim, order)
    X = abstract_features(abstraction, basis, observations, torch.float64)
    fit = ridge_cv(X, Y, lambdas=lambdas, folds=min(folds, n), generator=generator)
    return RegressedPolicy(abstraction, order, fit, low, high)
