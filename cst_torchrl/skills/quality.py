"""Flagging untrustworthy demonstrations from their segmentations (domain-agnostic).

The paper discarded 3 of 12 uBot demonstrations "because the perceptual features were too noisy".
A noisy trajectory is fit badly by every model, so the MAP segmentation pays for it twice: more,
shorter segments, and a lower joint log-probability per step. This module turns that into a test
on a *set* of chains of the same task:

1. **Per-step log-probability, robust z-score.** ``s_i = chain_i.log_prob / chain_i.length`` (nats
   per step: length prior, model priors and segment evidences). With ``med`` the median of the
   ``s_i`` and ``MAD`` their median absolute deviation, ``z_i = (s_i - med) / max(1.4826 MAD,
   min_scale)``. A chain with ``z_i < -z_threshold`` is flagged ("low_log_prob"). Median and MAD
   are unmoved by a minority of bad chains; ``min_scale`` keeps nearly identical clean chains from
   flagging each other on tiny differences.
2. **Segment count** (optional): with ``expected_segments`` given, a chain with another count is
   flagged ("segment_count").
3. **Shortest segment** (optional): with ``min_segment_length`` given, a chain holding a shorter
   segment is flagged ("short_segment"); noise bursts show up as segments of a few steps.

A chain is *trustworthy* when no test flags it. Only the per-step test is on by default; it needs
at least 3 chains to say anything (with fewer, it flags nothing).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Sequence

import torch

from cst_torchrl.skills.chain import SkillChain

__all__ = ["ChainQuality", "assess_chains", "flag_untrustworthy"]


@dataclass
class ChainQuality:
    """Verdict on one chain: ``trustworthy``, the statistics behind it and the failed tests."""

    trustworthy: bool
    log_prob_per_step: float
    z: float
    num_segments: int
    min_segment_length: int
    reasons: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"trustworthy": self.trustworthy, "log_prob_per_step": self.log_prob_per_step, "z": self.z,
                "num_segments": self.num_segments, "min_segment_length": self.min_segment_length,
                "reasons": list(self.reasons)}


def assess_chains(
    chains: Sequence[SkillChain],
    *,
    z_threshold: float = 3.5,
    min_scale: float = 0.05,
    expected_segments: Optional[int] = None,
    min_segment_length: Optional[int] = None,
) -> list[ChainQuality]:
    """Judge each chain of a set of demonstrations of one task (see the module docstring).

    Args:
        chains: the segmentations, one per demonstration.
        z_threshold: flag when the robust z-score of the per-step log-probability is below ``-z_threshold``.
        min_scale: floor of the robust scale (nats per step).
        expected_segments: if set, flag chains with another number of segments.
        min_segment_length: if set, flag chains holding a segment shorter than this (steps).

    Returns:
        One :class:`ChainQuality` per chain, in order.
    """
    if not chains:
        return []
    s = torch.tensor([c.log_prob / max(c.length, 1) for c in chains], dtype=torch.float64)
    if len(chains) >= 3:
        med = s.median() if len(s) % 2 else s.sort().values[len(s) // 2 - 1 : len(s) // 2 + 1].mean()
        dev = (s - med).abs()
        mad = dev.median() if len(s) % 2 else dev.sort().values[len(s) // 2 - 1 : len(s) // 2 + 1].mean()
        z = (s - med) / max(1.4826 * float(mad), min_scale)
    else:
        z = torch.zeros_like(s)
    out = []
    for c, si, zi in zip(chains, s.tolist(), z.tolist()):
        reasons = []
        if zi < -z_threshold:
            reasons.append("low_log_prob")
        if expected_segments is not None and len(c) != expected_segments:
            reasons.append("segment_count")
        shortest = min((seg.length for seg in c), default=0)
        if min_segment_length is not None and shortest < min_segment_length:
            reasons.append("short_segment")
        out.append(ChainQuality(not reasons, si, zi, len(c), shortest, reasons))
    return out


def flag_untrustworthy(chains: Sequence[SkillChain], **kwargs) -> torch.Tensor:
    """``[len(chains)]`` bool, True where :func:`assess_chains` flags the chain (keyword arguments
    are passed on)."""
    return torch.tensor([not q.trustworthy for q in assess_chains(chains, **kwargs)], dtype=torch.bool)
