"""A skill's training rows and its regressed policy (appendix B: ridge over an order-5 Fourier
basis of the skill's abstraction, straight to the action, lambda by 10-fold cross-validation)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict
from torch import Tensor

from cst_torchrl.basis import Abstraction, Model
from cst_torchrl.experiments.config import UBotConfig
from cst_torchrl.skills.chain import SkillChain
from cst_torchrl.skills.policy import RegressedPolicy, fit_policy
from cst_torchrl.skills.tree import SkillTree
from cst_torchrl.experiments.ubot.data import idle_steps
from envs.ubot import MOTOR_ACTION_COLUMNS

__all__ = ["SkillData", "skill_data", "fit_skill"]


@dataclass
class SkillData:
    """Training rows of one skill node, one pair per demonstration segment, in demonstration order.

    observations[k]: ``[n_k, 19]``; actions[k]: ``[n_k, a]`` the action part of the skill's motor
    abstraction (base: v, omega; hand: 3-D velocity); idle[k]: ``[n_k]`` bool (no command);
    demos[k]: the segment's demonstration index.
    """

    node: int
    abstraction: Abstraction
    observations: list[Tensor]
    actions: list[Tensor]
    idle: list[Tensor]
    demos: list[int]

    @property
    def motor(self) -> int:
        return int(self.abstraction.motor)

    @property
    def max_length(self) -> int:
        """Steps of the longest demonstrated segment."""
        return max(len(o) for o in self.observations)


def skill_data(tree: SkillTree, node_id: int, keep: list[int], demos: list[TensorDict],
               chains: list[SkillChain], models: list[Model]) -> SkillData:
    """The steps of the segments assigned to ``node_id`` (``keep[k]``: demonstration of tree chain
    k; ``chains``: every demonstration's chain over all its steps)."""
    node = tree.nodes[node_id]
    ab = models[node.model].abstraction
    cols = list(MOTOR_ACTION_COLUMNS[ab.motor])
    obs, act, idle, who = [], [], [], []
    for k, j in sorted(node.members):
        seg, td = chains[keep[k]][j], demos[keep[k]]
        rows = slice(seg.start, seg.end + 1)
        obs.append(td["observation"][rows].double())
        act.append(td["action"][rows][:, cols].double())
        idle.append(idle_steps(td["action"][rows]))
        who.append(keep[k])
    return SkillData(node_id, ab, obs, act, idle, who)


def fit_skill(data: SkillData, n: int | None, cfg: UBotConfig, generator: torch.Generator) -> RegressedPolicy:
    """The policy regressed from the first ``n`` segments (all with ``None``); ``generator`` draws
    the cross-validation folds. With ``policy.drop_idle`` idle rows are left out: kept, they teach
    the policy to rest where the skill starts, a fixed point it never leaves."""
    n = len(data.observations) if n is None else n
    X, Y = torch.cat(data.observations[:n]), torch.cat(data.actions[:n])
    if cfg.policy.drop_idle:
        moving = ~torch.cat(data.idle[:n])
        X, Y = X[moving], Y[moving]
    a = Y.shape[1]
    return fit_policy(X, Y, data.abstraction, order=int(cfg.policy.order), folds=int(cfg.policy.folds),
                      generator=generator, low=-torch.ones(a), high=torch.ones(a))
