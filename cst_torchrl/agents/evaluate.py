"""Greedy evaluation of an agent: ``evaluate(agent, env, episodes)``, through the manager's TorchRL face."""

from __future__ import annotations

from typing import NamedTuple, Optional

import torch
from torch import Tensor

from cst_torchrl.actions import env_actions
from cst_torchrl.agents.loop import NO_CAP
from cst_torchrl.agents.rows import flat_rows
from cst_torchrl.manager import OptionManager

__all__ = ["evaluate", "EvalResult"]


def _reset_rows(env, td, done: Tensor):
    """Partial reset (``"_reset"``) of the env rows ``done [B]``. The env's reset zeroes the keys it
    does not own, so the manager's state is put back, with no option and no choice in the rows that
    start a new episode."""
    kept = td.get("cst").clone()
    td.set("_reset", done.reshape(*env.batch_size, 1).to(td.device))
    td = env.reset(td)
    td.pop("_reset", None)
    d = done.to(td.device).reshape(env.batch_size)
    for key in ("option", "option_steps", "choice"):
        old = kept.get(key)
        kept.set(key, torch.where(d, torch.full_like(old, 0 if key == "option_steps" else -1), old))
    td.set("cst", kept)
    return td


class EvalResult(NamedTuple):
    """What :func:`evaluate` returns, per env row and episode ``[B, episodes]``: ``returns``
    (float64), ``steps`` (long) and ``reached`` (bool: the episode ended at the goal: it terminated,
    or its last step's ``success_key`` holds)."""

    returns: Tensor
    steps: Tensor
    reached: Tensor


@torch.no_grad()
def evaluate(agent, env, episodes: int, max_episode_steps: Optional[int] = None, observation_key="observation",
             seed: int = 0, success_key=None) -> EvalResult:
    """Run ``episodes`` greedy episodes of ``agent`` in every row of ``env``, learning nothing.

    ``agent``: a :class:`~cst_torchrl.agents.CSTAgent` or :class:`~cst_torchrl.agents.FlatAgent`,
    trained (its ``manager``: ``train(...).agent`` or :func:`~cst_torchrl.agents.load_agent`) or
    not (then built for one run per env row with the generator seeded by ``seed``: a CST agent's
    options as initialised from the demonstrations). The episodes run under TorchRL's
    ``set_exploration_type(DETERMINISTIC)`` (epsilon 0 at both levels); the agent's generator is
    left as it was. The actions go in the env's encoding (``Categorical`` or ``OneHot``), whichever
    the agent was built on; another number of actions is refused (:func:`~cst_torchrl.actions.env_actions`).
    The env's batch is the learners' ``num_runs * envs_per_run`` rows (or
    unbatched for one); seed it for reproducible starts. ``success_key``: the next tensordict's bool
    key of the task's goal, as :func:`~cst_torchrl.agents.train` takes it (``None``: ``"terminated"``)."""
    if isinstance(agent, OptionManager):
        raise TypeError("evaluate takes the agent (a CSTAgent or FlatAgent; train(...).agent holds its trained "
                        "learners), not its OptionManager")
    manager = getattr(agent, "manager", None)
    if manager is None:
        rows = tuple(env.batch_size)
        manager = agent.build(rows[0] if rows else 1, env_actions(env.action_spec),
                              torch.Generator().manual_seed(int(seed)))
    rng = manager.generator.get_state()
    try:
        return _greedy_episodes(manager, env, episodes, NO_CAP if max_episode_steps is None else max_episode_steps,
                                observation_key, success_key)
    finally:
        manager.generator.set_state(rng)


def _greedy_episodes(manager: OptionManager, env, episodes: int, max_episode_steps: int, observation_key,
                     success_key) -> EvalResult:
    """:func:`evaluate`'s episodes, acted by ``manager``."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    B = manager.num_runs * manager.envs_per_run
    if tuple(env.batch_size) not in ((B,),) and not (tuple(env.batch_size) == () and B == 1):
        raise ValueError(f"env batch size {tuple(env.batch_size)}: this agent acts in {B} rows "
                         f"({manager.num_runs} runs x {manager.envs_per_run} envs per run)")
    actions = env_actions(env.action_spec, manager)  # another count or a continuous env: refused before any step
    dev = manager.q.weight.device
    returns = torch.full((B, episodes), float("nan"), dtype=torch.float64)
    steps = torch.zeros(B, episodes, dtype=torch.long)
    reached = torch.zeros(B, episodes, dtype=torch.bool)
    count = torch.zeros(B, dtype=torch.long)
    ret, length = torch.zeros(B, dtype=torch.float64), torch.zeros(B, dtype=torch.long)
    td = env.reset()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        while bool((count < episodes).any()):
            td = manager(td.to(dev)).to(env.device)
            act = actions.encode(td.get(("cst", "action")))  # in the env's encoding, whatever the agent was built on
            td.set("action", act.reshape(tuple(env.batch_size) + tuple(act.shape[td.get(("cst", "action")).dim():])))
            td = env.step(td)
            nxt = td.get("next")
            ret += flat_rows(nxt, "reward", B).cpu().double()
            length += 1
            goal = flat_rows(nxt, "terminated" if success_key is None else success_key, B).cpu().bool()
            done = flat_rows(nxt, "terminated", B).cpu().bool() | flat_rows(nxt, "done", B).cpu().bool() \
                | (length >= max_episode_steps)
            td = env.step_mdp(td)
            fin = done & (count < episodes)
            i = fin.nonzero().squeeze(-1)
            returns[i, count[i]], steps[i, count[i]], reached[i, count[i]] = ret[i], length[i], goal[i]
            count += fin.long()
            if bool(done.any()):
                ret, length = torch.where(done, 0.0, ret), torch.where(done, 0, length)
                td = _reset_rows(env, td, done)
    return EvalResult(returns, steps, reached)
