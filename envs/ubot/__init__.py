"""Simulated uBot door-and-panel domain (Konidaris et al. 2010, section 5): world, robot,
perception, batched TorchRL env, abstractions, demonstrator and rendering."""
from .abstractions import ABSTRACTIONS, MARKERS, MOTOR_COL, OBS_DIM, VISIBLE_COLS, abstraction
from .env import UBotEnv
from .perception import PerceptionParams
from .robot import RobotParams
from .world import World
from .skills import (MOTOR_ACTION_COLUMNS, PAPER_DEMOS_NEEDED, SKILL_ABSTRACTIONS, SKILL_DESCRIPTIONS, SKILL_MOTORS,
                     SKILLS, skill_stopped)
from .demonstrator import DemoParams, demonstration_set, generate_demonstrations

__all__ = [
    "ABSTRACTIONS", "MARKERS", "MOTOR_COL", "OBS_DIM", "VISIBLE_COLS", "abstraction",
    "UBotEnv", "PerceptionParams", "RobotParams", "World",
    "SKILLS", "SKILL_ABSTRACTIONS", "SKILL_MOTORS", "SKILL_DESCRIPTIONS", "PAPER_DEMOS_NEEDED", "MOTOR_ACTION_COLUMNS",
    "skill_stopped", "DemoParams", "demonstration_set", "generate_demonstrations",
]
