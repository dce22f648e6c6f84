"""The Figure-4 experiment (``cst-torchrl pinball figure4=true``), timed; replaces its section of RESULTS.md.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_figure4.py \
        train.runs=2 train.episodes=5 fig4.prelearn_episodes=5

The arguments are ``cst-torchrl pinball`` overrides (``figure4=true`` and ``out=outputs/bench_figure4``
are prepended; a later ``out=`` wins). The paper's scale: ``train.runs=20 train.episodes=50
fig4.prelearn_episodes=250``. The section records the command, the wall time, whether the
pre-learning cache held the pre-learned agents before the run (warm) or not (cold), each pair's
tree, and the experiment's summary table (``figure4.md``).
"""

from __future__ import annotations

import multiprocessing as mp
import platform
import sys
import time
from datetime import date
from pathlib import Path

import torch
from results import write_section


def main() -> None:
    from cst_torchrl.experiments.compose import load_config
    from cst_torchrl.experiments.figure4 import run

    overrides = ["figure4=true", "out=outputs/bench_figure4", *sys.argv[1:]]
    cfg = load_config("pinball", overrides)
    cache = Path(cfg.fig4.cache_dir)
    before = len(list(cache.glob("prelearned-*.pt"))) if cache.exists() else 0
    t0 = time.perf_counter()
    summary = run(cfg)
    seconds = time.perf_counter() - t0
    after = len(list(cache.glob("prelearned-*.pt")))
    warm = "warm" if "prelearned" in cfg.fig4.agents and before >= after else "cold"
    title = (f"## Figure 4, all agents ({date.today()} · {platform.node() or 'vm'} · {platform.machine()}, nproc "
             f"{mp.cpu_count()} · torch {torch.__version__} · 1 thread a process)")
    t = cfg.train
    paper = ("This is the paper's scale." if (t.runs, t.episodes, cfg.fig4.prelearn_episodes) == (20, 50, 250) else
             "The paper's scale: `bench_figure4.py train.runs=20 train.episodes=50 fig4.prelearn_episodes=250` "
             "(not run here).")
    lines = [title, "", f"`OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_figure4.py {' '.join(sys.argv[1:])}` "
             f"({seconds:.0f} s wall, engine {cfg.engine.value} with {cfg.workers} workers, pre-learning cache "
             f"{warm}): {t.runs} runs per agent x {t.episodes} episodes, cap {t.max_actions} actions, "
             f"{cfg.fig4.prelearn_episodes} pre-learning episodes per run, CST's runs over pairs "
             f"{', '.join(f'{p} ({n} skills)' for p, n in summary['pairs'].items())} (pair p: demonstration seed "
             f"{cfg.seed} + p). Mean return per 5-episode window over the runs [interquartile range of the runs' "
             "window means]; `time`: the agent's shards' seconds, summed.", "",
             (Path(cfg.out) / "figure4.md").read_text().rstrip(), "",
             f"Figures: `{cfg.out}/figure4.png`, `goal_rate.png`, `cst_pairs.png`. " + paper, ""]
    text = "\n".join(lines)
    print(text)
    write_section(title, text)


if __name__ == "__main__":
    main()
