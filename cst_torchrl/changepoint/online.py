"""Online MAP changepoint detection (Fearnhead & Liu 2007; the paper's Figures 8 and 9), batched.

One call segments ``B`` trajectories of different lengths. The recursion (``blocks.py``) keeps
for each particle its segment start ``j``, model ``q``, ``logMAP_j`` and the sufficient statistics
of its segment as ``P^{-1}``, ``log|P|``, ``b``, the trace ``z``, ``S``, ``c``, ``e``; it advances
whole blocks of steps between resamplings at once, exactly. That is the torch path (the reference,
and the one for CUDA); on the CPU in float64 the compiled kernel (``compiled.py``) makes the same
recursion step by step (``backend=``, the same chains draw for draw).

Conventions (docs/algorithm.md, "Conventions"): data index ``i = 0..T-1``; after step ``t`` (``t = i + 1``) a
particle with start ``j`` covers data ``j..t-1``; ``logMAP_0 = 0``. Several models of different
feature counts share the slots by zero-padding features to the largest ``m``: a zero feature adds
``log(1/s2)`` to ``log|P|`` which the ``-(m_max/2) log s2`` term cancels, so the evidence is exact.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
from torch import Tensor

from cst_torchrl.basis import Abstraction, Model
from cst_torchrl._kernels import check_backend
from cst_torchrl.engine import EngineConfig, imap
from cst_torchrl.changepoint._backend import choose_backend
from cst_torchrl.changepoint.alignment import AlignmentBias
from cst_torchrl.changepoint.blocks import BlockRecursion
from cst_torchrl.changepoint.compiled import CompiledRecursion
from cst_torchrl.changepoint.oracle import exact_map_segmentation
from cst_torchrl.regression import FIT_STRENGTH, FIT_WINDOW, EvidencePrior, SufficientStats, window_stats
from cst_torchrl.skills.chain import Segment, SkillChain

__all__ = ["ChangepointDetector", "check_trajectories", "segment_aligned"]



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
        prior: conjugate prior of the segment regression (:class:`EvidencePrior`); ``None`` (the
            default): the data-set prior of each ``segment`` call's rewards
            (:meth:`EvidencePrior.fit`, :meth:`prior_for`).
        dtype: float dtype of the computation (float64 keeps the rank-one updates exact).
        batch_chunk: trajectories advanced together (bounds the working set; results do not
            depend on it).
        max_block: longest block of steps advanced at once (see ``blocks.py``); memory grows with
            its square, speed with it up to ``N - M``.
        exact_below: trajectories shorter than this many steps get the exact MAP segmentation
            (the DP of :func:`exact_map_segmentation`, ``O(T^2)``) instead of the particle filter's;
            ``0`` (the default): the particle filter for all, as the paper. The presets set it for
            demonstrations, where the paper's particle counts miss the MAP (``docs/deviations.md``).
        backend: ``"torch"`` (the block recursion of ``blocks.py``, and the exact DP's torch path;
            the reference, and the one for CUDA), ``"numba"`` (the compiled kernels, float64 on the
            CPU: ``compiled.py``, the same chains draw for draw) or ``"auto"`` (the default: numba
            for float64 on the CPU, torch otherwise).
    """

    models: Sequence[Model]
    expected_length: float = 100.0
    num_kept: int = 30
    max_particles: int = 50
    gamma: float = 1.0
    prior: EvidencePrior | None = None
    dtype: torch.dtype = torch.float64
    batch_chunk: int = 64
    max_block: int = 24
    exact_below: int = 0
    backend: str = "auto"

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
        check_backend(self.backend)

    # ------------------------------------------------------------------ public API
    def prior_for(self, observations: Sequence[Tensor], rewards: Sequence[Tensor], direct: bool = False,
                  window: int | None = None) -> EvidencePrior:
        """The prior a ``segment`` call uses on these trajectories (``[T_k, D]`` and ``[T_k]`` each):
        :attr:`prior`, or the data-set prior fitted to them (``direct``: the rewards are targets):
        :meth:`EvidencePrior.fit` on windows of ``window`` steps (default ``FIT_WINDOW k``) with
        ``v = FIT_STRENGTH`` times their mean number of points (docs/deviations.md item 30)."""
        if self.prior is not None:
            return self.prior
        obs = [torch.as_tensor(o).to(self.dtype) for o in observations]
        stats = window_stats(self.features, obs, [torch.as_tensor(r).reshape(-1) for r in rewards],
                             0.0 if direct else self.gamma, window or math.ceil(FIT_WINDOW * self.expected_length))
        v = FIT_STRENGTH * float(stats.n[:, 0].double().mean())
        return EvidencePrior.fit(stats, self._log_priors(stats.A), v)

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
        seeds: Tensor | None = None,
        engine: EngineConfig | None = None,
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
            generator: the source of every random draw: one seed per trajectory for its own
                counter-based stream of resampling draws, so a trajectory's draws do not depend
                on what else is in the batch (the last bits of the particle filter's scores can:
                the features' matrix product rounds a row differently with the rows beside it).
            seeds: ``[B]`` (int64) those seeds themselves, instead of drawing them from
                ``generator`` (a caller that splits its trajectories over several calls).
            engine: an :class:`~cst_torchrl.engine.EngineConfig`: the trajectories are split into
                parts (whole chunks of the particle filter's rows as this call makes them, and the
                exact DP's rows), segmented on its workers (:func:`cst_torchrl.engine.imap`; the
                workers are kept for the next call), and come back as this process's chains bit for
                bit (the workers compute on the CPU, so this holds for CPU data). ``None`` (the
                default): here.

        Returns:
            A :class:`SkillChain`, or a list of them for batched input.
        """
        if (reward is None) == (target is None):
            raise ValueError("give exactly one of reward (return target) or target (direct)")
        y = reward if target is None else target
        gamma = self.gamma if target is None else 0.0
        single = observation.ndim == 2
        if y.ndim == observation.ndim and y.shape[-1] == 1:  # TorchRL's reward [..., T, 1]
            y = y.squeeze(-1)
        obs = (observation[None] if single else observation).to(self.dtype)
        y = (y[None] if single else y).to(self.dtype)
        B, T = obs.shape[:2]
        full = lengths is None
        if full:
            lengths = torch.full((B,), T, dtype=torch.long, device=obs.device)
        lengths = torch.as_tensor(lengths, dtype=torch.long, device=obs.device)
        check_trajectories(obs, y, lengths)
        if full and not single:
            _warn_if_padded(obs, y)
        if motor is not None:
            motor = torch.as_tensor(motor, device=obs.device)
            if motor.is_floating_point() and not bool((motor == motor.round()).all()):
                raise ValueError("motor must hold integer motor-abstraction indices, got a non-integer value")
            motor = motor.long()
            motor = motor[None] if single else motor
            if motor.shape != (B, T):
                raise ValueError(f"motor must be [B, T] = {(B, T)}, got {tuple(motor.shape)}")
        log_bias = self._log_bias(obs, alignment)
        valid = torch.arange(T, device=obs.device) < lengths[:, None]
        if not bool(valid.all()):  # padding is never read, but keep it finite (no copy without padding)
            obs, y = obs * valid[..., None], y * valid
        allowed, switch = self._motor_masks(motor, B, T, obs.device)
        prior = self.prior_for([obs[b, : lengths[b]] for b in range(B)], [y[b, : lengths[b]] for b in range(B)],
                               direct=target is not None)
        # one seed per trajectory: its resampling draws do not depend on the rest of the batch
        if seeds is None:
            seeds = torch.randint(0, 2**62, (B,), generator=generator)
        seeds = torch.as_tensor(seeds, dtype=torch.long).reshape(-1).to(obs.device)
        if seeds.shape != (B,):
            raise ValueError(f"seeds must be [B] = [{B}], got {tuple(seeds.shape)}")
        if engine is not None and B > 1:
            return self._segment_on(engine, obs, y, lengths, motor, alignment, seeds, prior, target is not None)
        chains = [None] * B
        for b in torch.nonzero(lengths < self.exact_below).flatten().tolist():
            n = int(lengths[b])
            path, log_prob = exact_map_segmentation(
                self.models, obs[b, :n], y[b, :n], gamma=gamma, expected_length=self.expected_length, prior=prior,
                motor=None if motor is None else motor[b, :n], log_bias=None if log_bias is None else log_bias[b, :n],
                backend=self.backend)
            chains[b] = self._chain(obs[b, :n], y[b, :n], path, log_prob, gamma, prior)
        # the particle filter for the rest, longest first: the active ones are always a prefix of the batch
        order = torch.argsort(lengths.cpu(), descending=True, stable=True).to(obs.device)
        order = order[lengths[order] >= self.exact_below]
        compiled = choose_backend(self.backend, obs.device, obs.dtype) == "numba"
        for lo in range(0, order.numel(), self.batch_chunk):  # chunks of rows keep the working set in cache
            rows = order[lo : lo + self.batch_chunk]
            Tc, sel = int(lengths[rows[0]]), _as_slice(rows)
            args = (self.features, obs[sel, :Tc], y[sel, :Tc], lengths[rows].tolist(), allowed[sel, :Tc],
                    switch[sel, : Tc + 1], None if log_bias is None else log_bias[sel, :Tc], self._log_priors(obs),
                    gamma, self.expected_length, self.num_kept, self.max_particles, prior.weight_var, prior.u, prior.v)
            rec = CompiledRecursion(*args) if compiled else BlockRecursion(*args, self.max_block)
            bp, log_prob = rec.run(seeds[rows])
            bp = bp.cpu()
            for rank, b in enumerate(rows.tolist()):
                path = _backtrack(bp[rank], int(lengths[b]))
                chains[b] = self._chain(obs[b, : lengths[b]], y[b, : lengths[b]], path, log_prob[rank], gamma, prior)
        return chains[0] if single else chains

    # ------------------------------------------------------------------ internals
    def _segment_on(self, engine: EngineConfig, obs: Tensor, y: Tensor, lengths: Tensor, motor: Tensor | None,
                    alignment, seeds: Tensor, prior: EvidencePrior, direct: bool) -> list[SkillChain]:
        """``segment`` of the batch on ``engine``: parts of rows, each one ``segment`` call there with
        its rows' seeds and the batch's prior, whose chains travel as arrays (:func:`_pack_chains`).

        A part holds whole chunks of the particle filter's rows as this process would make them
        (longest first, ``batch_chunk`` at a time; inside the part its rows sort into the same
        chunks), and rows of the exact DP (one trajectory at a time anyway), so every computation
        is the one made here, on the same numbers: the chains are bit for bit this process's. The
        chunks and rows go to up to four parts a worker, longest work first to the lightest part."""
        B = obs.shape[0]
        if isinstance(alignment, AlignmentBias):
            alignment = [alignment] * B
        n = lengths.cpu()
        order = torch.argsort(n, descending=True, stable=True)
        filtered = order[n[order] >= self.exact_below]
        units = [filtered[lo : lo + self.batch_chunk] for lo in range(0, filtered.numel(), self.batch_chunk)]
        units += [torch.tensor([b]) for b in torch.nonzero(n < self.exact_below).flatten().tolist()]
        cost = [float((n[u].double() ** (2 if int(n[u[0]]) < self.exact_below else 1)).sum()) for u in units]
        parts: list[list[Tensor]] = [[] for _ in range(min(len(units), 4 * engine.workers))]
        load = [0.0] * len(parts)
        for k in sorted(range(len(units)), key=lambda k: -cost[k]):
            lightest = min(range(len(parts)), key=load.__getitem__)
            parts[lightest].append(units[k])
            load[lightest] += cost[k]
        rows_of = [torch.sort(torch.cat(part)).values for part in parts]  # in batch order: the part's sort keeps the chunks
        work = _Parts(dataclasses.replace(self, prior=prior), rows_of, obs, y, n, seeds, motor, alignment, direct)
        chains: list = [None] * B
        for i, packed in imap(_segment_part, work, engine, keep=True):
            for b, chain in zip(rows_of[i].tolist(), _unpack_chains(packed, self.models, y.dtype)):
                chains[b] = chain
        return chains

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

    def _log_priors(self, obs: Tensor) -> Tensor:
        priors = torch.tensor([q.prior for q in self.models], dtype=obs.dtype, device=obs.device)
        return torch.log(priors / priors.sum())

    def _motor_masks(self, motor: Tensor | None, B: int, T: int, device) -> tuple[Tensor, Tensor]:
        """``allowed [B, T, Q]``: models a segment starting at each data index may take;
        ``switch [B, T + 1]``: a forced changepoint at time ``t`` (motor of ``t - 1`` != of ``t``)."""
        Q = len(self.models)
        if motor is None:
            return (torch.ones(B, T, Q, dtype=torch.bool, device=device),
                    torch.zeros(B, T + 1, dtype=torch.bool, device=device))
        mm = torch.tensor([-1 if q.abstraction.motor is None else q.abstraction.motor for q in self.models],
                          device=device)
        allowed = (mm == -1) | (mm == motor[..., None])
        if not allowed.any(-1).all():
            b, t = (int(v) for v in torch.nonzero(~allowed.any(-1))[0])
            raise ValueError(f"no model fits motor abstraction {int(motor[b, t])} (trajectory {b}, step {t})")
        switch = torch.zeros(B, T + 1, dtype=torch.bool, device=device)
        switch[:, 1:T] = motor[:, 1:] != motor[:, :-1]
        return allowed, switch

    def _chain(self, obs: Tensor, y: Tensor, path: list, log_prob: float, gamma: float,
               prior: EvidencePrior) -> SkillChain:
        """A :class:`SkillChain` from a back-tracked path, with each segment's statistics."""
        ends = [p for p, _ in path[1:]] + [obs.shape[0]]
        segments = []
        for (start, q), end in zip(path, ends):
            model = self.models[q]
            x, r = obs[start:end], y[start:end]
            stats = SufficientStats.from_rewards(model.features(x), r, gamma)
            segments.append(Segment(start, end - 1, q, model.name, float(stats.log_evidence(prior)), stats))
        return SkillChain(segments, obs.shape[0], log_prob)


class _Parts:
    """The parts of :meth:`ChangepointDetector._segment_on` as a sequence that makes each one (its
    rows' data, on the CPU) when the engine sends it, so only those in flight are held twice."""

    def __init__(self, detector, rows_of, obs, y, lengths, seeds, motor, alignment, direct):
        self.detector, self.rows_of, self.obs, self.y, self.lengths = detector, rows_of, obs, y, lengths
        self.seeds, self.motor, self.alignment, self.direct = seeds, motor, alignment, direct

    def __len__(self) -> int:
        return len(self.rows_of)

    def __getitem__(self, i: int) -> tuple:
        rows = self.rows_of[i]
        T = int(self.lengths[rows].max())
        kw = dict(lengths=self.lengths[rows], seeds=self.seeds[rows.to(self.seeds.device)].cpu(),
                  motor=None if self.motor is None else self.motor[rows.to(self.motor.device), :T].cpu(),
                  alignment=None if self.alignment is None else [self.alignment[b] for b in rows.tolist()])
        dev = self.obs.device
        kw["target" if self.direct else "reward"] = self.y[rows.to(dev), :T].cpu()
        return self.detector, self.obs[rows.to(dev), :T].cpu(), kw


def _segment_part(work) -> tuple:
    """One part of :meth:`ChangepointDetector._segment_on`, on a worker: its chains, packed."""
    detector, obs, kw = work
    return _pack_chains(detector.segment(obs, **kw))


def _pack_chains(chains: Sequence[SkillChain]) -> tuple:
    """Chains as a few numpy arrays (a pickle of many small tensors costs milliseconds a chain):
    per chain its length, log-probability and segment count; per segment start, end, model,
    log-evidence, and its statistics ``A``, ``b`` flattened end to end, ``S`` and ``n``."""
    segs = [s for c in chains for s in c]
    head = np.array([[c.length, len(c)] for c in chains], dtype=np.int64).reshape(-1, 2)
    log_prob = np.array([c.log_prob for c in chains], dtype=np.float64)
    ints = np.array([[s.start, s.end, s.model] for s in segs], dtype=np.int64).reshape(-1, 3)
    floats = np.array([[s.log_evidence, float(s.stats.S)] for s in segs], dtype=np.float64).reshape(-1, 2)
    counts = np.array([int(s.stats.n) for s in segs], dtype=np.int64)
    A = np.concatenate([s.stats.A.reshape(-1).numpy() for s in segs]) if segs else np.zeros(0)
    b = np.concatenate([s.stats.b.numpy() for s in segs]) if segs else np.zeros(0)
    return head, log_prob, ints, floats, counts, A, b


def _unpack_chains(packed: tuple, models: Sequence[Model], dtype: torch.dtype) -> list[SkillChain]:
    """The chains of :func:`_pack_chains`, each segment's statistics as views of the arrays."""
    head, log_prob, ints, floats, counts, A, b = packed
    A, b = torch.from_numpy(A).to(dtype), torch.from_numpy(b).to(dtype)
    S = torch.from_numpy(floats[:, 1]).to(dtype)
    n = torch.from_numpy(counts)
    m = [q.num_features for q in models]
    chains, k, oa, ob = [], 0, 0, 0
    for (length, count), lp in zip(head.tolist(), log_prob.tolist()):
        segments = []
        for (start, end, q), ev in zip(ints[k : k + count].tolist(), floats[k : k + count, 0].tolist()):
            mq = m[q]
            stats = SufficientStats(A[oa : oa + mq * mq].view(mq, mq), b[ob : ob + mq], S[k], n[k])
            segments.append(Segment(start, end, q, models[q].name, ev, stats))
            oa, ob, k = oa + mq * mq, ob + mq, k + 1
        chains.append(SkillChain(segments, length, lp))
    return chains


def _warn_if_padded(obs: Tensor, y: Tensor) -> None:
    """Warn when a row of a batch ``[B, T, D]`` / ``[B, T]`` given without ``lengths`` ends as padding
    does: its last two observations equal and its last two rewards (targets) zero. Every row is
    taken as ``T`` steps long."""
    if obs.shape[1] < 2:
        return
    padded = (obs[:, -1] == obs[:, -2]).all(-1) & (y[:, -2:] == 0).all(-1)
    if padded.any():
        rows = torch.nonzero(padded).flatten().tolist()
        warnings.warn(
            f"ChangepointDetector.segment: row(s) {rows[:5]}{' ...' if len(rows) > 5 else ''} of the batch end in "
            f"a repeated observation with zero reward, as padding does; without lengths every row is taken as "
            f"T = {obs.shape[1]} steps long (pass lengths=[B] for padded trajectories)",
            UserWarning, stacklevel=3,
        )


def _as_slice(rows: Tensor) -> Tensor | slice:
    """``rows [n]`` (distinct row indices) as a slice where they are consecutive and ascending: the
    same rows as a view, without the copy an index tensor makes (a 10^6-step trajectory's data)."""
    lo, n = int(rows[0]), rows.numel()
    consecutive = int(rows[-1]) - lo == n - 1 and bool((rows.diff() > 0).all())
    return slice(lo, lo + n) if consecutive else rows


def _backtrack(bp: Tensor, length: int) -> list[tuple[int, int]]:
    """``[(start, model), ...]`` of the MAP path ending at ``length`` from back-pointers ``[T + 1, 2]``."""
    path, t = [], length
    while t > 0:
        j, q = bp[t].tolist()
        path.append((j, q))
        t = j
    return path[::-1]


def segment_aligned(detector: ChangepointDetector, observations: Sequence[Tensor], rewards: Sequence[Tensor], *,
                    variance: float, abstraction: Abstraction | None = None,
                    generator: torch.Generator | None = None) -> list[SkillChain]:
    """Segment demonstrations in turn, each biased toward the changepoint states of the ones before
    (the paper's alignment bias; PinBall: ``variance = 0.5**2`` in the normalised state space).

    ``abstraction`` is the space of the bias (default: the first model's).
    """
    ab = abstraction or detector.models[0].abstraction
    chains: list[SkillChain] = []
    for obs, r in zip(observations, rewards):
        states = [o[c.changepoints] for o, c in zip(observations, chains)]
        bias = AlignmentBias(ab(torch.cat(states)) if states else ab(obs[:0]), variance, ab) if chains else None
        chains.append(detector.segment(obs, r, alignment=bias, generator=generator))
    return chains
