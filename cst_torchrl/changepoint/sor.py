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

__all__ = ["counter_uniform", "sor_threshold", "stratified_optimal_resample"]

_MASK64 = (1 << 64) - 1


def _i64(c: int) -> int:
    """An unsigned 64-bit constant as the int64 with the same bits."""
    return c - (1 << 64) if c >= 1 << 63 else c


def _srl(x: Tensor, k: int) -> Tensor:
    """Logical right shift of int64 bits (torch's ``>>`` is arithmetic)."""
    return (x >> k) & ((1 << (64 - k)) - 1)


def counter_uniform(seed: Tensor, counter: Tensor) -> Tensor:
    """Uniforms in ``(0, 1]``, one per element: splitmix64 of ``(seed, counter)`` (int64 tensors).

    A counter-based stream: a trajectory's draws depend on its own seed and on how many draws it
    has made, never on which other trajectories share the batch.
    """
    z = seed * _i64(0xD1B54A32D192ED03) + counter * _i64(0x9E3779B97F4A7C15)
    z = (z ^ _srl(z, 30)) * _i64(0xBF58476D1CE4E5B9)
    z = (z ^ _srl(z, 27)) * _i64(0x94D049BB133111EB)
    z = z ^ _srl(z, 31)
    return 1.0 - _srl(z, 11).to(torch.float64) / float(1 << 53)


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


def stratified_optimal_resample(log_w: Tensor, M: int, u: Tensor, rows: Tensor | None = None) -> Tensor:
    """Which particles survive, as a bool mask ``[B, K]``.

    Args:
        log_w: ``[B, K]`` unnormalised log-weights; ``-inf`` marks an empty slot. Slots are in
            changepoint-time order (the order of the stratified pass).
        M: survivors per row.
        u: ``[B]`` one uniform in ``(0, 1]`` per row (the stratified pass's offset).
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
    u = u.to(log_w.dtype)
    n_le = torch.floor(c - u[:, None] + 1.0).clamp_min(0.0)  # points u, u+1, ... at or below c
    picked = torch.diff(n_le, dim=-1, prepend=torch.zeros_like(n_le[:, :1])) > 0
    keep = sure | (picked & alive)
    return torch.where(resample[:, None], keep, alive)
