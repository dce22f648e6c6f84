"""``cst-torchrl train``: CST from demonstrations on any discrete-action TorchRL environment.

demonstrations (a saved TensorDict directory or ``.npz`` set, or a demonstrator callable) ->
segmentation with a preset's models and detector (each demonstration biased toward the
changepoints of the ones before) -> skill tree (with the demonstrations' actions and rewards) -> CST agents,
and optionally flat Sarsa agents, trained on the configured env (a gymnasium id through
``GymEnv``, or an importable ``EnvBase`` factory; ``runs`` copies in a ``SerialEnv``) ->
``learning_curves.png`` / ``goal_rate.png``, per-episode CSVs, TorchRL CSV logs, the saved
agents (``<agent>_agent.pt``) and ``summary.json`` under ``out``.

This module imports no domain: the env, the demonstrator and the preset are named by the config.
"""

from __future__ import annotations

import importlib
import json
import time
from pathlib import Path

import numpy as np
import torch

from cst_torchrl.experiments.config import TrainCommandConfig

__all__ = ["run", "demonstrations", "build_tree", "make_env", "learn"]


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
    if (d.path is None) == (d.demonstrator is None):
        raise ValueError("demos: give exactly one of path (a saved TensorDict directory or .npz) and demonstrator")
    if d.path is not None:
        from cst_torchrl.cli import load_trajectories

        trajs = load_trajectories(d.path)
        if any("action" not in t for t in trajs):
            raise ValueError(f"{d.path}: the demonstrations need their actions ('action')")
    else:
        trajs = [{"observation": td["observation"], "action": td["action"], "reward": td["next", "reward"]}
                 for td in _import(d.demonstrator)(**d.kwargs)]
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
    gen = torch.Generator().manual_seed(seed)
    if s.alignment_variance:
        chains = segment_aligned(det, obs, rew, variance=s.alignment_variance, generator=gen)
    else:
        chains = [det.segment(o, r, generator=gen) for o, r in zip(obs, rew)]
    return SkillTree.from_chains(chains, obs, det.models, rewards=rew, actions=[t["action"] for t in trajectories],
                                 merge_order=s.merge_order, prior=det.prior, overlap=s.overlap, gamma=det.gamma)


def make_env(cfg: TrainCommandConfig, runs: int):
    """``runs`` copies of the configured env in one ``SerialEnv`` of batch size ``(runs,)``, seeded."""
    from torchrl.envs import EnvBase, GymEnv, SerialEnv

    e = cfg.env
    if (e.id is None) == (e.factory is None):
        raise ValueError("env: give exactly one of id (a gymnasium id) and factory ('module:function')")
    if e.id is not None:
        for m in e.imports:
            importlib.import_module(m)  # e.g. a package that registers its gymnasium ids on import

        def make():
            return GymEnv(e.id, **e.kwargs)
    else:
        factory = _import(e.factory)

        def make():
            env = factory(**e.kwargs)
            if not isinstance(env, EnvBase):
                raise ValueError(f"env factory {e.factory!r} returned a {type(env).__name__}, not a TorchRL EnvBase")
            return env

    try:
        make().close()  # a bad id or factory is one clear line before any work
    except ValueError:
        raise
    except Exception as err:  # noqa: BLE001 - gymnasium's and the factory's own errors
        raise ValueError(f"env {e.id or e.factory}: {type(err).__name__}: {str(err).splitlines()[0]}") from None
    env = SerialEnv(runs, make)
    env.set_seed(cfg.seed)
    return env


def learn(cfg: TrainCommandConfig, tree, out: Path) -> dict:
    """Train the CST agent (and the flat one) and write their records; returns the summary."""
    from torchrl.record.loggers import CSVLogger

    from cst_torchrl.agents import CSTAgent, FlatAgent, save_agent, train
    from cst_torchrl.plotting import plot_learning_curves

    t = cfg.train
    ab = tree.models[0].abstraction
    agents = [CSTAgent(tree, t.cst, ab)] + ([FlatAgent(ab, t.flat)] if t.flat_baseline else [])
    curves, goals, summary = {}, {}, {}
    late = slice(min(9, t.episodes - 1), None)
    for agent in agents:
        t0 = time.perf_counter()
        res = train(agent, make_env(cfg, t.runs), t.episodes, t.runs, seed=cfg.seed,
                    max_episode_steps=t.max_actions, log_path=out / f"{agent.name}.csv",
                    checkpoint_path=out / f"{agent.name}.ckpt", resume=t.resume,
                    logger=CSVLogger(exp_name=agent.name, log_dir=str(out / "logs")), progress=True)
        save_agent(out / f"{agent.name}_agent.pt", agent, res.manager)
        ret, goal = res.returns.numpy(), res.log.reached.numpy()
        curves[agent.name], goals[agent.name] = ret, goal.astype(float)
        summary[agent.name] = {"goal_rate": float(goal.mean()), "goal_rate_late": float(goal[:, late].mean()),
                               "goal_rate_per_episode": goal.mean(0).tolist(), "mean_return": float(np.nanmean(ret)),
                               "mean_return_per_episode": np.nanmean(ret, 0).tolist(),
                               "seconds": time.perf_counter() - t0}
        print(f"  {agent.name}: goal rate {summary[agent.name]['goal_rate']:.2f}, mean return "
              f"{summary[agent.name]['mean_return']:.1f} over {t.runs} runs x {t.episodes} episodes")
    title = f"{cfg.env.id or cfg.env.factory}: CST vs flat Sarsa"
    plot_learning_curves(curves, path=out / "learning_curves.png", title=title)
    plot_learning_curves(goals, path=out / "goal_rate.png", ylabel="runs reaching the goal (fraction)", title=title,
                         band=False)
    return summary


def run(cfg: TrainCommandConfig) -> dict:
    """The whole command; returns the summary (also ``summary.json`` under ``cfg.out``)."""
    from cst_torchrl.presets import load_preset

    load_preset(cfg.segment.preset)  # a malformed preset is refused before any work
    make_env(cfg, 1).close()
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
               "assignment": tree.assignment, "learning": learn(cfg, tree, out)}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    print(f"done in {time.perf_counter() - t0:.0f} s; outputs in {out}")
    return summary
