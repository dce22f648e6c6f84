"""The CST agent: options from a skill tree under an SMDP Sarsa manager (paper section 4.1)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import torch
from torch import Tensor

from cst_torchrl.agents.config import CSTConfig
from cst_torchrl.actions import DiscreteActions
from cst_torchrl.basis import Abstraction
from cst_torchrl.manager import OptionManager
from cst_torchrl.skills.option import OptionSet

__all__ = ["CSTAgent"]


@dataclass
class CSTAgent:
    """A CST agent of ``config`` over ``tree``; :meth:`build` makes the learners of ``R`` runs.

    Args:
        tree: the ``SkillTree`` built from the demonstrations (with their actions and rewards for
            the option initialisation and the manager's replay).
        config: the settings (:class:`CSTConfig`; defaults: the measured winners).
        abstraction: the manager's view of the observation (default: the tree's first model's,
            PinBall's full state).
        manager: the trained learners (in the agent that :func:`~cst_torchrl.agents.train` returns
            and :func:`~cst_torchrl.agents.load_agent` loads; ``None`` before training).
    """

    tree: object
    config: CSTConfig = field(default_factory=CSTConfig)
    abstraction: Optional[Abstraction] = None
    name: str = "cst"
    manager: Optional[OptionManager] = field(default=None, repr=False, compare=False)

    def __post_init__(self):
        if self.abstraction is None:
            self.abstraction = self.tree.models[0].abstraction

    def demonstrated_choices(self, num_actions: int) -> tuple[Tensor, ...]:
        """Every demonstration as the manager's SMDP transitions: segment ``j`` of demonstration
        ``k`` is the choice of option ``tree.assignment[k][j]`` (extended action ``num_actions +
        node``) at the segment's first state, with the segment's summed reward over its length,
        followed by the next segment's choice (the last one terminal: the demonstrations end at
        the goal). Returns ``(start_obs [n, D], choice [n], reward [n], duration [n], next_obs
        [n, D], next_choice [n], terminal [n])`` in the order of the demonstrations and segments."""
        if not self.tree.rewards:
            raise ValueError("the manager's replay needs the demonstrations' rewards in the tree")
        cols = [[] for _ in range(7)]
        for k, chain in enumerate(self.tree.chains):
            obs = self.tree.observations[k].double()
            rew = self.tree.rewards[k]
            nodes = self.tree.assignment[k]
            for j, seg in enumerate(chain.segments):
                last = j + 1 == len(chain.segments)
                nxt = seg.end if last else chain.segments[j + 1].start
                vals = (obs[seg.start], num_actions + nodes[j], rew[seg.start:seg.end + 1].sum(), seg.length,
                        obs[nxt], num_actions + (nodes[j] if last else nodes[j + 1]), last)
                for c, v in zip(cols, vals):
                    c.append(torch.as_tensor(v))
        return tuple(torch.stack(c) for c in cols)

    def build(self, runs: int, actions: DiscreteActions | int, generator: torch.Generator, envs_per_run: int = 1,
              device=None, initialise: bool = True) -> OptionManager:
        """The learners of ``runs`` runs (``envs_per_run`` env rows each) over the env's primitive
        ``actions`` (:func:`~cst_torchrl.actions.discrete_actions` of its spec, or their number),
        drawing from ``generator``, on ``device``; ``initialise=False`` skips the initiation fits, the
        init steps and the manager's replay (for loading saved weights)."""
        num_actions = actions if isinstance(actions, int) else actions.n
        m = self.config.manager.for_tree(self.tree)  # initial_value None: from the demonstrations' returns
        options = OptionSet.from_tree(self.tree, runs, num_actions, self.config.options, generator=generator,
                                      initialise=initialise)
        manager = OptionManager(options, self.abstraction, runs, m, actions=actions, envs_per_run=envs_per_run,
                                generator=generator)
        if m.replay and initialise:
            # last segments first: one pass carries the goal's value back to the demonstrations' starts
            manager.replay(*(v.flip(0) for v in self.demonstrated_choices(num_actions)), passes=m.replay)
        return manager.to(device) if device is not None else manager
