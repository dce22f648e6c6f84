"""The CST agent: options from a skill tree under an SMDP Sarsa manager (paper section 4.1)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Sequence

import torch
from torch import Tensor

from cst_torchrl.basis import Abstraction
from cst_torchrl.manager import OptionManager
from cst_torchrl.skills.option import OptionSet

__all__ = ["CSTAgent"]


@dataclass
class CSTAgent:
    """Configuration of CST agents; :meth:`build` makes the learners of ``R`` runs.

    Args:
        tree: the ``SkillTree`` built from the demonstrations.
        abstraction: the manager's view of the observation (PinBall: the full state).
        actions, rewards: per demonstration ``[T_k]`` (for the replay initialisation).
        init: option initialisation (``"replay"``, ``"lstsq"``, ``"lstsq+replay"``, ``"none"``).
        manager_order, option_order: Fourier orders (paper: 5 and 3).
        alpha, epsilon, gamma: of both levels (paper: 0.0005, 0.01, 1).
        option_kw: extra arguments of :meth:`OptionSet.from_tree` (e.g. ``termination_reward``,
            ``max_step_cap``; ``alpha`` here overrides the options' step size alone).
        manager_replay: passes of experience replay of the demonstrations, each replayed as the
            chain of options of its segments (:meth:`demonstrated_choices`), into the manager's
            values before learning, last segments first (0: none, the paper; a deviation, see
            ``README.md``). Needs ``rewards``.
    """

    tree: object
    abstraction: Abstraction
    actions: Optional[Sequence[Tensor]] = None
    rewards: Optional[Sequence[Tensor]] = None
    init: str = "replay"
    manager_order: int = 5
    option_order: int = 3
    alpha: float = 0.0005
    epsilon: float = 0.01
    gamma: float = 1.0
    num_actions: int = 5
    option_kw: dict = field(default_factory=dict)
    manager_replay: int = 0
    name: str = "cst"

    def demonstrated_choices(self) -> tuple[Tensor, ...]:
        """Every demonstration as the manager's SMDP transitions: segment ``j`` of demonstration
        ``k`` is the choice of option ``tree.assignment[k][j]`` at the segment's first state, with
        the segment's summed reward over its length, followed by the next segment's choice (the
        last one terminal: the demonstrations end at the goal). Returns ``(start_obs [n, D],
        choice [n], reward [n], duration [n], next_obs [n, D], next_choice [n], terminal [n])``
        in the order of the demonstrations and their segments."""
        cols = [[] for _ in range(7)]
        for k, chain in enumerate(self.tree.chains):
            obs = self.tree.observations[k].double()
            rew = torch.as_tensor(self.rewards[k], dtype=torch.float64).reshape(-1)
            nodes = self.tree.assignment[k]
            for j, seg in enumerate(chain.segments):
                last = j + 1 == len(chain.segments)
                nxt = seg.end if last else chain.segments[j + 1].start
                vals = (obs[seg.start], self.num_actions + nodes[j], rew[seg.start:seg.end + 1].sum(), seg.length,
                        obs[nxt], self.num_actions + (nodes[j] if last else nodes[j + 1]), last)
                for c, v in zip(cols, vals):
                    c.append(torch.as_tensor(v))
        return tuple(torch.stack(c) for c in cols)

    def build(self, runs: int, generator: torch.Generator, envs_per_run: int = 1) -> OptionManager:
        kw = dict(num_actions=self.num_actions, order=self.option_order, alpha=self.alpha, gamma=self.gamma,
                  epsilon=self.epsilon) | dict(self.option_kw)
        options = OptionSet.from_tree(self.tree, runs, actions=self.actions, rewards=self.rewards, init=self.init,
                                      generator=generator, **kw)
        manager = OptionManager(options, self.abstraction, runs, num_actions=self.num_actions,
                                order=self.manager_order, alpha=self.alpha, gamma=self.gamma, epsilon=self.epsilon,
                                envs_per_run=envs_per_run, generator=generator)
        if self.manager_replay:
            if self.rewards is None:
                raise ValueError("manager_replay needs the demonstrations' rewards")
            # last segments first: one pass carries the goal's value back to the demonstrations' starts
            manager.replay(*(v.flip(0) for v in self.demonstrated_choices()), passes=self.manager_replay)
        return manager
