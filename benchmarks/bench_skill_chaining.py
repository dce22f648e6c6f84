"""Skill chaining (Konidaris & Barto 2009) against flat Sarsa on a PinBall layout.

Both agents train ``--runs`` runs for ``--episodes`` episodes (cap ``--cap`` actions), from the same
env seed and agent seed, one process each, one thread each; the library defaults
(:class:`~cst_torchrl.agents.SkillChainingConfig`, :class:`~cst_torchrl.agents.FlatConfig`).

    .venv/bin/python benchmarks/bench_skill_chaining.py --layout pinball_hard_multi --runs 4 --episodes 50 --seed 1 \
        --workers 1

Writes under ``--out``: each agent's per-episode CSV, the trained skill-chaining agent
(``skill_chaining_agent.pt``) and ``initiation_sets.png`` (the mature options' initiation sets of
each run over the layout at zero velocity, with the states where they were created); replaces its
section of ``benchmarks/RESULTS.md``: mean return per 10-episode window with the interquartile
range over runs, goal rates, and the options created (target, creation state).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import platform
import time
from datetime import date
from pathlib import Path

import numpy as np
import torch

from results import write_section

FULL = dict(name="full", columns=(0, 1, 2, 3), low=(0.0, 0.0, -1.0, -1.0), high=(1.0, 1.0, 1.0, 1.0))


def run_agent(kind: str, layout: str, runs: int, episodes: int, cap: int, seed: int, out: str) -> dict:
    torch.set_num_threads(1)
    from cst_torchrl.agents import FlatAgent, SkillChainingAgent, SkillChainingConfig, save_agent, train
    from cst_torchrl.basis import Abstraction
    from envs.pinball import GOAL_REWARD, PinBallEnv

    ab = Abstraction(**FULL)
    sc = SkillChainingConfig(termination_reward=GOAL_REWARD)  # PinBall's goal reward, as configs/pinball.yaml sets it
    agent = SkillChainingAgent(ab, sc) if kind == "skill_chaining" else FlatAgent(ab)
    env = PinBallEnv(layout, batch_size=(runs,), seed=seed, dtype=torch.float64)
    t0 = time.perf_counter()
    res = train(agent, env, episodes, runs, seed, max_episode_steps=cap, progress=False,
                log_path=Path(out) / f"{kind}.csv")
    rec = {"kind": kind, "seconds": time.perf_counter() - t0, "returns": res.log.returns.numpy(),
           "reached": res.log.reached.numpy(), "steps": res.log.steps.numpy()}
    if kind == "skill_chaining":
        save_agent(Path(out) / "skill_chaining_agent.pt", agent, res.manager)
        o = res.manager.options
        rec["options"] = [[(int(o.run_parent[r, k]), bool(o.gestating[r, k]), o.trigger[r, k, :2].tolist())
                           for k in range(int(o.active[r].sum()))] for r in range(runs)]
        rec["option_successes"] = res.log.option_successes.sum(1).numpy()
    return rec


def figure(out: Path, layout: str) -> None:
    """The mature options' initiation sets of every run at zero velocity over the layout."""
    from matplotlib.figure import Figure

    from cst_torchrl.agents import load_agent
    from envs.pinball.render import render_frame

    _, man = load_agent(out / "skill_chaining_agent.pt")
    o = man.options
    R = o.num_runs
    n = 120
    g = (torch.arange(n) + 0.5) / n
    xy = torch.cartesian_prod(g, g)
    x = torch.cat([xy, torch.zeros(n * n, 2)], 1)
    img = render_frame(layout, size=n * 3)
    fig = Figure(figsize=(3.2 * R, 3.4))
    for r, ax in enumerate(fig.subplots(1, R, squeeze=False)[0]):
        ax.imshow(img, extent=(0, 1, 1, 0))  # y grows downward, as in the layout
        inside = o.contains(x, torch.full((n * n,), r))
        for k in range(int(o.active[r].sum())):
            if bool(o.mature[r, k]):
                m = inside[:, k].reshape(n, n).T.float().numpy()
                ax.contour(g.numpy(), g.numpy(), m, levels=[0.5], colors=[f"C{k % 10}"])
            s = o.trigger[r, k]
            ax.plot(float(s[0]), float(s[1]), "o" if bool(o.mature[r, k]) else "x", color=f"C{k % 10}")
            ax.annotate(f"{k}->{int(o.run_parent[r, k])}", (float(s[0]), float(s[1])), fontsize=7)
        ax.set_title(f"run {r}: {int(o.active[r].sum())} options", fontsize=9)
        ax.set_xlim(0, 1)
        ax.set_ylim(1, 0)
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(out / "initiation_sets.png", dpi=110)


def windows(returns: np.ndarray, width: int = 10) -> list[str]:
    """``mean [q1, q3]`` over runs of each run's mean return over ``width``-episode windows."""
    cells = []
    for a in range(0, returns.shape[1], width):
        per_run = np.nanmean(returns[:, a:a + width], 1)
        q1, q3 = np.percentile(per_run, [25, 75])
        cells.append(f"{per_run.mean():,.0f} [{q1:,.0f}, {q3:,.0f}]")
    return cells


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--layout", default="pinball_simple_single")
    p.add_argument("--runs", type=int, default=4)
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--cap", type=int, default=10000)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--out", default="outputs/bench_skill_chaining")
    p.add_argument("--workers", type=int, default=2, help="processes (1: the agents one after the other)")
    a = p.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with mp.get_context("spawn").Pool(a.workers) as pool:
        recs = pool.starmap(run_agent, [(k, a.layout, a.runs, a.episodes, a.cap, a.seed, str(out))
                                        for k in ("skill_chaining", "flat")])
    figure(out, a.layout)
    W = 10
    head = " | ".join(f"ep {s + 1}-{min(s + W, a.episodes)}" for s in range(0, a.episodes, W))
    lines = [f"## Skill chaining against flat Sarsa ({date.today()} · {platform.node() or 'vm'} · {platform.machine()}, "
             f"nproc {mp.cpu_count()} · torch {torch.__version__} · 1 thread a process)", "",
             f"`.venv/bin/python benchmarks/bench_skill_chaining.py --layout {a.layout} --runs {a.runs} "
             f"--episodes {a.episodes} --cap {a.cap} --seed {a.seed} --workers {a.workers}` "
             f"({time.perf_counter() - t0:.0f} s; the two agents in {a.workers} process(es)). Mean return per "
             f"{W}-episode window over the {a.runs} runs, "
             "[interquartile range of the runs' window means]; defaults of `SkillChainingConfig` and `FlatConfig`.", "",
             f"| agent | {head} | goal rate | goal rate, last {W} | time |", "|---" * (4 + len(range(0, a.episodes, W))) + "|"]
    for r in recs:
        lines.append(f"| {r['kind']} | " + " | ".join(windows(r["returns"], W)) + f" | {r['reached'].mean():.2f} | "
                     f"{r['reached'][:, -W:].mean():.2f} | {r['seconds']:.0f} s |")
    sc = recs[0]
    lines += ["", "Options created by skill chaining, per run, in creation order: `k -> target` (-1: the goal), "
              "the (x, y) it was created from, `g` while still in gestation; successful executions per option:", ""]
    for r, opts in enumerate(sc["options"]):
        desc = ", ".join(f"{k} -> {p} ({s[0]:.2f}, {s[1]:.2f}){' g' if g else ''}" for k, (p, g, s) in enumerate(opts))
        succ = sc["option_successes"][r][:len(opts)].tolist()
        lines.append(f"- run {r}: {len(opts)} options: {desc or 'none'}; successes {succ}")
    lines += ["", f"Initiation sets over the layout: `{out / 'initiation_sets.png'}`."]
    text = "\n".join(lines)
    print(text)
    write_section(lines[0], text)


if __name__ == "__main__":
    main()
