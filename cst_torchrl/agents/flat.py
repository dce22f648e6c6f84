"""The flat baseline: linear Sarsa over primitive actions (order-5 Fourier over the full state)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from cst_torchrl.basis import Abstraction
from cst_torchrl.manager import OptionManager

__all__ = ["FlatAgent"]


@dataclass
class FlatAgent:
    """Configuration of flat Sarsa agents (gamma 1, epsilon 0.01, alpha 0.0005 scaled per feature):
    an :class:`OptionManager` without options, so it runs through the same loop as CST."""

    abstraction: Abstraction
    order: int = 5
    alpha: float = 0.0005
    epsilon: float = 0.01
    gamma: float = 1.0
    num_actions: int = 5
    name: str = "flat"

    def build(self, runs: int, generator: torch.Generator, envs_per_run: int = 1) -> OptionManager:
        return OptionManager(None, self.abstraction, runs, num_actions=self.num_actions, order=self.order,
                             alpha=self.alpha, gamma=self.gamma, epsilon=self.epsilon, envs_per_run=envs_per_run,
                             generator=generator)
