"""What the options read from a skill tree's demonstrations: their ``(state, action)`` pairs (the
imitation and the large-margin step) and their reward scale (the settings that follow the
domain's rewards), and their lowest return (the manager's value of an untried choice)."""

from __future__ import annotations

from typing import Sequence

import torch

__all__ = ["demonstrated_pairs", "reward_scale", "lowest_return"]


def demonstrated_pairs(tree, options: Sequence, scope: str = "children") -> tuple[list, list]:
    """The demonstrated ``(state, action)`` pairs of every option: the states ``[n_o, D]`` (float64)
    and actions ``[n_o]`` (long) of its own segments (``scope="own"``) or of those and its
    children's (``"children"``: where a child hands over). Needs the tree's demonstrated actions."""
    if scope not in ("own", "children"):
        raise ValueError(f"scope must be 'own' or 'children', got {scope!r}")
    if not tree.actions:
        raise ValueError("the options' demonstrated pairs need the demonstrations' actions in the tree "
                         "(SkillTree.from_chains(..., actions=) or CSTTransform)")
    states, actions = [], []
    for o in options:
        segs = o.segments
        if scope == "children":
            segs = segs + sum((c.segments for c in options if c.parent == o.id), ())
        states.append(torch.cat([tree.observations[k][st:en + 1] for k, st, en in segs]).double())
        actions.append(torch.cat([torch.as_tensor(tree.actions[k]).reshape(-1)[st:en + 1] for k, st, en in segs]).long())
    return states, actions


def reward_scale(tree) -> float:
    """The demonstrations' reward scale: the largest ``|r|`` of a demonstrated step (PinBall: its
    goal reward, 10,000). The CST options' termination reward, imitation margin and large margin
    default to it, so that they follow the domain's units (``OptionConfig``, ``Imitation``)."""
    if not tree.rewards:
        raise ValueError("the options' reward scale needs the demonstrations' rewards in the tree "
                         "(SkillTree.from_chains(..., rewards=) or CSTTransform), or set termination_reward, "
                         "large_margin and the Imitation margin")
    scale = max(float(torch.as_tensor(r).abs().max()) for r in tree.rewards if torch.as_tensor(r).numel())
    if not scale > 0:
        raise ValueError("the demonstrations' rewards are all zero: set termination_reward, large_margin and the "
                         "Imitation margin")
    return scale


def lowest_return(tree) -> float:
    """The demonstrations' lowest return, ``min_k sum_t r_{k,t}`` (undiscounted, in the rewards' units;
    MountainCar: -124, the longest of its -1-a-step demonstrations). The CST manager's untried
    choices start at ``min(0, lowest_return)`` (:meth:`~cst_torchrl.agents.ManagerConfig.for_tree`)."""
    if not tree.rewards:
        raise ValueError("the manager's initial value needs the demonstrations' rewards in the tree "
                         "(SkillTree.from_chains(..., rewards=) or CSTTransform), or set initial_value")
    return min(float(torch.as_tensor(r).sum()) for r in tree.rewards)
