"""Options that skill chaining creates while it learns (Konidaris & Barto 2009): a growing :class:`OptionSet`.

Every run grows its own tree of options, so the set holds ``capacity`` preallocated option
slots per run, filled in creation order, with per-run state (buffers ``[R, O]``, in ``state_dict``):

* ``active``: the slot holds an option of that run (unused slots are never offered, never run);
* ``run_parent``: the option's target, per run: -1 the task's goal, ``p`` option ``p``'s initiation set;
* ``gestating``: the option is in its gestation period: its initiation set, first fit on the
  states of its creation trajectory (below), learns from the start states of its executions
  (success positive, time-out negative); after ``gestation`` successful executions it becomes a
  target event and stays fixed (children learn to reach it; a moving target would undo them);
* ``successes``: successful executions during gestation; ``trigger [R, O, D]``: the state the
  agent entered the option's target event from (where it was created).

:meth:`grow` sees every transition ``s -> s'`` of the ``rows`` env rows and keeps each row's
trajectory of the current episode, its last ``step_cap`` states (``recent [rows, step_cap, D]``,
``recent_count [rows]``, ``last [rows, D]``; a row whose ``s`` is not its previous ``s'`` was
reset and starts a new trajectory). When a transition of a run enters a target event (the goal,
or the initiation set of a mature option) from ``s`` outside *every* initiation set of that run's
options, the run gets a new option targeting that event, unless the event already has
``max_children`` options or the run's slots are full. At most one option per run per call (the
goal first, then the lowest option; the lowest env row of the run). The new option's initiation
set is first fit on the row's last ``step_cap`` states up to ``s`` (the 2009 paper's positives:
states from which the event was reached within the execution window), against the classifier's
uniform pseudo-negatives drawn from ``generator``.

The slot's other learners start as they were built: zero Q weights and the manager's untouched
value for its choice (``ManagerConfig.initial_value``). The options learn off-policy (:meth:`learn`):
every step of a run updates every option of that run whose initiation set holds at its start.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch
from torch import Tensor

from cst_torchrl._kernels import options as kernels
from cst_torchrl._kernels import flat, uses_kernels, view
from cst_torchrl.basis import Abstraction
from cst_torchrl.learners import Observed
from cst_torchrl.skills.option import OptionLearning, OptionSet, Transition, observed

__all__ = ["GrowingOptionSet"]


class GrowingOptionSet(OptionSet):
    """Up to ``capacity`` options per run over one ``abstraction``, created by :meth:`grow`.

    Args:
        num_runs: ``R``.
        abstraction: the options' view of the observation (policies and initiation sets).
        obs_dim: ``D`` of the observations (for ``trigger``).
        config: the learners' settings (:class:`~cst_torchrl.skills.option.OptionLearning`).
        num_actions: ``A``.
        capacity: option slots per run ``O``.
        step_cap: steps of one execution before it fails (and states of a creation trajectory).
        gestation: successful executions that end an option's gestation.
        max_children: options that may target one event (the branching factor).
        rows: env rows :meth:`grow` sees (``runs x envs per run``; default ``num_runs``).
        generator: draws the first fits' pseudo-negatives (may be set later, as ``generator``).
        dtype, backend: as :class:`~cst_torchrl.skills.option.OptionSet`'s.
    """

    active: Tensor
    run_parent: Tensor
    gestating: Tensor
    successes: Tensor
    trigger: Tensor
    recent: Tensor
    recent_count: Tensor
    last: Tensor

    def __init__(self, num_runs: int, abstraction: Abstraction, obs_dim: int, config: OptionLearning, *,
                 num_actions: int, capacity: int, step_cap: int, gestation: int, max_children: int,
                 rows: Optional[int] = None, generator: Optional[torch.Generator] = None,
                 dtype: torch.dtype = torch.float32, backend: str = "auto"):
        rows = num_runs if rows is None else rows
        if min(capacity, step_cap, gestation, max_children, rows) < 1:
            raise ValueError("GrowingOptionSet: capacity, step_cap, gestation, max_children and rows must be >= 1")
        O = int(capacity)
        super().__init__(num_runs, [abstraction], [0] * O, [-1] * O, [int(step_cap)] * O, config,
                         num_actions=num_actions, dtype=dtype, backend=backend)
        self.gestation, self.max_children, self.generator = int(gestation), int(max_children), generator
        R, dt = self.num_runs, self.groups[0].q.weight.dtype
        self.register_buffer("active", torch.zeros(R, O, dtype=torch.bool))
        self.register_buffer("run_parent", torch.full((R, O), -1, dtype=torch.long))
        self.register_buffer("gestating", torch.zeros(R, O, dtype=torch.bool))
        self.register_buffer("successes", torch.zeros(R, O, dtype=torch.long))
        self.register_buffer("trigger", torch.zeros(R, O, int(obs_dim), dtype=dt))
        self.register_buffer("recent", torch.zeros(int(rows), int(step_cap), int(obs_dim), dtype=dt))
        self.register_buffer("recent_count", torch.zeros(int(rows), dtype=torch.long))
        self.register_buffer("last", torch.zeros(int(rows), int(obs_dim), dtype=dt))

    @property
    def mature(self) -> Tensor:
        """``[R, O]``: options past their gestation (their initiation sets are target events)."""
        return self.active & ~self.gestating

    # ------------------------------------------------------------------ per-step queries
    def _contains(self, s: Observed) -> Tensor:
        """Initiation sets ``[B, O]``: an option's classifier, nowhere for an unused slot."""
        return super()._contains(s, self.active)

    def targets(self, run: Tensor) -> Tensor:
        """Each row's options' targets ``[B, O]``: its run's own (``run_parent``), made again only
        when ``run_parent`` or ``run`` changed (the last result is kept, keyed by their identity
        and ``run_parent``'s version counter)."""
        rp, last = self.run_parent, self.__dict__.get("_targets")
        if last is None or last[0] is not run or last[1] is not rp or last[2] != rp._version:
            last = self.__dict__["_targets"] = (run, rp, rp._version, rp[run])
        return last[3]

    def _bonus(self, run: Tensor, option: Tensor) -> Tensor:
        return self.run_parent[run, option] >= 0

    # ------------------------------------------------------------------ learning
    @torch.no_grad()
    def step(self, t: Transition, generator: Optional[torch.Generator] = None) -> tuple[Tensor, Tensor]:
        """The options' termination at ``s'`` (:meth:`terminates`, returned) and skill chaining's
        off-policy learning (Konidaris & Barto 2009): the step of every ``active`` env row updates,
        by Q-learning, *every* option of the row's run whose initiation set holds at ``s``, the
        executing one or not; the step is terminal for an option whose target holds at ``s'`` or
        where the episode terminated (``goal``). On the CPU in one kernel
        (:func:`~cst_torchrl._kernels.options.growing_step`); ``generator`` is unused."""
        if not uses_kernels(self.backend, t.reward):
            ended, success = self.terminates(t.next, t.option, t.steps, t.success)
            if self.learning:
                b, o = (self.contains(t.s) & t.active.reshape(-1, 1)).nonzero(as_tuple=True)
                if b.numel():
                    hold = self.target_holds(t.next, goal=t.goal)[b, o] | t.goal[b]
                    self._q_update(t.s, t.next, b, t.action, t.reward, hold, o)
            return ended, success
        q = self._first.q
        R, O, A, m = q.weight.shape
        ended, success, ended_np, success_np = self._step_work(t.option.shape[0])[:4]
        learning = self.learning
        phi, next_phi = (s.np(self.features(s)) if learning else np.empty((0, 0), dtype=np.float32) for s in (t.s, t.next))
        kernels.growing_step(
            t.next.np(self.contains(t.next)), t.next.np(self.targets_at(t.next)), view(t.success), view(t.goal),
            view(t.option),
            view(t.steps), self.np("step_cap"), ended_np, success_np, view(t.active), learning,
            q.np("weight", (R * O, A, m)), q.np("step_scales"), phi, next_phi, O, t.s.run_np, self.np("local"),
            self.np("run_parent"), t.s.np(self.contains(t.s)), view(t.action), view(t.reward), self.termination_reward,
            q.gamma, q.alpha)
        return ended, success

    @torch.no_grad()
    def refine(self, start_obs: Tensor, success: Tensor, run: Tensor, option: Tensor) -> None:
        """Gestating options learn their initiation sets from the executions' start states and
        count their successes; at ``gestation`` successes an option matures. Mature sets are fixed."""
        g = self.gestating[run, option]
        if not bool(g.any()):
            return
        start_obs, success, run, option = start_obs[g], success[g].bool(), run[g], option[g]
        super().refine(start_obs, success, run, option)
        self.successes.index_put_((run, option), success.long(), accumulate=True)
        self.gestating &= self.successes < self.gestation

    # ------------------------------------------------------------------ growth
    @torch.no_grad()
    def record(self, obs: Tensor, next_obs: Tensor) -> None:
        """Append ``obs [rows, D]`` to each row's trajectory (restarted where ``obs`` is not the
        row's previous ``next_obs``: a reset) and keep ``next_obs``."""
        if obs.shape[0] != self.recent.shape[0]:
            raise ValueError(f"GrowingOptionSet: transitions of {obs.shape[0]} rows, built for {self.recent.shape[0]}")
        obs, next_obs = obs.to(self.recent.dtype), next_obs.to(self.recent.dtype)
        if uses_kernels(self.backend, self.recent):
            kernels.record_transitions(view(obs.contiguous()), view(next_obs.contiguous()), self.np("recent"),
                                       self.np("recent_count"), self.np("last"))
            return
        self.recent_count.masked_fill_((obs != self.last).any(1), 0)
        at = torch.arange(obs.shape[0], device=obs.device)
        self.recent[at, self.recent_count % self.recent.shape[1]] = obs
        self.recent_count += 1
        self.last.copy_(next_obs)

    def trajectory(self, row: int) -> Tensor:
        """Row ``row``'s last ``min(step_cap, recorded)`` states ``[n, D]``, oldest first."""
        cap, n = self.recent.shape[1], int(self.recent_count[row])
        idx = torch.arange(max(n - cap, 0), n, device=self.recent.device) % cap
        return self.recent[row, idx]

    @torch.no_grad()
    def grow(self, s, nxt, goal: Tensor, rows: Optional[Tensor] = None, run: Optional[Tensor] = None) -> bool:
        """Record the transitions ``s -> nxt`` of every env row (:class:`~cst_torchrl.learners.Observed`,
        or observations ``[B, D]`` of runs ``run [B]``) and create the options they call for
        (module docstring); ``goal [B]``: ``nxt`` is the task's goal; ``rows [B]`` (bool): the rows
        that may create (default all). Returns whether any option was created (then the sets that
        ``s`` and ``nxt`` keep are dropped)."""
        s, nxt = observed(s, run), observed(nxt, run)
        B, O = s.obs.shape[0], self.num_options
        goal = flat(goal, torch.bool)
        rows = torch.ones(B, dtype=torch.bool) if rows is None else flat(rows, torch.bool)
        if uses_kernels(self.backend, self.active) and s.obs.shape[0] == self.recent.shape[0]:
            cast, cast_next, events = self._grow_work(B)
            hit = kernels.growth_step(s.np(s.obs), nxt.np(nxt.obs), cast, cast_next, self.np("recent"),
                                      self.np("recent_count"), self.np("last"), view(goal), nxt.np(self.contains(nxt)),
                                      s.np(self.contains(s)), view(rows), s.run_np, self.np("active"),
                                      self.np("gestating"), self.np("run_parent"), self.max_children, view(events))
        else:
            self.record(s.obs, nxt.obs)
            events = self._events(s, nxt, goal, rows)
            hit = bool(events.any())
        made = hit and self.create(events, s.obs, s.run)
        if made:
            self.forget(s)
            self.forget(nxt)
        return made

    def _grow_work(self, B: int) -> tuple:
        """:func:`~cst_torchrl._kernels.options.growth_step`'s work arrays ``[rows, D]`` of the
        record's dtype and its events ``[B, 1 + O]`` (a tensor, as :meth:`create` takes them)."""
        work = self.__dict__.get("_grow_arrays")
        if work is None:
            work = self.__dict__["_grow_arrays"] = (np.empty_like(self.np("last")), np.empty_like(self.np("last")),
                                                    torch.empty(B, 1 + self.num_options, dtype=torch.bool))
        return work

    def _events(self, s: Observed, nxt: Observed, goal: Tensor, rows: Tensor) -> Tensor:
        """:meth:`grow`'s target events with room ``[B, 1 + O]`` (the torch path of
        :func:`~cst_torchrl._kernels.options.growth_events`)."""
        events = torch.cat([goal.reshape(-1, 1), self.mature[s.run] & self.contains(nxt)], 1) & rows.reshape(-1, 1)
        events &= ~self.contains(s).any(1, keepdim=True)  # from outside every set
        R, O = self.active.shape
        children = torch.zeros(R, O + 1, dtype=torch.long, device=s.run.device)
        children.scatter_add_(1, self.run_parent + 1, self.active.long())
        room = (children < self.max_children) & (self.active.sum(1, keepdim=True) < O)
        return events & room[s.run]

    @torch.no_grad()
    def create(self, events: Tensor, obs: Tensor, run: Tensor) -> bool:
        """The options that ``events [B, 1 + O]`` call for (:meth:`grow`'s, with room: column 0
        the goal, ``1 + p`` option ``p``'s set), entered from ``obs [B, D]`` by rows of runs
        ``run [B]``: one per run, its lowest row's first event. Returns whether any was created."""
        hit = events.any(1).nonzero().squeeze(-1)
        if hit.numel() and self.generator is None:
            raise ValueError("GrowingOptionSet.create needs its generator (the first fits' pseudo-negatives)")
        made = set()
        for b in hit.tolist():
            r = int(run[b])
            if r in made:
                continue
            made.add(r)
            slot = int(self.active[r].sum())
            self.active[r, slot], self.gestating[r, slot] = True, True
            self.run_parent[r, slot] = int(events[b].long().argmax()) - 1
            self.successes[r, slot] = 0
            self.trigger[r, slot] = obs[b].to(self.trigger.dtype)
            self.groups[0].initiation.fit(self.trajectory(b), r, slot, generator=self.generator)
        return bool(made)

    def extra_repr(self) -> str:
        return (f"R={self.num_runs}, capacity={self.num_options}, A={self.num_actions}, gestation={self.gestation}, "
                f"max_children={self.max_children}, options per run={self.active.sum(1).tolist()}")
