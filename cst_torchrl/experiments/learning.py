"""CST agents (from a skill tree) against flat Sarsa agents in PinBall: the paper's Figure 4 setting.

Every node of the tree is an option (initiation classifier, termination = the parent's initiation
set, Q-learning policy initialised by the steps of ``train.cst.options.init``: by default the
least-squares value fit plus imitation of the demonstrated actions, the paper's 10 passes of replay
on request); the manager is SMDP Sarsa over an order-5 Fourier basis, its values first replayed
from the demonstrations' option chains (``train.cst.manager.replay``); episodes are capped at
``train.max_actions``. All runs of an agent step together through one batched ``PinBallEnv``
(float64 observations, starts drawn by the env's generator seeded with ``seed``); the agents
train in parallel processes, each logging per episode to a TorchRL ``CSVLogger`` under
``out/logs/<agent>``.
"""

from __future__ import annotations

import csv
import json
import multiprocessing as mp
import time
from pathlib import Path

import numpy as np
import torch

from cst_torchrl.skills.tree import SkillTree

__all__ = ["learning_curves", "train_agent", "read_log"]


def train_agent(name: str, layout: str, out: str, runs: int, episodes: int, seed: int, cap: int, resume: bool,
                config) -> None:
    """Train ``runs`` agents of kind ``name`` ("cst" or "flat") of the settings ``config``
    (:class:`CSTConfig` or :class:`FlatConfig`); the CST agent reads the tree saved in ``out``
    (``skill_tree.pt``, with the demonstrations' actions and rewards)."""
    torch.set_num_threads(1)
    from torchrl.record.loggers import CSVLogger

    from envs.pinball import PINBALL_ABSTRACTIONS, PinBallEnv

    from cst_torchrl.agents import CSTAgent, FlatAgent, train
    from cst_torchrl.basis import Abstraction

    out = Path(out)
    env = PinBallEnv(layout, batch_size=(runs,), dtype=torch.float64, seed=seed)
    ab = Abstraction.from_dict(PINBALL_ABSTRACTIONS[0])
    if name == "cst":
        agent = CSTAgent(SkillTree.load(out / "skill_tree.pt"), config, ab)
    else:
        agent = FlatAgent(ab, config)
    t = time.time()
    logger = CSVLogger(exp_name=name, log_dir=str(out / "logs"))
    result = train(agent, env, episodes, runs, seed=seed, log_path=out / f"{name}.csv", logger=logger,
                   checkpoint_path=out / f"{name}.ckpt", resume=resume, max_episode_steps=cap, progress=True)
    log = result.log
    counts = {"option_starts": log.option_starts.sum((0, 1)).tolist(),
              "option_successes": log.option_successes.sum((0, 1)).tolist(),
              "primitive_choices": int(log.primitive_choices.sum()), "choices": int(log.choices.sum())}
    (out / f"{name}.json").write_text(json.dumps({"seconds": time.time() - t, "counts": counts}))


def read_log(path: Path, runs: int, episodes: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Returns, steps and goal flags ``[runs, episodes]`` from a training CSV (NaN where missing)."""
    ret = np.full((runs, episodes), np.nan)
    steps = np.zeros((runs, episodes), dtype=int)
    goal = np.zeros((runs, episodes), dtype=bool)
    with open(path) as f:
        for r in csv.DictReader(f):
            i, e = int(r["run"]), int(r["episode"])
            ret[i, e], steps[i, e], goal[i, e] = float(r["return"]), int(r["steps"]), r["reached_goal"] in ("1", "True")
    return ret, steps, goal


def learning_curves(cfg, tree: SkillTree, out: Path) -> dict:
    """Train CST (and flat, if configured) agents; write ``learning_curves.png`` / ``.csv``; return a summary."""
    from cst_torchrl.plotting import plot_learning_curves

    t = cfg.train
    names = ["cst", "flat"] if t.flat_baseline else ["cst"]
    jobs = [(n, cfg.layout, str(out), t.runs, t.episodes, cfg.seed, t.max_actions, t.resume, getattr(t, n))
            for n in names]
    print(f"[4/4] training {' and '.join(names)} agents: {t.runs} runs x {t.episodes} episodes "
          f"(cap {t.max_actions} actions)")
    with mp.get_context("spawn").Pool(len(names)) as pool:
        pool.starmap(train_agent, jobs)
        pool.close()  # workers exit on their own and release their semaphores (tqdm's lock): the
        pool.join()   # `with` alone terminates them, and the resource tracker reports a leak at exit
    curves, goals, rows, summary = {}, {}, [], {}
    late = slice(min(9, t.episodes - 1), None)  # episode 10 (1-based) on, or the last one of a short run
    for n in names:
        ret, steps, goal = read_log(out / f"{n}.csv", t.runs, t.episodes)
        curves[n], goals[n] = ret, goal.astype(float)
        rows += [[n, r, e, ret[r, e], steps[r, e], int(goal[r, e])] for r in range(t.runs) for e in range(t.episodes)]
        per_run = ret[:, late].mean(1)
        summary[n] = {"goal_rate_late": float(goal[:, late].mean()), "mean_return_late": float(per_run.mean()),
                      "std_over_runs": float(per_run.std(ddof=1)) if t.runs > 1 else 0.0,
                      "mean_steps": float(steps.mean()), "first_late_episode": late.start + 1}
        print(f"  {n}: from episode {late.start + 1}: goal rate {summary[n]['goal_rate_late']:.2f}, "
              f"mean return {per_run.mean():.0f} (std over runs {summary[n]['std_over_runs']:.0f})")
    with open(out / "learning_curves.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["agent", "run", "episode", "return", "steps", "reached_goal"])
        w.writerows(rows)
    title = f"PinBall ({cfg.layout}): CST vs flat Sarsa"
    plot_learning_curves(curves, path=out / "learning_curves.png", title=title)
    plot_learning_curves(goals, path=out / "goal_rate.png", ylabel="runs reaching the goal (fraction)", title=title,
                         band=False)
    print(f"  wrote {out / 'learning_curves.png'} and {out / 'goal_rate.png'}")
    return summary
