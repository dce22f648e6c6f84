"""The env's action spec, read for agents over primitive actions: how many, and in which encoding."""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

__all__ = ["DiscreteActions", "discrete_actions"]


class DiscreteActions(NamedTuple):
    """``n`` primitive actions, taken as an index (``Categorical``) or as a one-hot vector
    (``OneHot``) of ``dtype``."""

    n: int
    one_hot: bool
    dtype: torch.dtype

    def encode(self, index: Tensor) -> Tensor:
        """Action indices ``[...]`` as the env takes them: ``[...]`` or one-hot ``[..., n]``."""
        if self.one_hot:
            return torch.nn.functional.one_hot(index.long(), self.n).to(self.dtype)
        return index.to(self.dtype)


def discrete_actions(spec) -> DiscreteActions:
    """:class:`DiscreteActions` of a TorchRL action spec: ``Categorical(n)`` or ``OneHot(n)``.
    Anything else (a continuous ``Bounded`` / ``Unbounded`` spec, ``MultiCategorical``, a
    ``Composite``) raises ``ValueError`` naming it: CST agents choose among discrete actions."""
    from torchrl.data import Categorical, OneHot

    if isinstance(spec, OneHot):
        return DiscreteActions(int(spec.space.n), True, spec.dtype)
    if isinstance(spec, Categorical) and type(spec).__name__ == "Categorical":
        return DiscreteActions(int(spec.space.n), False, spec.dtype)
    raise ValueError(f"CST agents take discrete actions (a Categorical or OneHot action_spec); this env's "
                     f"action_spec is {type(spec).__name__} with shape {tuple(spec.shape)} and dtype {spec.dtype}")
