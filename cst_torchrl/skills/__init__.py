"""Skills: segments and chains (from segmentation), trees and options (from merging)."""

from cst_torchrl.skills.chain import Segment, SkillChain

__all__ = ["Segment", "SkillChain"]
