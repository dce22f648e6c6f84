"""CST agents (from a skill tree) against flat Sarsa agents in PinBall: the paper's Figure 4 setting.

Every node of the tree is an option (initiation classifier, termination = the parent's initiation
set, Q-learning policy initialised as ``train.cst.option_init`` says: by default the least-squares
value fit plus imitation of the demonstrated actions, the paper's 10 passes of replay on request);
the manager is SMDP Sarsa over an order-5 Fourier basis, its values first replayed from the
demonstrations' option chains (``train.cst.manager_replay``); episodes are capped at
``train.max_actions``. All runs of an agent step together through the batched physics; the
agents train in parallel processes.
"""

from __future__ import annotations

import csv
import json
import multiprocessing as mp
import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig

from cst_torchrl.skills.tree import SkillTree

__all__ = ["cst_agent", "learning_curves", "pinball_stepper", "train_agent", "read_log", "save_demo_actions"]


def pinball_stepper(layout: str):
    """The batched PinBall physics as the training loop's :class:`BatchedStepFn` (starts: the
    layout's, at rest), and the layout."""
    from envs.pinball import Geometry, load_layout, pinball_step

    from cst_torchrl.agents import BatchedStepFn

    lay = load_layout(layout)
    geom = Geometry(lay)

    def step_fn(s, a):
        nxt, goal, r = pinball_step(geom, s, a)
        return nxt, r, goal

    starts = torch.tensor([[x, y, 0.0, 0.0] for x, y in lay.starts], dtype=torch.float64)
    return BatchedStepFn(step_fn, starts), lay


def save_demo_actions(trajectories, out: Path) -> Path:
    """The demonstrations' actions and rewards, which the CST agent's option replay needs."""
    path = Path(out) / "demo_actions.pt"
    torch.save({"actions": [tr["action"] for tr in trajectories],
                "rewards": [tr["next", "reward"].reshape(-1).double() for tr in trajectories]}, path)
    return path


def cst_agent(tree: SkillTree, demos: dict, cst: dict | None = None, **option_kw):
    """The CST agent of the settings ``cst`` (``configs/pinball.yaml``, ``train.cst``; missing keys
    take the library's defaults, unknown ones are refused by :meth:`OptionSet.from_tree`):
    ``option_init``, ``manager_replay``, ``initiation_negatives`` (pseudo-negatives per positive of
    the initiation sets' first fit), ``initiation_sweeps`` (its sweep cap), and ``from_tree``'s
    own ``imitation_margin``, ``imitation_scope``, ``demo_negatives`` (the other nodes'
    demonstrated states as negatives of that fit), ``update_inside_only``, ``terminate_outside``.
    ``demos``: the demonstrations' ``"actions"`` and ``"rewards"`` (:func:`save_demo_actions`);
    ``option_kw``: further :meth:`OptionSet.from_tree` keywords (e.g. ``alpha``)."""
    from envs.pinball import PINBALL_ABSTRACTIONS

    from cst_torchrl.agents import CSTAgent
    from cst_torchrl.basis import Abstraction

    c = dict(cst or {})
    init, replay = c.pop("option_init", "replay"), int(c.pop("manager_replay", 0))
    renamed = (("initiation_negatives", "negative_ratio"), ("initiation_sweeps", "max_sweeps"))
    initiation_kw = {key: c.pop(name) for name, key in renamed if name in c}
    kw = c | ({"initiation_kw": initiation_kw} if initiation_kw else {}) | option_kw  # the rest: from_tree's names
    return CSTAgent(tree, Abstraction.from_dict(PINBALL_ABSTRACTIONS[0]), demos["actions"], demos["rewards"],
                    init=init, manager_replay=replay, option_kw=kw)


def train_agent(name: str, layout: str, out: str, runs: int, episodes: int, seed: int, cap: int, resume: bool,
                cst: dict | None = None) -> None:
    """Train ``runs`` agents of kind ``name`` ("cst" or "flat"); the CST agent (:func:`cst_agent`
    of the settings ``cst``) reads the tree and the demonstrations' actions and rewards saved in
    ``out`` (``skill_tree.pt``, ``demo_actions.pt``)."""
    torch.set_num_threads(1)
    from envs.pinball import PINBALL_ABSTRACTIONS

    from cst_torchrl.agents import FlatAgent, train
    from cst_torchrl.basis import Abstraction

    out = Path(out)
    stepper, _ = pinball_stepper(layout)
    if name == "cst":
        agent = cst_agent(SkillTree.load(out / "skill_tree.pt"), torch.load(out / "demo_actions.pt", weights_only=True),
                          cst)
    else:
        agent = FlatAgent(Abstraction.from_dict(PINBALL_ABSTRACTIONS[0]))
    t = time.time()
    result = train(agent, stepper, episodes, runs, seed=seed, log_path=out / f"{name}.csv",
          checkpoint_path=out / f"{name}.ckpt", resume=resume, max_episode_steps=cap, progress=True)
    (out / f"{name}.json").write_text(json.dumps({"seconds": time.time() - t, "counts": result.counts}))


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


def learning_curves(cfg: DictConfig, tree: SkillTree, trajectories, out: Path) -> dict:
    """Train CST (and flat, if configured) agents; write ``learning_curves.png`` / ``.csv``; return a summary."""
    from cst_torchrl.plotting import plot_learning_curves

    t = cfg.train
    save_demo_actions(trajectories, out)
    names = ["cst", "flat"] if t.flat_baseline else ["cst"]
    cst = dict(t.cst) if "cst" in t else {}
    jobs = [(n, cfg.layout, str(out), t.runs, t.episodes, cfg.seed, t.max_actions, t.resume, cst) for n in names]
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
