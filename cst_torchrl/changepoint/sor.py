"""Stratified Optimal Resampling (Fearnhead & Liu 2007), batched over trajectories.

Given normalised weights ``w_1..w_K`` and a target ``M``: find ``alpha`` with
``sum_i min(1, w_i / alpha) = M``; keep every particle with ``w >= alpha``; stratified-resample the
others in their slot (changepoint-time) order with inclusion probability ``w_i / alpha``. Exactly
``M`` particles survive.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["sor_threshold", "stratified_optimal_resample"]


def sor_threshold(w: Tensor, M: int) -> tuple[Tensor, Tensor]:
    """``alpha [B]`` and the number ``L [B]`` of particles with ``w >= alpha``.

    ``w [B, K]``: non-negative weights summing to 1 per row, with more than ``M`` positive.
    """
    s, _ = torch.sort(w, dim=-1, descending=True)
    k = torch.arange(M, device=w.device)
    # tail[k] = sum of the weights after the k largest
    tail = (s.sum(-1, keepdim=True) - torch.cumsum(s, -1) + s)[:, :M]
    alpha = tail / (M - k).to(w.dtype)
    prev = torch.cat([torch.full_like(s[:, :1], float("inf")), s[:, : M - 1]], dim=-1)
    ok = (prev >= alpha) & (alpha > s[:, :M])
    first = torch.argmax(ok.to(torch.int8), dim=-1)  # first k that satisfies the condition
    return alpha.gather(1, first[:, None]).squeeze(1), first


def stratified_optimal_resample(
    log_w: Tensor, M: int, generator: torch.Generator | None = None, rows: Tensor | None = None
) -> Tensor:
    """Which particles survive, as a bool mask ``[B, K]``.

    Args:
        log_w: ``[B, K]`` unnormalised log-weights; ``-inf`` marks an empty slot. Slots are in
            changepoint-time order (the order of the stratified pass).
        M: survivors per row.
        generator: the source of the one uniform draw per row.
        rows: optional bool ``[B]``; rows where it is false (and rows with at most ``M`` particles)
            keep every particle.
    """
    alive = torch.isfinite(log_w)
    if log_w.shape[1] <= M:
        return alive
    resample = alive.sum(-1) > M
    if rows is not None:
        resample &= rows
    w = torch.softmax(torch.where(alive, log_w, -torch.inf), dim=-1).nan_to_num(0.0)
    alpha, L = sor_threshold(w, M)
    sure = alive & (w >= alpha[:, None])
    resid = torch.where(sure | ~alive, 0.0, w / alpha[:, None])
    c = torch.cumsum(resid, -1)
    total = (M - sure.sum(-1)).to(w.dtype)  # what the stratified pass must keep
    c = torch.minimum(c / c[:, -1:].clamp_min(1e-300) * total[:, None], total[:, None])
    c[:, -1] = total
    u = 1.0 - torch.rand(w.shape[0], dtype=w.dtype, device=w.device, generator=generator)  # (0, 1]
    n_le = torch.floor(c - u[:, None] + 1.0).clamp_min(0.0)  # points u, u+1, ... at or below c
    picked = torch.diff(n_le, dim=-1, prepend=torch.zeros_like(n_le[:, :1])) > 0
    keep = sure | (picked & alive)
    return torch.where(resample[:, None], keep, alive)
