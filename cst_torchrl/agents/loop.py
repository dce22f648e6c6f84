"""The training loop shared by the CST and flat agents, on any discrete-action TorchRL env.

``train(agent, env, episodes, runs)`` drives an ``EnvBase`` through its tensordict interface:
``env.reset()``, then per step ``manager(td)`` (the :class:`~cst_torchrl.manager.OptionManager`,
the agent's only acting path), ``env.step(td)``, the learning updates from ``td["next"]``,
``env.step_mdp`` and a partial reset (``"_reset"``) of the rows whose episode ended. The env has batch
size ``(R * E,)`` (``R`` runs x ``E`` envs per run; env row ``b`` belongs to run ``b // E``) or is
unbatched (``()``, one run, one env). Its ``action_spec`` must be ``Categorical`` or ``OneHot``
(:func:`~cst_torchrl.actions.discrete_actions`); its ``"terminated"`` marks the goal (the task's
end), its ``"truncated"`` and the loop's ``max_episode_steps`` cap (paper: 10,000 actions) a
truncation. Seed the env yourself (``env.set_seed``) for reproducible starts; ``seed`` seeds the
one ``torch.Generator`` of the agent's draws (initiation pseudo-negatives, exploration).

Every env row is one run's current episode; rows run their episodes one after another,
unsynchronised (a short episode is followed at once by the run's next one), until every run has
``episodes`` episodes. Per step, for every active row (a run still short of its episodes):

1. ``manager(td)``: options whose termination holds at ``s`` end; rows with no running option make
   a new choice ``c'`` (epsilon-greedy among primitives and available options), and the choice
   that just completed, ``(s_0, c)`` with return ``G`` over ``k`` steps, gets the SMDP Sarsa update
   ``Q(s_0, c) += alpha (G + Q(s, c') - Q(s_0, c))``.
2. ``env.step``: ``s'``, ``r``.
3. Executing options: Q-learning on ``(s, a, r, s')`` (only from inside the option's initiation
   set with ``OptionSet.update_inside_only``; skill chaining's options learn off-policy instead:
   every option whose set holds at ``s``), terminal where the target holds at ``s'``
   (or the episode terminated); an execution that reached its target (success) or hit its step cap
   (failure) adds its start state to the option's initiation data with that label. Options that
   grow (skill chaining's :class:`~cst_torchrl.skills.growing.GrowingOptionSet`) then see every
   transition ``s -> s'`` (``grow``) and may create options.
4. Episode end: the current choice gets a terminal update (goal) or one bootstrapped from ``c'``
   chosen at ``s'`` (truncation); the episode is recorded (:class:`EpisodeLog`) and the row reset.

Why not a ``Collector`` and a loss module: learning here is online and per step (the SMDP update of
a choice needs the choice made at the next state, and options' initiation sets change what the
manager may choose at the next step), with ``R`` learners in one batch; a collector's batches of
frames would delay every update by a batch and a loss module's gradient step is not the linear
TD rule. The loop uses TorchRL's env interface (``env.step_mdp``: the env's precomputed
``step_mdp``) and loggers instead.

The compiled step: skill chaining's agents (a :class:`~cst_torchrl.skills.growing.GrowingOptionSet`
of one abstraction, shared with the manager) on the CPU with a batched env take
:meth:`Trainer._compiled_step` instead of the general :meth:`Trainer.step`. It runs the same kernels on
the same inputs in the same order and draws the same uniforms, so its numbers are the general
step's, bit for bit (``tests/test_skill_chaining.py`` compares the two over whole runs); it keeps
the manager's per-row state in the loop's own tensors rather than in the tensordict's ``"cst"``
entries (a checkpoint holds it there, so either step resumes the other's), computes the
abstraction once a state for the features and the initiation sets, and does the options' work
after the env's step in one kernel and the growth's events in another. It is about 2-3x faster a
step at 20 rows (``benchmarks/bench_skill_chaining_step.py``); skill chaining's 250 pre-learning
episodes are most of the Figure-4 experiment. ``Trainer(..., compiled_step=False)`` takes the
general step.

Checkpoints (``torch.save``, loadable with ``weights_only=True``) hold every learner tensor, the
generator state, the env rows' states (``reset(td, set_state=True)`` with a ``"state"`` key and the
env's ``rng_state``, where the env has them: ``PinBallEnv`` does, and its resume is exact; other
envs restart their episodes) and the loop's counters; ``resume=True`` continues an interrupted run.
"""

from __future__ import annotations

import os
from pathlib import Path
from types import SimpleNamespace
from typing import NamedTuple, Optional

import numpy as np
import torch
from tensordict import TensorDict
from torch import Tensor

from cst_torchrl.actions import discrete_actions
from cst_torchrl.agents.episodes import EpisodeLog
from cst_torchrl.learners import kernels
from cst_torchrl.learners.kernels import view
from cst_torchrl.manager import STATE_KEYS, Known, OptionManager, OptionState, greedy_now

__all__ = ["TrainResult", "Trainer", "train", "evaluate", "EvalResult", "CHECKPOINT_FORMAT", "TrainingInterrupted"]

CHECKPOINT_FORMAT = "cst-torchrl/training-checkpoint"
CHECKPOINT_VERSION = 2


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C during :func:`train`: raised after the run's state was written to ``checkpoint``
    (``None``: the run had no checkpoint path, nothing was kept); ``resume=True`` continues it."""

    def __init__(self, checkpoint: Optional[Path]):
        super().__init__(str(checkpoint))
        self.checkpoint = checkpoint


class TrainResult(NamedTuple):
    """What :func:`train` returns: ``returns [runs, episodes]`` (float64, NaN where unfinished), the
    trained manager, and the run's :class:`EpisodeLog` (steps, goals, option counts per episode)."""

    returns: Tensor
    manager: OptionManager
    log: EpisodeLog


class _Rows:
    """Per-row loop state ``[B]``: the running choice's return ``G`` and length ``k``, the episode's
    return and steps, and the options' termination at the current state (from step 3). ``inside
    [B, O]`` holds the options' initiation sets at the current state when still valid (evaluated at
    step 3 and neither refined nor reset since), else ``None``; ``phi`` / ``option_phi`` hold the
    manager's / the (one-group) options' features at the current state and ``phi_start`` the
    manager's at the choice's start (each ``None`` until computed, and after a reset)."""

    FIELDS = ("G", "k", "ep_ret", "ep_steps", "ended", "success")

    def __init__(self, B: int, device):
        f, z, b = torch.float64, torch.long, torch.bool
        self.G, self.ep_ret = (torch.zeros(B, dtype=f, device=device) for _ in range(2))
        self.k, self.ep_steps = (torch.zeros(B, dtype=z, device=device) for _ in range(2))
        self.ended, self.success = (torch.zeros(B, dtype=b, device=device) for _ in range(2))
        self.inside = self.phi = self.option_phi = self.phi_start = None

    def advance(self, decision: Tensor, reward: Tensor, goal: Tensor, env_done: Tensor, option: Tensor, active: Tensor,
                max_steps: int) -> _Step:
        """One step's bookkeeping (float64 ``reward``, bool ``goal`` and ``env_done`` ``[B]`` from
        the env, the manager's ``decision`` and ``option [B]``): the choice's ``G``, ``k`` (restarted
        where ``decision``) and the episode's return and steps add the step; ``ended`` /
        ``success`` must already hold the options' termination at the new state. On the CPU in one
        kernel (:func:`kernels.loop_rows <cst_torchrl.learners.kernels.loop_rows>`)."""
        if kernels.compiled(self.G):
            out = [torch.empty(decision.shape[0], dtype=torch.bool) for _ in range(5)]
            flags = kernels.loop_rows(view(decision), view(reward), view(goal), view(env_done), view(option),
                                      view(active), view(self.ended), view(self.success), int(max_steps), view(self.G),
                                      view(self.k), view(self.ep_ret), view(self.ep_steps), *(view(t) for t in out))
            return _Step(*out, *flags)
        self.G = self.G.masked_fill(decision, 0.0) + reward
        self.k = self.k.masked_fill(decision, 0) + 1
        self.ep_ret, self.ep_steps = self.ep_ret + reward, self.ep_steps + 1
        done = goal | (self.ep_steps >= max_steps) | env_done
        executing = (option >= 0) & active
        labelled = executing & self.ended & ~(goal & ~self.success)
        finished = done & active
        out = (done, executing, self.success | goal, labelled, finished)
        return _Step(*out, *(bool(t.any()) for t in (executing, labelled, finished, done)))

    def clear(self, rows: Tensor) -> None:
        for name in self.FIELDS:
            v = getattr(self, name)
            setattr(self, name, torch.where(rows, torch.zeros_like(v), v))

    def state_dict(self) -> dict:
        return {name: getattr(self, name) for name in self.FIELDS}

    def load_state_dict(self, d: dict) -> None:
        for name in self.FIELDS:
            setattr(self, name, d[name])
        self.inside = self.phi = self.option_phi = self.phi_start = None


class _Step(NamedTuple):
    """The rows' flags after one env step ``[B]`` bool (:meth:`_Rows.advance`) and whether any holds."""

    done: Tensor       # the episode ended (goal, the env's end or the step cap)
    executing: Tensor  # an option ran this step (in an active row)
    target: Tensor     # the option reached its target or the episode its goal: its step is terminal
    labelled: Tensor   # the execution ended with a label for its initiation set
    finished: Tensor   # an episode of an active row ended
    any_executing: bool
    any_labelled: bool
    any_finished: bool
    any_done: bool


def _flat(td, key, B: int, *tail) -> Tensor:
    v = td.get(key)
    return v if v.dim() == 1 + len(tail) and v.shape[0] == B else v.reshape(B, *tail)


def _reset_rows(env, td, done: Tensor):
    """Partial reset (``"_reset"``) of the env rows ``done [B]``. The env's reset zeroes the keys it
    does not own, so the manager's state is put back, with no option and no choice in the rows that
    start a new episode."""
    kept = td.get("cst").clone()
    td.set("_reset", done.reshape(*env.batch_size, 1).to(td.device))
    td = env.reset(td)
    td.pop("_reset", None)
    d = done.to(td.device).reshape(env.batch_size)
    for key in ("option", "option_steps", "choice"):
        old = kept.get(key)
        kept.set(key, torch.where(d, torch.full_like(old, 0 if key == "option_steps" else -1), old))
    td.set("cst", kept)
    return td


class Trainer:
    """One training run of ``agent`` on ``env`` (see the module docstring); :func:`train` drives it.
    ``compiled_step=False``: skill chaining on the CPU takes the general step too (module
    docstring, "The compiled step"; the same numbers, slower)."""

    def __init__(self, agent, env, episodes: int, runs: int, seed: int = 0, envs_per_run: int = 1,
                 max_episode_steps: int = 10000, observation_key="observation", device=None,
                 compiled_step: bool = True):
        self.agent, self.env, self.key = agent, env, observation_key
        self.R, self.E, self.episodes, self.seed = int(runs), int(envs_per_run), int(episodes), int(seed)
        self.B = self.R * self.E
        bs = tuple(env.batch_size)
        if bs not in ((self.B,),) and not (bs == () and self.B == 1):
            raise ValueError(f"env batch size {bs}: the loop needs ({self.B},) = runs x envs per run"
                             + (" (or an unbatched env for one run of one env)" if self.B == 1 else ""))
        self.actions = discrete_actions(env.action_spec)
        self.max_episode_steps = int(max_episode_steps)
        self.device = torch.device(device if device is not None else (env.device or "cpu"))
        # the learners are built on the CPU (their first fits draw from a CPU generator), then moved;
        # on another device the exploration draws come from a generator there, seeded alike
        build_gen = torch.Generator().manual_seed(self.seed)
        self.manager: OptionManager = agent.build(self.R, self.actions, build_gen, self.E, device=self.device)
        if self.device.type != "cpu":
            self.manager.generator = torch.Generator(device=self.device).manual_seed(self.seed)
        self.generator = self.manager.generator
        self.run = self.manager.run_index(self.B, self.device)
        # options that create options from the transitions (skill chaining's GrowingOptionSet.grow)
        self.grows = callable(getattr(self.manager.options, "grow", None))
        O = self.manager.num_options
        self.log = EpisodeLog(self.R, self.episodes, O, self.B, self.E)
        self.rows = _Rows(self.B, self.device)
        self._active: Optional[Tensor] = None  # the rows whose run is short of its episodes, while valid
        self.total = 0
        self.td = env.reset()
        # skill chaining on the CPU: the compiled step (module docstring), unless asked for the general one
        self.compiled_step = bool(compiled_step) and self._compiles(env)
        if self.compiled_step:
            D = self.obs(self.td).shape[-1]
            self._state = OptionState.empty(self.B, D, self.obs(self.td).dtype)
            self._started = False
            self._flags = tuple(torch.zeros(self.B, dtype=torch.bool) for _ in range(6))
            self._action = torch.zeros(self.B, dtype=torch.long)
            self._events = torch.zeros(self.B, 1 + self.manager.num_options, dtype=torch.bool)
            self._views = self._feature_buffers = None

    def _compiles(self, env) -> bool:
        """Whether :meth:`_compiled_step` can stand for :meth:`step`: a ``GrowingOptionSet`` of one
        abstraction and Fourier basis shared with the manager, one env row per ``rows`` of its
        record, learners and env on the CPU with the kernels on (outside ``torch_reference``)."""
        from cst_torchrl.basis import FourierBasis
        from cst_torchrl.skills.growing import GrowingOptionSet

        man, opts = self.manager, self.manager.options
        if type(opts) is not GrowingOptionSet or len(opts.groups) != 1:
            return False
        grp = opts.groups[0]
        dt = man.q.weight.dtype
        return (kernels.compiled(man.q.weight) and torch.device(env.device or "cpu").type == "cpu"
                and tuple(env.batch_size) == (self.B,) and opts.recent.shape[0] == self.B
                and man.abstraction == grp.abstraction == grp.initiation.abstraction
                and grp.q.weight.dtype == grp.initiation.weight.dtype == dt
                and type(man.basis) is FourierBasis and type(grp.basis) is FourierBasis)

    @property
    def finished(self) -> bool:
        return self.log.finished

    def obs(self, td) -> Tensor:
        return _flat(td, self.key, self.B, -1).to(self.device)

    @torch.no_grad()
    def step(self) -> None:
        """One loop step for every row (module docstring, steps 1-4)."""
        if self.compiled_step:
            if not kernels.compiled(self.manager.q.weight):
                raise RuntimeError("this Trainer took skill chaining's compiled step when it was built: build it "
                                   "inside kernels.torch_reference() for the torch path, or with compiled_step=False")
            self._compiled_step()
            return
        B, man, opts, rows, run = self.B, self.manager, self.manager.options, self.rows, self.run
        if self._active is None:  # changes only when an episode is recorded
            self._active = self.log.active(run)
        active = self._active
        td = self.td
        obs = self.obs(td)
        cst = td.get("cst", None)
        prev_choice = None if cst is None else cst.get("choice", None)
        prev_start = None if cst is None else cst.get("choice_start", None)
        one_group = opts is not None and len(opts.groups) == 1
        if rows.phi is None:
            rows.phi = man.features(obs)
            rows.option_phi = opts.groups[0].features(obs) if one_group else None
        known = Known(rows.ended, rows.success, rows.inside, rows.phi, rows.option_phi)
        inside = rows.inside
        if self.device.type != "cpu" and td.device != self.device:  # learners on another device: act there
            td.update(man(td.to(self.device), known=known).select("action", "cst").to(td.device))
        else:
            man(td, known=known)
        cst = td.get("cst")
        decision, choice, option, steps, action = (_flat(cst, k, B).to(self.device) for k in
                                                   ("decision", "choice", "option", "option_steps", "action"))
        start = _flat(cst, "choice_start", B, -1).to(self.device)
        # 1. SMDP update of the choices completed at s (a new decision follows them)
        if prev_choice is not None:
            prev_choice, prev_start = prev_choice.reshape(B).to(self.device), prev_start.reshape(B, -1).to(self.device)
            if rows.phi_start is None:
                rows.phi_start = man.features(prev_start)
            man.complete(rows.phi_start, prev_choice, rows.G, rows.k, rows.phi, choice, run, decision, active)
        # the rows that decided here start their choice at this state
        rows.phi_start = rows.phi.clone() if rows.phi_start is None else \
            torch.where(decision.unsqueeze(-1), rows.phi, rows.phi_start)
        new = (decision & active).nonzero().squeeze(-1)
        if new.numel():
            self.log.count_choices(new, choice[new], man.num_actions)
        # 2. act
        td = self.env.step(td)
        nxt = td.get("next")
        next_obs = self.obs(nxt)
        reward = _flat(nxt, "reward", B).to(self.device, torch.float64)
        goal = _flat(nxt, "terminated", B).to(self.device).bool()
        env_done = _flat(nxt, "done", B).to(self.device).bool()
        self.total += 1
        next_phi = man.features(next_obs)
        next_option_phi = opts.groups[0].features(next_obs) if one_group else None
        if opts is not None:  # the options' termination at s'
            rows.inside = opts.contains(next_obs, run)
            rows.ended, rows.success = opts.terminates(next_obs, run, option, steps, goal, inside=rows.inside)
        st = rows.advance(decision, reward, goal, env_done, option, active, self.max_episode_steps)
        done = st.done
        # 3. executing options: Q-learning, initiation refinement
        if opts is not None:
            opts.learn(obs, action, reward, next_obs, st.target, run, option, st.executing, inside,
                       None if next_option_phi is None else (rows.option_phi, next_option_phi), self.generator,
                       goal=goal, next_inside=rows.inside, active=active)
            if st.any_executing:
                if st.any_labelled:
                    j = st.labelled.nonzero().squeeze(-1)
                    opts.refine(start[j], rows.success[j], run[j], option[j])
                    rows.inside = None  # the refined sets changed
                    self.log.count_outcomes(j, option[j], rows.success[j])
            if self.grows and opts.grow(obs, next_obs, goal, run, active, next_inside=rows.inside):
                rows.inside = None  # a new option (skill chaining)
        # 4. episode ends
        if st.any_finished:
            i = st.finished.nonzero().squeeze(-1)
            nxt_choice = man.choose(next_obs[i], run[i])
            man.smdp_update(start[i], choice[i], rows.G[i], rows.k[i], next_obs[i], nxt_choice, goal[i], run[i],
                            rows.phi_start[i], next_phi[i])
            self.log.record(i, rows.ep_ret[i], rows.ep_steps[i], goal[i])
            self._active = None
        td = self.env.step_mdp(td)
        rows.phi, rows.option_phi = next_phi, next_option_phi
        if st.any_done:
            rows.clear(done)
            rows.inside = rows.phi = rows.option_phi = None  # the reset rows are at new states
            td = _reset_rows(self.env, td, done)
        self.td = td

    def _bind(self) -> SimpleNamespace:
        """Numpy views of the learners' and the loop's tensors that :meth:`_compiled_step` updates in
        place (made again after a checkpoint is loaded, which replaces some of them, and after an
        option is created, which changes the rows' targets and slots)."""
        man, opts, log, st = self.manager, self.manager.options, self.log, self._state
        grp = opts.groups[0]
        A, O, W, Wo = man.num_actions, man.num_options, man.q.weight, grp.q.weight
        R, _, Ao, m = Wo.shape
        v = SimpleNamespace(**{k: view(t) for k, t in dict(
            W=W.view(man.num_runs, A + O, -1), scales=man.q.step_scales, Wo=Wo.view(R * O, Ao, m),
            scales_o=grp.q.step_scales, run=self.run, local=opts.local, run_parent=opts.run_parent,
            step_cap=opts.step_cap, gestating=opts.gestating, slot_active=opts.active, recent=opts.recent,
            recent_count=opts.recent_count, last=opts.last, option=st.option, steps=st.steps, choice=st.choice,
            start=st.start, action=self._action, events=self._events, row_choices=log.row_choices,
            row_primitives=log.row_primitives, row_starts=log.row_starts, row_successes=log.row_successes,
            **{f: getattr(self.rows, f) for f in _Rows.FIELDS}).items()})
        v.flags = tuple(view(t) for t in self._flags)
        v.prev = np.empty_like(v.choice)
        B, D = st.start.shape
        v.cast = tuple(np.empty((B, D), dtype=v.recent.dtype) for _ in range(2))
        v.q_work, v.qo_work = man._work(self.B, A + O, W.dtype), man._work(self.B, Ao, Wo.dtype)[0]
        v.slots = opts.active[self.run]  # [B, O]: the slots that hold an option, per row
        v.parent = view(opts.targets(self.run).contiguous())
        return v

    def _at(self, obs: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """At observations ``obs [B, D]``: the manager's and the options' features
        (``OptionManager.features``, ``_Group.features``) and the options' initiation sets
        (``GrowingOptionSet.contains``: the classifier's logits, ``sigmoid >= 0.5``, the used
        slots), the same numbers by fewer calls: the abstraction (which
        the three share) in one kernel (:func:`kernels.abstract <cst_torchrl.learners.kernels.abstract>`),
        the features into the one of two pairs of buffers that the rows' current features do not hold."""
        man, opts = self.manager, self.manager.options
        grp = opts.groups[0]
        init = grp.initiation
        if self._feature_buffers is None:  # one abstraction and dtype for all three (_compiles)
            B, dt = obs.shape[0], man.q.weight.dtype
            self._feature_buffers = [(torch.empty(B, man.basis.num_features, dtype=dt),
                                      torch.empty(B, grp.basis.num_features, dtype=dt)) for _ in range(2)]
            self._unit = torch.empty(B, man.abstraction.dim, dtype=dt)
            self._bounds = tuple(view(t) for t in man.abstraction.bounds(dt, columns_of=obs.shape[-1]))
        phi, option_phi = next(p for p in self._feature_buffers if p[0] is not self.rows.phi)
        u = self._unit
        kernels.abstract(view(obs), *self._bounds, view(u))
        z = torch.empty(obs.shape[0], opts.num_options, dtype=u.dtype)
        kernels.polynomial_logits(view(u), view(init._exponents), view(init.weight), self._views.run, view(z))
        return man.basis(u, out=phi), grp.basis(u, out=option_phi), (torch.sigmoid(z) >= 0.5) & self._views.slots

    def _compiled_step(self) -> None:
        """:meth:`step` for skill chaining on the CPU (module docstring, "The compiled step"): the
        same kernels on the same inputs in the same order, so the same numbers, with the manager's
        per-row state in the loop's own tensors (``_state``) instead of the tensordict's ``"cst"``
        entries, the work around the decisions in :func:`kernels.decision_bookkeeping
        <cst_torchrl.learners.kernels.decision_bookkeeping>`, the options' part after the env's
        step in :func:`kernels.skill_chaining_after_step
        <cst_torchrl.learners.kernels.skill_chaining_after_step>` and their growth's events in
        :func:`kernels.growth_events <cst_torchrl.learners.kernels.growth_events>`."""
        B, man, opts, rows, run, g = self.B, self.manager, self.manager.options, self.rows, self.run, self.generator
        if self._views is None:
            self._views = self._bind()
        v = self._views
        if self._active is None:
            self._active = self.log.active(run)
            self._active_view = view(self._active)
        st, grp, log = self._state, opts.groups[0], self.log
        A, O = man.num_actions, man.num_options
        td = self.td
        obs = self.obs(td).contiguous()
        if rows.phi is None:
            rows.phi, rows.option_phi, inside = self._at(obs)
            rows.inside = inside if rows.inside is None else rows.inside
        if rows.inside is None:
            rows.inside = opts.contains(obs, run)
        inside = rows.inside
        if rows.phi_start is None:  # the running choices' start features (none yet: the state's)
            rows.phi_start = man.features(st.start) if self._started else rows.phi.clone()
        phi, option_phi, vin, obs_v = view(rows.phi), view(rows.option_phi), view(inside), view(obs)
        # 1. the manager's decisions (OptionManager.step), the options' actions, the SMDP update
        greedy = greedy_now()
        decision, done, _, _, labelled, finished = self._flags
        f_dec, f_done, f_exe, f_tgt, f_lab, f_fin = v.flags
        np.copyto(v.prev, v.choice)
        u = torch.rand(B * (2 * (A + O) + 1), generator=g)
        any_executing = kernels.manager_decide(
            phi, v.W, v.run, vin, v.parent, v.option, v.steps, v.choice, v.ended, view(u),
            0.0 if greedy else man.q.epsilon, A, *v.q_work, f_dec, obs_v, v.start, v.start)
        if any_executing:
            u = torch.rand(B * (2 * opts.num_actions + 1), generator=g)
            kernels.option_act(option_phi, v.Wo, O, v.run, v.local, v.option, v.choice, view(u),
                               0.0 if greedy else grp.q.epsilon, v.qo_work, v.action)
        else:
            np.copyto(v.action, v.choice)
        kernels.decision_bookkeeping(self._started, v.W, v.scales, view(rows.phi_start),
                                     phi, v.prev, v.choice, v.G, v.k, f_dec, self._active_view, v.run, man.q.gamma,
                                     man.q.alpha, A, v.row_choices, v.row_primitives, v.row_starts, v.steps)
        self._started = True
        # 2. act
        td.set("action", self.actions.encode(self._action.clone()))
        td = self.env.step(td)
        nxt = td.get("next")
        next_obs = self.obs(nxt).contiguous()
        reward = _flat(nxt, "reward", B).to(torch.float64).contiguous()
        goal = _flat(nxt, "terminated", B).bool().contiguous()
        env_done = _flat(nxt, "done", B).bool().contiguous()
        self.total += 1
        next_phi, next_option_phi, next_inside = self._at(next_obs)
        # 3. the options' termination, the rows' bookkeeping, off-policy learning, trajectories
        q_o = grp.q
        vgoal = view(goal)
        any_executing, refines, any_finished, any_done = kernels.skill_chaining_after_step(
            vin, view(next_inside), v.run, v.run_parent, v.parent, v.step_cap, v.gestating, v.option, v.steps, f_dec,
            self._active_view, view(reward), vgoal, view(env_done), self.max_episode_steps, v.ended, v.success, v.G,
            v.k, v.ep_ret, v.ep_steps, f_done, f_exe, f_tgt, f_lab, f_fin, opts.learning, v.Wo, v.scales_o,
            option_phi, view(next_option_phi), v.local, v.action, opts.termination_reward, q_o.gamma, q_o.alpha, obs_v,
            view(next_obs), *v.cast, v.recent, v.recent_count, v.last, v.row_successes)
        inside_now = inside
        if refines:  # a gestating option's initiation set learns: the sets at s and s' change
            j = labelled.nonzero().squeeze(-1)
            opts.refine(st.start[j], rows.success[j], run[j], st.option[j])
            inside_now, next_inside = opts.contains(obs, run), opts.contains(next_obs, run)
        if kernels.growth_events(vgoal, view(next_inside), view(inside_now), self._active_view, v.run, v.slot_active,
                                 v.gestating, v.run_parent, opts.max_children, v.events) \
                and opts.create(self._events, obs, run):
            next_inside = None  # a new option (its set holds somewhere)
            self._views = None  # its slot's target and rows changed
        # 4. episode ends
        if any_finished:
            i = finished.nonzero().squeeze(-1)
            nxt_choice = man.choose(next_obs[i], run[i])
            man.smdp_update(st.start[i], st.choice[i], rows.G[i], rows.k[i], next_obs[i], nxt_choice, goal[i], run[i],
                            rows.phi_start[i], next_phi[i])
            log.record(i, rows.ep_ret[i], rows.ep_steps[i], goal[i])
            self._active = None
        td = self.env.step_mdp(td)
        rows.phi, rows.option_phi, rows.inside = next_phi, next_option_phi, next_inside
        if any_done:
            for f in _Rows.FIELDS:  # rows.clear, in place (the views stay valid)
                getattr(rows, f).masked_fill_(done, 0)
            rows.inside = rows.phi = rows.option_phi = None
            td.set("_reset", done.reshape(*self.env.batch_size, 1))
            td = self.env.reset(td)
            td.pop("_reset", None)
            st.option.masked_fill_(done, -1)
            st.steps.masked_fill_(done, 0)
            st.choice.masked_fill_(done, -1)
        self.td = td

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict:
        env = self.env
        td_state = self.td.exclude("next", "_reset").to_dict()
        if self.compiled_step and self._started:  # the manager's state, where the general step keeps it
            td_state["cst"] = {k: v.clone() for k, v in zip(STATE_KEYS, self._state)}
        return {
            "format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "agent": self.agent.name,
            "runs": self.R, "episodes": self.episodes, "envs_per_run": self.E, "seed": self.seed,
            "total_steps": self.total, "manager": self.manager.state_dict(), "generator": self.generator.get_state(),
            "rows": self.rows.state_dict(), "log": self.log.state_dict(),
            "env_td": td_state,
            "env_rng": env.rng_state() if hasattr(env, "rng_state") else None,
        }

    def load_state_dict(self, d: dict, source: str) -> None:
        if not isinstance(d, dict) or d.get("format") != CHECKPOINT_FORMAT or d.get("version") != CHECKPOINT_VERSION:
            raise ValueError(f"{source}: not a cst-torchrl training checkpoint of version {CHECKPOINT_VERSION}")
        cfg = (d["runs"], d["episodes"], d["envs_per_run"], d["seed"], d["agent"])
        want = (self.R, self.episodes, self.E, self.seed, self.agent.name)
        if cfg != want:
            raise ValueError(f"{source}: checkpoint of (runs, episodes, envs_per_run, seed, agent) = {cfg}, asked {want}")
        try:
            self.manager.load_state_dict(d["manager"])
        except RuntimeError as e:
            raise ValueError(f"{source}: the checkpoint's agent does not fit this one ({str(e).splitlines()[0]})") from None
        self.generator.set_state(d["generator"])
        self.rows.load_state_dict(d["rows"])
        self.log.load_state_dict(d["log"])
        self._active = None
        self.total = int(d["total_steps"])
        saved = TensorDict(d["env_td"], batch_size=self.env.batch_size)
        if "state" in saved.keys() and getattr(self.env, "_supports_set_state", False):
            self.td = self.env.reset(saved.clone(), set_state=True).update(saved.select("cst", strict=False))
        else:  # the env cannot be put back: its episodes restart (not exact)
            self.td = self.env.reset().update(saved.select("cst", strict=False))
        if d.get("env_rng") is not None and hasattr(self.env, "set_rng_state"):
            self.env.set_rng_state(d["env_rng"])
        self._views = None
        if self.compiled_step:  # the saved manager state, or none yet (a checkpoint of step 0)
            cst = saved.get("cst", None)
            fresh = OptionState.empty(self.B, self._state.start.shape[-1], self._state.start.dtype)
            for mine, k, empty in zip(self._state, STATE_KEYS, fresh):
                mine.copy_(empty if cst is None else _flat(cst, k, self.B, *mine.shape[1:]))
            self._started = cst is not None

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".tmp")
        torch.save(self.state_dict(), tmp)
        os.replace(tmp, path)


def _load_checkpoint(path: Path) -> dict:
    try:
        return torch.load(path, weights_only=True, map_location="cpu")
    except Exception as e:  # noqa: BLE001 - a truncated or foreign file is one clear line
        raise ValueError(f"{path}: unreadable training checkpoint ({type(e).__name__}); delete it or run "
                         f"without resume") from None


@torch.no_grad()
def train(agent, env, episodes: int, runs: int, seed: int = 0, *, envs_per_run: int = 1,
          max_episode_steps: int = 10000, checkpoint_path=None, resume: bool = False, checkpoint_every: int = 20000,
          stop_after_steps: Optional[int] = None, progress: bool = True, logger=None, log_path=None,
          observation_key="observation", device=None, compiled_step: bool = True) -> TrainResult:
    """Train ``runs`` independent agents for ``episodes`` episodes each (module docstring); the
    trained learners are returned and kept as ``agent.manager`` (for :func:`evaluate`, :func:`save_agent
    <cst_torchrl.agents.save_agent>`).

    Args:
        agent: a :class:`~cst_torchrl.agents.CSTAgent` or :class:`~cst_torchrl.agents.FlatAgent`
            (anything with ``build(runs, actions, generator, envs_per_run, device) -> OptionManager``
            and ``name``).
        env: a TorchRL ``EnvBase`` of batch size ``(runs * envs_per_run,)``, or unbatched for one
            run of one env; discrete actions (``Categorical`` or ``OneHot``).
        episodes: per run.
        seed: seeds the agent's generator (initiation pseudo-negatives, exploration).
        max_episode_steps: episode cap (paper: 10,000 actions).
        checkpoint_path: written every ``checkpoint_every`` steps and at the end; ``None``: none.
        resume: continue from ``checkpoint_path`` if it exists (a truncated or mismatched one is a
            ``ValueError`` of one line).
        stop_after_steps: stop (after checkpointing) once this many loop steps are done in total
            (simulates an interruption; unfinished episodes stay NaN).
        logger: a ``torchrl.record.loggers`` logger (e.g. ``CSVLogger``), or ``None``: per episode,
            :meth:`EpisodeLog.log_to` writes ``{name}/return``, ``/length``, ``/reached_goal``,
            ``/primitive_share`` and per option ``/option_{o}_starts`` and ``_successes``, at step
            ``run * episodes + episode``.
        log_path: a per-episode CSV (run, episode, return, steps, reached_goal), rewritten from
            the checkpoint on resume.
        observation_key: the observation's key.
        device: of the learners (default: the env's; built on the CPU, then moved; not exercised on
            a GPU in this project's tests).
        compiled_step: ``False``: skill chaining takes the general step too (module docstring,
            "The compiled step"; the same numbers).
    """
    tr = Trainer(agent, env, episodes, runs, seed, envs_per_run, max_episode_steps, observation_key, device,
                 compiled_step)
    ckpt = Path(checkpoint_path) if checkpoint_path is not None else None
    if resume and ckpt is not None and ckpt.exists():
        tr.load_state_dict(_load_checkpoint(ckpt), str(ckpt))
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=tr.R * episodes, initial=tr.log.num_done, desc=f"{agent.name} episodes", unit="ep")
    sink = tr.log.sink(log_path, logger, agent.name)
    last_ckpt = tr.total
    try:
        while not tr.finished and (stop_after_steps is None or tr.total < stop_after_steps):
            before = tr.log.num_done
            tr.step()
            if tr.log.num_done > before:
                sink.flush()
                if bar is not None:
                    bar.update(tr.log.num_done - before)
            if ckpt is not None and tr.total - last_ckpt >= checkpoint_every:
                tr.save(ckpt)
                last_ckpt = tr.total
    except KeyboardInterrupt:
        if bar is not None:
            bar.close()
        if ckpt is not None:
            tr.save(ckpt)
        raise TrainingInterrupted(ckpt) from None
    if ckpt is not None:
        tr.save(ckpt)
    if bar is not None:
        bar.close()
    agent.manager = tr.manager
    return TrainResult(tr.log.returns, tr.manager, tr.log)


class EvalResult(NamedTuple):
    """What :func:`evaluate` returns, per env row and episode ``[B, episodes]``: ``returns``
    (float64), ``steps`` (long) and ``reached`` (bool: the episode ended at the goal)."""

    returns: Tensor
    steps: Tensor
    reached: Tensor


@torch.no_grad()
def evaluate(agent, env, episodes: int, max_episode_steps: int = 10000, observation_key="observation",
             seed: int = 0) -> EvalResult:
    """Run ``episodes`` greedy episodes of ``agent`` in every row of ``env``, learning nothing.

    ``agent``: a :class:`~cst_torchrl.agents.CSTAgent` or :class:`~cst_torchrl.agents.FlatAgent`,
    trained (its ``manager``, set by :func:`train` or :func:`~cst_torchrl.agents.load_agent`) or
    not (then built for one run per env row with the generator seeded by ``seed``: a CST agent's
    options as initialised from the demonstrations). The episodes run under TorchRL's
    ``set_exploration_type(DETERMINISTIC)`` (epsilon 0 at both levels); the agent's generator is
    left as it was. The env's batch is the learners' ``num_runs * envs_per_run`` rows (or
    unbatched for one); seed it for reproducible starts."""
    if isinstance(agent, OptionManager):
        raise TypeError("evaluate takes the agent (a CSTAgent or FlatAgent; its trained learners are agent.manager), "
                        "not its OptionManager")
    manager = getattr(agent, "manager", None)
    if manager is None:
        rows = tuple(env.batch_size)
        manager = agent.build(rows[0] if rows else 1, discrete_actions(env.action_spec),
                              torch.Generator().manual_seed(int(seed)))
    rng = manager.generator.get_state()
    try:
        return _greedy_episodes(manager, env, episodes, max_episode_steps, observation_key)
    finally:
        manager.generator.set_state(rng)


def _greedy_episodes(manager: OptionManager, env, episodes: int, max_episode_steps: int, observation_key) -> EvalResult:
    """:func:`evaluate`'s episodes, acted by ``manager``."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    B = manager.num_runs * manager.envs_per_run
    if tuple(env.batch_size) not in ((B,),) and not (tuple(env.batch_size) == () and B == 1):
        raise ValueError(f"env batch size {tuple(env.batch_size)}: this agent acts in {B} rows "
                         f"({manager.num_runs} runs x {manager.envs_per_run} envs per run)")
    discrete_actions(env.action_spec)  # refuse a continuous env before any step
    dev = manager.q.weight.device
    returns = torch.full((B, episodes), float("nan"), dtype=torch.float64)
    steps = torch.zeros(B, episodes, dtype=torch.long)
    reached = torch.zeros(B, episodes, dtype=torch.bool)
    count = torch.zeros(B, dtype=torch.long)
    ret, length = torch.zeros(B, dtype=torch.float64), torch.zeros(B, dtype=torch.long)
    td = env.reset()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        while bool((count < episodes).any()):
            td = env.step(manager(td.to(dev)).to(env.device))
            nxt = td.get("next")
            ret += _flat(nxt, "reward", B).cpu().double()
            length += 1
            goal = _flat(nxt, "terminated", B).cpu().bool()
            done = goal | _flat(nxt, "done", B).cpu().bool() | (length >= max_episode_steps)
            td = env.step_mdp(td)
            fin = done & (count < episodes)
            i = fin.nonzero().squeeze(-1)
            returns[i, count[i]], steps[i, count[i]], reached[i, count[i]] = ret[i], length[i], goal[i]
            count += fin.long()
            if bool(done.any()):
                ret, length = torch.where(done, 0.0, ret), torch.where(done, 0, length)
                td = _reset_rows(env, td, done)
    return EvalResult(returns, steps, reached)
