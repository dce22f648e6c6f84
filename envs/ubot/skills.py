"""The task's six skills as domain facts: letters, abstractions, motor abstractions, descriptions,
the action columns each motor abstraction drives, and the stopping conditions.

A skill stops where the next skill's initiation set begins; the demonstrator switches there and
replay of regressed skills stops there, both through :func:`skill_stopped`::

    a  torso-purple     base  drive to door      door marker in view, torso within ``a_door`` m of it
    b  endpoint-purple  hand  open door          the door wide open and the orange marker in view
    c  torso-orange     base  drive toward wall  orange in view, torso within ``c_orange`` m of it
    d  torso-yellow     base  turn               the panel marker in view
    e  torso-purple     base  drive to panel     panel in view, torso within ``e_panel`` m of it
    f  endpoint-purple  hand  press panel        the panel pressed (the episode terminates)
"""
from __future__ import annotations

import torch
from torch import Tensor

from .abstractions import VISIBLE_COLS, abstraction

__all__ = ["SKILLS", "SKILL_ABSTRACTIONS", "SKILL_MOTORS", "SKILL_DESCRIPTIONS", "PAPER_DEMOS_NEEDED",
           "MOTOR_ACTION_COLUMNS", "skill_stopped"]

SKILLS = ("a", "b", "c", "d", "e", "f")
SKILL_ABSTRACTIONS = ("torso-purple", "endpoint-purple", "torso-orange", "torso-yellow", "torso-purple", "endpoint-purple")
SKILL_MOTORS = (0, 1, 0, 0, 0, 1)
SKILL_DESCRIPTIONS = ("drive to door", "open door", "drive toward wall", "turn", "drive to panel", "press panel")
PAPER_DEMOS_NEEDED = (2, 1, 1, 2, 1, 3)  # the paper's Figure 6: demonstrations needed to replay 9 in 10
MOTOR_ACTION_COLUMNS = ((0, 1), (2, 3, 4))  # "action" columns of motor 0 (v, omega) and 1 (hand velocity)

_DIST_PURPLE = abstraction("torso-purple")["columns"][0]
_DIST_ORANGE = abstraction("torso-orange")["columns"][0]
_SEEN_PURPLE, _SEEN_ORANGE = VISIBLE_COLS[0], VISIBLE_COLS[1]


def skill_stopped(skill: Tensor, observation: Tensor, door_angle: Tensor, terminated: Tensor, *,
                  a_door: Tensor | float, c_orange: Tensor | float, e_panel: Tensor | float,
                  door_open_angle: float) -> Tensor:
    """Whether each robot's current skill has reached its stopping condition, ``[R]`` bool.

    Args:
        skill: ``[R]`` int64, 0..5 = a..f.
        observation: ``[R, 19]`` the env's "observation" after the step.
        door_angle: ``[R]`` rad; terminated: ``[R]`` bool (the press).
        a_door, c_orange, e_panel: stop distances (m), floats or ``[R]`` per robot.
        door_open_angle: the world's wide-open door angle (rad).
    """
    seen_p, seen_o = observation[:, _SEEN_PURPLE] > 0.5, observation[:, _SEEN_ORANGE] > 0.5
    dist_p, dist_o = observation[:, _DIST_PURPLE], observation[:, _DIST_ORANGE]
    stop = torch.stack((
        seen_p & (dist_p <= a_door),
        (door_angle >= door_open_angle - 1e-4) & seen_o,
        seen_o & (dist_o <= c_orange),
        seen_p,
        seen_p & (dist_p <= e_panel),
        terminated,
    ), 1)
    return stop.gather(1, skill.clamp(0, len(SKILLS) - 1).unsqueeze(1)).squeeze(1)
