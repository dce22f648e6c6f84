"""A scripted demonstrator for Gymnasium's ``MountainCar-v0``: energy pumping.

The car pushes in the direction it is moving (action 2, right, when the velocity is >= 0; action 0,
left, otherwise), which swings it higher each time until it reaches the goal (position >= 0.5),
in about 115-125 steps from the env's starts. Knows nothing of CST.
"""

from __future__ import annotations

import gymnasium
import numpy as np
import torch
from tensordict import TensorDict

__all__ = ["energy_pumping", "demonstrate"]


def energy_pumping(observation) -> int:
    """The action for an observation ``(position, velocity)``."""
    return 2 if float(observation[1]) >= 0.0 else 0


def demonstrate(n: int = 4, seed: int = 0) -> list[TensorDict]:
    """``n`` episodes of energy pumping from ``reset(seed=seed + k)``: TensorDicts ``[T]`` with
    ``observation [T, 2]`` (float64), ``action [T]`` (long), ``("next", "reward") [T, 1]`` and
    ``("next", "done")`` / ``("next", "terminated")`` (true at the last step)."""
    env = gymnasium.make("MountainCar-v0")
    out = []
    for k in range(n):
        o, _ = env.reset(seed=seed + k)
        obs, act, rew, term = [], [], [], False
        while not term:
            a = energy_pumping(o)
            obs.append(o)
            act.append(a)
            o, r, term, trunc, _ = env.step(a)
            rew.append(r)
            if trunc and not term:
                raise RuntimeError(f"energy pumping did not reach the goal from seed {seed + k}")
        T = len(obs)
        done = torch.zeros(T, 1, dtype=torch.bool)
        done[-1] = True
        out.append(TensorDict({"observation": torch.from_numpy(np.stack(obs)).double(), "action": torch.tensor(act),
                               "next": {"reward": torch.tensor(rew, dtype=torch.float64)[:, None], "done": done,
                                        "terminated": done.clone()}}, [T]))
    return out
