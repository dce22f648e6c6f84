"""Demonstrations, the segmentation's data and one batched segmentation call.

Idle steps, those whose action is all zero, are the operator's reaction delay after a switch: the
robot at rest or coasting to rest, no command. Over them the state barely moves while the return
falls by one a step, so the return is not a function of the state there, and a model whose
features hold still (a marker not yet seen reads a constant) fits the stretch best and wins a
short segment of its own. With ``target.drop_idle`` the idle rows are not regression points: the
detector sees the moving rows only, each idle step's reward is added to the next moving row's
(the time still counts), and each idle row joins the segment of the moving row after it (the skill
it delays). docs/deviations.md, item 27.
"""

from __future__ import annotations

from dataclasses import replace

import torch
from tensordict import TensorDict
from torch import Tensor

from cst_torchrl.changepoint import ChangepointDetector
from cst_torchrl.experiments.config import PriorConfig, UBotConfig
from cst_torchrl.presets import load_preset
from cst_torchrl.regression import EvidencePrior
from cst_torchrl.skills.chain import SkillChain
from envs.ubot import demonstration_set

__all__ = ["demonstrations", "detector", "idle_steps", "regression_rows", "expand", "prior", "segment"]


def demonstrations(cfg: UBotConfig) -> tuple[list[TensorDict], Tensor]:
    """``demos.n`` demonstrations, ``demos.degraded`` of them degraded; (list of ``[T_i]``, mask ``[n]``)."""
    return demonstration_set(int(cfg.demos.n), int(cfg.demos.degraded), seed=int(cfg.seed))


def idle_steps(action: Tensor) -> Tensor:
    """``[T, 5] -> [T]`` bool: the steps with an all-zero action (no motor command)."""
    return (action == 0).all(-1)


def regression_rows(td: TensorDict, drop_idle: bool) -> tuple[Tensor, Tensor]:
    """The rows the detector sees and their rewards: ``(rows [n] long, reward [n] float64)``.

    With ``drop_idle`` the moving rows only, each carrying its own reward plus those of the idle
    steps just before it (idle steps at the very end go to the last moving row); else every row
    with its own reward."""
    r = td["next", "reward"].reshape(len(td)).double()
    moving = ~idle_steps(td["action"]) if drop_idle else torch.ones(len(td), dtype=torch.bool)
    if not moving.any():
        raise ValueError("a demonstration without a single moving step")
    rank = torch.cumsum(moving.long(), 0)
    owner = torch.where(moving, rank - 1, rank).clamp_max(int(rank[-1]) - 1)  # the next moving row
    return moving.nonzero().squeeze(-1), torch.zeros(int(rank[-1]), dtype=torch.float64).index_add_(0, owner, r)


def expand(chain: SkillChain, rows: Tensor, length: int) -> SkillChain:
    """A chain over the regression ``rows`` as a chain over all ``length`` steps: a segment runs
    from the step after the previous one's last row to its own last row (the last to the end)."""
    ends = [int(rows[s.end]) for s in chain][:-1] + [length - 1]
    starts = [0] + [e + 1 for e in ends[:-1]]
    segs = [replace(s, start=a, end=b) for s, a, b in zip(chain, starts, ends)]
    return SkillChain(segs, length, chain.log_prob)


def detector(cfg: UBotConfig) -> ChangepointDetector:
    """The detector of ``detector.preset`` (the uBot preset: the six sensorimotor abstractions,
    order-1 Fourier, k = 50, M = 60, N = 120, the exact MAP below 1,000 steps, its prior)."""
    return load_preset(cfg.detector.preset).detector()


def prior(d: PriorConfig) -> EvidencePrior:
    """An :class:`EvidencePrior` from a ``{weight_var, u, v}`` block."""
    return EvidencePrior(weight_var=float(d.weight_var), u=float(d.u), v=float(d.v))


def segment(demos: list[TensorDict], det: ChangepointDetector, cfg: UBotConfig,
            generator: torch.Generator) -> tuple[list[SkillChain], list[tuple[Tensor, Tensor]]]:
    """All demonstrations in one batched call (their regression rows, padded to the longest, with
    ``lengths`` and the motor constraint). Returns the chains over each demonstration's regression
    rows and those rows with their rewards (:func:`regression_rows`); :func:`expand` gives the
    chains over every step."""
    picked = [regression_rows(td, bool(cfg.target.drop_idle)) for td in demos]
    lengths = torch.tensor([len(rows) for rows, _ in picked])
    B, T, D = len(demos), int(lengths.max()), demos[0]["observation"].shape[-1]
    obs = torch.zeros(B, T, D, dtype=torch.float64)
    rew = torch.zeros(B, T, dtype=torch.float64)
    motor = torch.zeros(B, T, dtype=torch.long)
    for i, (td, (rows, r)) in enumerate(zip(demos, picked)):
        n = len(rows)
        obs[i, :n] = td["observation"][rows].double()
        rew[i, :n] = r
        motor[i, :n] = td["motor"][rows]
        motor[i, n:] = motor[i, n - 1]
    return det.segment(obs, rew, motor=motor, lengths=lengths, generator=generator), picked
