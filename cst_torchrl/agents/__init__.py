"""Agents: the CST agent (options from a skill tree under an SMDP manager), the flat Sarsa baseline,
and the training loop they share. Agents take an environment object or a batched step function;
they import no domain."""

from .config import CSTConfig, FlatConfig, InitiationConfig, ManagerConfig, OptionConfig
from .cst_agent import CSTAgent
from .flat import FlatAgent
from .loop import CHECKPOINT_FORMAT, BatchedStepFn, EnvStepper, TrainResult, train

__all__ = ["CSTAgent", "CSTConfig", "FlatConfig", "ManagerConfig", "OptionConfig", "InitiationConfig", "FlatAgent", "BatchedStepFn", "EnvStepper", "TrainResult", "train", "CHECKPOINT_FORMAT"]
