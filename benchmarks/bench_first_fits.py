"""How much of its demonstrations CST's first-fit initiation sets hold, per pseudo-negative ratio.

For each tree and each ``--ratios`` value of ``OptionConfig.initiation.negative_ratio``, the CST
agent of ``--runs`` runs is built (its first fits only, no learning; pseudo-negatives from a
generator seeded 0) and two shares are printed: of the (run, demonstration) pairs whose start
state, where every episode begins, lies inside some option's initiation set, and of all
demonstrated states inside some set. Replaces its section of ``benchmarks/RESULTS.md``.

    .venv/bin/python benchmarks/bench_first_fits.py outputs/figure4_full/pair*/skill_tree.pt
"""

from __future__ import annotations

import argparse
import platform
from datetime import date

import torch

from results import write_section


def shares(tree, ratio: float, runs: int) -> tuple[float, float]:
    """(start states inside, demonstrated states inside) over ``runs`` runs of ``tree``'s agent."""
    from cst_torchrl.agents import CSTAgent, CSTConfig
    from cst_torchrl.skills.option import InitiationConfig, OptionConfig

    cfg = CSTConfig(options=OptionConfig(initiation=InitiationConfig(negative_ratio=ratio)))
    opts = CSTAgent(tree, cfg).build(runs, 5, torch.Generator().manual_seed(0)).options
    starts, states = [], []
    for obs in tree.observations:
        x = torch.as_tensor(obs, dtype=torch.float64)
        inside = torch.stack([opts.contains(x, torch.full((x.shape[0],), r)).any(1) for r in range(runs)])  # [R, T]
        starts.append(inside[:, 0].double().mean())
        states.append(inside.double().mean())
    return float(torch.stack(starts).mean()), float(torch.stack(states).mean())


def main() -> None:
    from cst_torchrl.skills.tree import SkillTree

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("trees", nargs="+", help="skill_tree.pt files")
    p.add_argument("--ratios", default="1,0.5,0.25,0.1")
    p.add_argument("--runs", type=int, default=8)
    a = p.parse_args()
    torch.set_num_threads(1)
    trees = [SkillTree.load(t) for t in a.trees]
    lines = ["| pseudo-negatives per positive | start states inside a set | demonstrated states inside a set |",
             "|---:|---:|---:|"]
    for ratio in (float(r) for r in a.ratios.split(",")):
        s = [shares(t, ratio, a.runs) for t in trees]
        lines.append(f"| {ratio:g} | {sum(v[0] for v in s) / len(s):.2f} | {sum(v[1] for v in s) / len(s):.3f} |")
    title = (f"## CST's first fits: how much of the demonstrations they hold ({date.today()} · "
             f"{platform.node() or 'vm'} · torch {torch.__version__})")
    text = "\n".join([title, "", f"`.venv/bin/python benchmarks/bench_first_fits.py {' '.join(a.trees)}"
                      + (f" --ratios {a.ratios}" if a.ratios != "1,0.5,0.25,0.1" else "")
                      + (f" --runs {a.runs}" if a.runs != 8 else "") + f"`: {len(trees)} trees, {a.runs} runs each "
                      "(means over trees of the shares over runs and demonstrations).", "", *lines])
    print(text)
    write_section(title, text)


if __name__ == "__main__":
    main()
