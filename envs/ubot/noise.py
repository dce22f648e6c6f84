"""Counter-based random numbers: the same robot draws the same numbers whatever the batch size.

Every draw is a pure function of (robot key, episode, step, slot), hashed with splitmix64 in int64
torch ops. The robot keys come from the env's torch.Generator (see ``UBotEnv.set_seed``), so all
randomness still flows from it, and robot 0 of a batched env sees exactly what an unbatched env
with the same seed sees.
"""
from __future__ import annotations

import torch

__all__ = ["mix", "uniform", "normal"]


def _signed(c: int) -> int:
    return c - (1 << 64) if c >= 1 << 63 else c


_GOLDEN = _signed(0x9E3779B97F4A7C15)
_C1 = _signed(0xBF58476D1CE4E5B9)
_C2 = _signed(0x94D049BB133111EB)


def _shr(x: torch.Tensor, k: int) -> torch.Tensor:
    """Logical right shift of int64."""
    return (x >> k) & ((1 << (64 - k)) - 1)


def mix(x: torch.Tensor) -> torch.Tensor:
    """splitmix64 finaliser on int64 tensors (wrapping arithmetic)."""
    x = x + _GOLDEN
    x = (x ^ _shr(x, 30)) * _C1
    x = (x ^ _shr(x, 27)) * _C2
    return x ^ _shr(x, 31)


def _bits(key: torch.Tensor, episode: torch.Tensor, step: torch.Tensor, n: int) -> torch.Tensor:
    """n hashed int64 words per robot: key, episode, step [B] int64 -> [B, n]."""
    base = mix(mix(key ^ mix(episode)) + step)
    slots = torch.arange(n, device=key.device, dtype=torch.int64)
    return mix(base.unsqueeze(-1) * 1024 + slots)


def uniform(key: torch.Tensor, episode: torch.Tensor, step: torch.Tensor, n: int, stream: int = 0) -> torch.Tensor:
    """Uniform numbers in [0, 1), [B, n] float32; ``stream`` separates independent uses."""
    b = _bits(key ^ mix(torch.full_like(key, stream)), episode, step, n)
    return (_shr(b, 11).to(torch.float64) * 2.0**-53).to(torch.float32)


def normal(key: torch.Tensor, episode: torch.Tensor, step: torch.Tensor, n: int, stream: int = 0) -> torch.Tensor:
    """Standard normal numbers [B, n] float32 (Box-Muller over 2n uniforms)."""
    u = uniform(key, episode, step, 2 * n, stream).to(torch.float64)
    u1, u2 = 1.0 - u[:, :n], u[:, n:]
    return (torch.sqrt(-2.0 * torch.log(u1)) * torch.cos(2 * torch.pi * u2)).to(torch.float32)
