"""``cst-torchrl train``: CST from demonstrations on any discrete-action TorchRL environment.

demonstrations (a saved TensorDict directory or ``.npz`` set, or a demonstrator callable) ->
segmentation with a preset's models and detector (each demonstration biased toward the
changepoints of the ones before) -> skill tree (with the demonstrations' actions and rewards) -> CST agents,
and optionally flat Sarsa agents, trained on the configured env (a gymnasium id through
``GymEnv``, or an importable ``EnvBase`` factory, batched or ``runs`` copies in a ``SerialEnv``),
each agent a work item of the engine (:mod:`cst_torchrl.engine`: its own spawned process by
default, or a Ray task with ``engine=ray``) -> ``learning_curves.png`` / ``goal_rate.png``, per-episode CSVs,
TorchRL CSV logs, the saved agents (``<agent>_agent.pt``) and ``summary.json`` under ``out``.
``cst-torchrl pinball`` is this pipeline with PinBall's settings (its planner's demonstrations,
the PinBall preset, the batched ``PinBallEnv``) and Figure 3.

This module imports no domain: the env, the demonstrator and the preset are named by the config.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import time
from pathlib import Path

import numpy as np
import torch

from cst_torchrl.agents import TrainingInterrupted
from cst_torchrl.engine import Interrupted, check_engine, map_list
from cst_torchrl.experiments.config import TrainCommandConfig, logger_kind
from cst_torchrl.trajectories import load_minari, load_trajectories

__all__ = ["run", "demonstrations", "build_tree", "make_env", "learn", "train_agent", "train_agents", "RunInterrupted"]


class RunInterrupted(TrainingInterrupted):
    """Ctrl-C during :func:`train_agents`: raised once every agent's worker has stopped, each after
    writing its checkpoint; ``checkpoints`` lists those written (``checkpoint``: the first, or ``None``)."""

    def __init__(self, checkpoints: list[Path]):
        super().__init__(checkpoints[0] if checkpoints else None)
        self.checkpoints = list(checkpoints)


def _import(name: str):
    """``"package.module:attribute"`` -> the attribute."""
    module, _, attr = name.partition(":")
    if not attr:
        raise ValueError(f"{name!r}: name a callable as 'module:function'")
    try:
        return getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as e:
        raise ValueError(f"{name!r}: cannot import it ({type(e).__name__}: {e})") from None


def demonstrations(cfg: TrainCommandConfig) -> list[dict]:
    """The demonstrations as ``[{"observation" [T, D], "action" [T], "reward" [T]}, ...]`` (float64
    observations and rewards, long action indices; a one-hot action is read by its argmax)."""
    d = cfg.demos
    if sum(x is not None for x in (d.path, d.demonstrator, d.minari)) != 1:
        raise ValueError("demos: give exactly one of path (a saved TensorDict directory or .npz), demonstrator "
                         "and minari (a local Minari dataset's id)")
    if d.path is not None:
        trajs = load_trajectories(d.path)
        if any("action" not in t for t in trajs):
            raise ValueError(f"{d.path}: the demonstrations need their actions ('action')")
    else:
        tds = load_minari(d.minari) if d.minari is not None else _import(d.demonstrator)(**d.kwargs)
        trajs = [{"observation": td["observation"], "action": td["action"], "reward": td["next", "reward"]}
                 for td in tds]
    out = []
    for t in trajs:
        a = torch.as_tensor(t["action"])
        a = a.argmax(-1) if a.ndim == 2 and a.shape[-1] > 1 else a.reshape(-1)
        out.append({"observation": torch.as_tensor(t["observation"]).double(), "action": a.long(),
                    "reward": torch.as_tensor(t["reward"]).reshape(-1).double()})
    return out


def build_tree(s, trajectories: list[dict], seed: int):
    """Segment the demonstrations with the detector of ``s.preset`` (``s``: a :class:`SegmentConfig`,
    whose set keys override the preset's), aligned in order when ``s.alignment_variance``, and
    merge their chains into a tree that keeps their actions and rewards."""
    from cst_torchrl.changepoint import segment_aligned
    from cst_torchrl.presets import load_preset
    from cst_torchrl.skills.tree import SkillTree

    det = load_preset(s.preset).with_prior(weight_var=s.weight_var, u=s.u, v=s.v).detector(
        expected_length=s.expected_length, num_kept=s.num_kept, max_particles=s.max_particles, gamma=s.gamma)
    obs = [t["observation"] for t in trajectories]
    rew = [t["reward"] for t in trajectories]
    det = dataclasses.replace(det, prior=det.prior_for(obs, rew))  # one prior for every demonstration and the tree
    gen = torch.Generator().manual_seed(seed)
    if s.alignment_variance:
        chains = segment_aligned(det, obs, rew, variance=s.alignment_variance, generator=gen)
    else:
        chains = [det.segment(o, r, generator=gen) for o, r in zip(obs, rew)]
    return SkillTree.from_chains(chains, obs, det.models, rewards=rew, actions=[t["action"] for t in trajectories],
                                 merge_order=s.merge_order, prior=det.prior, overlap=s.overlap, overlap_share=s.overlap_share,
                                 gamma=det.gamma)


def make_env(cfg: TrainCommandConfig, runs: int):
    """The configured env for ``runs`` runs, batch size ``(runs,)``, seeded with ``cfg.seed``: a
    batched factory (``env.batched``) called with ``batch_size=(runs,)``, else ``runs`` copies of
    the (unbatched) env in one ``SerialEnv``."""
    from torchrl.envs import EnvBase, GymEnv, SerialEnv

    e = cfg.env
    if (e.id is None) == (e.factory is None):
        raise ValueError("env: give exactly one of id (a gymnasium id) and factory ('module:function')")
    if e.id is not None:
        for m in e.imports:
            importlib.import_module(m)  # e.g. a package that registers its gymnasium ids on import

        def make(**kw):
            return GymEnv(e.id, **e.kwargs, **kw)
    else:
        factory = _import(e.factory)

        def make(**kw):
            env = factory(**e.kwargs, **kw)
            if not isinstance(env, EnvBase):
                raise ValueError(f"env factory {e.factory!r} returned a {type(env).__name__}, not a TorchRL EnvBase")
            return env

    try:
        env = make(batch_size=(runs,)) if e.batched else SerialEnv(runs, make)
        if not e.batched:
            make().close()  # a bad id or factory is one clear line before any work
    except ValueError:
        raise
    except Exception as err:  # noqa: BLE001 - gymnasium's and the factory's own errors
        raise ValueError(f"env {e.id or e.factory}: {type(err).__name__}: {str(err).splitlines()[0]}") from None
    env.set_seed(cfg.seed)
    return env


def make_logger(kind, log_dir: Path, name: str):
    """The TorchRL logger ``kind`` writing under ``log_dir`` as experiment ``name`` (``None`` for ``none``)."""
    from torchrl.record.loggers import get_logger

    kind = logger_kind(kind)
    return None if kind == "none" else get_logger(kind, logger_name=str(log_dir), experiment_name=name)


def train_agent(cfg: TrainCommandConfig, name: str, out: str) -> dict:
    """Train the ``runs`` agents of kind ``name`` ("cst": on the tree saved in ``out``, or
    "flat"), save the trained agent (``<name>_agent.pt``) and return its record (one process)."""
    torch.set_num_threads(1)
    from cst_torchrl.agents import CSTAgent, FlatAgent, save_agent, train
    from cst_torchrl.skills.tree import SkillTree

    out, t = Path(out), cfg.train
    tree = SkillTree.load(out / "skill_tree.pt")
    ab = tree.models[0].abstraction
    agent = CSTAgent(tree, t.cst, ab) if name == "cst" else FlatAgent(ab, t.flat)
    t0 = time.perf_counter()
    res = train(agent, make_env(cfg, t.runs), t.episodes, t.runs, seed=cfg.seed, max_episode_steps=t.max_actions,
                log_path=out / f"{name}.csv", checkpoint_path=out / f"{name}.ckpt", resume=t.resume,
                logger=make_logger(t.logger, out / "logs", name), progress=True, success_key=t.success_key)
    save_agent(out / f"{name}_agent.pt", agent, res.manager)
    log = res.log
    return {"returns": res.returns.tolist(), "steps": log.steps.tolist(), "reached": log.reached.tolist(),
            "seconds": time.perf_counter() - t0, "option_starts": log.option_starts.sum((0, 1)).tolist(),
            "option_successes": log.option_successes.sum((0, 1)).tolist(),
            "primitive_share": float(log.primitive_choices.sum()) / max(int(log.choices.sum()), 1)}


def _train_in_worker(work: tuple[TrainCommandConfig, str, str]) -> dict:
    """:func:`train_agent` as one work item of the engine: an interruption is a record
    ``{"interrupted": checkpoint}`` (``train`` wrote the checkpoint before it raised)."""
    try:
        return train_agent(*work)
    except TrainingInterrupted as e:
        return {"interrupted": None if e.checkpoint is None else str(e.checkpoint)}


def train_agents(cfg: TrainCommandConfig, names: list[str], out: Path) -> list[dict]:
    """The records of :func:`train_agent` for each agent of ``names``, each one work item of
    ``cfg``'s engine (:mod:`cst_torchrl.engine`: a spawned process of its own by default, or a Ray
    task; a Ray cluster needs ``out`` on a filesystem its workers share). Ctrl-C (the terminal's,
    which reaches every local worker, or one sent to this process alone, which the engine passes on;
    on Ray, each task is cancelled) stops each agent after it wrote its checkpoint; then
    :class:`RunInterrupted` names them (``train.resume=true`` continues)."""
    check_engine(cfg)
    try:
        records = map_list(_train_in_worker, [(cfg, n, str(out)) for n in names], cfg)
    except Interrupted as e:  # an agent that stopped outside ``train`` wrote nothing
        records = [r if isinstance(r, dict) else {"interrupted": None} for r in e.outcomes.values()]
    stopped = [r for r in records if "interrupted" in r]
    if stopped:
        raise RunInterrupted([Path(r["interrupted"]) for r in stopped if r["interrupted"] is not None])
    return records


def learn(cfg: TrainCommandConfig, out: Path, title: str) -> dict:
    """Train the CST agent on the tree saved in ``out`` (and the flat one), each one work item of
    the engine (:func:`train_agents`); write ``learning_curves.png``, ``goal_rate.png`` and ``<agent>.json``; return the
    summary (goal rates and returns, overall and from episode 10 on, per episode, per run)."""
    from cst_torchrl.plotting import plot_learning_curves

    t = cfg.train
    names = ["cst", "flat"] if t.flat_baseline else ["cst"]
    records = train_agents(cfg, names, out)
    curves, goals, summary = {}, {}, {}
    late = slice(min(9, t.episodes - 1), None)  # episode 10 (1-based) on, or the last one of a short run
    for n, rec in zip(names, records):
        ret, steps, goal = np.array(rec["returns"]), np.array(rec["steps"]), np.array(rec["reached"], dtype=bool)
        curves[n], goals[n] = ret, goal.astype(float)
        per_run = ret[:, late].mean(1)
        summary[n] = {"goal_rate": float(goal.mean()), "goal_rate_late": float(goal[:, late].mean()),
                      "first_late_episode": late.start + 1, "mean_return": float(ret.mean()),
                      "mean_return_late": float(per_run.mean()),
                      "std_over_runs": float(per_run.std(ddof=1)) if t.runs > 1 else 0.0,
                      "mean_steps": float(steps.mean()), "goal_rate_per_episode": goal.mean(0).tolist(),
                      "mean_return_per_episode": ret.mean(0).tolist(), "seconds": rec["seconds"]}
        (out / f"{n}.json").write_text(json.dumps({k: rec[k] for k in ("seconds", "option_starts", "option_successes",
                                                                        "primitive_share")}))
        print(f"  {n}: goal rate {summary[n]['goal_rate']:.2f}, mean return {summary[n]['mean_return']:.1f}; from "
              f"episode {late.start + 1}: goal rate {summary[n]['goal_rate_late']:.2f}, mean return "
              f"{per_run.mean():.0f} (std over runs {summary[n]['std_over_runs']:.0f})")
    plot_learning_curves(curves, path=out / "learning_curves.png", title=title)
    plot_learning_curves(goals, path=out / "goal_rate.png", ylabel="runs reaching the goal (fraction)", title=title,
                         band=False)
    print(f"  wrote {out / 'learning_curves.png'} and {out / 'goal_rate.png'}")
    return summary


def run(cfg: TrainCommandConfig) -> dict:
    """The whole command; returns the summary (also ``summary.json`` under ``cfg.out``)."""
    from cst_torchrl.presets import load_preset

    load_preset(cfg.segment.preset)  # a malformed preset is refused before any work
    check_engine(cfg)  # and an engine that cannot run
    logger_kind(cfg.train.logger)  # likewise a logger whose backend is not installed (a config built in Python)
    make_env(cfg, cfg.train.runs).close()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    trajs = demonstrations(cfg)
    print(f"[1/3] {len(trajs)} demonstrations: lengths {[len(t['reward']) for t in trajs]}")
    tree = build_tree(cfg.segment, trajs, cfg.seed)
    tree.save(out / "skill_tree.pt")
    print(f"[2/3] skill tree: {len(tree)} skills, {len(tree.roots)} root(s)\n{tree.describe()}")
    print(f"[3/3] training: {cfg.train.runs} runs x {cfg.train.episodes} episodes (cap {cfg.train.max_actions})")
    summary = {"demonstrations": [len(t["reward"]) for t in trajs], "skills": len(tree),
               "assignment": tree.assignment,
               "learning": learn(cfg, out, f"{cfg.env.id or cfg.env.factory}: CST vs flat Sarsa")}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    print(f"done in {time.perf_counter() - t0:.0f} s; outputs in {out}")
    return summary
