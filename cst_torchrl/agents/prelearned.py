"""Pre-learned skills, the paper's third Figure-4 agent: options from ``250`` episodes of skill chaining.

:func:`prelearn` runs skill chaining for ``episodes`` episodes per run and keeps the trained agents
in one file of the saved-agent format (:func:`~cst_torchrl.agents.save_agent`), cached under
``cache_dir`` by a hash of everything that determines the result (the agent's settings and
abstraction, its demonstrations, the env's name, runs, episodes, seed, episode cap): a rerun with
the same inputs loads the file instead of training. :class:`PrelearnedAgent` starts new agents
from such a file: each run keeps its own options (policies, initiation sets, gestation state) and
gets a fresh manager (every choice at ``initial_value``), then goes on with skill chaining.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import torch

from cst_torchrl.actions import DiscreteActions
from cst_torchrl.agents.loop import train
from cst_torchrl.agents.saved import load_agent, save_agent
from cst_torchrl.agents.skill_chaining import SkillChainingAgent
from cst_torchrl.manager import OptionManager

__all__ = ["prelearn", "prelearn_key", "PrelearnedAgent", "PRELEARN_VERSION"]

#: Part of the cache key: bump it when a code change alters what skill chaining learns.
PRELEARN_VERSION = 3  # 3: the options learn off-policy (skills.growing.GrowingOptionSet.learn)


def prelearn_key(agent: SkillChainingAgent, env_id: str, runs: int, episodes: int, seed: int,
                 max_episode_steps: Optional[int], envs_per_run: int) -> str:
    """The cache key (hex sha256, 16 digits) of a :func:`prelearn` call."""
    ab = agent.abstraction
    demos = hashlib.sha256()
    for d in agent.demonstrations or ():
        for k in ("observation", "action", "reward"):
            demos.update(torch.as_tensor(d[k]).double().contiguous().numpy().tobytes())
    spec = {"version": PRELEARN_VERSION, "config": dataclasses.asdict(agent.config), "demos": demos.hexdigest(),
            "abstraction": [ab.name, list(ab.columns), list(ab.low), list(ab.high)], "env": env_id, "runs": runs,
            "episodes": episodes, "seed": seed, "max_episode_steps": max_episode_steps, "envs_per_run": envs_per_run}
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:16]


def prelearn(agent: SkillChainingAgent, env, runs: int, episodes: int = 250, seed: int = 0, *, cache_dir,
             env_id: str, max_episode_steps: Optional[int] = None, envs_per_run: int = 1, progress: bool = False,
             logger=None) -> Path:
    """``runs`` skill-chaining agents trained for ``episodes`` episodes each on ``env`` (batch
    ``runs * envs_per_run``, seeded here with ``seed``), saved as
    ``cache_dir/prelearned-<key>.pt``; the file is reused when it exists. ``env_id`` names the env
    in the key (e.g. the PinBall layout); ``progress`` and ``logger`` as :func:`train`'s. Returns the file's path."""
    path = Path(cache_dir) / f"prelearned-{prelearn_key(agent, env_id, runs, episodes, seed, max_episode_steps, envs_per_run)}.pt"
    if path.exists():
        load_agent(path)  # a corrupt cache entry is a one-line error, not a silent retrain
        return path
    env.set_seed(seed)
    res = train(agent, env, episodes, runs, seed, envs_per_run=envs_per_run, max_episode_steps=max_episode_steps,
                progress=progress, logger=logger)
    path.parent.mkdir(parents=True, exist_ok=True)
    return save_agent(path, agent, res.manager)


@dataclass
class PrelearnedAgent(SkillChainingAgent):
    """Skill-chaining agents that start from the options of a :func:`prelearn` file ``source``
    (run ``r`` from the file's run ``r``) with a fresh manager. Make one with :meth:`from_file`."""

    source: Path = None
    name: str = "prelearned"

    def __post_init__(self):
        if self.source is None:
            raise ValueError("PrelearnedAgent needs the source file of prelearn (PrelearnedAgent.from_file(path))")

    @classmethod
    def from_file(cls, source, name: str = "prelearned") -> "PrelearnedAgent":
        agent, _ = load_agent(source)
        return cls(agent.abstraction, agent.config, source=Path(source), name=name)

    def build(self, runs: int, actions: DiscreteActions | int, generator: torch.Generator, envs_per_run: int = 1,
              device=None, initialise: bool = True) -> OptionManager:
        """The file's options for ``runs`` runs under a fresh manager (``initialise`` has nothing
        more to do: no replay, the options come learnt)."""
        _, saved = load_agent(self.source)
        n = actions if isinstance(actions, int) else actions.n
        rows = saved.options.recent.shape[0]
        if (saved.num_runs, saved.num_actions, rows) != (runs, n, runs * envs_per_run):
            raise ValueError(f"{self.source}: pre-learned for {saved.num_runs} runs of {saved.num_actions} actions "
                             f"({rows} env rows), asked {runs} runs of {n} ({runs * envs_per_run} env rows)")
        saved.options.generator = generator
        manager = self.fresh_manager(saved.options, runs, actions, generator, envs_per_run)
        return manager.to(device) if device is not None else manager
