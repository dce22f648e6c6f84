"""Online MAP changepoint detection (Fearnhead & Liu 2007; the paper's Figures 8 and 9), batched.

One call segments ``B`` trajectories of different lengths. Time is the only loop; each step is a
few tensor ops over ``[B, K]`` particle slots (``K = N + |Q| - 1``). A particle holds its segment
start ``j``, model ``q``, ``logMAP_j``, the evidence state of its statistics (``P^{-1}`` kept by
Sherman-Morrison rank-one updates, ``log|P|``, ``b``, the trace ``z``, and ``S``, ``c``, ``e``) and
its Viterbi path as a list of (start, model) pairs of the segments before ``j``: storage per
particle grows with its changepoints only, never with ``T``.

Conventions (ALGORITHM.md section 1): data index ``i = 0..T-1``; after step ``t`` (``t = i + 1``) a
particle with start ``j`` covers data ``j..t-1``; ``logMAP_0 = 0``. Several models of different
feature counts share the slots by zero-padding features to the largest ``m``: a zero feature adds
``log(1/s2)`` to ``log|P|`` which the ``-(m_max/2) log s2`` term cancels, so the evidence is exact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch
from torch import Tensor

from cst_torchrl.basis import FourierBasis, Model
from cst_torchrl.changepoint.alignment import AlignmentBias
from cst_torchrl.changepoint.sor import stratified_optimal_resample
from cst_torchrl.regression import EvidencePrior, SufficientStats
from cst_torchrl.skills.chain import Segment, SkillChain

__all__ = ["ChangepointDetector", "check_trajectories"]

# columns of the per-particle float state
_PREV, _LOGDET, _S, _C, _E = range(5)
# columns of the per-particle integer state
_J, _Q, _PLEN = range(3)


def check_trajectories(observation: Tensor, reward: Tensor, lengths: Tensor) -> None:
    """Raise ``ValueError`` naming the problem for malformed input (shapes, NaN/inf, empty)."""
    if observation.ndim != 3:
        raise ValueError(f"observation must be [B, T, D] or [T, D], got shape {tuple(observation.shape)}")
    if reward.shape != observation.shape[:2]:
        raise ValueError(
            f"reward/target must be [B, T] matching observation {tuple(observation.shape[:2])}, "
            f"got {tuple(reward.shape)}"
        )
    if lengths.shape != observation.shape[:1]:
        raise ValueError(f"lengths must be [B], got {tuple(lengths.shape)}")
    if (lengths < 1).any():
        raise ValueError(f"empty trajectory (length 0) at index {int(torch.nonzero(lengths < 1)[0])}")
    if (lengths > observation.shape[1]).any():
        raise ValueError("a length exceeds the padded time dimension")
    valid = torch.arange(observation.shape[1], device=lengths.device) < lengths[:, None]
    for name, x in (("observation", observation), ("reward", reward)):
        bad = ~torch.isfinite(x)
        if bad.ndim == 3:
            bad = bad.any(-1)
        bad &= valid
        if bad.any():
            b, t = (int(v) for v in torch.nonzero(bad)[0])
            raise ValueError(f"{name} has a NaN or infinite value (trajectory {b}, step {t})")


@dataclass
class ChangepointDetector:
    """Online MAP changepoint detector over a set of models.

    Args:
        models: candidate models (abstraction + basis + prior); the priors are normalised.
        expected_length: ``k``, mean of the geometric segment-length prior (``p = 1/k``).
        num_kept: ``M``, particles kept by a resampling.
        max_particles: ``N``, the count that triggers a resampling (``N > M``).
        gamma: discount of the return target; ``segment(..., target=y)`` uses ``y`` directly.
        prior: conjugate prior of the segment regression (:class:`EvidencePrior`).
        merge_order: if set, every result segment also carries the sufficient statistics of an
            order-``merge_order`` Fourier basis over its model's abstraction (for merging).
        dtype: float dtype of the computation (float64 keeps the rank-one updates exact).
        feature_chunk: steps whose features are computed at once (bounds memory for long streams).
    """

    models: Sequence[Model]
    expected_length: float = 100.0
    num_kept: int = 30
    max_particles: int = 50
    gamma: float = 1.0
    prior: EvidencePrior = EvidencePrior()
    merge_order: int | None = None
    dtype: torch.dtype = torch.float64
    feature_chunk: int = 4096

    def __post_init__(self) -> None:
        self.models = list(self.models)
        if not self.models:
            raise ValueError("ChangepointDetector needs at least one model")
        if not 1 <= self.num_kept < self.max_particles:
            raise ValueError(f"need 1 <= M < N, got M={self.num_kept}, N={self.max_particles}")
        if not self.expected_length > 1:
            raise ValueError("expected_length must exceed 1")
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError("gamma must be in [0, 1]")

    # ------------------------------------------------------------------ public API
    def segment(
        self,
        observation: Tensor,
        reward: Tensor | None = None,
        *,
        target: Tensor | None = None,
        lengths: Tensor | None = None,
        motor: Tensor | None = None,
        alignment: AlignmentBias | Sequence[AlignmentBias | None] | None = None,
        generator: torch.Generator | None = None,
    ) -> SkillChain | list[SkillChain]:
        """Segment trajectories into skill chains.

        Args:
            observation: ``[T, D]`` or ``[B, T, D]`` (padded past each length).
            reward: ``[T]`` / ``[B, T]`` rewards; the target is the return (discount ``gamma``).
            target: instead of ``reward``, a direct regression target ``y`` per step.
            lengths: ``[B]`` valid steps per trajectory (default: all ``T``).
            motor: ``[T]`` / ``[B, T]`` integer motor abstraction per step: particles are created
                only for models whose ``abstraction.motor`` matches (or is ``None``), and a switch
                of motor abstraction forces a changepoint.
            alignment: a bias for all trajectories, or one (or ``None``) per trajectory.
            generator: the source of every random draw (resampling).

        Returns:
            A :class:`SkillChain`, or a list of them for batched input.
        """
        if (reward is None) == (target is None):
            raise ValueError("give exactly one of reward (return target) or target (direct)")
        y = reward if target is None else target
        gamma = self.gamma if target is None else 0.0
        single = observation.ndim == 2
        obs = (observation[None] if single else observation).to(self.dtype)
        y = (y[None] if single else y).to(self.dtype)
        B, T = obs.shape[:2]
        if lengths is None:
            lengths = torch.full((B,), T, dtype=torch.long, device=obs.device)
        lengths = torch.as_tensor(lengths, dtype=torch.long, device=obs.device)
        check_trajectories(obs, y, lengths)
        if motor is not None:
            motor = torch.as_tensor(motor, device=obs.device).long()
            motor = motor[None] if single else motor
            if motor.shape != (B, T):
                raise ValueError(f"motor must be [B, T] = {(B, T)}, got {tuple(motor.shape)}")
        log_bias = self._log_bias(obs, alignment)
        path, log_prob = self._run(obs, y, lengths, motor, log_bias, gamma, generator)
        chains = [
            self._chain(obs[b, : lengths[b]], y[b, : lengths[b]], path[b], float(log_prob[b]), gamma)
            for b in range(B)
        ]
        return chains[0] if single else chains

    # ------------------------------------------------------------------ internals
    @property
    def num_features(self) -> int:
        return max(m.num_features for m in self.models)

    def features(self, obs: Tensor) -> Tensor:
        """``[..., D]`` -> ``[..., Q, m_max]``, every model's features zero-padded to ``m_max``."""
        m = self.num_features
        out = [torch.nn.functional.pad(q.features(obs), (0, m - q.num_features)) for q in self.models]
        return torch.stack(out, dim=-2)

    def _log_bias(self, obs: Tensor, alignment) -> Tensor | None:
        if alignment is None:
            return None
        B = obs.shape[0]
        if isinstance(alignment, AlignmentBias):
            alignment = [alignment] * B
        if len(alignment) != B:
            raise ValueError(f"need one alignment bias per trajectory ({B}), got {len(alignment)}")
        zero = torch.zeros(obs.shape[1], dtype=obs.dtype, device=obs.device)
        return torch.stack([zero if a is None else a.log_pdf(obs[b]) for b, a in enumerate(alignment)])

    def _allowed(self, motor_t: Tensor | None, B: int, device) -> Tensor:
        """``[B, Q]`` bool: models a new particle may take given the motor abstraction."""
        Q = len(self.models)
        if motor_t is None:
            return torch.ones(B, Q, dtype=torch.bool, device=device)
        mm = torch.tensor([-1 if q.abstraction.motor is None else q.abstraction.motor for q in self.models],
                          device=device)
        return (mm[None] == -1) | (mm[None] == motor_t[:, None])

    def _run(self, obs, y, lengths, motor, log_bias, gamma, generator):
        """The online recursion. Returns per trajectory the MAP path as ``[(start, model), ...]``
        and the log-probability of the segmentation."""
        dev, dt = obs.device, self.dtype
        B, T = obs.shape[:2]
        Q, m = len(self.models), self.num_features
        N, M = self.max_particles, self.num_kept
        K = N + Q - 1  # live slots: at most N - 1 survive a step unresampled, then up to Q are added
        s2, v, u = self.prior.weight_var, self.prior.v, self.prior.u
        log1mp, logp = math.log1p(-1.0 / self.expected_length), -math.log(self.expected_length)
        priors = torch.tensor([q.prior for q in self.models], dtype=dt, device=dev)
        logpi = torch.log(priors / priors.sum())
        # trajectories sorted by length, longest first: the active ones are always a prefix
        order = torch.argsort(lengths.cpu(), descending=True, stable=True).to(dev)
        obs, y, lengths = obs[order], y[order], lengths[order]
        motor = None if motor is None else motor[order]
        log_bias = None if log_bias is None else log_bias[order]
        len_host = lengths.tolist()
        # eq. 3 without its particle-dependent terms, and a table over n of the n-dependent ones
        # (lnGamma((n+v)/2), -(n/2) log pi, and log(1 - G(n - 1)) of eq. 1)
        const = -0.5 * m * math.log(s2) + 0.5 * v * math.log(u) - math.lgamma(0.5 * v)
        n_all = torch.arange(T + 1, dtype=dt, device=dev)
        n_table = torch.lgamma(0.5 * (n_all + v)) - 0.5 * n_all * math.log(math.pi) + (n_all - 1) * log1mp

        st = _Particles(B, K + 1, m, s2, dt, dev)  # slot K: scratch target of masked scatters
        final_path: list = [None] * B
        final_lp = [0.0] * B
        nb = B
        st.add(0, torch.zeros(B, dtype=dt, device=dev), None, self._allowed(_col(motor, 0), B, dev), K)
        for i in range(T):
            t = i + 1
            if i % self.feature_chunk == 0:
                feats = self.features(obs[:nb, i : i + self.feature_chunk])  # [nb, chunk, Q, m]
                rew = y[:nb, i : i + self.feature_chunk]
            fs, ist, Pinv, bz, alive = st.view(nb)
            # 1. statistics update with (x_i, r_i)  (Figure 9); P^-1 by Sherman-Morrison
            phi = _gather_phi(feats[:nb, i % self.feature_chunk], ist[..., _Q])  # [nb, K+1, m]
            r = rew[:nb, i % self.feature_chunk, None]
            uvec = torch.matmul(Pinv, phi.unsqueeze(-1)).squeeze(-1)
            denom = 1.0 + (phi * uvec).sum(-1)
            Pinv.sub_(uvec.unsqueeze(-1) * (uvec / denom.unsqueeze(-1)).unsqueeze(-2))
            fs[..., _LOGDET] += torch.log(denom)
            z, b = bz[:, :, 0], bz[:, :, 1]
            z.mul_(gamma).add_(phi)
            b.add_(z * r.unsqueeze(-1))
            c_new = gamma * gamma * fs[..., _C] + 1.0
            fs[..., _S] += r * (2.0 * gamma * fs[..., _E] + r * c_new)
            fs[..., _E] = gamma * fs[..., _E] + r * c_new
            fs[..., _C] = c_new
            # 2. eq. 1: l_t(j, q) for every particle
            quad = (b * torch.matmul(Pinv, b.unsqueeze(-1)).squeeze(-1)).sum(-1)
            n = t - ist[..., _J]
            log_l = (
                n_table[n] - 0.5 * fs[..., _LOGDET]
                - 0.5 * (n + v) * torch.log((fs[..., _S] - quad).clamp_min(0.0) + u)
                + (const + logpi[ist[..., _Q]] + fs[..., _PREV])
            )
            log_l = torch.where(alive, log_l, -torch.inf)
            # 3. logMAP_t and the particle achieving it (eq. 2; geometric prior: score = l + log p)
            best, best_slot = log_l.max(-1)
            ending = nb
            while ending > 0 and len_host[ending - 1] == t:
                ending -= 1
            for row in range(ending, nb):  # trajectories that end now: back-track the best particle
                final_path[row] = st.path_of(row, int(best_slot[row]))
                final_lp[row] = float(best[row])
            nb = ending
            if nb == 0:
                break
            log_l, best_slot = log_l[:nb], best_slot[:nb]
            # 4. the MAP path at t, read before any particle is dropped
            path_new = st.extended_path(best_slot, nb)
            # 5. forced changepoints (motor switch) end every segment; resample when N is reached
            keep = alive[:nb]
            motor_next = _col(motor, t, nb)
            if motor_next is not None:
                keep = keep & (motor_next == motor[:nb, i])[:, None]
            need = st.count[:nb] >= N
            if bool(need.any()):
                keep = keep & stratified_optimal_resample(torch.where(keep, log_l, -torch.inf), M, generator, need)
            if not torch.equal(keep, alive[:nb]):
                st.compact(keep, nb)
            # 6. new particles at t: logMAP_t (+ the alignment bias at x_t), path = the MAP path
            map_new = best[:nb] + logp
            if log_bias is not None:
                map_new = map_new + log_bias[:nb, i]
            st.add(t, map_new, path_new, self._allowed(motor_next, nb, dev), K)

        inv = torch.empty_like(order)
        inv[order] = torch.arange(B, device=dev)
        inv = inv.tolist()
        return [final_path[inv[b]] for b in range(B)], [final_lp[inv[b]] for b in range(B)]

    def _chain(self, obs: Tensor, y: Tensor, path: list, log_prob: float, gamma: float) -> SkillChain:
        """A :class:`SkillChain` from a back-tracked path, with each segment's statistics."""
        starts = [p for p, _ in path] + [obs.shape[0]]
        segments = []
        for (start, q), end in zip(path, starts[1:]):
            model = self.models[q]
            x, r = obs[start:end], y[start:end]
            stats = SufficientStats.from_rewards(model.features(x), r, gamma)
            merge = None
            if self.merge_order is not None:
                hi = model.with_basis(FourierBasis(model.abstraction.dim, self.merge_order))
                merge = SufficientStats.from_rewards(hi.features(x), r, gamma)
            segments.append(Segment(start, end - 1, q, model.name, float(stats.log_evidence(self.prior)),
                                    stats, merge))
        return SkillChain(segments, obs.shape[0], log_prob)


def _col(motor: Tensor | None, t: int, nb: int | None = None) -> Tensor | None:
    """Motor abstraction at data index ``t`` of the first ``nb`` trajectories (``None``-safe)."""
    if motor is None:
        return None
    return motor[:, t] if nb is None else motor[:nb, t]


def _gather_phi(phi_t: Tensor, q: Tensor) -> Tensor:
    """Each slot's features: ``phi_t [nb, Q, m]``, ``q [nb, K]`` -> ``[nb, K, m]``."""
    if phi_t.shape[1] == 1:
        return phi_t.expand(q.shape[0], q.shape[1], phi_t.shape[-1])
    return torch.take_along_dim(phi_t, q.unsqueeze(-1), dim=1)


class _Particles:
    """Slot storage of the particles of ``B`` trajectories, ``K`` slots each, kept compact: the
    live particles of a row are its first ``count`` slots, in changepoint-time order."""

    def __init__(self, B: int, K: int, m: int, s2: float, dt: torch.dtype, dev):
        self.fs = torch.zeros(B, K, 5, dtype=dt, device=dev)  # prev logMAP, log|P|, S, c, e
        self.ist = torch.zeros(B, K, 3, dtype=torch.long, device=dev)  # j, q, path length
        self.Pinv = torch.zeros(B, K, m, m, dtype=dt, device=dev)
        self.bz = torch.zeros(B, K, 2, m, dtype=dt, device=dev)  # trace z, b
        self.path = torch.zeros(B, K, 16, 2, dtype=torch.long, device=dev)  # (start, model) pairs
        self.alive = torch.zeros(B, K, dtype=torch.bool, device=dev)
        self.count = torch.zeros(B, dtype=torch.long, device=dev)
        self.prior_inv = torch.eye(m, dtype=dt, device=dev) * s2  # P^-1 of an empty segment
        self.prior_logdet = -m * math.log(s2)  # its log|P|

    def view(self, nb: int):
        return self.fs[:nb], self.ist[:nb], self.Pinv[:nb], self.bz[:nb], self.alive[:nb]

    def path_of(self, row: int, slot: int) -> list[tuple[int, int]]:
        """The MAP path ending with particle ``slot``'s own segment."""
        j, q, plen = self.ist[row, slot].tolist()
        return [tuple(p) for p in self.path[row, slot, :plen].tolist()] + [(j, q)]

    def extended_path(self, slot: Tensor, nb: int) -> tuple[Tensor, Tensor]:
        """Paths ``[nb, cap, 2]`` and lengths ``[nb]`` of particle ``slot`` plus its own segment."""
        rows = torch.arange(nb, device=slot.device)
        src = self.ist[rows, slot]
        plen = src[:, _PLEN] + 1
        if int(plen.max()) > self.path.shape[2]:  # grow the path capacity (doubling)
            self.path = torch.cat([self.path, torch.zeros_like(self.path)], 2)
        path = self.path[rows, slot].clone()
        path[rows, plen - 1] = src[:, :2]
        return path, plen

    def compact(self, keep: Tensor, nb: int) -> None:
        """Keep the ``keep [nb, K]`` particles of the first ``nb`` rows, moved to the front in order."""
        perm = torch.argsort((~keep).to(torch.int8), dim=1, stable=True)
        for name in ("fs", "ist", "Pinv", "bz", "path"):
            x = getattr(self, name)
            idx = perm.view(nb, -1, *([1] * (x.ndim - 2))).expand(nb, -1, *x.shape[2:])
            x[:nb] = torch.take_along_dim(x[:nb], idx, dim=1)
        self.count[:nb] = keep.sum(-1)
        self.alive[:nb] = torch.arange(keep.shape[1], device=keep.device) < self.count[:nb, None]

    def add(self, t: int, map_val: Tensor, path, allowed: Tensor, scratch: int) -> None:
        """New particles with start ``t``, ``logMAP_t = map_val [nb]`` for each allowed model."""
        nb, Q = allowed.shape
        rank = torch.cumsum(allowed.long(), -1) - 1
        idx = torch.where(allowed, self.count[:nb, None] + rank, scratch)  # [nb, Q]
        rows = torch.arange(nb, device=idx.device)[:, None]
        if path is None:
            plen = torch.zeros(nb, dtype=torch.long, device=idx.device)
        else:
            p, plen = path
            self.path[rows, idx] = p[:, None]
        q_idx = torch.arange(Q, device=idx.device).expand(nb, Q)
        self.ist[rows, idx] = torch.stack([torch.full_like(q_idx, t), q_idx, plen[:, None].expand(nb, Q)], -1)
        f_new = torch.zeros(nb, Q, 5, dtype=self.fs.dtype, device=idx.device)
        f_new[..., _PREV] = map_val[:, None]
        f_new[..., _LOGDET] = self.prior_logdet
        self.fs[rows, idx] = f_new
        self.Pinv[rows, idx] = self.prior_inv
        self.bz[rows, idx] = 0.0
        self.alive[rows, idx] = True
        self.alive[:, scratch] = False
        self.count[:nb] += allowed.sum(-1)
