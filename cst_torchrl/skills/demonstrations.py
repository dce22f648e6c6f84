"""The demonstrated ``(state, action)`` pairs of the options of a skill tree (what the imitation
and the large-margin step read)."""

from __future__ import annotations

from typing import Sequence

import torch

__all__ = ["demonstrated_pairs"]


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
