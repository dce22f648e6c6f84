"""Gymnasium ids of the domains, registered on ``import envs`` without loading any env module.

``PinBall-v0`` (the paper's ``pinball_hard_multi``) and one id per shipped layout,
``PinBall-<layout with dashes>-v0`` (``PinBall-hard-single-v0``, ``PinBall-box-v0``, ...), each
truncated at the paper's cap of 10,000 actions (``max_episode_steps`` overrides it).
"""

from __future__ import annotations

from pathlib import Path

import gymnasium

#: The papers' episode cap in PinBall (actions).
PINBALL_MAX_EPISODE_STEPS = 10_000
_PINBALL_LAYOUTS = Path(__file__).with_name("pinball") / "layouts"


def pinball_gym_id(layout: str) -> str:
    """``pinball_hard_single`` -> ``PinBall-hard-single-v0``."""
    return "PinBall-" + layout.removeprefix("pinball_").replace("_", "-") + "-v0"


def register_pinball() -> list[str]:
    """Register the PinBall ids (idempotent); returns them."""
    layouts = sorted(p.stem for p in _PINBALL_LAYOUTS.glob("*.cfg"))
    ids = {"PinBall-v0": "pinball_hard_multi"} | {pinball_gym_id(name): name for name in layouts}
    for env_id, layout in ids.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(env_id, entry_point="envs.pinball.gym_env:PinBallGymEnv", kwargs={"layout": layout},
                               max_episode_steps=PINBALL_MAX_EPISODE_STEPS)
    return list(ids)
