"""The agents' settings: one typed home each, defaults = the measured winners.

:class:`CSTConfig` (the CST agent) holds a :class:`ManagerConfig` and an
:class:`~cst_torchrl.skills.option.OptionConfig`; :class:`FlatConfig` is the flat Sarsa baseline's.
They are plain dataclasses, and also the schemas of the experiment configs: Hydra / OmegaConf
check every override against them (an unknown key or a value of the wrong type is refused when the
config is composed, before any work), and ``OmegaConf.to_object`` returns these very objects.

Deviations from the paper (each named, measured and listed in docs/deviations.md): the options'
``init`` (least squares + imitation, not replay), their ``alpha`` (0: the policies keep that
initialisation), ``update_inside_only`` and ``large_margin`` (for options that learn), the
manager's ``replay``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Optional

from cst_torchrl.manager import SarsaConfig
from cst_torchrl.skills.demonstrations import lowest_return
from cst_torchrl.skills.option import InitiationConfig, OptionConfig, OptionLearning

__all__ = ["CSTConfig", "ManagerConfig", "FlatConfig", "OptionConfig", "InitiationConfig", "SkillChainingConfig"]


@dataclass
class ManagerConfig(SarsaConfig):
    """The CST agent's SMDP Sarsa manager: Fourier ``order`` (paper: 5), ``alpha`` (0.0005,
    scaled per feature), ``epsilon`` (0.01), ``gamma`` (1), ``replay`` passes of experience
    replay of the demonstrations' option chains into its values before learning (a deviation;
    0: none, the paper), and ``initial_value``, every choice's value before learning (the paper:
    0; ``None``, the default, a deviation, docs/deviations.md, 41: ``min(0, untried_returns`` (2)
    ``x the demonstrations' lowest return)``, :meth:`for_tree`: where every return is negative, e.g. MountainCar's -1 a
    step, zero makes the untried primitives look better than the replayed options)."""

    replay: int = 100
    initial_value: Optional[float] = None
    untried_returns: float = 2.0

    def for_tree(self, tree) -> "ManagerConfig":
        """These settings with ``initial_value`` ``None`` set to ``min(0, untried_returns *
        lowest_return(tree))`` (:func:`~cst_torchrl.skills.demonstrations.lowest_return`): untried
        choices start below the worst demonstration, at the return of an episode ``untried_returns``
        (2, as the options' ``step_cap_factor``) times as long; 0 (the paper's) where every
        demonstrated return is positive. MountainCar at 1 times: 0.52 of episodes reach the goal."""
        if self.initial_value is not None:
            return self
        return dataclasses.replace(self, initial_value=min(0.0, self.untried_returns * lowest_return(tree)))


@dataclass
class CSTConfig:
    """The CST agent: its manager and its options."""

    manager: ManagerConfig = field(default_factory=ManagerConfig)
    options: OptionConfig = field(default_factory=OptionConfig)


@dataclass
class FlatConfig(SarsaConfig):
    """Flat linear Sarsa over primitive actions: Fourier ``order`` (5) over the full state,
    ``alpha`` (0.0005 scaled per feature), ``epsilon`` (0.01), ``gamma`` (1), ``initial_value`` (0)."""


@dataclass
class SkillChainingConfig(OptionLearning):
    """Skill chaining (Konidaris & Barto 2009; :mod:`cst_torchrl.agents.skill_chaining`): the
    manager (as CST's, but ``replay`` passes of the whole demonstrated trajectories, 0: none, i.e.
    skill chaining from scratch), and the options it creates (docs/deviations.md, "Skill chaining",
    names each value the 2009 paper leaves open): Q-learning over an order-``order`` Fourier basis
    (``alpha``, ``epsilon``, ``gamma`` as CST's options), ``termination_reward`` on reaching an
    option target, ``update_inside_only``, an execution fails after ``step_cap`` steps, an option
    matures after ``gestation`` successful executions, at most ``max_children`` options target one
    event and ``max_options`` options per run; the initiation classifiers' ``initiation`` settings."""

    manager: ManagerConfig = field(default_factory=lambda: ManagerConfig(replay=0))
    step_cap: int = 250
    gestation: int = 10
    max_children: int = 2
    max_options: int = 12
