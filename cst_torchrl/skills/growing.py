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

import torch
from torch import Tensor

from cst_torchrl.basis import Abstraction
from cst_torchrl.learners import kernels
from cst_torchrl.learners.kernels import view
from cst_torchrl.skills.option import OptionSet

__all__ = ["GrowingOptionSet"]


class GrowingOptionSet(OptionSet):
    """Up to ``capacity`` options per run over one ``abstraction``, created by :meth:`grow`.

    Args:
        num_runs: ``R``.
        abstraction: the options' view of the observation (policies and initiation sets).
        capacity: option slots per run ``O``.
        obs_dim: ``D`` of the observations (for ``trigger``).
        step_cap: steps of one execution before it fails (and states of a creation trajectory).
        gestation: successful executions that end an option's gestation.
        max_children: options that may target one event (the branching factor).
        rows: env rows :meth:`grow` sees (``runs x envs per run``; default ``num_runs``).
        generator: draws the first fits' pseudo-negatives (may be set later, as ``generator``).
        **kw: :class:`OptionSet`'s learner settings (``num_actions``, ``order``, ``alpha``,
            ``gamma``, ``epsilon``, ``termination_reward``, ``initiation_kw``, ``update_inside_only``).
    """

    active: Tensor
    run_parent: Tensor
    gestating: Tensor
    successes: Tensor
    trigger: Tensor
    recent: Tensor
    recent_count: Tensor
    last: Tensor

    def __init__(self, num_runs: int, abstraction: Abstraction, capacity: int, obs_dim: int, *, step_cap: int = 250,
                 gestation: int = 10, max_children: int = 2, rows: Optional[int] = None,
                 generator: Optional[torch.Generator] = None, **kw):
        rows = num_runs if rows is None else rows
        if min(capacity, step_cap, gestation, max_children, rows) < 1:
            raise ValueError("GrowingOptionSet: capacity, step_cap, gestation, max_children and rows must be >= 1")
        O = int(capacity)
        super().__init__(num_runs, [abstraction], [0] * O, [-1] * O, [int(step_cap)] * O, **kw)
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
    def contains(self, obs: Tensor, run: Tensor) -> Tensor:
        """Initiation sets ``[B, O]``: an option's classifier, nowhere for an unused slot."""
        return super().contains(obs, run) & self.active[run]

    def targets(self, run: Tensor) -> Tensor:
        """Each row's options' targets ``[B, O]``: its run's own (``run_parent``)."""
        return self.run_parent[run]

    def target_holds(self, obs: Tensor, run: Tensor, goal: Optional[Tensor] = None,
                     inside: Optional[Tensor] = None) -> Tensor:
        """``beta_o(obs)`` ``[B, O]`` with each run's own targets (``run_parent``)."""
        inside = self.contains(obs, run) if inside is None else inside
        par = self.run_parent[run]
        hold = inside.gather(1, par.clamp(min=0))
        g = torch.zeros(obs.shape[0], 1, dtype=torch.bool, device=obs.device) if goal is None else goal.reshape(-1, 1).bool()
        return torch.where(par < 0, g.expand_as(hold), hold)

    # ------------------------------------------------------------------ learning
    @torch.no_grad()
    def q_update(self, obs: Tensor, action: Tensor, reward: Tensor, next_obs: Tensor, success: Tensor,
                 run: Tensor, option: Tensor, *, add_termination_reward: bool = True,
                 features: Optional[tuple[Tensor, Tensor]] = None) -> None:
        """:meth:`OptionSet.q_update` with the termination reward for the options that have an
        option as their target in their own run."""
        if obs.shape[0] == 0:
            return
        reward = reward.to(torch.float64)
        if add_termination_reward and self.termination_reward:
            bonus = success.bool() & (self.run_parent[run, option] >= 0)
            reward = reward + bonus.double() * self.termination_reward
        super().q_update(obs, action, reward, next_obs, success, run, option, add_termination_reward=False,
                         features=features)

    @torch.no_grad()
    def learn(self, obs: Tensor, action: Tensor, reward: Tensor, next_obs: Tensor, success: Tensor, run: Tensor,
              option: Tensor, rows: Tensor, inside: Optional[Tensor] = None,
              features: Optional[tuple[Tensor, Tensor]] = None, generator: Optional[torch.Generator] = None, *,
              goal: Optional[Tensor] = None, next_inside: Optional[Tensor] = None,
              active: Optional[Tensor] = None) -> None:
        """Skill chaining's off-policy learning (Konidaris & Barto 2009): the step ``(s, a, r, s')``
        of every ``active [B]`` env row (default all) updates, by Q-learning (:meth:`q_update`),
        *every* option of the row's run whose initiation set holds at ``s`` (``inside [B, O]``, if
        evaluated), the executing one or not; updates from outside a set are ignored. The step is
        terminal for an option whose target holds at ``s'`` (``next_inside``: the sets at ``s'``, if
        evaluated) or where ``goal [B]`` (the episode terminated; ``None``: nowhere, and no root's
        target holds). ``success``, ``rows``, ``option`` and ``generator`` are unused: the executing
        option learns as the others do."""
        if not self.learning:
            return
        inside = self.contains(obs, run) if inside is None else inside
        if kernels.compiled(reward) and features is not None and goal is not None and next_inside is not None:
            self._compiled_learn_off_policy(action, reward, run, inside, features, goal, next_inside, active)
            return
        if active is not None:
            inside = inside & active.reshape(-1, 1)
        b, o = inside.nonzero(as_tuple=True)
        if b.numel() == 0:
            return
        hold = self.target_holds(next_obs, run, goal, inside=next_inside)[b, o]
        if goal is not None:
            hold |= goal.reshape(-1).bool()[b]
        grp = self.groups[0]
        phi, next_phi = (grp.features(obs), grp.features(next_obs)) if features is None else features
        self.q_update(obs[b], action[b], reward[b], next_obs[b], hold, run[b], o, features=(phi[b], next_phi[b]))

    def _compiled_learn_off_policy(self, action, reward, run, inside, features, goal, next_inside, active) -> None:
        """:meth:`learn` on the CPU with the features, ``goal`` and ``next_inside`` given, in one kernel
        (:func:`kernels.option_off_policy_q_learning <cst_torchrl.learners.kernels.option_off_policy_q_learning>`)."""
        q = self.groups[0].q
        R, O, A, m = q.weight.shape
        B = run.shape[0]
        active = torch.ones(B, dtype=torch.bool) if active is None else active.reshape(-1)
        phi, next_phi = (f.to(q.weight.dtype).contiguous() for f in features)
        kernels.option_off_policy_q_learning(
            view(q.weight.view(R * O, A, m)), view(q.step_scales), view(phi), view(next_phi), O,
            view(run.long().contiguous()), view(self.local), view(self.run_parent), view(inside.contiguous()),
            view(next_inside.contiguous()), view(active.contiguous()), view(goal.reshape(-1).bool().contiguous()),
            view(action.long().contiguous()), view(reward.to(torch.float64).contiguous()), float(self.termination_reward),
            float(q.gamma), float(q.alpha))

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
        obs = obs.to(self.recent.dtype)
        if kernels.compiled(self.recent):
            kernels.record_transitions(view(obs.contiguous()), view(next_obs.to(self.recent.dtype).contiguous()),
                                       view(self.recent), view(self.recent_count), view(self.last))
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
    def grow(self, obs: Tensor, next_obs: Tensor, goal: Tensor, run: Tensor, rows: Optional[Tensor] = None,
             next_inside: Optional[Tensor] = None) -> bool:
        """Record the transitions ``obs -> next_obs [B, D]`` of every env row (runs ``run [B]``)
        and create the options they call for (module docstring); ``goal [B]``: ``next_obs`` is the
        task's goal; ``rows [B]`` (bool): the rows that may create (default all); ``next_inside
        [B, O]``: :meth:`contains` at ``next_obs``, if evaluated. Returns whether any option was created."""
        self.record(obs, next_obs)
        goal, mature = goal.reshape(-1, 1).bool(), self.mature[run]
        # the events first (most steps enter none), the initiation sets at obs only then
        if bool(mature.any()):
            mature = mature & (self.contains(next_obs, run) if next_inside is None else next_inside)
        events = torch.cat([goal, mature], 1)
        if rows is not None:
            events &= rows.reshape(-1, 1)
        if not bool(events.any()):
            return False
        events &= ~self.contains(obs, run).any(1, keepdim=True)  # [B, 1 + O], from outside every set
        R, O = self.active.shape
        children = torch.zeros(R, O + 1, dtype=torch.long, device=run.device)
        children.scatter_add_(1, self.run_parent + 1, self.active.long())
        room = (children < self.max_children) & (self.active.sum(1, keepdim=True) < O)
        events &= room[run]
        return self.create(events, obs, run)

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
