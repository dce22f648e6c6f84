"""Agents: the CST agent (options from a skill tree under an SMDP manager), the flat Sarsa baseline,
and the training loop they share on any discrete-action TorchRL env. They import no domain."""

from .config import CSTConfig, FlatConfig, InitiationConfig, ManagerConfig, OptionConfig
from .cst_agent import CSTAgent
from .episodes import EpisodeLog
from .flat import FlatAgent
from .loop import CHECKPOINT_FORMAT, TrainResult, Trainer, train

__all__ = ["CSTAgent", "CSTConfig", "FlatConfig", "ManagerConfig", "OptionConfig", "InitiationConfig", "FlatAgent",
           "EpisodeLog", "TrainResult", "Trainer", "train", "CHECKPOINT_FORMAT"]
