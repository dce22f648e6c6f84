"""CST agent variants on one PinBall skill tree: goal rate and episode length per episode.

Each variant overrides some settings of ``train.cst`` in ``configs/pinball.yaml``
(:func:`cst_torchrl.experiments.learning.cst_agent`); all variants train
``--runs`` agents for ``--episodes`` episodes (cap ``--cap`` actions) from the same tree and seed,
one process per variant (``--jobs`` at a time, one thread each).

    .venv/bin/python benchmarks/bench_cst_learning.py --tree outputs/pinball/skill_tree.pt \\
        --demos outputs/pinball/demo_actions.pt --runs 20 --episodes 12

(the two files ``make demo`` writes). Prints, per variant, the goal rate and the median steps of
every episode, and the option counts (starts, successes, time-outs); ``--out DIR`` keeps each
variant's per-episode CSV (``DIR/<variant>.csv``, as the training loop writes it).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

VARIANTS = {  # overrides of train.cst; "option_kw": further OptionSet.from_tree keywords
    "default": {},
    "margin-1000": dict(imitation_margin=1000.0),
    "learn-anywhere": dict(imitation_margin=1000.0, update_inside_only=False),
    "last-stop": dict(imitation_margin=1000.0, update_inside_only=False, imitation_scope="own"),  # last defaults
    "subtree-scope": dict(imitation_margin=1000.0, imitation_scope="subtree"),
    "terminate-outside": dict(imitation_margin=1000.0, terminate_outside=True),
    "demo-negatives": dict(imitation_margin=1000.0, update_inside_only=False, demo_negatives=True,
                           initiation_sweeps=5000),
    "frozen-options": dict(option_kw=dict(alpha=0.0)),  # options never learn (a reference, not a setting)
}


def run_variant(name: str, tree_path: str, demos_path: str, layout: str, runs: int, episodes: int, cap: int,
                seed: int, out: str | None) -> tuple:
    torch.set_num_threads(1)
    from cst_torchrl.agents import train
    from cst_torchrl.cli import load_config
    from cst_torchrl.experiments.learning import cst_agent, pinball_stepper, read_log
    from cst_torchrl.skills.tree import SkillTree

    c = dict(load_config("pinball", []).train.cst) | VARIANTS[name]
    option_kw = c.pop("option_kw", {})
    agent = cst_agent(SkillTree.load(tree_path), torch.load(demos_path, weights_only=True), c, **option_kw)
    t = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(out or tmp) / f"{name}.csv"
        log.parent.mkdir(parents=True, exist_ok=True)
        res = train(agent, pinball_stepper(layout)[0], episodes, runs, seed=seed, log_path=log, max_episode_steps=cap,
                    progress=False)
        _, steps, reached = read_log(log, runs, episodes)
    return name, time.perf_counter() - t, res.counts, steps, reached


def _run(job: tuple) -> tuple:
    return run_variant(*job)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tree", default="outputs/pinball/skill_tree.pt")
    p.add_argument("--demos", default="outputs/pinball/demo_actions.pt")
    p.add_argument("--layout", default="pinball_hard_multi")
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--episodes", type=int, default=12)
    p.add_argument("--cap", type=int, default=10000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--out", default=None, help="keep each variant's per-episode CSV here")
    a = p.parse_args()
    names = a.variants.split(",")
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise SystemExit(f"unknown variants {unknown}; known: {list(VARIANTS)}")
    jobs = [(n, a.tree, a.demos, a.layout, a.runs, a.episodes, a.cap, a.seed, a.out) for n in names]
    print(f"{a.runs} runs x {a.episodes} episodes, cap {a.cap}, seed {a.seed}; defaults: configs/pinball.yaml train.cst")
    with mp.get_context("spawn").Pool(a.jobs) as pool:
        for name, secs, counts, steps, reached in pool.imap_unordered(_run, jobs):  # each as it ends
            late = slice(min(9, a.episodes - 1), None)
            print(f"\n{name} ({VARIANTS[name]}): {secs:.0f} s; goal rate from episode {late.start + 1}: "
                  f"{reached[:, late].mean():.2f}")
            print("  goal rate    ", " ".join(f"{v:.2f}" for v in reached.mean(0)))
            print("  median steps ", " ".join(f"{int(v)}" for v in np.median(steps, 0)))
            print("  option starts", counts["option_starts"], "successes", counts["option_successes"],
                  "time-outs", counts["option_timeouts"], flush=True)


if __name__ == "__main__":
    main()
