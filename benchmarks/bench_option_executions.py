"""Where a CST agent's PinBall steps go: its options' executions, their time-outs and their starts.

Runs the CST agent (``--variant``: a ``bench_cst_learning.py`` variant, default the library's
``CSTConfig()``) on one tree for ``--runs`` runs x ``--episodes`` episodes and records every option
execution (run, episode, option, start state, length). Prints, per option: executions, the share
that time out (an execution that reaches its step cap fails), the share of the option's steps spent
in failed executions, the failure rate per episode, how often the manager starts the *same* option
again right after it failed, and how far the start states of successful and of failed executions
lie from the option's demonstrated states (Euclidean, in the abstraction's ``[0, 1]^4``; and in
position alone). Issue 12's question: why are successful CST episodes many times the
demonstrations' length?

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_option_executions.py --tree T/skill_tree.pt --seed S

(``T`` from ``cst-torchrl pinball seed=S train.episodes=0 out=T``).
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_cst_learning as bench  # noqa: E402


def record(tree_path: str, seed: int, runs: int, episodes: int, variant: str, cap: int = 10000):
    """Train and return ``(executions, trainer)``; an execution is ``(run, episode, option, start [D], length)``."""
    from cst_torchrl.agents import CSTAgent, CSTConfig
    from cst_torchrl.agents.loop import Trainer
    from cst_torchrl.skills.tree import SkillTree
    from envs.pinball import PinBallEnv

    cfg = CSTConfig()
    bench.apply_variant(variant, cfg)
    tree = SkillTree.load(tree_path)
    env = PinBallEnv("pinball_hard_multi", batch_size=(runs,), dtype=torch.float64, seed=seed)
    tr = Trainer(CSTAgent(tree, cfg), env, episodes, runs, seed=seed, max_episode_steps=cap)
    current: list = [None] * runs
    done: list = []
    env_step = env.step

    def step(td):  # the loop's chosen option per row, read before the env moves (a decision: its first step)
        option, decision = tr.state.option.tolist(), (tr.state.steps == 1).tolist()
        obs, ep = td.get("observation"), tr.log.count.tolist()
        for r in range(runs):
            if ep[r] >= episodes:  # a finished run's row steps on, unrecorded
                current[r] = None
                continue
            if decision[r]:
                if current[r] is not None:
                    done.append(tuple(current[r]))
                current[r] = [r, ep[r], option[r], obs[r].numpy().copy(), 0] if option[r] >= 0 else None
            if current[r] is not None:
                current[r][4] += 1
        return env_step(td)

    env.step = step
    while not tr.finished:
        tr.step()
    return done, tr, tree


def report(done, tr, tree) -> None:
    opts = tr.manager.options
    ab = opts.groups[0].abstraction
    caps = opts.step_cap.tolist()
    L = tr.log
    ok_ep = L.reached.numpy()
    print(f"episodes: goal rate {ok_ep.mean():.2f}, median successful episode "
          f"{np.median(L.steps.numpy()[ok_ep]):.0f} steps; demonstrations {[len(o) for o in tree.observations]}")
    by_episode = defaultdict(list)
    for x in done:
        by_episode[(x[0], x[1])].append(x)
    for o, desc in enumerate(opts.options):
        ex = [x for x in done if x[2] == o]
        if not ex:
            print(f"option {o}: never started")
            continue
        n = np.array([x[4] for x in ex])
        fail = n >= caps[o]
        demo = torch.cat([tree.observations[k][s:e + 1] for k, s, e in desc.segments]).double()
        u_demo = ab(demo).numpy()
        u = ab(torch.as_tensor(np.stack([x[3] for x in ex]))).numpy()
        dist = np.sqrt(((u[:, None] - u_demo[None]) ** 2).sum(-1)).min(1)
        dpos = np.sqrt(((u[:, None, :2] - u_demo[None, :, :2]) ** 2).sum(-1)).min(1)
        again = [b[2] == o for xs in by_episode.values() for a, b in zip(xs, xs[1:]) if a[2] == o and a[4] >= caps[o]]
        per_ep = [np.mean([x[4] >= caps[o] for x in ex if x[1] == e]) for e in range(L.N)
                  if any(x[1] == e for x in ex)]

        def med(v, m):
            return f"{np.median(v[m]):.3f}" if m.any() else "-"

        print(f"option {o} (parent {desc.parent}, cap {caps[o]}): {len(ex)} executions, time-outs {fail.mean():.2f}, "
              f"steps in failed executions {n[fail].sum() / n.sum():.2f}; same option again after a failure "
              f"{np.mean(again) if again else float('nan'):.2f}")
        print(f"  time-out share per episode: {' '.join(f'{v:.2f}' for v in per_ep)}")
        print(f"  start distance to its demonstrated states, success / failure: state {med(dist, ~fail)} / "
              f"{med(dist, fail)}, position {med(dpos, ~fail)} / {med(dpos, fail)}")
    n_all = sum(x[4] for x in done)
    n_fail = sum(x[4] for x in done if x[4] >= caps[x[2]])
    print(f"all options: {n_fail / max(n_all, 1):.2f} of their steps in failed executions; "
          f"{n_all / L.steps.numpy().sum():.2f} of all steps under options")
    episodes = sorted({x[1] for x in done})
    share = [sum(x[4] for x in done if x[1] == e and x[4] >= caps[x[2]]) / max(sum(x[4] for x in done if x[1] == e), 1)
             for e in episodes]
    print(f"  steps in failed executions per episode: {' '.join(f'{v:.2f}' for v in share)}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tree", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--runs", type=int, default=8)
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--variant", default="default", help="a bench_cst_learning.py variant; a+b: both")
    a = p.parse_args()
    if any(part not in bench.VARIANTS for part in a.variant.split("+")):
        raise SystemExit(f"unknown variant {a.variant!r}; known: {list(bench.VARIANTS)}")
    torch.set_num_threads(1)
    print(f"{a.tree}, seed {a.seed}, {a.runs} runs x {a.episodes} episodes, variant {a.variant}")
    report(*record(a.tree, a.seed, a.runs, a.episodes, a.variant))


if __name__ == "__main__":
    main()
