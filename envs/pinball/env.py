"""``PinBallEnv``: the batched PinBall domain as a TorchRL ``EnvBase``.

Keys (shapes for ``batch_size = bs``):
- ``"observation"`` ``(*bs, 4)`` in ``dtype`` (float32 by default): ``(x, y, xdot, ydot)``.
- ``"state"`` ``(*bs, 4)`` float64: the exact simulator state (the observation is its cast).
- ``"step_count"`` ``(*bs, 1)`` int64: actions taken since the last reset.
- ``"action"`` ``(*bs,)`` int64 in 0..4 (ACC_X, ACC_Y, DEC_X, DEC_Y, NONE).
- ``("next", "reward")`` ``(*bs, 1)`` in ``dtype``: -1 (NONE), -5 (thrust), +10000 at the goal.
- ``"done"``, ``"terminated"`` (goal reached), ``"truncated"`` (``max_steps`` reached): ``(*bs, 1)`` bool.

A ball whose input ``"terminated"`` is true does not move and gets reward 0. ``_step`` needs only
``"state"`` and ``"action"`` (``"terminated"`` and ``"step_count"`` default to False and 0), so a
planner can step any batch of states: ``env.step(TensorDict(state=s, action=a, batch_size=bs))``.
Reset to a given state: ``env.reset(TensorDict(state=s, batch_size=bs), set_state=True)``
(with an optional ``"_reset"`` mask) or ``env.reset_to(s)``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from . import kernel
from .layout import Layout, load_layout
from .physics import Geometry, _numpy

#: The abstractions this domain publishes for CST: observation columns and their nominal bounds.
PINBALL_ABSTRACTIONS = [dict(name="full", columns=[0, 1, 2, 3], low=[0.0, 0.0, -1.0, -1.0], high=[1.0, 1.0, 1.0, 1.0])]
#: A reflection can rotate a clipped velocity (|v| <= sqrt 2), so a component can reach sqrt 2.
VMAX = 1.4142136
_NONE_BOOL, _NONE_INT = np.zeros(0, dtype=np.bool_), np.zeros(0, dtype=np.int64)  # the kernel's "not given"


def _flat(t: torch.Tensor, dtype: torch.dtype, shape) -> np.ndarray:
    """``t`` as a host numpy array in ``dtype`` of ``shape`` (the kernel's ``[N]`` or ``[N, 4]``)."""
    a = _numpy(t, dtype)
    return a if a.shape == shape else a.reshape(shape)


class PinBallEnv(EnvBase):
    """B independent PinBall balls stepped in one tensor op.

    Args:
        layout: a shipped layout name (``"pinball_hard_multi"``), a ``.cfg`` path, or a ``Layout``.
        batch_size: ``()`` for one ball, ``(B,)`` (or any shape) for many.
        max_steps: truncate after this many actions (``None``: never).
        dtype: dtype of ``"observation"`` and the reward (the simulation is float64 regardless), or
            its name (``"float64"``).
        device: torch device.
        seed: optional seed for the env's ``torch.Generator`` (start choice).
    """

    _supports_set_state = True

    def __init__(
        self,
        layout: str | Path | Layout = "pinball_hard_multi",
        batch_size=(),
        max_steps: int | None = None,
        dtype: torch.dtype | str = torch.float32,
        device="cpu",
        seed: int | None = None,
    ):
        super().__init__(device=device, batch_size=torch.Size(batch_size))
        dtype = getattr(torch, dtype) if isinstance(dtype, str) else dtype  # "float64" from a config file
        self.layout = load_layout(layout)
        self.geometry = Geometry(self.layout)
        self.max_steps = max_steps
        if dtype not in (torch.float16, torch.float32, torch.float64):
            raise ValueError(f"PinBallEnv: dtype must be float16, float32 or float64, got {dtype}")
        self.dtype = dtype
        self._np_dtype = torch.empty(0, dtype=dtype).numpy().dtype
        self._starts = torch.tensor(self.layout.starts, dtype=torch.float64)
        self._generator = torch.Generator()
        self._generator.seed() if seed is None else self._generator.manual_seed(seed)
        self._make_specs()

    @property
    def abstractions(self) -> list[dict]:
        """The published abstractions (plain data, see ``PINBALL_ABSTRACTIONS``)."""
        return [dict(a) for a in PINBALL_ABSTRACTIONS]

    def _make_specs(self):
        bs = self.batch_size
        low = torch.tensor([0.0, 0.0, -VMAX, -VMAX]).expand(*bs, 4)
        high = torch.tensor([1.0, 1.0, VMAX, VMAX]).expand(*bs, 4)
        self.observation_spec = Composite(
            observation=Bounded(low, high, shape=(*bs, 4), dtype=self.dtype),
            state=Bounded(low, high, shape=(*bs, 4), dtype=torch.float64),
            step_count=Unbounded((*bs, 1), dtype=torch.int64),
            shape=bs,
        )
        self.action_spec = Categorical(5, shape=bs)
        self.reward_spec = Unbounded((*bs, 1), dtype=self.dtype)
        self.full_done_spec = Composite(
            done=Categorical(2, shape=(*bs, 1), dtype=torch.bool),
            terminated=Categorical(2, shape=(*bs, 1), dtype=torch.bool),
            truncated=Categorical(2, shape=(*bs, 1), dtype=torch.bool),
            shape=bs,
        )

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            self._generator.seed()
        else:
            self._generator.manual_seed(seed)

    def _out(self, state, step_count, terminated, truncated, done, reward=None) -> TensorDict:
        """The output TensorDict of the kernel's numpy arrays ``[N, 4]`` and ``[N, 1]``."""
        bs = self.batch_size
        arrays = dict(observation=state.astype(self._np_dtype), state=state, step_count=step_count,
                      terminated=terminated, truncated=truncated, done=done)
        if reward is not None:
            arrays["reward"] = reward.astype(self._np_dtype)
        if len(bs) != 1:  # [N, k] is (*bs, k) already for a 1-d batch
            arrays = {key: a.reshape(*bs, a.shape[-1]) for key, a in arrays.items()}
        td = TensorDict({key: torch.from_numpy(a) for key, a in arrays.items()}, batch_size=bs)
        return td if self.device.type == "cpu" else td.to(self.device)

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDict:
        n = math.prod(self.batch_size)
        pick = torch.randint(len(self.layout.starts), (n,), generator=self._generator)
        state = torch.cat([self._starts[pick], self._starts.new_zeros(n, 2)], -1)
        if kwargs.get("set_state") and tensordict is not None and "state" in tensordict.keys():
            state = tensordict.get("state").to(device="cpu", dtype=torch.float64).reshape(n, 4).clone()
        flags = (np.zeros((n, 1), dtype=np.bool_) for _ in range(3))
        return self._out(state.numpy(), np.zeros((n, 1), dtype=np.int64), *flags)

    def _step(self, tensordict: TensorDictBase) -> TensorDict:
        n = math.prod(self.batch_size)
        get = tensordict.get
        was_done, count = get("terminated", None), get("step_count", None)
        out = kernel.env_step(
            *self.geometry.arrays,
            _flat(get("state"), torch.float64, (n, 4)),
            _flat(get("action"), torch.int64, (n,)),
            _NONE_BOOL if was_done is None else _flat(was_done, torch.bool, (n,)),
            _NONE_INT if count is None else _flat(count, torch.int64, (n,)),
            -1 if self.max_steps is None else self.max_steps,
        )
        return self._out(*out)

    def rng_state(self) -> torch.Tensor:
        """The state of the start-draw generator (for exact checkpoints of a training run)."""
        return self._generator.get_state()

    def set_rng_state(self, state: torch.Tensor) -> None:
        self._generator.set_state(state)

    def reset_to(self, state: torch.Tensor) -> TensorDictBase:
        """Reset every ball to ``state`` ``(*batch_size, 4)`` (velocity included)."""
        td = TensorDict(state=torch.as_tensor(state, dtype=torch.float64), batch_size=self.batch_size, device=self.device)
        return self.reset(td, set_state=True)
