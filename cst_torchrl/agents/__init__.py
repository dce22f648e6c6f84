"""Agents: the CST agent (options from a skill tree under an SMDP manager), the flat Sarsa baseline,
the skill-chaining baselines (from scratch, after replay, pre-learned) and the training loop they
share on any discrete-action TorchRL env. They import no domain."""

from .config import CSTConfig, FlatConfig, InitiationConfig, ManagerConfig, OptionConfig, SkillChainingConfig
from .cst_agent import CSTAgent
from .episodes import EpisodeLog
from .flat import FlatAgent
from .evaluate import EvalResult, evaluate
from .loop import CHECKPOINT_FORMAT, TrainingInterrupted, TrainResult, Trainer, train
from .saved import load_agent, save_agent
from .skill_chaining import SkillChainingAgent
from .prelearned import PrelearnedAgent, prelearn

__all__ = ["CSTAgent", "CSTConfig", "FlatConfig", "ManagerConfig", "OptionConfig", "InitiationConfig", "FlatAgent",
           "EpisodeLog", "TrainResult", "Trainer", "train", "evaluate", "EvalResult", "save_agent", "load_agent",
           "CHECKPOINT_FORMAT", "TrainingInterrupted", "SkillChainingAgent", "SkillChainingConfig", "PrelearnedAgent", "prelearn"]
