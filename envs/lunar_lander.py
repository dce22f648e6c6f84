"""Gymnasium's ``LunarLander-v3`` (discrete actions) for ``cst-torchrl train``: the env with a
landing signal, and gymnasium's own ``heuristic`` controller as the demonstrator. Knows nothing of CST.

A *landing* (:func:`landed`) is an episode that ends with the lander at rest on the pad:

* at rest: the step terminates with gymnasium's +100, the reward it gives when the lander's body
  falls asleep (a crash, or leaving the screen, terminates with -100 instead);
* on the pad: ``|x| <= 0.2`` in the observation's units, between the two flags (the pad is world
  ``x`` 8 to 12 of a 20-wide screen, and the observation's ``x`` is ``(x_world - 10) / 10``).

Gymnasium's leg-contact flags (observation columns 6 and 7) are not part of the rule: at rest they
are unreliable (the heuristic's rest on the pad from ``reset(seed=0)`` and ``seed=7`` ends with both
flags 0, ``seed=11`` with one), so a rule that asked for both legs would miss landings.
The heuristic lands on the pad from 82% of the starts of seeds 0-199 by this rule; it comes to
rest off the pad from 11% and crashes (or times out at 1,000 steps) from 7%.
"""

from __future__ import annotations

import gymnasium
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical
from torchrl.envs import GymEnv, Transform, TransformedEnv

__all__ = ["ENV_ID", "PAD_HALF_WIDTH", "REST_REWARD", "landed", "LandingSuccess", "make_env", "demonstrate"]

ENV_ID = "LunarLander-v3"
PAD_HALF_WIDTH = 0.2  # the pad's half width in the observation's x (world units 2 of the scale 10)
REST_REWARD = 100.0   # gymnasium's reward on the step the lander comes to rest (assigned, not added)


def landed(observation: torch.Tensor, reward: torch.Tensor, terminated: torch.Tensor) -> torch.Tensor:
    """Whether each step ends the episode at rest on the pad (module docstring): ``observation
    [..., 8]`` (the step's next observation), ``reward [..., 1]``, ``terminated [..., 1]`` ->
    bool ``[..., 1]``."""
    on_pad = observation[..., :1].abs() <= PAD_HALF_WIDTH
    return terminated.bool() & (reward == REST_REWARD) & on_pad


class LandingSuccess(Transform):
    """Writes the bool ``success`` ``[*batch, 1]`` of :func:`landed` into each step's next
    tensordict (``False`` at reset). Put it right on the ``GymEnv``, before any transform that
    changes the reward: it reads gymnasium's own +100."""

    def __init__(self, key: str = "success"):
        super().__init__(in_keys=["observation", "reward", "terminated"], out_keys=[key])
        self.key = key

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict.set(self.key, landed(next_tensordict["observation"], next_tensordict["reward"],
                                                    next_tensordict["terminated"]))

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset.set(self.key, torch.zeros(*tensordict_reset.batch_size, 1, dtype=torch.bool))

    def transform_observation_spec(self, observation_spec):
        observation_spec[self.key] = Categorical(2, shape=(*observation_spec.shape, 1), dtype=torch.bool)
        return observation_spec


def make_env(**kwargs) -> TransformedEnv:
    """``LunarLander-v3`` through TorchRL's ``GymEnv`` (one-hot actions, the env's 1,000-step
    limit), with :class:`LandingSuccess`; ``kwargs`` go to ``GymEnv`` (``continuous`` is refused:
    CST's agents take discrete actions)."""
    if kwargs.get("continuous"):
        raise ValueError("LunarLander: continuous=True has no discrete actions for CST's agents")
    return TransformedEnv(GymEnv(ENV_ID, **kwargs), LandingSuccess())


def _episode(env, seed: int):
    """One heuristic episode from ``reset(seed=seed)``: observations, actions, rewards, whether it landed."""
    from gymnasium.envs.box2d.lunar_lander import heuristic

    o, _ = env.reset(seed=seed)
    obs, act, rew, term, trunc = [], [], [], False, False
    while not (term or trunc):
        a = int(heuristic(env, o))
        obs.append(o)
        act.append(a)
        o, r, term, trunc, _ = env.step(a)
        rew.append(r)
    ok = bool(landed(torch.from_numpy(o), torch.tensor([float(r)]), torch.tensor([term])))
    return obs, act, rew, ok


def demonstrate(n: int = 10, seed: int = 0) -> list[TensorDict]:
    """``n`` landings of gymnasium's heuristic: the episodes from ``reset(seed=seed)``,
    ``seed + 1``, ... that land (:func:`landed`; the others, 18% of starts, are skipped: a crash
    or a rest off the pad demonstrates no landing). TensorDicts ``[T]`` with ``observation [T, 8]``
    (float64), ``action [T]`` (long, 0-3), ``("next", "reward") [T, 1]`` (float64), and
    ``("next", "done")`` / ``"terminated"`` / ``"success"`` ``[T, 1]`` (true at the last step)."""
    if n < 1:
        raise ValueError(f"demonstrate: n must be at least 1, got {n}")
    env = gymnasium.make(ENV_ID)
    out, k = [], seed
    while len(out) < n:
        if k - seed >= 5 * n:
            raise RuntimeError(f"the heuristic landed only {len(out)} times from seeds {seed}..{k - 1}")
        obs, act, rew, ok = _episode(env, k)
        if ok:
            T = len(obs)
            end = torch.zeros(T, 1, dtype=torch.bool)
            end[-1] = True
            out.append(TensorDict({"observation": torch.from_numpy(np.stack(obs)).double(), "action": torch.tensor(act),
                                   "next": {"reward": torch.tensor(rew, dtype=torch.float64)[:, None], "done": end,
                                            "terminated": end.clone(), "success": end.clone()}}, [T]))
        k += 1
    env.close()
    return out
