"""Regressed skills replayed in ``UBotEnv`` from perturbed start poses, all trials in one batch.

Each robot runs the skills a..f in sequence, each until its stopping condition
(``envs.ubot.skill_stopped``, the next skill's initiation set, at the config's ``stop`` distances)
or ``replay.time_factor`` times its longest demonstrated segment. A skill SUCCEEDS in a trial when
it reaches its stopping condition within that limit, starting where the previous skill stopped
(a trial whose earlier skill failed counts as a failure of every later one). "Demonstrations
needed" for skill s: the smallest n such that, with s fit from the first n segments of its node and
every other skill from all of them, s succeeds in at least ``replay.success`` of
``replay.trials`` trials.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict
from torch import Tensor
from torchrl.envs.utils import step_mdp
from tqdm.auto import tqdm

from cst_torchrl.basis import FourierBasis
from cst_torchrl.experiments.config import UBotConfig
from cst_torchrl.experiments.ubot.policies import SkillData, fit_skill
from envs.ubot import MOTOR_ACTION_COLUMNS, UBotEnv, skill_stopped

__all__ = ["start_poses", "run_replay", "replay_experiment"]


def start_poses(cfg: UBotConfig, perturbation: list[float], generator: torch.Generator) -> Tensor:
    """``[replay.trials, 3]`` start poses: ``replay.start_pose`` plus uniform +-``perturbation``
    (x m, y m, heading rad)."""
    u = torch.rand(int(cfg.replay.trials), 3, generator=generator) * 2 - 1
    return torch.tensor(list(cfg.replay.start_pose), dtype=torch.float32) + torch.tensor(list(perturbation)) * u


def _act(skills: list[SkillData], bases: list[FourierBasis], weights: list[Tensor], obs: Tensor, skill: Tensor,
         active: Tensor) -> Tensor:
    """Each active robot's action ``[R, 5]`` from its current skill's policy (clipped to [-1, 1])."""
    action = torch.zeros(obs.shape[0], 5, dtype=torch.float64)
    for k, s in enumerate(skills):
        rows = (active & (skill == k)).nonzero().squeeze(-1)
        if len(rows):
            a = torch.einsum("rm,rma->ra", bases[k](s.abstraction(obs[rows])), weights[k][rows]).clamp(-1.0, 1.0)
            action[rows[:, None], torch.tensor(MOTOR_ACTION_COLUMNS[s.motor])] = a
    return action


def run_replay(skills: list[SkillData], weights: list[Tensor], poses: Tensor, limits: list[int], cfg: UBotConfig,
               record: int = 0, progress: bool = False) -> dict:
    """Roll out ``R`` robots, each running skills 0..K-1 in sequence with its own weights.

    Args:
        weights: ``weights[k] [R, m_k, a_k]``, robot r's policy weights for skill k.
        poses: ``[R, 3]`` start poses. limits: step limit of each skill.
        record: the base path of the first ``record`` robots is kept.

    Returns:
        ``reached [R, K]`` bool (skill k's stopping condition reached within its limit), ``steps
        [R, K]`` (steps skill k ran) and, with ``record``, ``path [record, t, 3]`` and ``labels
        [record, t]`` (the skill running, -1 once stopped).
    """
    R, K = poses.shape[0], len(skills)
    env = UBotEnv(batch_size=(R,), seed=int(cfg.replay.seed), max_steps=sum(limits) + 10,
                  noise_scale=float(cfg.replay.noise_scale))
    bases = [FourierBasis(s.abstraction.dim, int(cfg.policy.order)) for s in skills]
    motors, limit = torch.tensor([s.motor for s in skills]), torch.tensor(limits)
    stop = dict(a_door=float(cfg.stop.a_door_distance), c_orange=float(cfg.stop.c_orange_distance),
                e_panel=float(cfg.stop.e_panel_distance), door_open_angle=env.world.door_open_angle)
    td = env.reset(TensorDict(start_pose=poses, batch_size=[R]))
    skill = torch.zeros(R, dtype=torch.long)
    t_in = torch.zeros(R, dtype=torch.long)
    active = torch.ones(R, dtype=torch.bool)
    reached = torch.zeros(R, K, dtype=torch.bool)
    steps = torch.zeros(R, K, dtype=torch.long)
    rows = torch.arange(R)
    path, lab = [], []
    bar = tqdm(total=sum(limits), desc="replay steps", unit="step", disable=not progress, leave=False)
    while active.any():
        if record:
            path.append(td["pose"][:record].clone())
            lab.append(torch.where(active[:record], skill[:record], -1))
        td.set("action", _act(skills, bases, weights, td["observation"].double(), skill, active).float())
        td.set("motor", motors[skill.clamp_max(K - 1)])
        td = env.step(td)
        nxt = td["next"]
        t_in = t_in + active.long()
        idx = skill.clamp_max(K - 1)
        done = active & skill_stopped(idx, nxt["observation"], nxt["door_angle"].reshape(R),
                                      nxt["terminated"].reshape(R), **stop)
        steps[rows, idx] = torch.where(active, t_in, steps[rows, idx])
        reached[rows, idx] |= done
        skill = torch.where(done, skill + 1, skill)
        t_in = torch.where(done, 0, t_in)
        timeout = active & ~done & (t_in >= limit[idx])
        active = active & ~timeout & (skill < K) & ~nxt["truncated"].reshape(R)
        td = step_mdp(td, keep_other=False, exclude_action=True)
        bar.update(1)
    bar.close()
    out = {"reached": reached, "steps": steps}
    if record:
        out["path"], out["labels"] = torch.stack(path, 1), torch.stack(lab, 1)
    return out


def replay_experiment(skills: list[SkillData], cfg: UBotConfig, perturbation: list[float],
                      progress: bool = False) -> dict:
    """Replay with every skill fit from all its segments, and the "demonstrations needed" curves,
    all in one batch of ``(1 + sum_k n_k) x trials`` robots (start poses perturbed by
    ``perturbation``). The policy folds and the start poses come from generators seeded by
    ``seed`` and ``replay.seed``."""
    r = cfg.replay
    trials, need, K = int(r.trials), int(r.success), len(skills)

    def fit(k: int, n: int | None):
        return fit_skill(skills[k], n, cfg, torch.Generator().manual_seed(int(cfg.seed) + 17 * k))

    full = [fit(k, None) for k in range(K)]
    counts = [min(len(s.observations), int(r.max_demos)) for s in skills]
    partial = {(k, n): fit(k, n) for k in range(K) for n in range(1, counts[k] + 1)}
    groups = [None, *partial]  # None: every skill from all its segments
    poses = start_poses(cfg, perturbation, torch.Generator().manual_seed(int(r.seed)))
    weights = [torch.stack([partial[g].weight if g is not None and g[0] == k else full[k].weight for g in groups])
               .repeat_interleave(trials, 0) for k in range(K)]
    limits = [int(math.ceil(float(r.time_factor) * s.max_length)) for s in skills]
    res = run_replay(skills, weights, poses.repeat(len(groups), 1), limits, cfg, record=trials, progress=progress)
    reached = res["reached"].view(len(groups), trials, K)
    curves = [[int(reached[groups.index((k, n)), :, k].sum()) for n in range(1, counts[k] + 1)] for k in range(K)]
    return {
        "trials": trials, "success_threshold": need, "time_limits": limits, "perturbation": list(perturbation),
        "start_poses": poses.tolist(),
        "full": {"success": reached[0].sum(0).tolist(), "task_success": int(reached[0].all(-1).sum()),
                 "steps": res["steps"][:trials].tolist(), "demos_used": [len(s.observations) for s in skills],
                 "lambda": [p.fit.lam for p in full]},
        "success_by_demos": curves,
        "demos_needed": [next((n for n, c in enumerate(curve, 1) if c >= need), None) for curve in curves],
        "_path": res["path"], "_labels": res["labels"],
    }
