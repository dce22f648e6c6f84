"""Learners: batched linear Q-learning/Sarsa, initiation classifiers, ridge regression.

Imports only ``cst_torchrl.basis`` (and may import ``cst_torchrl.regression``).
"""

from .initiation import InitiationClassifier, logistic_grad
from .linear_q import LinearQ, discounted_sum, epsilon_greedy
from .ridge import RidgeFit, default_lambdas, kfold_assignment, ridge, ridge_cv

__all__ = [
    "LinearQ",
    "discounted_sum",
    "epsilon_greedy",
    "InitiationClassifier",
    "logistic_grad",
    "RidgeFit",
    "default_lambdas",
    "kfold_assignment",
    "ridge",
    "ridge_cv",
]
