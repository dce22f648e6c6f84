"""Learners: batched linear Q-learning/Sarsa, initiation classifiers, ridge regression.

Imports only ``cst_torchrl.basis`` and the kernels (and may import ``cst_torchrl.regression``).
"""

from .initiation import InitiationClassifier, InitiationConfig, logistic_grad
from .linear_q import LinearQ, TDConfig, discounted_sum, epsilon_greedy
from .observed import Observed
from .ridge import RidgeFit, default_lambdas, kfold_assignment, ridge, ridge_cv

__all__ = [
    "LinearQ",
    "TDConfig",
    "Observed",
    "discounted_sum",
    "epsilon_greedy",
    "InitiationClassifier",
    "InitiationConfig",
    "logistic_grad",
    "RidgeFit",
    "default_lambdas",
    "kfold_assignment",
    "ridge",
    "ridge_cv",
]
