"""The flat baseline: linear Sarsa over primitive actions (order-5 Fourier over the full state)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import torch

from cst_torchrl.agents.config import FlatConfig
from cst_torchrl.actions import DiscreteActions
from cst_torchrl.basis import Abstraction
from cst_torchrl.manager import OptionManager

__all__ = ["FlatAgent"]


@dataclass
class FlatAgent:
    """Flat Sarsa agents of ``config`` over ``abstraction``: an :class:`OptionManager` without
    options, so they run through the same loop as CST. ``manager``: the trained learners (in the
    agent that :func:`~cst_torchrl.agents.train` returns and :func:`~cst_torchrl.agents.load_agent` loads)."""

    abstraction: Abstraction
    config: FlatConfig = field(default_factory=FlatConfig)
    name: str = "flat"
    manager: Optional[OptionManager] = field(default=None, repr=False, compare=False)

    def build(self, runs: int, actions: DiscreteActions | int, generator: torch.Generator, envs_per_run: int = 1,
              device=None, initialise: bool = True) -> OptionManager:
        """The learners of ``runs`` runs (``envs_per_run`` env rows each) over the env's primitive
        ``actions`` (:func:`~cst_torchrl.actions.discrete_actions` of its spec, or their number),
        drawing from ``generator``, on ``device`` (zero weights; ``initialise`` has nothing to do)."""
        manager = OptionManager(None, self.abstraction, runs, self.config, actions=actions, envs_per_run=envs_per_run,
                                generator=generator)
        return manager.to(device) if device is not None else manager
