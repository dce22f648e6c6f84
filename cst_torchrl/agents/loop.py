"""The training loop shared by the CST and flat agents (SMDP Sarsa manager, intra-option Q-learning,
initiation-set refinement), batched over ``R`` runs x ``E`` envs per run.

Every env row is one run's current episode; rows run their episodes one after another, unsynchronised
(a short episode is followed at once by the run's next one), until every run has ``episodes``
episodes. All learning in a step is a few batched tensor ops over the rows.

Per step, for every active row (a run still short of its episodes):

1. ``manager.step``: options whose termination holds at ``s`` end; rows with no running option make a
   new choice ``c'`` (epsilon-greedy among primitives and available options), and the choice that
   just completed, ``(s_0, c)`` with return ``G`` over ``k`` steps, gets the SMDP Sarsa update
   ``Q(s_0, c) += alpha (G + Q(s, c') - Q(s_0, c))``.
2. The primitive action (the choice, or the option's epsilon-greedy action) is taken: ``s'``, ``r``.
3. Executing options: Q-learning on ``(s, a, r, s')`` (only from inside the option's initiation
   set with ``OptionSet.update_inside_only``), terminal where the target holds at ``s'`` (or the
   episode terminated); an execution that reached its target (success) or hit its step cap
   (failure) adds its start state to the option's initiation data with that label.
4. Episode end (goal, or ``max_episode_steps`` = 10,000 actions): the current choice gets a terminal
   update (goal) or one bootstrapped from ``c'`` chosen at ``s'`` (truncation); the episode's return,
   steps and success are recorded and the row is reset.

Environments: a :class:`BatchedStepFn` (a raw batched ``step_fn(state, action) -> (next_state,
reward, terminated)`` plus start states; the fast path, and the one whose resume is exact) or a
TorchRL ``EnvBase`` of batch size ``(R * E,)`` (wrapped in :class:`EnvStepper`; its own
``max_steps`` should be unset, the loop truncates).

Checkpoints (``torch.save``, loadable with ``weights_only=True``) hold every learner tensor, the
generator states, the env rows' states and the loop's counters; ``resume=True`` continues an
interrupted run and, with a :class:`BatchedStepFn`, gives exactly the results of an uninterrupted
one. The per-episode CSV log (run, episode, return, steps, reached_goal) is rewritten from the
checkpoint on resume, so it never holds an episode twice.
"""

from __future__ import annotations

import csv
import os
from pathlib import Path
from typing import Callable, NamedTuple, Optional

import torch
from torch import Tensor

from cst_torchrl.manager import OptionManager, OptionState

__all__ = ["BatchedStepFn", "EnvStepper", "TrainResult", "train", "CHECKPOINT_FORMAT"]

CHECKPOINT_FORMAT = "cst-torchrl/agent-checkpoint"
CHECKPOINT_VERSION = 1


class TrainResult(NamedTuple):
    """What :func:`train` returns: ``returns [runs, episodes]`` (NaN where unfinished), the trained
    manager, and counts of the run's events (e.g. option starts) for diagnostics."""

    returns: Tensor
    manager: OptionManager
    counts: dict


class BatchedStepFn:
    """A batched environment from a bare step function.

    Args:
        step_fn: ``(state [B, D], action [B]) -> (next_state [B, D], reward [B], terminated [B])``.
        starts: ``[S, D]`` start states; a reset picks one uniformly (from the loop's generator).
        observe: state -> observation (default: the state itself).
    """

    exact_resume = True

    def __init__(self, step_fn: Callable, starts: Tensor, num_actions: int, observe: Optional[Callable] = None):
        self.step_fn, self.starts, self.observe = step_fn, torch.as_tensor(starts), observe or (lambda s: s)
        self.num_actions = int(num_actions)
        self.state: Optional[Tensor] = None
        self.generator: Optional[torch.Generator] = None

    def _draw(self, n: int) -> Tensor:
        pick = torch.randint(self.starts.shape[0], (n,), generator=self.generator)
        return self.starts[pick].clone()

    def reset(self, batch: int, generator: torch.Generator) -> Tensor:
        self.generator = generator
        self.state = self._draw(batch)
        return self.observe(self.state)

    def reset_rows(self, mask: Tensor) -> Tensor:
        n = int(mask.sum())
        if n:
            self.state = self.state.clone()
            self.state[mask] = self._draw(n).to(self.state.dtype)
        return self.observe(self.state)

    def step(self, action: Tensor):
        nxt, reward, term = self.step_fn(self.state, action)
        self.state = nxt
        return self.observe(nxt), reward.reshape(-1), term.reshape(-1).bool()

    def state_dict(self) -> dict:
        return {"state": self.state}

    def load_state_dict(self, d: dict) -> None:
        self.state = d["state"]


class EnvStepper:
    """A TorchRL ``EnvBase`` of batch size ``(B,)`` driven row by row (partial resets by ``"_reset"``).

    Resume restores the observation only where the env supports ``reset(td, set_state=True)`` with
    a ``"state"`` key (PinBallEnv does); otherwise resumed episodes restart, so resume is not exact.
    """

    def __init__(self, env, observation_key="observation"):
        from torchrl.envs.utils import step_mdp

        from cst_torchrl.agents.spec import discrete_actions

        self.env, self.key, self._step_mdp = env, observation_key, step_mdp
        self.actions = discrete_actions(env.action_spec)
        self.num_actions = self.actions.n
        self.td = None
        self.exact_resume = False

    def reset(self, batch: int, generator: torch.Generator) -> Tensor:
        if tuple(self.env.batch_size) != (batch,):
            raise ValueError(f"env batch size {tuple(self.env.batch_size)} != ({batch},) = runs x envs per run")
        self.td = self.env.reset()
        return self.td.get(self.key)

    def reset_rows(self, mask: Tensor) -> Tensor:
        if bool(mask.any()):
            self.td.set("_reset", mask.reshape(-1, 1))
            self.td = self.env.reset(self.td)
            self.td.pop("_reset", None)
        return self.td.get(self.key)

    def step(self, action: Tensor):
        self.td.set("action", self.actions.encode(action))
        td = self.env.step(self.td)
        nxt = td.get("next")
        out = (nxt.get(self.key), nxt.get("reward").reshape(-1), nxt.get("terminated").reshape(-1).bool())
        self.td = self._step_mdp(td, keep_other=True)
        return out

    def state_dict(self) -> dict:
        return {"state": self.td.get("state", None)}

    def load_state_dict(self, d: dict) -> None:
        if d.get("state") is not None and getattr(self.env, "_supports_set_state", False):
            from tensordict import TensorDict

            self.td = self.env.reset(TensorDict(state=d["state"], batch_size=self.env.batch_size), set_state=True)
            self.exact_resume = True


def _as_stepper(env_or_step_fn):
    if isinstance(env_or_step_fn, (BatchedStepFn, EnvStepper)):
        return env_or_step_fn
    try:
        from torchrl.envs import EnvBase
    except ImportError:  # pragma: no cover
        EnvBase = ()
    if isinstance(env_or_step_fn, EnvBase):
        return EnvStepper(env_or_step_fn)
    raise TypeError("train needs a BatchedStepFn, an EnvStepper or a TorchRL EnvBase")


_CSV_FIELDS = ["run", "episode", "return", "steps", "reached_goal"]


def _write_csv(path: Path, rows, mode: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    new = mode == "w" or not path.exists()
    with open(path, mode, newline="") as f:
        w = csv.writer(f)
        if new:
            w.writerow(_CSV_FIELDS)
        w.writerows(rows)


@torch.no_grad()
def train(agent, env_or_step_fn, episodes: int, runs: int, seed: int = 0, log_path=None, checkpoint_path=None,
          resume: bool = False, *, envs_per_run: int = 1, max_episode_steps: int = 10000,
          checkpoint_every: int = 20000, stop_after_steps: Optional[int] = None, progress: bool = True,
          logger=None) -> TrainResult:
    """Train ``runs`` independent agents for ``episodes`` episodes each.

    Args:
        agent: a :class:`~cst_torchrl.agents.CSTAgent` or :class:`~cst_torchrl.agents.FlatAgent`
            (anything with ``build(runs, generator, envs_per_run) -> OptionManager`` and ``name``).
        env_or_step_fn: a :class:`BatchedStepFn` or a TorchRL env of batch size ``(runs * envs_per_run,)``.
        episodes: per run.
        seed: seeds the one generator of every draw (initiation pseudo-negatives, exploration, starts).
        log_path: per-episode CSV (run, episode, return, steps, reached_goal); ``None``: none.
        checkpoint_path: written every ``checkpoint_every`` steps and at the end; ``None``: none.
        resume: continue from ``checkpoint_path`` if it exists.
        max_episode_steps: episode cap (paper setting: 10,000 actions).
        stop_after_steps: stop (after checkpointing) once this many loop steps are done in total
            (simulates an interruption; the returned arrays then hold NaN for unfinished episodes).
        logger: optional ``torchrl.record.loggers`` logger; gets ``"{name}/return"`` per episode
            (step = the episode's global index ``run * episodes + episode``).

    Returns:
        a :class:`TrainResult` (returns float64). The steps and goal flags are in the CSV and the
        checkpoint.
    """
    stepper = _as_stepper(env_or_step_fn)
    R, E = int(runs), int(envs_per_run)
    B = R * E
    gen = torch.Generator().manual_seed(int(seed))
    ckpt = Path(checkpoint_path) if checkpoint_path is not None else None
    log = Path(log_path) if log_path is not None else None
    loaded = None
    if resume and ckpt is not None and ckpt.exists():
        loaded = torch.load(ckpt, weights_only=True)
        if loaded.get("format") != CHECKPOINT_FORMAT or loaded.get("version") != CHECKPOINT_VERSION:
            raise ValueError(f"{ckpt}: not a cst-torchrl agent checkpoint of version {CHECKPOINT_VERSION}")
        cfg = (loaded["runs"], loaded["episodes"], loaded["envs_per_run"], loaded["seed"], loaded["agent"])
        if cfg != (R, episodes, E, int(seed), agent.name):
            raise ValueError(f"{ckpt}: checkpoint of (runs, episodes, envs_per_run, seed, agent) = {cfg}, "
                             f"asked {(R, episodes, E, int(seed), agent.name)}")
    manager: OptionManager = agent.build(R, stepper.num_actions, gen, E)
    options = manager.options
    run = manager.run_index(B)
    obs = stepper.reset(B, gen)
    D = obs.shape[-1]
    ostate = OptionState.empty(B, D, torch.float64)
    G = torch.zeros(B, dtype=torch.float64)
    k = torch.zeros(B, dtype=torch.long)
    ep_ret = torch.zeros(B, dtype=torch.float64)
    ep_steps = torch.zeros(B, dtype=torch.long)
    ep_count = torch.zeros(R, dtype=torch.long)       # episodes started... finished per run
    returns = torch.full((R, episodes), float("nan"), dtype=torch.float64)
    steps_out = torch.zeros(R, episodes, dtype=torch.long)
    reached = torch.zeros(R, episodes, dtype=torch.bool)
    term_ended = torch.zeros(B, dtype=torch.bool)
    term_success = torch.zeros(B, dtype=torch.bool)
    O = 0 if options is None else options.num_options
    counts = {"option_starts": torch.zeros(O, dtype=torch.long), "option_successes": torch.zeros(O, dtype=torch.long),
              "option_timeouts": torch.zeros(O, dtype=torch.long), "primitive_choices": torch.zeros((), dtype=torch.long)}
    total = 0
    if loaded is not None:
        manager.load_state_dict(loaded["manager"])
        gen.set_state(loaded["generator"])
        s = loaded["loop"]
        obs, G, k, ep_ret, ep_steps, ep_count = s["obs"], s["G"], s["k"], s["ep_ret"], s["ep_steps"], s["ep_count"]
        returns, steps_out, reached = s["returns"], s["steps"], s["reached"]
        term_ended, term_success = s["term_ended"], s["term_success"]
        ostate = OptionState(s["option"], s["option_steps"], s["choice"], s["choice_start"])
        total = int(loaded["total_steps"])
        stepper.load_state_dict(loaded["stepper"])
        stepper.generator = gen
        if log is not None:
            done_rows = [[r, e, float(returns[r, e]), int(steps_out[r, e]), int(reached[r, e])]
                         for r in range(R) for e in range(episodes) if not torch.isnan(returns[r, e])]
            _write_csv(log, done_rows, "w")
    elif log is not None:
        _write_csv(log, [], "w")

    def save_checkpoint():
        if ckpt is None:
            return
        ckpt.parent.mkdir(parents=True, exist_ok=True)
        payload = {
            "format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "agent": agent.name,
            "runs": R, "episodes": episodes, "envs_per_run": E, "seed": int(seed), "total_steps": total,
            "manager": manager.state_dict(), "generator": gen.get_state(), "stepper": stepper.state_dict(),
            "loop": {"obs": obs, "G": G, "k": k, "ep_ret": ep_ret, "ep_steps": ep_steps, "ep_count": ep_count,
                     "returns": returns, "steps": steps_out, "reached": reached, "term_ended": term_ended,
                     "term_success": term_success, "option": ostate.option, "option_steps": ostate.steps,
                     "choice": ostate.choice, "choice_start": ostate.start},
        }
        tmp = ckpt.with_suffix(ckpt.suffix + ".tmp")
        torch.save(payload, tmp)
        os.replace(tmp, ckpt)

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=R * episodes, initial=int(ep_count.sum()), desc=f"{agent.name} episodes", unit="ep")
    A = manager.num_actions
    last_ckpt = total
    while bool((ep_count < episodes).any()):
        if stop_after_steps is not None and total >= stop_after_steps:
            break
        active = ep_count[run] < episodes                                   # [B]
        out = manager.step(obs, ostate, run, termination=(term_ended, term_success))
        # 1. SMDP update of the choices completed at s (a new decision follows them)
        upd = out.decision & (out.prev.choice >= 0) & active
        if bool(upd.any()):
            i = upd.nonzero().squeeze(-1)
            manager.smdp_update(out.prev.start[i], out.prev.choice[i], G[i], k[i], obs[i], out.state.choice[i],
                                torch.zeros_like(i, dtype=torch.bool), run[i])
        G = torch.where(out.decision, torch.zeros_like(G), G)
        k = torch.where(out.decision, torch.zeros_like(k), k)
        ostate = out.state
        dec = out.decision & active
        if O and bool(dec.any()):
            c = ostate.choice[dec]
            counts["option_starts"] += torch.bincount((c - A).clamp(min=0), weights=(c >= A).double(), minlength=O).long()
            counts["primitive_choices"] += (c < A).sum()
        # 2. act
        action = out.action
        next_obs, reward, goal = stepper.step(action)
        reward = reward.to(torch.float64)
        total += 1
        G, k = G + reward, k + 1
        ep_ret, ep_steps = ep_ret + reward, ep_steps + 1
        trunc = ~goal & (ep_steps >= max_episode_steps)
        done = goal | trunc
        # 3. executing options: Q-learning, termination, initiation refinement
        if options is not None:
            executing = ostate.option >= 0
            term_ended, term_success = options.terminates(next_obs, run, ostate.option, ostate.steps, goal)
            rows = executing & active
            if bool(rows.any()):
                i = rows.nonzero().squeeze(-1)
                u = i[options.learns_at(obs[i], run[i], ostate.option[i])]
                options.q_update(obs[u], action[u], reward[u], next_obs[u], term_success[u] | goal[u], run[u],
                                 ostate.option[u])
                lab = rows & term_ended & ~(goal & ~term_success)
                if bool(lab.any()):
                    j = lab.nonzero().squeeze(-1)
                    options.refine(ostate.start[j], term_success[j], run[j], ostate.option[j])
                    counts["option_successes"] += torch.bincount(ostate.option[j], weights=term_success[j].double(), minlength=O).long()
                    counts["option_timeouts"] += torch.bincount(ostate.option[j], weights=(~term_success[j]).double(), minlength=O).long()
        # 4. episode ends
        if bool(done.any()):
            fin = done & active
            if bool(fin.any()):
                i = fin.nonzero().squeeze(-1)
                nxt = manager.choose(next_obs[i], run[i])
                manager.smdp_update(ostate.start[i], ostate.choice[i], G[i], k[i], next_obs[i], nxt, goal[i], run[i])
                r_i = run[i]
                # episode index of each finishing row: its run's count plus its rank among the run's finishers
                order = torch.argsort(r_i, stable=True)
                r_sorted = r_i[order]
                first = torch.searchsorted(r_sorted, r_sorted)
                rank = torch.empty_like(r_i)
                rank[order] = torch.arange(r_i.numel()) - first
                epi = ep_count[r_i] + rank
                keep = epi < episodes
                ri, ei, ii = r_i[keep], epi[keep], i[keep]
                returns[ri, ei] = ep_ret[ii]
                steps_out[ri, ei] = ep_steps[ii]
                reached[ri, ei] = goal[ii]
                ep_count += torch.bincount(r_i, minlength=R)
                ep_count.clamp_(max=episodes)
                rows_out = [[int(a), int(b), float(c), int(d), int(e)] for a, b, c, d, e in
                            zip(ri.tolist(), ei.tolist(), ep_ret[ii].tolist(), ep_steps[ii].tolist(), goal[ii].tolist())]
                if log is not None and rows_out:
                    _write_csv(log, rows_out, "a")
                if logger is not None:
                    for a, b, c, *_ in rows_out:
                        logger.log_scalar(f"{agent.name}/return", c, step=a * episodes + b)
                if bar is not None:
                    bar.update(len(rows_out))
                    bar.set_postfix(ret=f"{float(ep_ret[ii].mean()):.0f}", steps=total)
            next_obs = stepper.reset_rows(done)
            z = torch.zeros_like(ep_steps)
            ep_ret = torch.where(done, torch.zeros_like(ep_ret), ep_ret)
            ep_steps = torch.where(done, z, ep_steps)
            G = torch.where(done, torch.zeros_like(G), G)
            k = torch.where(done, z, k)
            ostate = OptionState(torch.where(done, z - 1, ostate.option), torch.where(done, z, ostate.steps),
                                 torch.where(done, z - 1, ostate.choice), ostate.start)
            term_ended = term_ended & ~done
            term_success = term_success & ~done
        obs = next_obs
        if ckpt is not None and total - last_ckpt >= checkpoint_every:
            save_checkpoint()
            last_ckpt = total
    save_checkpoint()
    if bar is not None:
        bar.close()
    return TrainResult(returns, manager, {kk: v.tolist() for kk, v in counts.items()})
