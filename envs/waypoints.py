"""Waypoints: a small multi-phase task (visit A, then B, then reach the goal) as a batched TorchRL env.

A point moves in the unit square by ``step`` per action (0 = +x, 1 = +y, 2 = -x, 3 = -y). Its
task has three phases in sequence: reach waypoint A, then waypoint B, then the goal (each within
``radius``); reaching the goal terminates the episode. Reward -1 a step, ``goal_reward`` at the
goal. ``scripted_action`` demonstrates it (greedy moves toward the current target, a random action
with probability ``eps``): about 155 steps an episode with the defaults, phases switching near
steps 52 and 104, so a segmenter should find three skills.

The observation is the position and the distance to each target, ``(x, y, d_a, d_b, d_goal)``
(distances over ``sqrt 2``, in ``[0, 1]``); the phase is not observed. :data:`ABSTRACTIONS` are the
three distances: the return of each phase is (nearly) linear in the distance to its target and in
no other distance over the whole phase, so each phase is one skill with its own abstraction, as the
uBot's skills are.

Keys (shapes for ``batch_size = bs``): ``"observation"`` ``(*bs, 5)``; ``"phase"`` ``(*bs,)`` int64
(0, 1, 2: the ground truth of the skill being done); ``"position"`` ``(*bs, 2)``; ``"action"``
``(*bs,)``; ``("next", "reward")`` ``(*bs, 1)``; ``"done"``, ``"terminated"``, ``"truncated"``
(``max_steps``) ``(*bs, 1)``.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

__all__ = ["WaypointsEnv", "scripted_action", "ABSTRACTIONS"]

#: The distance to each target (observation columns 2, 3, 4), one abstraction per phase, as plain
#: data (``cst_torchrl.basis.Abstraction.from_dict`` reads each).
ABSTRACTIONS = tuple({"name": f"to-{name}", "columns": [col], "low": [-1.0], "high": [1.0], "motor": None}
                     for col, name in ((2, "a"), (3, "b"), (4, "goal")))

#: Move of actions 0..3 in units of ``step``.
MOVES = ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))


class WaypointsEnv(EnvBase):
    """``B`` points, each doing the three phases, stepped in one set of tensor ops.

    Args:
        batch_size: ``()`` or ``(B,)`` (any shape).
        start, waypoint_a, waypoint_b, goal: ``(x, y)`` positions; starts are jittered by
            ``+-start_jitter`` per coordinate.
        step: distance moved per action; radius: how close counts as reaching a target.
        goal_reward: reward of the step that reaches the goal (other steps: -1).
        max_steps: truncation; seed: of the env's ``torch.Generator`` (start jitter).
    """

    def __init__(self, batch_size=(), start=(0.15, 0.15), waypoint_a=(0.15, 0.85), waypoint_b=(0.85, 0.85),
                 goal=(0.85, 0.15), start_jitter: float = 0.03, step: float = 0.0145, radius: float = 0.05,
                 goal_reward: float = 100.0, max_steps: int = 400, dtype: torch.dtype = torch.float32,
                 device="cpu", seed: int | None = None):
        super().__init__(device=device, batch_size=torch.Size(batch_size))
        self.targets = torch.tensor([waypoint_a, waypoint_b, goal], dtype=torch.float64, device=self.device)
        self.start = torch.tensor(start, dtype=torch.float64, device=self.device)
        self.moves = torch.tensor(MOVES, dtype=torch.float64, device=self.device)
        self.start_jitter, self.step_size, self.radius = start_jitter, step, radius
        self.goal_reward, self.max_steps, self.dtype = goal_reward, max_steps, dtype
        self._generator = torch.Generator()
        self._generator.seed() if seed is None else self._generator.manual_seed(seed)
        bs = self.batch_size
        self.observation_spec = Composite(
            observation=Bounded(0.0, 1.0, shape=(*bs, 5), dtype=dtype),
            phase=Bounded(0, 2, shape=bs, dtype=torch.int64),
            position=Unbounded((*bs, 2), dtype=torch.float64),
            step_count=Unbounded((*bs, 1), dtype=torch.int64),
            shape=bs,
        )
        self.action_spec = Categorical(4, shape=bs)
        self.reward_spec = Unbounded((*bs, 1), dtype=dtype)
        self.full_done_spec = Composite(
            done=Categorical(2, shape=(*bs, 1), dtype=torch.bool),
            terminated=Categorical(2, shape=(*bs, 1), dtype=torch.bool),
            truncated=Categorical(2, shape=(*bs, 1), dtype=torch.bool),
            shape=bs,
        )

    def _set_seed(self, seed: int | None) -> None:
        self._generator.seed() if seed is None else self._generator.manual_seed(seed)

    def _observe(self, pos, phase, count, terminated, truncated) -> TensorDict:
        distance = (self.targets - pos.unsqueeze(-2)).norm(dim=-1) / 2**0.5
        obs = torch.cat([pos, distance], -1).to(self.dtype)
        return TensorDict(observation=obs, phase=phase, position=pos, step_count=count, terminated=terminated,
                          truncated=truncated, done=terminated | truncated, batch_size=self.batch_size,
                          device=self.device)

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDict:
        bs = self.batch_size
        jitter = (torch.rand(*bs, 2, generator=self._generator, dtype=torch.float64) * 2 - 1) * self.start_jitter
        pos = self.start + jitter.to(self.device)
        zeros = torch.zeros(*bs, 1, dtype=torch.bool, device=self.device)
        return self._observe(pos, torch.zeros(bs, dtype=torch.int64, device=self.device),
                             torch.zeros(*bs, 1, dtype=torch.int64, device=self.device), zeros, zeros.clone())

    def _step(self, tensordict: TensorDictBase) -> TensorDict:
        action, phase = tensordict.get("action").long(), tensordict.get("phase")
        pos = (tensordict.get("position") + self.step_size * self.moves[action]).clamp(0.0, 1.0)
        reached = (pos - self.targets[phase]).norm(dim=-1) < self.radius
        terminated = (reached & (phase == 2)).unsqueeze(-1)
        phase = torch.where(reached & (phase < 2), phase + 1, phase)
        count = tensordict.get("step_count") + 1
        truncated = ~terminated & (count >= self.max_steps)
        reward = torch.where(terminated, self.goal_reward, -1.0).to(self.dtype)
        return self._observe(pos, phase, count, terminated, truncated).set("reward", reward)


def scripted_action(tensordict: TensorDictBase, env: WaypointsEnv, eps: float = 0.1,
                    generator: torch.Generator | None = None) -> TensorDictBase:
    """The demonstrator: a move along the axis with the larger distance to the current target,
    or, with probability ``eps``, a uniformly random action. Writes ``"action"``."""
    pos, phase = tensordict.get("position"), tensordict.get("phase")
    d = env.targets[phase] - pos
    greedy = torch.where(d[..., 0].abs() >= d[..., 1].abs(), torch.where(d[..., 0] >= 0, 0, 2),
                         torch.where(d[..., 1] >= 0, 1, 3))
    shape = greedy.shape
    explore = torch.rand(shape, generator=generator).to(greedy.device) < eps
    random = torch.randint(4, shape, generator=generator).to(greedy.device)
    return tensordict.set("action", torch.where(explore, random, greedy))

