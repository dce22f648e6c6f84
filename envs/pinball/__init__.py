"""PinBall (Konidaris 2009) as a batched TorchRL environment, with rendering and demonstrations.

Modules: ``layout`` (the .cfg parser), ``physics`` (batched float64 dynamics), ``env``
(``PinBallEnv``), ``gym_env`` (gymnasium ids), ``render`` (frames, GIFs), ``demonstrator`` (CEM
planner), ``io`` (demonstration sets on disk), ``teleop`` (pygame keyboard recorder, lazy import).
Importing this package registers the gymnasium ids (``PinBall-v0`` and one per shipped layout).
"""

from .demonstrator import CEMPlanner, demonstrate, replay
from .env import PINBALL_ABSTRACTIONS, PinBallEnv
from .gym_env import PinBallGymEnv, register_all
from .io import DemonstrationSet, trajectory_to_npz
from .layout import Layout, LayoutError, layout_names, load_layout, parse_layout
from .physics import Geometry, pinball_step
from .render import episode_frames, render_frame, save_gif

GYM_IDS = register_all()

__all__ = [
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
    "pinball_step",
    "render_frame",
    "replay",
    "save_gif",
    "trajectory_to_npz",
]
