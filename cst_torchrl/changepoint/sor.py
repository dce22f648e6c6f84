"""Stratified Optimal Resampling (Fearnhead & Liu 2007), batched over trajectories.

Given weights ``w_1..w_K`` and a target ``M``: find ``alpha`` with ``sum_i min(1, w_i / alpha) = M``;
keep every particle with ``w >= alpha``; stratified-resample the others in their slot
(changepoint-time) order with inclusion probability ``w_i / alpha``. Exactly ``M`` survive.
Everything is done on log-weights: MAP values of particles span thousands of nats, so plain
weights would underflow and the survivors' count would fall short of ``M``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["sor_threshold", "stratified_optimal_resample"]


def sor_threshold(log_w: Tensor, M: int) -> tuple[Tensor, Tensor]:
    """``log(alpha) [B]`` and the number ``L [B]`` of particles with ``w >= alpha``.

    ``log_w [B, K]``: log-weights (``-inf`` for empty slots), more than ``M`` finite per row.
    """
    s, _ = torch.sort(log_w, dim=-1, descending=True)
    k = torch.arange(M, device=log_w.device)
    # log of the sum of the weights after the k largest, for k = 0..M-1
    tail = torch.flip(torch.logcumsumexp(torch.flip(s, [-1]), -1), [-1])[:, :M]
    log_alpha = tail - torch.log((M - k).to(log_w.dtype))
    prev = torch.cat([torch.full_like(s[:, :1], math.inf), s[:, : M - 1]], dim=-1)
    # w_(k) >= alpha_k > w_(k+1); ">=" on the right too, as rounding can make alpha_k = w_(k+1)
    # (then that particle has w / alpha = 1 and counts as certain, which leaves the sum at M)
    ok = (prev >= log_alpha) & (log_alpha >= s[:, :M])
    first = torch.argmax(ok.to(torch.int8), dim=-1)  # the first k that satisfies the condition
    return log_alpha.gather(1, first[:, None]).squeeze(1), first


def stratified_optimal_resample(
    log_w: Tensor, M: int, generator: torch.Generator | None = None, rows: Tensor | None = None
) -> Tensor:
    """Which particles survive, as a bool mask ``[B, K]``.

    Args:
        log_w: ``[B, K]`` unnormalised log-weights; ``-inf`` marks an empty slot. Slots are in
            changepoint-time order (the order of the stratified pass).
        M: survivors per row.
        generator: the source of the one uniform draw per row (drawn for every row).
        rows: optional bool ``[B]``; rows where it is false (and rows with at most ``M`` particles)
            keep every particle.
    """
    alive = torch.isfinite(log_w)
    if log_w.shape[1] <= M:
        return alive
    resample = alive.sum(-1) > M
    if rows is not None:
        resample &= rows
    log_alpha, _ = sor_threshold(log_w, M)  # junk on rows not resampled, which keep all
    sure = alive & (log_w >= log_alpha[:, None])
    resid = torch.where(sure | ~alive, 0.0, torch.exp(log_w - log_alpha[:, None]))  # w / alpha < 1
    c = torch.cumsum(resid, -1)
    total = (M - sure.sum(-1)).to(log_w.dtype)  # what the stratified pass must keep
    c = torch.minimum(c / c[:, -1:].clamp_min(1e-300) * total[:, None], total[:, None])
    c[:, -1] = total
    u = 1.0 - torch.rand(log_w.shape[0], dtype=log_w.dtype, device=log_w.device, generator=generator)  # (0, 1]
    n_le = torch.floor(c - u[:, None] + 1.0).clamp_min(0.0)  # points u, u+1, ... at or below c
    picked = torch.diff(n_le, dim=-1, prepend=torch.zeros_like(n_le[:, :1])) > 0
    keep = sure | (picked & alive)
    return torch.where(resample[:, None], keep, alive)
