"""Learning curves of CST agents (skill tree from demonstrations) vs flat Sarsa agents in PinBall.

The paper's Figure 4 setting (section 4.1): a skill tree from one pair of demonstrations (one per
start) of ``pinball_hard_multi``; every node an option (initiation classifier, termination =
the parent's initiation set, Q-learning policy initialised by 10 passes of replay); the manager
SMDP Sarsa over an order-5 Fourier basis; episodes capped at 10,000 actions. All runs of an agent
step together through the batched physics; the two agents run in two processes (one core each).

    OMP_NUM_THREADS=1 .venv/bin/python examples/pinball_learning_curves.py --runs 10 --episodes 20 --out runs/curves

Writes ``learning_curves.png``, ``learning_curves.csv`` (agent, run, episode, return, steps,
reached_goal), the skill tree and per-agent checkpoints under ``--out``; prints the summary
(goal rate from episode 10 on, mean return over episodes 10-20 with its spread over runs).
"""

from __future__ import annotations

import argparse
import csv
import json
import multiprocessing as mp
import time
from pathlib import Path

import numpy as np
import torch


def make_tree(out: Path, seed: int):
    from envs.pinball import PINBALL_ABSTRACTIONS, demonstrate
    from cst_torchrl.basis import Abstraction, Model
    from cst_torchrl.changepoint import ChangepointDetector
    from cst_torchrl.regression import EvidencePrior
    from cst_torchrl.skills.tree import SkillTree

    tree_path, demo_path = out / "tree.pt", out / "demos.pt"
    if tree_path.exists() and demo_path.exists():
        return
    ds = demonstrate("pinball_hard_multi", n_per_start=1, seed=seed, dtype=torch.float64)
    prior = EvidencePrior(1e8, 100.0, 1.0)
    det = ChangepointDetector([Model.fourier(Abstraction.from_dict(PINBALL_ABSTRACTIONS[0]), 1)], expected_length=100,
                              num_kept=30, max_particles=50, prior=prior, merge_order=3)
    obs = [tr["observation"].double() for tr in ds.trajectories]
    rew = [tr["next", "reward"].reshape(-1).double() for tr in ds.trajectories]
    chains = [det.segment(o, r) for o, r in zip(obs, rew)]
    tree = SkillTree.from_chains(chains, obs, det.models, merge_order=3, prior=prior, overlap=0.05)
    print(tree.describe(), flush=True)
    tree.save(tree_path)
    torch.save({"actions": [tr["action"] for tr in ds.trajectories], "rewards": rew}, demo_path)


def run_agent(name: str, out: str, runs: int, episodes: int, seed: int, cap: int, resume: bool, init: str):
    torch.set_num_threads(1)
    from envs.pinball import PINBALL_ABSTRACTIONS, Geometry, load_layout, pinball_step
    from cst_torchrl.agents import BatchedStepFn, CSTAgent, FlatAgent, train
    from cst_torchrl.basis import Abstraction
    from cst_torchrl.skills.tree import SkillTree

    out = Path(out)
    lay = load_layout("pinball_hard_multi")
    geom = Geometry(lay)

    def step_fn(s, a):
        nxt, goal, r = pinball_step(geom, s, a)
        return nxt, r, goal

    starts = torch.tensor([[x, y, 0.0, 0.0] for x, y in lay.starts], dtype=torch.float64)
    ab = Abstraction.from_dict(PINBALL_ABSTRACTIONS[0])
    if name == "cst":
        d = torch.load(out / "demos.pt", weights_only=True)
        agent = CSTAgent(SkillTree.load(out / "tree.pt"), ab, d["actions"], d["rewards"], init=init)
    else:
        agent = FlatAgent(ab)
    t = time.time()
    ret = train(agent, BatchedStepFn(step_fn, starts), episodes, runs, seed=seed, log_path=out / f"{name}.csv",
                checkpoint_path=out / f"{name}.ckpt", resume=resume, max_episode_steps=cap, progress=True)
    info = {"seconds": time.time() - t, "counts": getattr(train, "last_counts", {})}
    (out / f"{name}.json").write_text(json.dumps(info))
    return ret.numpy()


def read_log(path: Path, runs: int, episodes: int):
    ret = np.full((runs, episodes), np.nan)
    steps = np.zeros((runs, episodes), dtype=int)
    goal = np.zeros((runs, episodes), dtype=bool)
    for r in csv.DictReader(open(path)):
        i, e = int(r["run"]), int(r["episode"])
        ret[i, e], steps[i, e], goal[i, e] = float(r["return"]), int(r["steps"]), r["reached_goal"] in ("1", "True")
    return ret, steps, goal


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--max-episode-steps", type=int, default=10000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--init", default="replay", help="option initialisation (replay, lstsq, lstsq+replay, none)")
    p.add_argument("--agents", default="cst,flat")
    p.add_argument("--out", default="runs/pinball_curves")
    p.add_argument("--resume", action="store_true")
    a = p.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    make_tree(out, a.seed)
    names = a.agents.split(",")
    args = [(n, str(out), a.runs, a.episodes, a.seed, a.max_episode_steps, a.resume, a.init) for n in names]
    with mp.get_context("spawn").Pool(len(names)) as pool:
        pool.starmap(run_agent, args)
    curves, rows = {}, []
    first = 9  # episode 10 (1-based) on
    for n in names:
        ret, steps, goal = read_log(out / f"{n}.csv", a.runs, a.episodes)
        curves[n] = ret
        rows += [[n, r, e, ret[r, e], steps[r, e], int(goal[r, e])] for r in range(a.runs) for e in range(a.episodes)]
        late = ret[:, first:].mean(1)
        info = json.loads((out / f"{n}.json").read_text())
        print(f"{n}: goal rate episodes 10-{a.episodes}: {goal[:, first:].mean():.3f}; mean return episodes "
              f"10-{a.episodes}: {late.mean():.0f} (std over runs {late.std(ddof=1):.0f}, quartiles "
              f"{np.percentile(late, 25):.0f} / {np.percentile(late, 75):.0f}); mean steps/episode "
              f"{steps.mean():.0f}; {info['seconds']:.0f} s; counts {info['counts']}")
    with open(out / "learning_curves.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["agent", "run", "episode", "return", "steps", "reached_goal"])
        w.writerows(rows)
    from cst_torchrl.plotting import plot_learning_curves

    plot_learning_curves(curves, path=out / "learning_curves.png", title="PinBall (hard_multi): CST vs flat Sarsa")
    print(f"wrote {out / 'learning_curves.png'} and {out / 'learning_curves.csv'} in {time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
