"""The online MAP recursion, advanced a block of ``W`` steps at a time, exactly.

Between two resamplings the particle set only grows: the particles alive at the block's start
(``old``) and the ``|Q|`` created after each of its steps (``new``). Their evidences over the block
depend on the data alone, not on the MAP values, so they are computed for all ``W`` steps at once
by the Woodbury identity (a particle's ``P`` after ``k`` more rows is ``P0 + Phi_k^T Phi_k``):

* ``log|P_k| = log|P0| + log|I + G_k|`` with ``G = Phi P0^-1 Phi^T``; the leading minors of one
  Cholesky factor ``L`` of ``I + G`` give every ``k``.
* ``b_k^T P_k^-1 b_k = b_k^T P0^-1 b_k - ||L_k^-1 Phi_k P0^-1 b_k||^2``, with ``b_k`` written in
  the span of ``b0``, ``z0`` and the block's rows (return target, Figure 9 unrolled).

A particle carries ``P = A + I / s2`` itself (not its inverse) and each block starts from a fresh
Cholesky factor of it, so rounding never accumulates across blocks: the evidences match a fresh
per-step Cholesky to about 1e-12 relative.

Only the MAP values themselves are sequential: a scan of ``W`` cheap steps (a max over particles).
The block ends where the step-by-step algorithm would resample (the count reaches ``N``) or a motor
switch forces a changepoint, so the result is the step-by-step algorithm's, draw for draw.
The MAP path is kept as one back-pointer ``(j*, q*)`` per time step (``[B, T]``, 8 bytes a step),
shared by all particles; a particle's own storage does not grow with ``T``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from cst_torchrl.changepoint.sor import counter_uniform, stratified_optimal_resample
from cst_torchrl.regression import guarded_cholesky

__all__ = ["BlockRecursion", "Recursion"]

# columns of the per-particle float state: logMAP_j, S, c, e
_PREV, _S, _C, _E = range(4)


def _take(x: Tensor, idx: Tensor) -> Tensor:
    """``x [nb, P, ...]`` at ``idx [nb, K]`` along dim 1 -> ``[nb, K, ...]``."""
    rows = torch.arange(idx.shape[0], device=x.device)[:, None]
    return x[rows, idx]


@dataclass
class Recursion:
    """The inputs of one run of the recursion over ``B`` trajectories (sorted longest first,
    zero-padded), as both of its implementations take them (:class:`BlockRecursion`, torch;
    :class:`~cst_torchrl.changepoint.compiled.CompiledRecursion`, the kernel).

    Args:
        feats: callable ``[nb, W, D] -> [nb, W, Q, m]`` (every model's features, zero-padded).
        obs, y: ``[B, T, D]``, ``[B, T]`` (rewards, or targets with ``gamma = 0``).
        lengths: host list of the ``B`` lengths, non-increasing.
        allowed: ``[B, T, Q]`` bool, models a particle starting at a data index may take.
        switch: ``[B, T]`` bool, a motor switch forces a changepoint at time ``t`` (before data ``t``).
        log_bias: ``[B, T]`` alignment log-pdf at each data index, or ``None``.
        logpi: ``[Q]`` log model priors. Others as in :class:`ChangepointDetector`.
    """

    feats: object
    obs: Tensor
    y: Tensor
    lengths: list
    allowed: Tensor
    switch: Tensor
    log_bias: Tensor | None
    logpi: Tensor
    gamma: float
    expected_length: float
    num_kept: int
    max_particles: int
    weight_var: float
    u: float
    v: float


@dataclass
class BlockRecursion(Recursion):
    """The recursion in torch, ``max_block`` steps of all particles at a time."""

    max_block: int = 24

    def run(self, seeds: Tensor) -> tuple[Tensor, list[float]]:
        """``seeds [B]`` (int64) start each trajectory's own stream of resampling draws.

        Returns the back-pointer table ``[B, T + 1, 2]`` (``(j*, q*)`` of the MAP at each time) and
        each trajectory's final log-probability."""
        obs, dev, dt = self.obs, self.obs.device, self.obs.dtype
        B, T = obs.shape[:2]
        Q = self.allowed.shape[-1]
        N, M = self.max_particles, self.num_kept
        K = N + Q - 1
        self._setup(T, dt, dev)
        self._fc_lo = -1  # first step of the feature cache (none yet)
        m = self.m
        self.bp = torch.zeros(B, T + 1, 2, dtype=torch.int32, device=dev)
        # particle slots (compact: the live ones of a row are its first `count`)
        self.fs = torch.zeros(B, K, 4, dtype=dt, device=dev)
        self.jq = torch.zeros(B, K, 2, dtype=torch.long, device=dev)
        self.P = self.prior_P.expand(B, K, m, m).clone()  # A + I / s2 of each particle's segment
        self.bz = torch.zeros(B, K, 2, m, dtype=dt, device=dev)
        self.alive = torch.zeros(B, K, dtype=torch.bool, device=dev)
        final = [0.0] * B
        n_allowed = self.allowed.sum(-1)  # [B, T]
        draws = torch.zeros(B, dtype=torch.long, device=dev)  # resamplings so far, per trajectory
        nb = B
        self._add(0, torch.zeros(B, dtype=dt, device=dev), nb)
        t0 = 0
        while nb > 0:
            W = self._block_length(t0, n_allowed, nb)
            l_end, best = self._block(t0, W, nb)
            ending = nb
            while ending > 0 and self.lengths[ending - 1] <= t0 + W:
                ending -= 1
            for row in range(ending, nb):
                final[row] = float(best[row, self.lengths[row] - t0 - 1])
            nb = ending
            if nb == 0:
                break
            t = t0 + W
            keep = torch.isfinite(l_end[:nb]) & ~self.switch[:nb, t, None]
            need = keep.sum(-1) >= N
            if bool(need.any()):
                u = counter_uniform(seeds[:nb], draws[:nb])
                keep &= stratified_optimal_resample(torch.where(keep, l_end[:nb], -torch.inf), M, u, need)
                draws[:nb] += need
            self._materialise(keep, nb)
            map_t = best[:nb, W - 1] + self.logp
            if self.log_bias is not None:
                map_t = map_t + self.log_bias[:nb, t - 1]
            self._add(t, map_t, nb)
            t0 = t
        return self.bp, final

    # ------------------------------------------------------------------ pieces
    def _setup(self, T: int, dt, dev) -> None:
        v, u, s2 = self.v, self.u, self.weight_var
        self.m = self.feats(self.obs[:1, :1]).shape[-1]
        self.logp = -math.log(self.expected_length)
        log1mp = math.log1p(-1.0 / self.expected_length)
        # eq. 3 + eq. 1 terms that depend on n only, and the constant ones
        n = torch.arange(T + 1, dtype=dt, device=dev)
        self.n_table = torch.lgamma(0.5 * (n + v)) - 0.5 * n * math.log(math.pi) + (n - 1) * log1mp
        self.const = -0.5 * self.m * math.log(s2) + 0.5 * v * math.log(u) - math.lgamma(0.5 * v)
        self.prior_P = torch.eye(self.m, dtype=dt, device=dev) / s2
        Wm = self.max_block
        i = torch.arange(Wm, device=dev)
        lag = (i[None, :] - i[:, None]).to(dt)  # [i, s] = s - i
        self.tri = lag >= 0  # [i, s]: s >= i
        self.gpow_lag = torch.where(self.tri, self.gamma ** lag.clamp_min(0), 0.0)  # gamma^(s-i)
        self.gpow = self.gamma ** torch.arange(2 * Wm + 2, dtype=dt, device=dev)

    def _features(self, t0: int, W: int, nb: int, chunk: int = 4096) -> Tensor:
        """Features of steps ``t0..t0+W-1``, ``[nb, Q, W, m]``, computed ``chunk`` steps at a time."""
        lo = self._fc_lo
        if lo < 0 or t0 + W > lo + self._fc.shape[2] or self._fc.shape[0] < nb:
            self._fc_lo = lo = t0
            self._fc = self.feats(self.obs[:nb, t0 : t0 + max(chunk, W)]).permute(0, 2, 1, 3)
        return self._fc[:nb, :, t0 - lo : t0 - lo + W]

    def _block_length(self, t0: int, n_allowed: Tensor, nb: int) -> int:
        """Steps until the first row must resample or switch motor (at most ``max_block``)."""
        W = min(self.max_block, self.lengths[0] - t0)
        # particle count at the check of time t0+1+k: count0 + new particles created at t0+1..t0+k
        created = torch.cumsum(n_allowed[:nb, t0 + 1 : t0 + W], -1)
        count = self.alive[:nb].sum(-1, keepdim=True) + torch.nn.functional.pad(created, (1, 0))
        stop = (count >= self.max_particles) | self.switch[:nb, t0 + 1 : t0 + W + 1]
        stop &= (torch.arange(t0 + 1, t0 + W + 1, device=stop.device) < torch.tensor(self.lengths[:nb], device=stop.device)[:, None])
        first = torch.where(stop.any(-1), stop.to(torch.int8).argmax(-1) + 1, W)
        return max(1, int(first.min()))

    def _block(self, t0: int, W: int, nb: int) -> tuple[Tensor, Tensor]:
        """Evidences of every block particle at every step, then the MAP scan. Leaves the block's
        intermediates for :meth:`_materialise`; returns ``l`` at the block's last step ``[nb, P]``
        and ``logMAP`` (before ``+ log p``) per step ``[nb, W]``."""
        dt, dev = self.obs.dtype, self.obs.device
        Q, m, g = self.allowed.shape[-1], self.m, self.gamma
        K = self.fs.shape[1]
        phi = self._features(t0, W, nb)  # [nb, Q, W, m]
        r = self.y[:nb, t0 : t0 + W]  # [nb, W]
        # block particles: the K slots, then Q new ones after each of the steps t0+1..t0+W-1,
        # which see the block's rows from their first one r0 on (rows before it are zero)
        Pn = Q * (W - 1)
        q_new = torch.arange(Q, device=dev).repeat(W - 1)
        r0 = torch.cat([torch.zeros(K, dtype=torch.long, device=dev), torch.arange(1, W, device=dev).repeat_interleave(Q)])
        jq = torch.cat([self.jq[:nb], torch.stack([t0 + r0[K:], q_new], -1).expand(nb, Pn, 2)], 1)  # [nb, P, 2]
        in_seg = torch.arange(W, device=dev)[None, :] >= r0[:, None]  # [P, W]
        Phi = _take(phi, jq[..., 1]) * in_seg[None, :, :, None]  # [nb, P, W, m]
        bz0 = torch.cat([self.bz[:nb], self.bz.new_zeros(nb, Pn, 2, m)], 1)  # b0, z0
        fs0 = torch.cat([self.fs[:nb], self.fs.new_zeros(nb, Pn, 4)], 1)
        # a fresh factor of each P0 (no error carried over blocks), then Woodbury over the block
        # a fresh factor of each old P0 (no error carried over blocks); new ones have P0 = I / s2
        L0 = guarded_cholesky(self.P[:nb], 1.0 / self.weight_var)
        rhs = torch.cat([Phi.transpose(-1, -2), bz0.transpose(-1, -2)], -1)  # [Phi^T | b0 | z0]
        Hc = torch.cat([torch.linalg.solve_triangular(L0, rhs[:, :K], upper=False),
                        math.sqrt(self.weight_var) * rhs[:, K:]], 1)  # L0^-1 [Phi^T | b0 | z0]
        logdet0 = torch.cat([2.0 * torch.log(torch.diagonal(L0, dim1=-2, dim2=-1)).sum(-1),
                             torch.full((nb, Pn), -m * math.log(self.weight_var), dtype=dt, device=dev)], 1)
        # Gram of [Phi^T | b0 | z0] under P0^-1: G = Phi P0^-1 Phi^T in its leading W x W block
        Mg = Hc.transpose(-1, -2) @ Hc  # [nb, P, W+2, W+2]
        L = guarded_cholesky(Mg[..., :W, :W] + torch.eye(W, dtype=dt, device=dev), 1.0)
        logdet = logdet0[..., None] + 2.0 * torch.cumsum(torch.log(torch.diagonal(L, dim1=-2, dim2=-1)), -1)
        # the return target over the block: w[k, i] = return at row i after rows 0..k (i <= k), and
        # b_k = b0 + beta_k z0 + Phi^T w_k = [Phi^T | b0 | z0] omega_k with omega_k = [w_k, 1, beta_k]
        E = self.gpow_lag[:W, :W] * r[:, None, :]  # [nb, i, s] = gamma^(s-i) r_s
        w = torch.cumsum(E, -1).transpose(-1, -2) * self.tri[:W, :W].T  # [nb, k, i]
        beta = torch.cumsum(r * self.gpow[1 : W + 1], -1)  # sum_{s<=k} r_s gamma^(s+1)
        rho = torch.cumsum(r * self.gpow[:W], -1)  # sum_{s<=k} r_s gamma^s
        omega = torch.cat([w, torch.ones_like(beta)[..., None], beta[..., None]], -1)  # [nb, k, W+2]
        # b_k^T P_k^-1 b_k = omega^T Mg omega - ||L_k^-1 (Phi P0^-1 b_k)_{<=k}||^2  (Woodbury)
        OM = omega[:, None] @ Mg  # [nb, P, k, W+2]; its first W columns are Phi P0^-1 b_k
        X = torch.linalg.solve_triangular(L.transpose(-1, -2), OM[..., :W], upper=True, left=False)  # [nb, P, k, i]
        quad = (OM * omega[:, None]).sum(-1) - (X * X * self.tri[:W, :W].T).sum(-1)  # [nb, P, k]
        # sum of squared returns: earlier rows' returns shift by gamma^(t0-i) rho_k, block rows are w
        w2 = torch.flip(torch.cumsum(torch.flip(w * w, [-1]), -1), [-1])  # [nb, k, r0]: sum_{i>=r0} w[k,i]^2
        S = (fs0[..., _S, None] + 2 * g * rho[:, None] * fs0[..., _E, None]
             + (g * rho[:, None]) ** 2 * fs0[..., _C, None] + w2[:, :, r0].transpose(1, 2))  # [nb, P, k]
        n = (t0 + 1 + torch.arange(W, device=dev))[None, None] - jq[..., 0, None]  # [nb, P, k]
        base = (self.n_table[n.clamp_min(0)] - 0.5 * logdet
                - 0.5 * (n + self.v) * torch.log((S - quad).clamp_min(0.0) + self.u)
                + (self.const + self.logpi[jq[..., 1]])[..., None])
        valid = torch.cat([self.alive[:nb], self.allowed[:nb, t0 + r0[K:], q_new]], 1)[..., None] & in_seg
        base = torch.where(valid, base, -torch.inf)
        # the MAP scan: a new particle's logMAP_j is the MAP of its creation time
        prev = torch.where(torch.arange(K + Pn, device=dev) < K, fs0[..., _PREV], -torch.inf)
        step_base = base.permute(2, 0, 1).contiguous()  # [k, nb, P]
        start = self.logp if self.log_bias is None else self.logp + self.log_bias[:nb, t0 : t0 + W].T[..., None]
        out = []
        for k in range(W):
            out.append((step_base[k] + prev).max(-1))
            if k < W - 1:  # the particles created after this step start from logMAP_t + log p (+ bias)
                prev[:, K + k * Q : K + (k + 1) * Q] = out[-1][0][:, None] + (start if isinstance(start, float) else start[k])
        best = torch.stack([o[0] for o in out], 1)  # [nb, W]
        arg = torch.stack([o[1] for o in out], 1)
        self.bp[:nb, t0 + 1 : t0 + W + 1] = _take(jq, arg).to(torch.int32)
        self._blk = dict(Phi=Phi, bz0=bz0, fs0=fs0, prev=prev, S=S[..., -1], jq=jq,
                         w=w[:, -1], beta=beta[:, -1], rho=rho[:, -1], in_seg=in_seg, W=W)
        return base[..., -1] + prev, best

    def _materialise(self, keep: Tensor, nb: int) -> None:
        """Write the state, at the block's end, of the ``keep [nb, P]`` particles into the slots."""
        W, K = self._blk["W"], self.fs.shape[1]
        bk = {k: v[:nb] if isinstance(v, Tensor) and k != "in_seg" else v for k, v in self._blk.items()}
        count = keep.sum(-1)
        idx = torch.argsort((~keep).to(torch.int8), dim=1, stable=True)[:, :K]  # survivors first
        Phi = _take(bk["Phi"], idx)  # [nb, K, W, m]
        P0 = torch.cat([self.P[:nb], self.prior_P.expand(nb, bk["Phi"].shape[1] - K, *self.prior_P.shape)], 1)
        self.P[:nb] = _take(P0, idx) + Phi.transpose(-1, -2) @ Phi
        b0, z0 = _take(bk["bz0"], idx).unbind(2)
        w_end = bk["w"]  # [nb, i]: the returns at the block's rows after its last row
        b = b0 + bk["beta"][:, None, None] * z0 + (w_end[:, None, :, None] * Phi).sum(-2)
        z = self.gpow[W] * z0 + (self.gpow_lag[:W, W - 1][None, None, :, None] * Phi).sum(-2)
        self.bz[:nb] = torch.stack([b, z], 2)
        fs0 = _take(bk["fs0"], idx)
        c0, e0 = fs0[..., _C], fs0[..., _E]
        in_seg = bk["in_seg"][idx].to(c0.dtype)  # [nb, K, W]
        lag_end = self.gpow_lag[:W, W - 1]  # gamma^(W-1-i)
        c = self.gpow[2 * W] * c0 + (in_seg * lag_end**2).sum(-1)
        e = self.gpow[W] * e0 + bk["rho"][:, None] * self.gpow[W + 1] * c0 + (in_seg * lag_end * w_end[:, None]).sum(-1)
        self.fs[:nb] = torch.stack([_take(bk["prev"], idx), _take(bk["S"], idx), c, e], -1)
        self.jq[:nb] = _take(bk["jq"], idx)
        self.alive[:nb] = torch.arange(K, device=idx.device)[None] < count[:, None]

    def _add(self, t: int, map_t: Tensor, nb: int) -> None:
        """New particles with start ``t`` and ``logMAP_t = map_t [nb]``, one per allowed model."""
        Q = self.allowed.shape[-1]
        K = self.fs.shape[1]
        count = self.alive[:nb].sum(-1)
        allowed = self.allowed[:nb, t]
        rank = torch.cumsum(allowed.long(), -1) - 1
        pos = torch.where(allowed, count[:, None] + rank, K)  # [nb, Q]; K: dropped
        rows = torch.arange(nb, device=pos.device)[:, None].expand(nb, Q)
        ok = allowed
        r_, p_ = rows[ok], pos[ok]
        self.jq[r_, p_] = torch.stack([torch.full_like(p_, t), torch.arange(Q, device=pos.device).expand(nb, Q)[ok]], -1)
        fs = torch.zeros(len(p_), 4, dtype=self.fs.dtype, device=pos.device)
        fs[:, _PREV] = map_t[r_]
        self.fs[r_, p_] = fs
        self.P[r_, p_] = self.prior_P
        self.bz[r_, p_] = 0.0
        self.alive[r_, p_] = True
