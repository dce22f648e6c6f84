"""The flat baseline: linear Sarsa over primitive actions (order-5 Fourier over the full state)."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from cst_torchrl.agents.config import FlatConfig
from cst_torchrl.basis import Abstraction
from cst_torchrl.manager import OptionManager

__all__ = ["FlatAgent"]


@dataclass
class FlatAgent:
    """Flat Sarsa agents of ``config`` over ``abstraction``: an :class:`OptionManager` without
    options, so they run through the same loop as CST."""

    abstraction: Abstraction
    config: FlatConfig = field(default_factory=FlatConfig)
    name: str = "flat"

    def build(self, runs: int, num_actions: int, generator: torch.Generator, envs_per_run: int = 1,
              device=None) -> OptionManager:
        c = self.config
        manager = OptionManager(None, self.abstraction, runs, num_actions=num_actions, order=c.order, alpha=c.alpha,
                                gamma=c.gamma, epsilon=c.epsilon, envs_per_run=envs_per_run, generator=generator)
        return manager.to(device) if device is not None else manager
