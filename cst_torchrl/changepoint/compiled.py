"""The online MAP recursion through the compiled kernel (``ChangepointDetector(backend="numba")``).

:class:`CompiledRecursion` takes what :class:`~cst_torchrl.changepoint.blocks.BlockRecursion`
takes and returns what it returns: the same recursion step by step, the same resampling draws
(each trajectory's uniforms are :func:`~cst_torchrl.changepoint.sor.counter_uniform` of its seed
and its count of resamplings, made here in torch and handed to the kernel in that order). The
features are made by the model's torch code, a chunk of steps at a time, so memory stays bounded
for long trajectories.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from cst_torchrl.changepoint import _filter_kernel
from cst_torchrl.changepoint.blocks import Recursion
from cst_torchrl.changepoint.sor import counter_uniform

__all__ = ["CompiledRecursion"]


@dataclass
class CompiledRecursion(Recursion):
    """The recursion on the CPU in float64 (the inputs of :class:`~cst_torchrl.changepoint.blocks.Recursion`;
    ``chunk_rows`` bounds the trajectory-steps whose features are held at once)."""

    chunk_rows: int = 1 << 14

    def run(self, seeds: Tensor) -> tuple[Tensor, list[float]]:
        """``seeds [B]`` (int64): each trajectory's stream of resampling draws. Returns the
        back-pointers ``[B, T + 1, 2]`` (int32, ``(j*, q*)`` of the MAP at each time) and each
        trajectory's final log-probability."""
        B, T = self.obs.shape[:2]
        Q = self.allowed.shape[-1]
        m = self.feats(self.obs[:1, :1]).shape[-1]
        K = self.max_particles + Q - 1
        state = (np.zeros((B, m, m, K)), np.zeros((B, m, K)), np.zeros((B, m, K)), np.zeros((B, m, K)),
                 np.zeros((B, 5, K)), np.zeros((B, 2, K), dtype=np.int64))
        fp, tables = self._constants(T, m)
        allowed, switch = self.allowed.contiguous().numpy(), self.switch.contiguous().numpy()
        counts = np.array([_filter_kernel.add_particles(state, b, 0, 0, 0.0, allowed[b, 0], fp) for b in range(B)],
                          dtype=np.int64)
        draws = np.zeros(B, dtype=np.int64)
        bp = np.zeros((B, T + 1, 2), dtype=np.int32)
        final = np.zeros(B)
        log_bias = np.zeros((B, T)) if self.log_bias is None else self.log_bias.contiguous().numpy()
        rest = (self.y.contiguous().numpy(), np.asarray(self.lengths, dtype=np.int64), self._uniforms(seeds, T, Q),
                log_bias)
        ip = np.array([self.num_kept, self.max_particles], dtype=np.int64)
        step = max(1, self.chunk_rows // B)
        for lo in range(0, T, step):
            phi = np.ascontiguousarray(self.feats(self.obs[:, lo : lo + step]).numpy())  # [B, W, Q, m]
            _filter_kernel.advance(state, counts, draws, (phi, *rest), (allowed, switch), tables, fp, ip,
                                   lo, min(T, lo + step), bp, final)
        return torch.from_numpy(bp), final.tolist()

    def _constants(self, T: int, m: int) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
        """``fp = [gamma, log p, const, u, v, s2]`` and the tables ``(n_table [T + 1], logpi [Q])``,
        as the torch path builds them."""
        v, u, s2 = self.v, self.u, self.weight_var
        log1mp = math.log1p(-1.0 / self.expected_length)
        n = torch.arange(T + 1, dtype=torch.float64)
        n_table = torch.lgamma(0.5 * (n + v)) - 0.5 * n * math.log(math.pi) + (n - 1) * log1mp
        const = -0.5 * m * math.log(s2) + 0.5 * v * math.log(u) - math.lgamma(0.5 * v)
        fp = np.array([self.gamma, -math.log(self.expected_length), const, u, v, s2])
        return fp, (n_table.numpy(), self.logpi.double().numpy())

    def _uniforms(self, seeds: Tensor, T: int, Q: int) -> np.ndarray:
        """``[B, R]``: the ``R`` resampling draws each trajectory may make, in order. A resampling
        leaves ``M`` particles and at most ``Q`` are added a step, so the next comes at least
        ``ceil((N - M) / Q)`` steps later."""
        R = T // max(1, -(-(self.max_particles - self.num_kept) // Q)) + 2
        return counter_uniform(seeds[:, None], torch.arange(R)[None]).numpy()
