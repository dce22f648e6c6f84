"""PinBall (Konidaris 2009) as a batched TorchRL environment, with rendering and demonstrations.

Importing this package registers the gymnasium ids (``PinBall-v0`` and one per shipped layout).
"""

from .env import PINBALL_ABSTRACTIONS, PinBallEnv
from .gym_env import PinBallGymEnv, register_all
from .layout import Layout, LayoutError, layout_names, load_layout, parse_layout
from .physics import Geometry, pinball_step

GYM_IDS = register_all()

__all__ = [
    "GYM_IDS",
    "PINBALL_ABSTRACTIONS",
    "Geometry",
    "Layout",
    "LayoutError",
    "PinBallEnv",
    "PinBallGymEnv",
    "layout_names",
    "load_layout",
    "parse_layout",
    "pinball_step",
]
