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
            ``max_step_cap``).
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
    name: str = "cst"

    def build(self, runs: int, generator: torch.Generator, envs_per_run: int = 1) -> OptionManager:
        options = OptionSet.from_tree(
            self.tree, runs, actions=self.actions, rewards=self.rewards, init=self.init, generator=generator,
            num_actions=self.num_actions, order=self.option_order, alpha=self.alpha, gamma=self.gamma,
            epsilon=self.epsilon, **self.option_kw)
        return OptionManager(options, self.abstraction, runs, num_actions=self.num_actions, order=self.manager_order,
                             alpha=self.alpha, gamma=self.gamma, epsilon=self.epsilon, envs_per_run=envs_per_run,
                             generator=generator)
