"""Gymnasium face of PinBall: one ball in Python floats and numpy, stepped by the compiled kernel.

The ids (``PinBall-v0`` and one per shipped layout) are registered on ``import envs``
(``envs.registration``), truncated at 10,000 actions. Starts are drawn as ``PinBallEnv`` draws them
(a ``torch.Generator`` seeded by ``reset(seed=...)``), so both envs start alike for one seed.
"""

from __future__ import annotations

import gymnasium
import numpy as np
import torch
from gymnasium import spaces

from .env import VMAX
from .kernel import N_ACTIONS, kernel_arrays, step_one
from .layout import Layout, load_layout


class PinBallGymEnv(gymnasium.Env):
    """Observation ``Box(4,)`` float32 ``(x, y, xdot, ydot)``, action ``Discrete(5)``."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, layout: str | Layout = "pinball_hard_multi", render_mode: str | None = None):
        self.layout = load_layout(layout)
        self.render_mode = render_mode
        self.observation_space = spaces.Box(np.array([0, 0, -VMAX, -VMAX], dtype=np.float32),
                                            np.array([1, 1, VMAX, VMAX], dtype=np.float32), dtype=np.float32)
        self.action_space = spaces.Discrete(N_ACTIONS)
        self._arrays = kernel_arrays(self.layout)
        self._generator = torch.Generator()
        self._generator.seed()
        self._state = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._generator.manual_seed(seed)
        k = int(torch.randint(len(self.layout.starts), (1,), generator=self._generator))
        self._state = (*self.layout.starts[k], 0.0, 0.0)
        return np.array(self._state, dtype=np.float32), {}

    def step(self, action):
        if self._state is None:
            raise RuntimeError("PinBallGymEnv.step before reset")
        x, y, vx, vy, goal, reward = step_one(*self._arrays, *self._state, int(action))
        self._state = (x, y, vx, vy)
        return np.array(self._state, dtype=np.float32), reward, goal, False, {}

    def render(self):
        from .render import render_frame

        return render_frame(self.layout, np.array(self._state))
