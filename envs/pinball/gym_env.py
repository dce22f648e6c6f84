"""Gymnasium face of PinBall: one ball, numpy observations, over the same ``PinBallEnv``.

Registered on ``import envs.pinball``: ``PinBall-v0`` (pinball_hard_multi) and one id per shipped
layout, ``PinBall-<layout with dashes>-v0`` (e.g. ``PinBall-hard-single-v0``, ``PinBall-box-v0``).
"""

from __future__ import annotations

import gymnasium
import numpy as np
import torch
from gymnasium import spaces

from .env import VMAX, PinBallEnv
from .layout import layout_names


class PinBallGymEnv(gymnasium.Env):
    """Observation ``Box(4,)`` float32 ``(x, y, xdot, ydot)``, action ``Discrete(5)``."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, layout: str = "pinball_hard_multi", max_steps: int | None = None, render_mode: str | None = None):
        self._env = PinBallEnv(layout, batch_size=(), max_steps=max_steps, dtype=torch.float32)
        self.render_mode = render_mode
        high = np.array([1.0, 1.0, VMAX, VMAX], dtype=np.float32)
        self.observation_space = spaces.Box(np.array([0, 0, -VMAX, -VMAX], dtype=np.float32), high, dtype=np.float32)
        self.action_space = spaces.Discrete(5)
        self._td = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._env.set_seed(seed)
        self._td = self._env.reset()
        return self._td["observation"].numpy().copy(), {}

    def step(self, action):
        self._td.set("action", torch.as_tensor(int(action)))
        nxt = self._env.step(self._td)["next"]
        self._td = nxt.exclude("reward", "done")
        return (
            nxt["observation"].numpy().copy(),
            float(nxt["reward"]),
            bool(nxt["terminated"]),
            bool(nxt["truncated"]),
            {},
        )

    def render(self):
        from .render import render_frame

        return render_frame(self._env.layout, self._td["state"].numpy())


def gym_id(layout: str) -> str:
    """``pinball_hard_single`` -> ``PinBall-hard-single-v0``."""
    return "PinBall-" + layout.removeprefix("pinball_").replace("_", "-") + "-v0"


def register_all() -> list[str]:
    """Register ``PinBall-v0`` and one id per shipped layout (idempotent); returns the ids."""
    ids = {"PinBall-v0": "pinball_hard_multi"} | {gym_id(name): name for name in layout_names()}
    for env_id, layout in ids.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(env_id, entry_point=PinBallGymEnv, kwargs={"layout": layout})
    return list(ids)
