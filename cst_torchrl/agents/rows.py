"""The training loop's per-row bookkeeping: the running choices' returns, the episodes' returns and
lengths, and the step's flags (:class:`Rows`, :class:`Flags`)."""

from __future__ import annotations

from typing import NamedTuple, Optional

import torch
from torch import Tensor

from cst_torchrl._kernels import uses_kernels, view
from cst_torchrl._kernels.rows import loop_rows
from cst_torchrl.agents.episodes import EpisodeLog
from cst_torchrl.manager import OptionState

__all__ = ["Flags", "Rows", "flat_rows", "step_keys"]


class Flags(NamedTuple):
    """The rows' flags after one env step ``[B]`` bool (:meth:`Rows.advance`) and whether any holds."""

    done: Tensor      # the episode ended (goal, the env's end or the step cap)
    labelled: Tensor  # an option ran (in an active row) and its execution ended with a label for its set
    finished: Tensor  # an episode of an active row ended
    any_labelled: bool
    any_finished: bool
    any_done: bool


class Rows:
    """Per-row loop state ``[B]``: the running choice's return ``G`` and length ``k``, the episode's
    return and steps, the options' termination at the current state (``ended``, ``success``), and
    the manager's features at the choices' starts ``phi_start [B, m]`` (``None`` until known)."""

    FIELDS = ("G", "k", "ep_ret", "ep_steps", "ended", "success")

    def __init__(self, B: int, device, backend: str):
        self.backend = backend
        f, z, b = torch.float64, torch.long, torch.bool
        self.G, self.ep_ret = (torch.zeros(B, dtype=f, device=device) for _ in range(2))
        self.k, self.ep_steps = (torch.zeros(B, dtype=z, device=device) for _ in range(2))
        self.ended, self.success = (torch.zeros(B, dtype=b, device=device) for _ in range(2))
        self.phi_start: Optional[Tensor] = None
        self.flags = [torch.zeros(B, dtype=b, device=device) for _ in range(3)]  # Flags' tensors, reused
        self._np: Optional[tuple] = None

    def load(self, d: dict) -> None:
        for name in self.FIELDS:
            setattr(self, name, d[name].to(self.G.device))
        self.phi_start, self._np = None, None

    def advance(self, decision, reward, goal, env_done, state: OptionState, active, max_steps: int, log: EpisodeLog,
                num_actions: int) -> Flags:
        """One step's bookkeeping (float64 ``reward``, bool ``goal`` and ``env_done`` ``[B]`` from the
        env, the manager's ``decision`` and ``state``): ``G``, ``k`` (restarted where ``decision``)
        and the episode's return and steps add the step, the log counts the new choices; ``ended``
        / ``success`` must already hold the options' termination at the new state. On the CPU in
        one kernel (:func:`~cst_torchrl._kernels.rows.loop_rows`)."""
        if uses_kernels(self.backend, self.G):
            if self._np is None:  # the persistent tensors' views (the log's are replaced only by a load)
                self._np = tuple(view(t) for t in (self.G, self.k, self.ep_ret, self.ep_steps, *self.flags))
            option, _, choice, _ = state.np
            any_flags = loop_rows(view(decision), view(reward), view(goal), view(env_done), option, view(active),
                                  view(self.ended), view(self.success), int(max_steps), *self._np, choice,
                                  num_actions, *log.np)
            return Flags(*self.flags, *any_flags)
        new = (decision & active).nonzero().squeeze(-1)
        log.count_choices(new, state.choice[new], num_actions)
        self.G = self.G.masked_fill(decision, 0.0) + reward
        self.k = self.k.masked_fill(decision, 0) + 1
        self.ep_ret, self.ep_steps = self.ep_ret + reward, self.ep_steps + 1
        done = goal | (self.ep_steps >= max_steps) | env_done
        labelled = (state.option >= 0) & active & self.ended & ~(goal & ~self.success)
        out = (done, labelled, done & active)
        return Flags(*out, *(bool(t.any()) for t in (labelled, out[2], done)))

    def clear(self, rows: Tensor) -> None:
        for name in self.FIELDS:
            getattr(self, name).masked_fill_(rows, 0)


def flat_rows(td, key, B: int, *tail) -> Tensor:
    """``td[key]`` as ``[B, *tail]`` (the env's batch flattened)."""
    v = td.get(key)
    return v if v.dim() == 1 + len(tail) and v.shape[0] == B else v.reshape(B, *tail)


def step_keys(env) -> set:
    """The keys an env step's next tensordict holds: its observation, done and reward specs' (nested as tuples)."""
    return {k for spec in (env.full_observation_spec, env.full_done_spec, env.full_reward_spec)
            for k in spec.keys(True, True)}
