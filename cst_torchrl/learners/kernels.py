"""Compiled CPU kernels (numba) of the learners' small sequential work, one function per job.

The learners call these on CPU tensors through zero-copy numpy views (:func:`view`); on another
device, or inside :func:`torch_reference`, they keep their torch path, the plain reference the
tests and the benchmark compare against.
Each kernel implements one rule of its learner (named in its docstring) and nothing else, so a
change to a rule is a change in one place per device. Compiled on first use (``cache=True``).
"""

from __future__ import annotations

import contextlib
import math

import numpy as np
from numba import njit
from torch import Tensor

__all__ = ["view", "compiled", "torch_reference", "logistic_descent"]

_ENABLED = True


def compiled(t: Tensor) -> bool:
    """Whether work on ``t`` goes through the kernels: a CPU tensor, outside :func:`torch_reference`."""
    return _ENABLED and t.device.type == "cpu"


@contextlib.contextmanager
def torch_reference():
    """Within it the learners take their torch path on the CPU too (the plain reference of the
    tests and of ``benchmarks/bench_agents.py --reference``)."""
    global _ENABLED
    was, _ENABLED = _ENABLED, False
    try:
        yield
    finally:
        _ENABLED = was


def view(t: Tensor) -> np.ndarray:
    """A zero-copy numpy view of a contiguous CPU tensor (writes go through to ``t``)."""
    if not t.is_contiguous():
        raise ValueError("kernels take contiguous tensors")
    return t.detach().numpy()


@njit(cache=True)
def logistic_descent(w, feats, labels, size, step, sweeps, l2):
    """Full-batch gradient descent on batched logistic models, in place on ``w [P, F]``:
    ``sweeps[p]`` steps of ``w -= step[p] * grad``, ``grad`` the gradient of ``sum_{c < size[p]}
    (softplus(z) - y z) + l2/2 ||w||^2`` with ``z = feats[p, c] . w[p]`` (the rule of
    :func:`~cst_torchrl.learners.initiation.logistic_grad`); ``feats [P, C, F]``, ``labels [P, C]``
    bool, ``size, sweeps [P]`` int64, ``step [P]``. Sums in float64."""
    P, _, F = feats.shape
    wp = np.empty(F)
    g = np.empty(F)
    for p in range(P):
        for f in range(F):
            wp[f] = w[p, f]
        for _ in range(sweeps[p]):
            for f in range(F):
                g[f] = l2 * wp[f]
            for c in range(size[p]):
                z = 0.0
                for f in range(F):
                    z += feats[p, c, f] * wp[f]
                r = 1.0 / (1.0 + math.exp(-z)) - (1.0 if labels[p, c] else 0.0)
                for f in range(F):
                    g[f] += r * feats[p, c, f]
            for f in range(F):
                wp[f] -= step[p] * g[f]
        for f in range(F):
            w[p, f] = wp[f]
