"""Skills: segments and chains (from segmentation), trees (from merging), policies and options."""

from cst_torchrl.skills.chain import Segment, SkillChain
from cst_torchrl.skills.tree import SkillNode, SkillTree

__all__ = ["Segment", "SkillChain", "SkillNode", "SkillTree"]
