"""The training loop of every agent (CST, skill chaining, flat) on any discrete-action TorchRL env.

``train(agent, env, episodes, runs)`` drives an ``EnvBase`` through its tensordict interface. The
env has batch size ``(R * E,)`` (``R`` runs x ``E`` envs per run; env row ``b`` belongs to run
``b // E``) or is unbatched (``()``, one run, one env). Its ``action_spec`` must be ``Categorical``
or ``OneHot`` (:func:`~cst_torchrl.actions.discrete_actions`); its ``"terminated"`` marks a terminal
state, its ``"truncated"`` and the loop's ``max_episode_steps`` cap (none by default) a truncation.
The task's goal (the root options' target, the episodes' "reached" and the log's option
successes) is where it terminated, or with ``success_key`` the steps whose next tensordict holds
that key true (e.g. a landing where a crash terminates too). Seed the env yourself
(``env.set_seed``) for reproducible starts; ``seed`` seeds the one ``torch.Generator`` of the
agent's draws. Every env row runs its run's episodes one after another, unsynchronised, until every
run has ``episodes`` episodes.

One step (:meth:`Trainer.step`), its stages each a method that calls the learners' own rules:

1. :meth:`~Trainer._act`: the manager (:meth:`OptionManager.decide
   <cst_torchrl.manager.OptionManager.decide>`) ends the options whose termination holds at ``s``,
   makes a new choice ``c'`` where none runs and takes the options' actions; the choices that
   just completed, ``(s_0, c)`` with return ``G`` over ``k`` steps, get SMDP Sarsa toward ``c'``
   (:meth:`~cst_torchrl.manager.OptionManager.complete`).
2. :meth:`~Trainer._env_step`: ``env.step``; the options' termination at ``s'`` and their learning
   from ``(s, a, r, s')`` (:meth:`OptionSet.step <cst_torchrl.skills.option.OptionSet.step>`); the
   rows' bookkeeping of the step (returns, lengths, the episode log's counts).
3. :meth:`~Trainer._refine_and_grow`: an execution that reached its target or its step cap labels
   its start state for the option's initiation set (``refine``); options that grow (skill
   chaining) see the transition and may create options.
4. :meth:`~Trainer._end_episodes`: the choices of ended episodes get a terminal update (goal) or
   one bootstrapped from a choice at ``s'`` (truncation); the episodes are recorded (:class:`EpisodeLog`).
5. :meth:`~Trainer._next_state`: ``env.step_mdp`` and a partial reset (``"_reset"``) of the ended rows.

The manager's per-row state (:class:`~cst_torchrl.manager.OptionState`) lives in the trainer, and
each state is one :class:`~cst_torchrl.learners.Observed`, so the abstraction and features that the
manager, the options and their initiation sets share are computed once. The learners run their
rules as compiled kernels on the CPU or in torch (their ``backend``; ``Trainer(..., backend=)``
sets it on all of them), which agree up to the kernels' float64 sums (docs/deviations.md, item 33).

Why not a ``Collector`` and a loss module: learning here is online and per step (the SMDP update of
a choice needs the choice made at the next state, and options' initiation sets change what the
manager may choose at the next step), with ``R`` learners in one batch; a collector's batches of
frames would delay every update by a batch and a loss module's gradient step is not the linear TD rule.

Checkpoints (:mod:`cst_torchrl.sealed`: versioned, checksummed) hold every learner tensor, the
generator state, the manager's per-row state, the env rows' states (``reset(td, set_state=True)``
with a ``"state"`` key and the env's ``rng_state``, where the env has them: ``PinBallEnv`` does, and
its resume is exact; other envs restart their episodes) and the loop's counters.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import NamedTuple, Optional

import torch
from tensordict import TensorDict
from torch import Tensor

from cst_torchrl._kernels import set_backend
from cst_torchrl.actions import env_actions
from cst_torchrl.agents.episodes import EpisodeLog
from cst_torchrl.agents.rows import Flags, Rows, flat_rows, step_keys
from cst_torchrl.learners import Observed
from cst_torchrl.manager import ChoiceReturns, OptionState, greedy_now
from cst_torchrl.sealed import read_checkpoint, write_checkpoint
from cst_torchrl.skills.option import Transition

__all__ = ["TrainResult", "Trainer", "train", "CHECKPOINT_FORMAT", "TrainingInterrupted"]

CHECKPOINT_FORMAT = "cst-torchrl/training-checkpoint"
CHECKPOINT_VERSION = 3
NO_CAP = 2**62  # the episode cap of a loop without one (max_episode_steps=None)


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C during :func:`train`: raised after the run's state was written to ``checkpoint``
    (``None``: the run had no checkpoint path, nothing was kept); ``resume=True`` continues it."""

    def __init__(self, checkpoint: Optional[Path]):
        super().__init__(str(checkpoint))
        self.checkpoint = checkpoint


class TrainResult(NamedTuple):
    """What :func:`train` returns: ``returns [runs, episodes]`` (float64, NaN where unfinished), the
    trained ``agent`` (a copy of the one passed in, with its ``manager``) and the run's :class:`EpisodeLog`."""

    returns: Tensor
    agent: object
    log: EpisodeLog

    @property
    def manager(self):
        return self.agent.manager


class Trainer:
    """One training run of ``agent`` on ``env`` (module docstring); :func:`train` drives it.
    ``backend``: set on every learner (``"auto"``, ``"torch"``, ``"numba"``; ``None``: as built);
    ``success_key``: the next tensordict's bool key of the task's goal (``None``: ``"terminated"``)."""

    def __init__(self, agent, env, episodes: int, runs: int, seed: int = 0, envs_per_run: int = 1,
                 max_episode_steps: Optional[int] = None, observation_key="observation", device=None,
                 backend: Optional[str] = None, success_key=None):
        self.agent, self.env, self.key, self.success_key = agent, env, observation_key, success_key
        if success_key is not None and success_key not in step_keys(env):
            raise ValueError(f"success_key {success_key!r} is not among the env's keys {sorted(map(str, step_keys(env)))}")
        self.R, self.E, self.episodes, self.seed = int(runs), int(envs_per_run), int(episodes), int(seed)
        self.B = self.R * self.E
        bs = tuple(env.batch_size)
        if bs != (self.B,) and not (bs == () and self.B == 1):
            raise ValueError(f"env batch size {bs}: the loop needs ({self.B},) = runs x envs per run"
                             + (" (or an unbatched env for one run of one env)" if self.B == 1 else ""))
        self.actions = env_actions(env.action_spec, agent)
        self.max_episode_steps = NO_CAP if max_episode_steps is None else int(max_episode_steps)
        self.device = torch.device(device if device is not None else (env.device or "cpu"))
        # the learners are built on the CPU (their first fits draw from a CPU generator), then moved;
        # on another device the exploration draws come from a generator there, seeded alike
        self.manager = agent.build(self.R, self.actions, torch.Generator().manual_seed(self.seed), self.E,
                                   device=self.device)
        if backend is not None:
            set_backend(self.manager, backend)
        if self.device.type != "cpu":
            self.manager.generator = torch.Generator(device=self.device).manual_seed(self.seed)
        self.generator = self.manager.generator
        self.run = self.manager.run_index(self.B, self.device).contiguous()
        self.options = self.manager.options
        self.grows = callable(getattr(self.options, "grow", None))
        self.log = EpisodeLog(self.R, self.episodes, self.manager.num_options, self.B, self.E)
        self.rows = Rows(self.B, self.device, backend or "auto")
        self.total = 0
        self.td = env.reset()
        obs = self.obs(self.td)
        self.state = OptionState.empty(self.B, obs.shape[-1], obs.dtype, self.device)
        self._s, self._started, self._active = Observed(obs, self.run), False, None

    @property
    def finished(self) -> bool:
        return self.log.finished

    def obs(self, td) -> Tensor:
        return flat_rows(td, self.key, self.B, -1).to(self.device).contiguous()

    @torch.no_grad()
    def step(self) -> None:
        """One loop step for every row (module docstring, stages 1-5)."""
        if self._active is None:  # changes only when an episode is recorded
            self._active = self.log.active(self.run)
        s = self._s
        action, decision = self._act(s)
        t, flags = self._env_step(s, action, decision)
        self._refine_and_grow(t, flags)
        if flags.any_finished:
            self._end_episodes(t, flags.finished)
        self._next_state(t.next, flags)

    def _act(self, s: Observed) -> tuple[Tensor, Tensor]:
        """Stage 1: the manager's decisions and the options' actions at ``s``; the SMDP update of
        the choices they complete, and the new choices' start features."""
        man, rows = self.manager, self.rows
        if rows.phi_start is None:  # the running choices' start features (none yet: the state's)
            rows.phi_start = man.features(Observed(self.state.start, self.run)) if self._started \
                else man.features(s).clone()
        returns = ChoiceReturns(rows.phi_start, rows.G, rows.k, self._active, self._started)
        action, decision = man.decide(s, self.state, rows.ended, greedy_now(), returns)
        self._started = True
        return action, decision

    def _env_step(self, s: Observed, action: Tensor, decision: Tensor) -> tuple[Transition, Flags]:
        """Stages 2 and 3: the env's step from the rows' ``action [B]``; the options' termination at
        ``s'`` and their learning from the step (:meth:`OptionSet.step
        <cst_torchrl.skills.option.OptionSet.step>`); the rows' bookkeeping."""
        B, rows = self.B, self.rows
        act = self.actions.encode(action)
        self.td.set("action", act.reshape(tuple(self.env.batch_size) + tuple(act.shape[1:])).to(self.td.device))
        self.td = self.env.step(self.td)
        n = self.td.get("next")
        reward = flat_rows(n, "reward", B).to(self.device, torch.float64).contiguous()
        goal = flat_rows(n, "terminated", B).to(self.device).bool().contiguous()
        env_done = flat_rows(n, "done", B).to(self.device).bool().contiguous()
        reached = None if self.success_key is None else \
            flat_rows(n, self.success_key, B).to(self.device).bool().contiguous()
        self.total += 1
        t = Transition(s, Observed(self.obs(n), self.run), action, reward, goal, self.state.option, self.state.steps,
                       self._active, reached)
        if self.options is not None:
            rows.ended, rows.success = self.options.step(t, self.generator)
        return t, rows.advance(decision, reward, goal, env_done, self.state, self._active, self.max_episode_steps,
                               self.log, self.manager.num_actions)

    def _refine_and_grow(self, t: Transition, flags: Flags) -> None:
        """Stage 3 (the rest): the ended executions label their initiation sets; options that grow
        (skill chaining) see the transition and may create options."""
        opts = self.options
        if opts is None:
            return
        if flags.any_labelled:
            j = flags.labelled.nonzero().squeeze(-1)
            opts.refine(self.state.start[j], self.rows.success[j], self.run[j], t.option[j])
            opts.forget(t.s)
            opts.forget(t.next)
            self.log.count_outcomes(j, t.option[j], self.rows.success[j])
        if self.grows:
            opts.grow(t.s, t.next, t.success, self._active)

    def _end_episodes(self, t: Transition, finished: Tensor) -> None:
        """Stage 4: the manager's update of the ended episodes' choices (terminal where they
        terminated); their records (reached: the task's goal)."""
        i, rows = finished.nonzero().squeeze(-1), self.rows
        self.manager.finish(i, t.next, rows.phi_start, self.state.choice, rows.G, rows.k, t.goal)
        self.log.record(i, rows.ep_ret[i], rows.ep_steps[i], t.success[i])
        self._active = None

    def _next_state(self, nxt: Observed, flags: Flags) -> None:
        """Stage 5: ``s'`` becomes the state; the ended rows start their next episode."""
        td = self.env.step_mdp(self.td)
        self._s = nxt
        if flags.any_done:
            done = flags.done
            self.rows.clear(done)
            self.state.reset(done)
            td.set("_reset", done.reshape(*self.env.batch_size, 1).to(td.device))
            td = self.env.reset(td)
            td.pop("_reset", None)
            self._s = Observed(self.obs(td), self.run)  # the reset rows are at new states
        self.td = td

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict:
        env = self.env
        return {
            "agent": self.agent.name, "runs": self.R, "episodes": self.episodes, "envs_per_run": self.E,
            "seed": self.seed, "total_steps": self.total, "started": self._started,
            "manager": self.manager.state_dict(), "generator": self.generator.get_state(),
            "rows": {name: getattr(self.rows, name) for name in Rows.FIELDS}, "log": self.log.state_dict(),
            "state": self.state._asdict(), "env_td": self.td.exclude("next", "_reset").to_dict(),
            "env_rng": env.rng_state() if hasattr(env, "rng_state") else None,
        }

    def load_state_dict(self, d: dict, source: str) -> None:
        cfg = (d["runs"], d["episodes"], d["envs_per_run"], d["seed"], d["agent"])
        want = (self.R, self.episodes, self.E, self.seed, self.agent.name)
        if cfg != want:
            raise ValueError(f"{source}: checkpoint of (runs, episodes, envs_per_run, seed, agent) = {cfg}, asked {want}")
        try:
            self.manager.load_state_dict(d["manager"])
        except RuntimeError as e:
            raise ValueError(f"{source}: the checkpoint's agent does not fit this one ({str(e).splitlines()[0]})") from None
        self.generator.set_state(d["generator"])
        self.rows.load(d["rows"])
        self.log.load_state_dict(d["log"])
        for mine, k in zip(self.state, OptionState._fields):
            mine.copy_(d["state"][k])
        self._active, self.total, self._started = None, int(d["total_steps"]), bool(d["started"])
        saved = TensorDict(d["env_td"], batch_size=self.env.batch_size)
        if "state" in saved.keys() and getattr(self.env, "_supports_set_state", False):
            self.td = self.env.reset(saved.clone(), set_state=True)
        else:  # the env cannot be put back: its episodes restart (not exact)
            self.td = self.env.reset()
        if d.get("env_rng") is not None and hasattr(self.env, "set_rng_state"):
            self.env.set_rng_state(d["env_rng"])
        self._s = Observed(self.obs(self.td), self.run)

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_checkpoint(path, self.state_dict(), CHECKPOINT_FORMAT, CHECKPOINT_VERSION)


@torch.no_grad()
def train(agent, env, episodes: int, runs: int, seed: int = 0, *, envs_per_run: int = 1,
          max_episode_steps: Optional[int] = None, checkpoint_path=None, resume: bool = False, checkpoint_every: int = 20000,
          stop_after_steps: Optional[int] = None, progress: bool = True, logger=None, log_path=None,
          observation_key="observation", device=None, backend: Optional[str] = None, success_key=None) -> TrainResult:
    """Train ``runs`` independent agents for ``episodes`` episodes each (module docstring); returns
    the trained agent (a copy of ``agent`` holding the learners as ``manager``, for
    :func:`~cst_torchrl.agents.evaluate` and :func:`~cst_torchrl.agents.save_agent`), the returns and the log.

    Args:
        agent: a :class:`~cst_torchrl.agents.CSTAgent`, :class:`~cst_torchrl.agents.FlatAgent` or
            :class:`~cst_torchrl.agents.SkillChainingAgent` (a dataclass with ``build(runs, actions,
            generator, envs_per_run, device) -> OptionManager``, ``name`` and ``manager``).
        env: a TorchRL ``EnvBase`` of batch size ``(runs * envs_per_run,)``, or unbatched for one
            run of one env; discrete actions (``Categorical`` or ``OneHot``).
        episodes: per run.
        seed: seeds the agent's generator (initiation pseudo-negatives, exploration).
        max_episode_steps: the loop's episode cap (``None``: none, the env's own truncation only;
            the paper's PinBall: 10,000 actions, ``configs/pinball.yaml``'s ``train.max_actions``).
        checkpoint_path: written every ``checkpoint_every`` steps, at the end and on Ctrl-C
            (:class:`TrainingInterrupted`); ``None``: none.
        resume: continue from ``checkpoint_path`` if it exists (a truncated, corrupted or
            mismatched one is a ``ValueError`` of one line).
        stop_after_steps: stop (after checkpointing) once this many loop steps are done in total
            (simulates an interruption; unfinished episodes stay NaN).
        logger: a ``torchrl.record.loggers`` logger (e.g. ``CSVLogger``), or ``None``: per episode,
            :meth:`EpisodeLog.log_to` writes ``{name}/return``, ``/length``, ``/reached_goal``,
            ``/primitive_share`` and per option ``/option_{o}_starts`` and ``_successes``, at step
            ``run * episodes + episode``; with a checkpoint, at each checkpoint (what a resume
            repeats is never logged twice).
        log_path: a per-episode CSV (run, episode, return, steps, reached_goal), rewritten from
            the checkpoint on resume.
        observation_key: the observation's key.
        device: of the learners (default: the env's; built on the CPU, then moved).
        backend: the learners' kernels (``"auto"``, ``"torch"``, ``"numba"``; ``None``: as built).
        success_key: the next tensordict's bool key that marks the task's goal (the root options'
            target, the episodes' ``reached``); ``None``: ``"terminated"``.
    """
    tr = Trainer(agent, env, episodes, runs, seed, envs_per_run, max_episode_steps, observation_key, device, backend,
                 success_key)
    ckpt = Path(checkpoint_path) if checkpoint_path is not None else None
    if resume and ckpt is not None and ckpt.exists():
        tr.load_state_dict(read_checkpoint(ckpt, CHECKPOINT_FORMAT, CHECKPOINT_VERSION),
                           str(ckpt))
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=tr.R * episodes, initial=tr.log.num_done, desc=f"{agent.name} episodes", unit="ep")
    sink = tr.log.sink(log_path, logger, agent.name, deferred=ckpt is not None)
    last_ckpt = tr.total

    def save() -> None:
        tr.save(ckpt)
        sink.commit()

    try:
        while not tr.finished and (stop_after_steps is None or tr.total < stop_after_steps):
            before = tr.log.num_done
            tr.step()
            if tr.log.num_done > before:
                sink.flush()
                if bar is not None:
                    bar.update(tr.log.num_done - before)
            if ckpt is not None and tr.total - last_ckpt >= checkpoint_every:
                save()
                last_ckpt = tr.total
    except KeyboardInterrupt:
        if bar is not None:
            bar.close()
        if ckpt is not None:
            save()
        raise TrainingInterrupted(ckpt) from None
    if ckpt is not None:
        save()
    if bar is not None:
        bar.close()
    return TrainResult(tr.log.returns, dataclasses.replace(agent, manager=tr.manager), tr.log)
