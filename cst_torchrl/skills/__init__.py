"""Skills: segments and chains (from segmentation), trees (from merging), policies and options.

``skills.chain`` sits below the changepoint detector and ``skills.tree`` above it, so the names
of the upper modules are imported on first use.
"""

from cst_torchrl.skills.chain import Segment, SkillChain

__all__ = ["Segment", "SkillChain", "SkillNode", "SkillTree", "segment_aligned"]


def __getattr__(name):
    if name in ("SkillNode", "SkillTree", "segment_aligned"):
        from cst_torchrl.skills import tree

        return getattr(tree, name)
    raise AttributeError(f"module 'cst_torchrl.skills' has no attribute {name!r}")
