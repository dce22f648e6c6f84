"""Exact offline MAP segmentation by dynamic programming: the test oracle, and a choice for short data.

With a geometric length prior the MAP segmentation is an optimal partition (docs/algorithm.md, "Exact oracle"):
``MAP_t = max_{j < t, q} MAP_j + log g(t - j) + log pi(q) + log P(j, t, q)``, the last segment scored
with ``log(1 - G(l - 1))`` instead of ``log g(l)``. ``O(T^2 |Q|)`` evidences, each a Cholesky.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from cst_torchrl.basis import Model
from cst_torchrl.regression import EvidencePrior, SufficientStats, discounted_returns

__all__ = ["exact_map_segmentation", "segment_log_evidence_table"]


def segment_log_evidence_table(
    models: list[Model], observation: Tensor, y: Tensor, gamma: float, prior: EvidencePrior
) -> Tensor:
    """``E[j, t, q] = log P(j, t, q)`` for data ``j..t-1``, ``[T+1, T+1, Q]`` (``-inf`` where ``t <= j``).

    ``y`` are rewards (return target with discount ``gamma``; ``gamma = 0`` is a direct target).
    """
    T = observation.shape[0]
    E = torch.full((T + 1, T + 1, len(models)), -math.inf, dtype=observation.dtype)
    for q, model in enumerate(models):
        phi = model.features(observation)
        for j in range(T):
            # every segment starting at j: returns to each end t, statistics by prefix sums over t
            # R[t - j - 1, i - j] = return at step i of the segment j..t-1 (zero past t - 1)
            R = torch.stack([torch.cat([discounted_returns(y[j:t], gamma), y.new_zeros(T - t)])
                             for t in range(j + 1, T + 1)])
            p = phi[j:]
            A = torch.cumsum(p.unsqueeze(-1) * p.unsqueeze(-2), 0)
            stats = SufficientStats(A, R @ p, (R * R).sum(-1), torch.arange(1, T - j + 1))
            E[j, j + 1 :, q] = stats.log_evidence(prior)
    return E


def exact_map_segmentation(
    models: list[Model], observation: Tensor, y: Tensor, *, gamma: float = 1.0,
    expected_length: float = 100.0, prior: EvidencePrior = EvidencePrior(),
) -> tuple[list[tuple[int, int]], float]:
    """The MAP segmentation of one trajectory: ``[(start, model), ...]`` and its log-probability.

    Args:
        observation: ``[T, D]``; y: ``[T]`` rewards (or a direct target with ``gamma = 0``).
    """
    T = observation.shape[0]
    obs, y = observation.double(), y.double()
    E = segment_log_evidence_table(models, obs, y, gamma, prior)
    pri = torch.tensor([m.prior for m in models], dtype=torch.float64)
    logpi = torch.log(pri / pri.sum())
    p = 1.0 / expected_length
    l = torch.arange(T + 1, dtype=torch.float64)
    log_g = (l - 1) * math.log1p(-p) + math.log(p)  # log g(l)
    log_surv = (l - 1) * math.log1p(-p)  # log(1 - G(l - 1))
    best = torch.full((T + 1,), -math.inf, dtype=torch.float64)
    best[0] = 0.0
    arg: list[tuple[int, int]] = [(0, 0)] * (T + 1)
    for t in range(1, T + 1):
        lengths = t - torch.arange(t)
        prior_len = log_surv[lengths] if t == T else log_g[lengths]
        scores = best[:t, None] + prior_len[:, None] + logpi[None] + E[:t, t]  # [t, Q]
        flat = int(torch.argmax(scores))
        best[t] = scores.flatten()[flat]
        arg[t] = divmod(flat, len(models))
    path, t = [], T
    while t > 0:
        j, q = arg[t]
        path.append((j, q))
        t = j
    return path[::-1], float(best[T])
