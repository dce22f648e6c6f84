"""Per-step cost of CST and flat agents acting and learning on a batched ``PinBallEnv``.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_agents.py [--runs 10] [--steps 400]

Each agent: ``steps`` steps of the training loop (``agents.Trainer.step``: acting and learning) on
``pinball_hard_multi`` through ``PinBallEnv`` of ``runs`` rows (one per run, float64 observations),
the learners' build not counted, the median of ``--repeat`` consecutive blocks (the machine is
shared); the floor is
the same env stepped alone (``env.step`` + ``env.step_mdp``, as the loop steps it, random actions) in the same process. Needs
a skill tree: built from one planner demonstration pair (about 20 s) unless ``--tree DIR`` holds
``skill_tree.pt`` (as `cst-torchrl pinball` writes it). ``--reference`` also times both agents
on the learners' plain torch path (``backend="torch"``: no compiled kernels), in the same
process. Each figure is given as wall time and as the process's CPU time (the median block of
each; the CPU time is the less disturbed by other jobs on a shared machine). ``--profile`` prints
cProfile's top functions of the CST agent's steps.
"""

from __future__ import annotations

import argparse
import cProfile
import platform
import pstats
import statistics
import time
from pathlib import Path

import torch


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--tree", default="runs/bench_agents")
    p.add_argument("--repeat", type=int, default=3, help="blocks of --steps steps; the median block counts")
    p.add_argument("--reference", action="store_true", help="also time the torch path (no kernels)")
    p.add_argument("--profile", action="store_true")
    p.add_argument("--sort", default="tottime", help="cProfile order: tottime or cumulative")
    a = p.parse_args()
    torch.set_num_threads(1)
    from cst_torchrl.agents import CSTAgent, FlatAgent, Trainer
    from cst_torchrl.basis import Abstraction
    from cst_torchrl.experiments.compose import load_config
    from cst_torchrl.experiments.pinball import build_tree, demonstrations
    from cst_torchrl.skills.tree import SkillTree
    from envs.pinball import PINBALL_ABSTRACTIONS, PinBallEnv

    out = Path(a.tree)
    out.mkdir(parents=True, exist_ok=True)
    if not (out / "skill_tree.pt").exists():
        cfg = load_config("pinball", [])
        build_tree(cfg, demonstrations(cfg).trajectories).save(out / "skill_tree.pt")
    ab = Abstraction.from_dict(PINBALL_ABSTRACTIONS[0])
    agents = {"flat": FlatAgent(ab), "cst": CSTAgent(SkillTree.load(out / "skill_tree.pt"), abstraction=ab)}
    paths = [("", None)] + ([(" (torch reference)", "torch")] if a.reference else [])

    def env():
        return PinBallEnv("pinball_hard_multi", batch_size=(a.runs,), dtype=torch.float64, seed=0)

    e = env()
    td = e.reset()
    g = torch.Generator().manual_seed(0)
    walls, cpus = [], []
    for _ in range(a.repeat):
        t, c = time.perf_counter(), time.process_time()
        for _ in range(a.steps):
            td["action"] = torch.randint(0, 5, (a.runs,), generator=g)
            td = e.step_mdp(e.step(td))
        walls.append((time.perf_counter() - t) / a.steps * 1e3)
        cpus.append((time.process_time() - c) / a.steps * 1e3)
    floor, cpu_floor = statistics.median(walls), statistics.median(cpus)
    print(f"{platform.node()} {platform.processor() or platform.machine()}, torch {torch.__version__}, 1 thread, "
          f"{time.strftime('%Y-%m-%d')}, B = {a.runs}")
    print(f"PinBallEnv step + step_mdp alone: {floor:.3f} ms/step (CPU {cpu_floor:.3f} ms)")
    for suffix, backend in paths:
        for name, agent in agents.items():
            t = time.perf_counter()
            tr = Trainer(agent, env(), 10**6, a.runs, seed=0, backend=backend)  # the build is not timed per step
            build = time.perf_counter() - t
            prof = cProfile.Profile() if a.profile and name == "cst" and not suffix else None
            if prof is not None:
                prof.enable()
            walls, cpus = [], []
            for _ in range(a.repeat):
                t, c = time.perf_counter(), time.process_time()
                for _ in range(a.steps):
                    tr.step()
                walls.append((time.perf_counter() - t) / a.steps * 1e3)
                cpus.append((time.process_time() - c) / a.steps * 1e3)
            ms, cpu = statistics.median(walls), statistics.median(cpus)
            if prof is not None:
                prof.disable()
            print(f"{name}{suffix}: {ms:.3f} ms/step in all, {ms - floor:.3f} ms beyond the env step (CPU {cpu:.3f} / "
                  f"{cpu - cpu_floor:.3f} ms); build {build:.1f} s")
            if prof is not None:
                pstats.Stats(prof).sort_stats(a.sort).print_stats(30)


if __name__ == "__main__":
    main()
