"""The env's action spec, read for agents over primitive actions: how many, and in which encoding.

An agent records the actions it was built for (its manager's :class:`DiscreteActions`, kept in a
saved agent's file); :func:`env_actions` checks them against an env's spec: the same number of
actions in the other encoding is converted where the action leaves the agent (the env's encoding
is what the caller acts in), another number or a non-discrete spec is a ``ValueError`` of one line.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

__all__ = ["DiscreteActions", "discrete_actions", "env_actions"]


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

    def __str__(self) -> str:
        return f"{'OneHot' if self.one_hot else 'Categorical'}({self.n}, dtype={str(self.dtype).removeprefix('torch.')})"

    def to_dict(self) -> dict:
        """JSON-able: ``{"n", "one_hot", "dtype"}`` (a saved agent's record)."""
        return {"n": self.n, "one_hot": self.one_hot, "dtype": str(self.dtype).removeprefix("torch.")}

    @classmethod
    def from_dict(cls, d: dict) -> "DiscreteActions":
        """The inverse of :meth:`to_dict`; a bad record is a ``ValueError``."""
        dtype = getattr(torch, str(d["dtype"]), None)
        if not isinstance(dtype, torch.dtype) or int(d["n"]) < 1:
            raise ValueError(f"bad action record {d}")
        return cls(int(d["n"]), bool(d["one_hot"]), dtype)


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


def env_actions(spec, built=None) -> DiscreteActions:
    """The env's :class:`DiscreteActions` (of its action ``spec``, :func:`discrete_actions`), checked
    against the actions an agent was ``built`` for: a :class:`DiscreteActions`, or an agent or
    manager recording them (``agent.manager.actions``, ``manager.actions``); ``None`` (an agent not
    built yet) checks nothing. The same number of actions in either encoding passes (act in the
    returned, env's, encoding); another number is a ``ValueError`` naming both specs."""
    env = discrete_actions(spec)
    if built is not None and not isinstance(built, DiscreteActions):
        built = getattr(getattr(built, "manager", built), "actions", None)
    if built is not None and built.n != env.n:
        raise ValueError(f"this agent chooses among {built.n} primitive actions, the env's action_spec has {env.n} "
                         f"(the agent was built for {built}, the env's action_spec is {env})")
    return env
