"""Skill chaining (Konidaris & Barto 2009), the baseline of the paper's Figure 4, on CST's learners and loop.

The goal is the first target event. When a run first enters a target event from a state outside
every initiation set of its options, it creates an option to reach it; after a gestation period
(``gestation`` successful executions) the option's learned initiation set becomes a target event
in turn, so the options chain back from the goal, and branch into a tree where one event gets
several options (:class:`~cst_torchrl.skills.growing.GrowingOptionSet`). The options learn by
Q-learning over an order-3 Fourier basis of their abstraction (PinBall: the full state),
off-policy: every step updates each option whose initiation set holds there, executing or not; the
manager by SMDP Sarsa over the primitives and the options whose initiation set holds: the same
:class:`~cst_torchrl.manager.OptionManager` and :func:`~cst_torchrl.agents.train` loop as CST.

With ``config.manager.replay > 0`` the manager first learns from ``replay`` passes of experience
replay of whole ``demonstrations`` as primitive transitions (Sarsa, last transition first), the
paper's "experience replay on the overall task value function, then skill chaining".
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Optional, Sequence

import torch
from torch import Tensor

from cst_torchrl.actions import DiscreteActions
from cst_torchrl.agents.config import SkillChainingConfig
from cst_torchrl.basis import Abstraction
from cst_torchrl.manager import OptionManager
from cst_torchrl.skills.growing import GrowingOptionSet

__all__ = ["SkillChainingAgent", "demonstrated_transitions"]


def demonstrated_transitions(demonstrations: Sequence[dict]) -> tuple[Tensor, ...]:
    """Whole demonstrations ``[{"observation" [T, D], "action" [T], "reward" [T]}, ...]`` (each
    ending at the goal) as one-step transitions, last first: ``(obs [n, D], action [n], reward [n],
    duration [n] (ones), next_obs [n, D], next_action [n], terminal [n])``."""
    cols = [[] for _ in range(7)]
    for d in demonstrations:
        x, a, r = (torch.as_tensor(d[k]) for k in ("observation", "action", "reward"))
        T = x.shape[0]
        if a.shape[0] != T or r.reshape(-1).shape[0] != T or T == 0:
            raise ValueError(f"a demonstration needs as many actions and rewards as observations ({T})")
        nxt = torch.arange(1, T + 1).clamp(max=T - 1)  # the last step is terminal: its next state is unused
        vals = (x.double(), a.long(), r.reshape(-1).double(), torch.ones(T, dtype=torch.long), x[nxt].double(),
                a[nxt].long(), torch.arange(T) == T - 1)
        for c, v in zip(cols, vals):
            c.append(v)
    return tuple(torch.cat(c).flip(0) for c in cols)


@dataclass
class SkillChainingAgent:
    """Skill-chaining agents of ``config`` over ``abstraction`` (options and manager alike);
    :meth:`build` makes the learners of ``R`` runs, each growing its own options.

    Args:
        abstraction: the options' and the manager's view of the observation (PinBall: full state).
        config: :class:`~cst_torchrl.agents.SkillChainingConfig`.
        demonstrations: whole trajectories for the manager's replay (needed when
            ``config.manager.replay > 0``), as :func:`demonstrated_transitions` takes them.
        demonstration_runs: per trajectory, the runs that replay it (``None``: every run), e.g.
            the Figure-4 runs of each demonstration pair in one batch.
        manager: the trained learners (in the agent that :func:`~cst_torchrl.agents.train` returns
            and :func:`~cst_torchrl.agents.load_agent` loads; ``None`` before training).
    """

    abstraction: Abstraction
    config: SkillChainingConfig = field(default_factory=SkillChainingConfig)
    demonstrations: Optional[Sequence[dict]] = field(default=None, repr=False)
    demonstration_runs: Optional[Sequence[Sequence[int]]] = field(default=None, repr=False)
    name: str = "skill_chaining"
    manager: Optional[OptionManager] = field(default=None, repr=False, compare=False)

    @classmethod
    def after_replay(cls, abstraction: Abstraction, demonstrations: Sequence[dict],
                     config: Optional[SkillChainingConfig] = None, passes: int = 10,
                     demonstration_runs: Optional[Sequence[Sequence[int]]] = None) -> "SkillChainingAgent":
        """Replay + skill chaining (the paper's fifth agent): ``config`` (default
        :class:`SkillChainingConfig`) with ``passes`` of replay of ``demonstrations`` (each into
        its ``demonstration_runs``, default every run) into the manager first (10: the CST paper's
        episodes of replay for its skill policies)."""
        c = SkillChainingConfig() if config is None else config
        c = dataclasses.replace(c, manager=dataclasses.replace(c.manager, replay=int(passes)))
        return cls(abstraction, c, list(demonstrations), None if demonstration_runs is None else
                   [list(w) for w in demonstration_runs], name="replay_skill_chaining")

    def options(self, runs: int, num_actions: int, generator: torch.Generator,
                envs_per_run: int = 1) -> GrowingOptionSet:
        """An empty :class:`GrowingOptionSet` of ``runs`` runs (``envs_per_run`` env rows each),
        drawing from ``generator``."""
        c = self.config
        ab = self.abstraction
        return GrowingOptionSet(runs, ab, max(ab.columns) + 1, c, num_actions=num_actions, capacity=c.max_options,
                                step_cap=c.step_cap, gestation=c.gestation, max_children=c.max_children,
                                rows=runs * envs_per_run, generator=generator)

    def fresh_manager(self, options: GrowingOptionSet, runs: int, actions: DiscreteActions | int, generator: torch.Generator,
                envs_per_run: int = 1) -> OptionManager:
        """A fresh manager (no replay) over ``options``; its choices start at ``initial_value``, or
        at the paper's 0 where it is ``None`` (skill chaining has no tree of demonstrations to read
        the lowest return of, :meth:`ManagerConfig.for_tree <cst_torchrl.agents.ManagerConfig.for_tree>`)."""
        m = self.config.manager
        if m.initial_value is None:
            m = dataclasses.replace(m, initial_value=0.0)
        return OptionManager(options, self.abstraction, runs, m, actions=actions, envs_per_run=envs_per_run,
                             generator=generator)

    def build(self, runs: int, actions: DiscreteActions | int, generator: torch.Generator, envs_per_run: int = 1,
              device=None, initialise: bool = True) -> OptionManager:
        """The learners of ``runs`` runs (``envs_per_run`` env rows each) over the env's primitive
        ``actions``, drawing from ``generator``, on ``device``; no options yet; the manager's replay
        of the demonstrations when configured (``initialise=False``: none, for loading weights)."""
        replay = self.config.manager.replay and initialise
        if replay and not self.demonstrations:
            raise ValueError("skill chaining with manager replay needs the demonstrations")
        num_actions = actions if isinstance(actions, int) else actions.n
        manager = self.fresh_manager(self.options(runs, num_actions, generator, envs_per_run), runs, actions, generator,
                                     envs_per_run)
        if replay:
            for replay_runs, demos in self.replay_sets(runs):
                manager.replay(*demonstrated_transitions(demos), passes=self.config.manager.replay,
                               runs=torch.tensor(replay_runs))
        return manager.to(device) if device is not None else manager

    def replay_sets(self, runs: int) -> list[tuple[list[int], list[dict]]]:
        """``(runs, trajectories)`` of each set of runs that replays the same demonstrations, in
        the trajectories' order (``demonstration_runs``; ``None``: all of them, every run)."""
        who = self.demonstration_runs or [range(runs)] * len(self.demonstrations)
        if len(who) != len(self.demonstrations) or any(not 0 <= r < runs for w in who for r in w):
            raise ValueError(f"demonstration_runs: one list of runs in [0, {runs}) per demonstration "
                             f"({len(self.demonstrations)})")
        sets: dict[tuple, list] = {}
        for d, w in zip(self.demonstrations, who):
            sets.setdefault(tuple(w), []).append(d)
        return [(list(w), ds) for w, ds in sets.items()]
