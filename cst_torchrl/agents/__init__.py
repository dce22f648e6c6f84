"""Agents: the CST agent (options from a skill tree under an SMDP manager), the flat Sarsa baseline,
and the training loop they share on any discrete-action TorchRL env. They import no domain."""

from .config import CSTConfig, FlatConfig, InitiationConfig, ManagerConfig, OptionConfig
from .cst_agent import CSTAgent
from .episodes import EpisodeLog
from .flat import FlatAgent
from .loop import CHECKPOINT_FORMAT, EvalResult, TrainResult, Trainer, evaluate, train
from .saved import load_agent, save_agent

__all__ = ["CSTAgent", "CSTConfig", "FlatConfig", "ManagerConfig", "OptionConfig", "InitiationConfig", "FlatAgent",
           "EpisodeLog", "TrainResult", "Trainer", "train", "evaluate", "EvalResult", "save_agent", "load_agent",
           "CHECKPOINT_FORMAT"]
