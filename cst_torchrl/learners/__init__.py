"""Learners: batched linear Q-learning/Sarsa, initiation classifiers, ridge regression."""

from .initiation import InitiationClassifier, logistic_loss_grad
from .linear_q import LinearQ, discounted_sum, epsilon_greedy

__all__ = ["LinearQ", "discounted_sum", "epsilon_greedy", "InitiationClassifier", "logistic_loss_grad"]
