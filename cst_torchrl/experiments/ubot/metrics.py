"""A segmentation scored against the demonstrator's ground-truth skill labels."""

from __future__ import annotations

from torch import Tensor

from cst_torchrl.skills.chain import SkillChain
from envs.ubot import SKILL_ABSTRACTIONS

__all__ = ["true_changepoints", "changepoint_errors", "abstraction_accuracy", "is_a_to_f"]


def true_changepoints(labels: Tensor) -> list[int]:
    """Last step of every ground-truth skill but the final one (``labels [T]``, 0..5)."""
    return (labels[1:] != labels[:-1]).nonzero().squeeze(-1).tolist()


def changepoint_errors(found: list[int], truth: list[int]) -> list[int | None]:
    """For each true changepoint, found minus true of the nearest found one (steps; ``None``
    when nothing was found)."""
    if not found:
        return [None] * len(truth)
    return [min((f - t for f in found), key=abs) for t in truth]


def abstraction_accuracy(chain: SkillChain, labels: Tensor) -> float:
    """Share of steps whose segment's abstraction is the ground-truth skill's."""
    names = chain.model_names
    pred = [names[j] for j in chain.segment_ids().tolist()]
    return sum(p == SKILL_ABSTRACTIONS[int(k)] for p, k in zip(pred, labels.tolist())) / len(pred)


def is_a_to_f(chain: SkillChain) -> bool:
    """Six segments with the paper's abstractions, in order."""
    return chain.model_names == list(SKILL_ABSTRACTIONS)
