"""PinBall (Konidaris 2009) as a batched TorchRL environment, with rendering and demonstrations.

Modules: ``layout`` (the .cfg parser and its checks), ``kernel`` (the compiled float64 dynamics),
``physics`` (the kernel for torch tensors), ``env``
(``PinBallEnv``), ``gym_env`` (gymnasium ids), ``render`` (frames, GIFs), ``demonstrator`` (CEM
planner), ``io`` (demonstration sets on disk), ``teleop`` (pygame keyboard recorder, lazy import).
The gymnasium ids (``PinBall-v0`` and one per shipped layout) are registered on ``import envs``.
"""

from .. import GYM_IDS
from .demonstrator import CEMPlanner, demonstrate, replay
from .env import PINBALL_ABSTRACTIONS, PinBallEnv
from .gym_env import PinBallGymEnv
from .io import DemonstrationSet, trajectory_to_npz
from .kernel import GOAL_REWARD
from .layout import Layout, LayoutError, layout_names, load_layout, parse_layout
from .physics import Geometry, pinball_rollout, pinball_step
from .render import episode_frames, render_frame, save_gif


__all__ = [
    "GOAL_REWARD",
    "CEMPlanner",
    "DemonstrationSet",
    "GYM_IDS",
    "PINBALL_ABSTRACTIONS",
    "Geometry",
    "Layout",
    "LayoutError",
    "PinBallEnv",
    "PinBallGymEnv",
    "demonstrate",
    "episode_frames",
    "layout_names",
    "load_layout",
    "parse_layout",
    "pinball_rollout",
    "pinball_step",
    "render_frame",
    "replay",
    "save_gif",
    "trajectory_to_npz",
]
