"""Result types of segmentation: a :class:`Segment` and the :class:`SkillChain` of one trajectory."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from cst_torchrl.regression import SufficientStats

__all__ = ["Segment", "SkillChain"]


@dataclass
class Segment:
    """One skill segment: steps ``start..end`` (0-based, ``end`` inclusive) fit by ``model``.

    ``stats`` are the segmentation model's sufficient statistics (return target to the segment's
    end); ``log_evidence`` is eq. 3 of ``stats``. (The merge statistics, under the learner's
    basis, are the tree's: :meth:`SkillTree.merge_stats`.)
    """

    start: int
    end: int
    model: int
    model_name: str
    log_evidence: float
    stats: SufficientStats | None = field(default=None, repr=False)

    @property
    def length(self) -> int:
        return self.end - self.start + 1

    def to_dict(self) -> dict:
        return {"start": self.start, "end": self.end, "model": self.model_name,
                "log_evidence": self.log_evidence}


@dataclass
class SkillChain:
    """The MAP segmentation of one trajectory of ``length`` steps, first segment first.

    ``log_prob`` is the joint log-probability of the segmentation (length prior, model priors and
    evidences), the quantity the detector maximises.
    """

    segments: list[Segment]
    length: int
    log_prob: float

    def __len__(self) -> int:
        return len(self.segments)

    def __iter__(self):
        return iter(self.segments)

    def __getitem__(self, i: int) -> Segment:
        return self.segments[i]

    @property
    def changepoints(self) -> list[int]:
        """Last step of every segment but the final one."""
        return [s.end for s in self.segments[:-1]]

    @property
    def model_names(self) -> list[str]:
        return [s.model_name for s in self.segments]

    def segment_ids(self) -> Tensor:
        """Per-step index of the segment, ``[length]`` (long)."""
        lengths = torch.tensor([s.length for s in self.segments])
        return torch.repeat_interleave(torch.arange(len(self.segments)), lengths)

    def model_ids(self) -> Tensor:
        """Per-step model index, ``[length]`` (long)."""
        lengths = torch.tensor([s.length for s in self.segments])
        return torch.repeat_interleave(torch.tensor([s.model for s in self.segments]), lengths)

    def to_dict(self) -> dict:
        return {"length": self.length, "log_prob": self.log_prob,
                "segments": [s.to_dict() for s in self.segments]}
