"""Steps per second of CST and flat agents acting and learning in the batched PinBall physics.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_agents.py [--runs 10] [--steps 400]

Each agent: ``train(...)`` on ``pinball_hard_multi`` with ``runs`` env rows (one per run), stopped
after ``steps`` loop steps (``stop_after_steps``); the raw physics alone at the same batch is the
floor. Needs a skill tree: built from one planner demonstration pair (about 20 s) unless
``--tree DIR`` holds ``skill_tree.pt`` (as `cst-torchrl pinball` writes it).
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import torch


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--tree", default="runs/bench_agents")
    a = p.parse_args()
    torch.set_num_threads(1)
    from envs.pinball import PINBALL_ABSTRACTIONS
    from cst_torchrl.agents import CSTAgent, FlatAgent, train
    from cst_torchrl.basis import Abstraction
    from cst_torchrl.skills.tree import SkillTree
    from cst_torchrl.cli import load_config
    from cst_torchrl.experiments.learning import pinball_stepper
    from cst_torchrl.experiments.pinball import build_tree, demonstrations

    out = Path(a.tree)
    out.mkdir(parents=True, exist_ok=True)
    if not (out / "skill_tree.pt").exists():
        cfg = load_config("pinball", [])
        ds = demonstrations(cfg)
        build_tree(cfg, ds.trajectories).save(out / "skill_tree.pt")
    stepper, _ = pinball_stepper("pinball_hard_multi")
    step_fn, starts = stepper.step_fn, stepper.starts
    ab = Abstraction.from_dict(PINBALL_ABSTRACTIONS[0])
    agents = {"flat": FlatAgent(ab), "cst": CSTAgent(SkillTree.load(out / "skill_tree.pt"), abstraction=ab)}
    s = starts[torch.zeros(a.runs, dtype=torch.long)]
    t = time.perf_counter()
    for _ in range(a.steps):
        s, _, _ = step_fn(s, torch.randint(0, 5, (a.runs,)))
    phys = a.steps / (time.perf_counter() - t)
    print(f"{platform.node()} {platform.processor() or platform.machine()}, torch {torch.__version__}, 1 thread, "
          f"{time.strftime('%Y-%m-%d')}, B = {a.runs}")
    print(f"raw physics: {phys:.0f} loop steps/s ({phys * a.runs:.0f} ball-actions/s)")
    for name, agent in agents.items():
        # build cost (options: initiation fits and replay) is excluded: time a 1-step call first
        t = time.perf_counter()
        train(agent, stepper, 1000, a.runs, seed=0, stop_after_steps=1, progress=False)
        build = time.perf_counter() - t
        t = time.perf_counter()
        train(agent, stepper, 1000, a.runs, seed=0, stop_after_steps=a.steps, progress=False)
        dt = time.perf_counter() - t - build
        sps = a.steps / dt
        print(f"{name}: {sps:.0f} loop steps/s ({sps * a.runs:.0f} agent-actions/s), build {build:.1f} s, "
              f"{1e3 / sps:.2f} ms/step vs physics {1e3 / phys:.2f} ms/step")


if __name__ == "__main__":
    main()
