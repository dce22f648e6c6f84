"""PinBall dynamics for torch tensors, through the compiled kernel (:mod:`envs.pinball.kernel`).

``pinball_step`` hands zero-copy numpy views of CPU tensors to :func:`kernel.step_batch`; tensors on
another device make a round trip through host memory. (A float64 tensor-op version of the same
dynamics, one set of ops per sub-step over all balls, lost to the kernel at every batch size on the
CPU; the benchmark keeps it as its baseline, ``benchmarks/bench_pinball.py``.)
"""

from __future__ import annotations

import numpy as np
import torch

from . import kernel
from .kernel import DRAG, GOAL_REWARD, IMPULSES, KAPPA2, NONE_ACTION, SUBSTEPS, kernel_arrays
from .layout import Layout

__all__ = ["DRAG", "GOAL_REWARD", "IMPULSES", "KAPPA2", "NONE_ACTION", "SUBSTEPS", "Geometry", "pinball_rollout", "pinball_step"]

_ALL_ACTIVE = np.ones(0, dtype=np.bool_)  # the kernel reads an empty mask as "every ball active"


class Geometry:
    """A layout ready to step: ``arrays`` = :func:`kernel.kernel_arrays` of it; scalars ``r`` (ball
    radius), ``target`` ``(x, y)`` and ``target_r2`` (squared target radius)."""

    def __init__(self, layout: Layout):
        self.layout = layout
        self.arrays = kernel_arrays(layout)
        self.r = layout.ball_radius
        self.target = layout.target
        self.target_r2 = layout.target_radius * layout.target_radius


def pinball_step(
    geom: Geometry, state: torch.Tensor, action: torch.Tensor, active: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One action for ``N`` balls.

    Args:
        state: ``[N, 4]`` float64 ``(x, y, xdot, ydot)``.
        action: ``[N]`` integer in 0..4.
        active: ``[N]`` bool; inactive balls (e.g. already at the goal) do not move and get reward 0.

    Returns:
        ``(next_state [N, 4] float64, goal [N] bool, reward [N] float64)`` on ``state``'s device.
    """
    alive = _ALL_ACTIVE if active is None else _numpy(active, torch.bool)
    return _tensors(kernel.step_batch(*geom.arrays, _numpy(state, torch.float64), _numpy(action, torch.int64), alive), state)


def pinball_rollout(geom: Geometry, state: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``N`` balls from ``state [N, 4]`` through ``actions [N, H]`` each, stopping at the goal.

    Returns ``(final_state [N, 4] float64, reached_at [N] int64)``: the index of the action that
    reached the goal, ``-1`` where none did.
    """
    return _tensors(kernel.rollout(*geom.arrays, _numpy(state, torch.float64), _numpy(actions, torch.int64)), state)


def _numpy(t: torch.Tensor, dtype: torch.dtype) -> np.ndarray:
    """``t`` as a numpy array in ``dtype`` in host memory (a view where it can be)."""
    if t.dtype != dtype or t.requires_grad or not t.is_cpu:
        t = t.detach().to(device="cpu", dtype=dtype)
    return t.numpy()


def _tensors(arrays, like: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The kernel's output arrays as tensors on ``like``'s device (zero-copy on the CPU)."""
    if like.is_cpu:
        return tuple(map(torch.from_numpy, arrays))
    return tuple(torch.from_numpy(a).to(like.device) for a in arrays)
