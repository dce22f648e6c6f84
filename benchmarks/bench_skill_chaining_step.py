"""Per-step cost of skill chaining's training loop: the compiled step against the general one.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_skill_chaining_step.py [--runs 20] [--steps 400]
        [--prelearned outputs/prelearned/prelearned-<key>.pt]

``Trainer.step`` of skill-chaining agents (``SkillChainingConfig`` defaults) on ``pinball_hard_multi``
through a batched ``PinBallEnv`` of ``runs`` rows, two ways in one process: the compiled step
(``Trainer._compiled_step``, the default on the CPU) and the general one (``compiled_step=False``,
the plain reference). Two states: agents *from scratch* (few options: nearly every step a new
primitive choice of the manager), and, with ``--prelearned`` (a file of
``cst_torchrl.agents.prelearn``, as the Figure-4 experiment caches it), agents *after their
pre-learning* (12 mature options a run: options execute most steps). Each way is warmed up
(``--warmup`` steps), then the two alternate blocks of ``--steps`` steps, ``--repeat`` times: the
median block's process CPU time and wall time per step. Both ways start from the same seeds and
take the same steps, so their learners must end equal: the script checks it (every learner
tensor, the log, the generator). Writes the section "Skill chaining's compiled step" of
``benchmarks/RESULTS.md``.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import torch


def _state(tr) -> dict:
    out = dict(tr.manager.state_dict()) | {f"log.{k}": v for k, v in tr.log.state_dict().items()}
    out["generator"] = tr.generator.get_state()
    return out


def _same(a: dict, b: dict) -> bool:
    def eq(x, y):
        if x.is_floating_point():
            return torch.equal(x.isnan(), y.isnan()) and torch.equal(x.nan_to_num(), y.nan_to_num())
        return torch.equal(x, y)

    return a.keys() == b.keys() and all(eq(a[k], b[k]) for k in a)


def measure(agent, runs: int, steps: int, repeat: int, warmup: int) -> dict:
    from cst_torchrl.agents import Trainer
    from envs.pinball import PinBallEnv

    trainers = {}
    for compiled in (True, False):
        env = PinBallEnv("pinball_hard_multi", batch_size=(runs,), dtype=torch.float64, seed=0)
        trainers[compiled] = Trainer(agent, env, 10**6, runs, seed=0, compiled_step=compiled)
        for _ in range(warmup):
            trainers[compiled].step()
    cpu, wall = {True: [], False: []}, {True: [], False: []}
    for _ in range(repeat):
        for compiled, tr in trainers.items():
            t, c = time.perf_counter(), time.process_time()
            for _ in range(steps):
                tr.step()
            wall[compiled].append((time.perf_counter() - t) / steps * 1e3)
            cpu[compiled].append((time.process_time() - c) / steps * 1e3)
    med = {k: statistics.median(v) for k, v in cpu.items()}
    return {"cpu": med, "wall": {k: statistics.median(v) for k, v in wall.items()},
            "equal": _same(*(_state(tr) for tr in trainers.values())),
            "options": trainers[True].manager.options.active.sum(1).float().mean().item()}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--warmup", type=int, default=300)
    p.add_argument("--prelearned", default=None, help="a prelearn file: also time agents after their pre-learning")
    a = p.parse_args()
    torch.set_num_threads(1)
    from cst_torchrl.agents import PrelearnedAgent, SkillChainingAgent
    from envs.pinball import PINBALL_ABSTRACTIONS
    from cst_torchrl.basis import Abstraction

    agents = {"from scratch": SkillChainingAgent(Abstraction.from_dict(PINBALL_ABSTRACTIONS[0]))}
    if a.prelearned:
        agents["after pre-learning"] = PrelearnedAgent.from_file(a.prelearned)
    head = (f"{platform.node()} {platform.machine()}, torch {torch.__version__}, 1 thread, "
            f"{time.strftime('%Y-%m-%d %H:%M')}, B = {a.runs}")
    print(head)
    rows = []
    for name, agent in agents.items():
        r = measure(agent, a.runs, a.steps, a.repeat, a.warmup)
        c, w = r["cpu"], r["wall"]
        line = (f"| {name} | {r['options']:.1f} | {c[True]:.3f} ms ({w[True]:.3f}) | "
                f"{c[False]:.3f} ms ({w[False]:.3f}) | **{c[False] / c[True]:.2f}x** | "
                f"{'yes' if r['equal'] else '**no**'} |")
        print(line)
        rows.append(line)
        if not r["equal"]:
            raise SystemExit("the compiled and the general step ended with different learners")
    from results import write_section

    cmd = (f"OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_skill_chaining_step.py --runs {a.runs} "
           f"--steps {a.steps} --repeat {a.repeat}" + (f" --prelearned {a.prelearned}" if a.prelearned else ""))
    write_section("## Skill chaining's compiled step", "\n".join([
        "## Skill chaining's compiled step", "",
        f"`{cmd}` ({head}): `Trainer.step` of skill-chaining agents on `pinball_hard_multi`, the compiled "
        "step against the general one in one process, alternating blocks; the median block's CPU "
        "time per step (wall in brackets). Options: active options per run. Equal: both ended with "
        "the same learners, log and generator.", "",
        "| agents | options | compiled step | general step | speed-up | equal |", "|---|---:|---:|---:|---:|---|",
        *rows]))


if __name__ == "__main__":
    main()
