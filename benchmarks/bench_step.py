"""Per-step cost of the training loop's one step, for every agent, against another checkout's.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_step.py [--against DIR] [--runs 10 20] [--steps 300]
        [--repeat 7] [--prelearned FILE] [--no-write]

``Trainer.step`` of the flat, CST and skill-chaining agents (library defaults) on ``pinball_hard_multi``
through a batched ``PinBallEnv`` of ``runs`` rows. Each (agent, runs) is measured in two worker
processes at once, this checkout and ``--against`` (e.g. a worktree of an earlier commit; default:
none, this checkout only): after ``--warmup`` steps each, the two alternate blocks of ``--steps``
steps, ``--repeat`` times, and the median block's process CPU time per step is reported with the
ratio. Both start from the same seeds and take the same steps, so their learners must end equal:
the script checks it (every learner tensor, the log, the generator). Skill chaining is measured from
scratch (few options: most steps a primitive choice) and, with ``--prelearned`` (a file of
``cst_torchrl.agents.prelearn``, as the Figure-4 experiment caches it), after its pre-learning
(options execute most steps), at the file's number of runs. The CST tree is built once (the PinBall defaults) into ``--tree``.
Writes the section "The training step" of ``benchmarks/RESULTS.md``.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SECTION = "## The training step"

WORKER = r'''
import sys, time, torch
torch.set_num_threads(1)
from cst_torchrl.agents import CSTAgent, FlatAgent, PrelearnedAgent, SkillChainingAgent, SkillChainingConfig, Trainer
from cst_torchrl.basis import Abstraction
from cst_torchrl.skills.tree import SkillTree
from envs.pinball import PINBALL_ABSTRACTIONS, PinBallEnv
kind, runs, source = sys.argv[1], int(sys.argv[2]), sys.argv[3]
ab = Abstraction.from_dict(PINBALL_ABSTRACTIONS[0])
agent = {"flat": lambda: FlatAgent(ab), "cst": lambda: CSTAgent(SkillTree.load(source), abstraction=ab),
         "skill chaining": lambda: SkillChainingAgent(ab, SkillChainingConfig(termination_reward=10000.0)),
         "skill chaining, pre-learned": lambda: PrelearnedAgent.from_file(source)}[kind]()
tr = Trainer(agent, PinBallEnv("pinball_hard_multi", batch_size=(runs,), dtype=torch.float64, seed=0), 10**6, runs,
             seed=0)
for line in sys.stdin:
    cmd, n = line.split()
    if cmd == "steps":
        c = time.process_time()
        for _ in range(int(n)):
            tr.step()
        print(time.process_time() - c, flush=True)
    else:
        st = {f"m.{k}": v for k, v in tr.manager.state_dict().items()}
        st |= {f"log.{k}": v for k, v in tr.log.state_dict().items()} | {"generator": tr.generator.get_state()}
        torch.save(st, n)
        print("saved", flush=True)
'''


class Worker:
    """One checkout's trainer in a process, stepped on request."""

    def __init__(self, root: Path, kind: str, runs: int, source: str):
        env = dict(os.environ, PYTHONPATH=str(root), OMP_NUM_THREADS="1")
        self.p = subprocess.Popen([sys.executable, "-c", WORKER, kind, str(runs), source], cwd=root, env=env,
                                  stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)

    def ask(self, cmd: str, arg) -> str:
        self.p.stdin.write(f"{cmd} {arg}\n")
        self.p.stdin.flush()
        return self.p.stdout.readline().strip()

    def close(self) -> None:
        self.p.stdin.close()
        self.p.wait()


def same(a: Path, b: Path) -> bool:
    import torch

    x, y = torch.load(a), torch.load(b)

    def eq(u, v):
        return torch.equal(u.nan_to_num(), v.nan_to_num()) if u.is_floating_point() else torch.equal(u, v)

    return x.keys() == y.keys() and all(eq(x[k], y[k]) for k in x)


def prelearned_runs(path: str) -> int:
    """The runs a prelearn file holds (its agents are measured at that many rows only)."""
    from cst_torchrl.agents import load_agent

    return load_agent(path)[1].num_runs


def measure(roots: list[Path], kind: str, runs: int, source: str, a) -> list[float]:
    """Median CPU ms per step of each checkout (alternating blocks); checks the learners end equal."""
    workers = [Worker(r, kind, runs, source) for r in roots]
    for w in workers:
        w.ask("steps", a.warmup)
    times = [[] for _ in workers]
    for _ in range(a.repeat):
        for w, t in zip(workers, times):
            t.append(float(w.ask("steps", a.steps)) / a.steps * 1e3)
    if len(workers) == 2:
        files = [Path(a.tree).resolve().parent / f"state-{i}.pt" for i in range(2)]
        for w, f in zip(workers, files):
            w.ask("save", f)
        if not same(*files):
            raise SystemExit(f"{kind}, {runs} rows: the two checkouts' learners differ after the same steps")
    for w in workers:
        w.close()
    return [statistics.median(t) for t in times]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--against", type=Path, help="another checkout to compare with (e.g. a worktree of main)")
    p.add_argument("--runs", type=int, nargs="+", default=[10, 20])
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--repeat", type=int, default=7)
    p.add_argument("--warmup", type=int, default=300)
    p.add_argument("--prelearned", help="a prelearn file: also skill chaining after its pre-learning")
    p.add_argument("--tree", default="outputs/bench_step/skill_tree.pt", help="the CST tree (built if missing)")
    p.add_argument("--agents", nargs="+", help="only these agents (flat, cst, skill chaining, ...)")
    p.add_argument("--no-write", action="store_true")
    a = p.parse_args()
    sys.path.insert(0, str(ROOT))
    tree = Path(a.tree)
    if not tree.exists():
        from cst_torchrl.experiments.compose import load_config
        from cst_torchrl.experiments.pinball import build_tree, demonstrations

        cfg = load_config("pinball", [])
        tree.parent.mkdir(parents=True, exist_ok=True)
        build_tree(cfg, demonstrations(cfg).trajectories).save(tree)
    roots = [ROOT] + ([a.against.resolve()] if a.against else [])
    kinds = [("flat", ""), ("cst", str(tree.resolve())), ("skill chaining", "")]
    if a.prelearned:
        kinds.append(("skill chaining, pre-learned", str(Path(a.prelearned).resolve())))
    kinds = [k for k in kinds if not a.agents or k[0] in a.agents]
    head = "| agent | rows | this checkout (ms/step) |" + (" against (ms/step) | ratio |" if a.against else "")
    lines = [head, "|---|---:|---:|" + ("---:|---:|" if a.against else "")]
    for kind, source in kinds:
        for runs in a.runs if kind != "skill chaining, pre-learned" else [prelearned_runs(source)]:
            t = measure(roots, kind, runs, source, a)
            row = f"| {kind} | {runs} | {t[0]:.3f} |" + (f" {t[1]:.3f} | {t[0] / t[1]:.2f} |" if a.against else "")
            print(row, flush=True)
            lines.append(row)
    info = (f"`OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_step.py"
            f"{' --against ' + str(a.against) if a.against else ''} --runs {' '.join(map(str, a.runs))}"
            f" --steps {a.steps} --repeat {a.repeat}{' --prelearned ' + a.prelearned if a.prelearned else ''}`, "
            f"{time.strftime('%Y-%m-%d')}; `{platform.system()} {platform.release()} {platform.machine()}`, "
            f"nproc {os.cpu_count()}, one thread. Median process CPU time per step over {a.repeat} alternating "
            f"blocks of {a.steps} steps (after {a.warmup}), PinBall `pinball_hard_multi`, library defaults"
            + (f"; the learners of both checkouts end equal (checked)." if a.against else "."))
    text = "\n".join([SECTION, "", info, "", *lines])
    print(text)
    if not a.no_write:
        from results import write_section

        write_section(SECTION, text)


if __name__ == "__main__":
    main()
