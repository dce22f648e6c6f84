"""The domains: PinBall (``envs.pinball``) and the simulated uBot (``envs.ubot``), as TorchRL envs.

Importing ``envs`` registers the PinBall gymnasium ids (``envs.registration``); the env modules
load only when an id is made.
"""

from .registration import register_pinball

GYM_IDS = register_pinball()
