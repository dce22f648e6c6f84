"""PinBall skill trees over demonstration seeds: how the overlap test shapes them.

For each seed, the planner's pair of demonstrations of pinball_hard_multi (one per start; the pair
a Figure-4 run with that ``seed`` learns from) is segmented with the PinBall preset, with and
without the alignment bias (0.5^2, the paper's), and merged with the learner's order-3 basis under
two overlap tests: the touching test (``overlap_share=0``: some pair of states within 0.05) and
the library's (``SkillTree`` default: a share of each segment's states within 0.05 of the other's).
Per seed and test: skills, whether the pair merged into one tree (one root), and where the chains
part (the last shared skill's depth and each demonstration's first step outside the shared part).
Seeds 0-4 are the paper's merge experiment (5 pairs). Also: whether the data-set prior
(``EvidencePrior.from_rewards`` of the pair, the library's default without a preset) segments the
pair exactly as the preset's prior does.

Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_pinball_trees.py [--seeds 0-19]
[--no-write]``; it prints a table, replaces the "## PinBall trees over demonstration seeds"
section of benchmarks/RESULTS.md and writes ``benchmarks/pinball_trees.png`` (one merged panel
per seed, coloured by skill, under the library's test with the bias).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import os
import platform
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cst_torchrl.changepoint import segment_aligned  # noqa: E402
from cst_torchrl.presets import load_preset  # noqa: E402
from cst_torchrl.skills.tree import SkillTree  # noqa: E402
from results import write_section  # noqa: E402

SECTION = "## PinBall trees over demonstration seeds"
LAYOUT = "pinball_hard_multi"
BIAS_VARIANCE = 0.5**2
TESTS = {"touching": 0.0, "library": SkillTree.__dataclass_fields__["overlap_share"].default}


def seeds(text: str) -> list[int]:
    a, _, b = text.partition("-")
    return list(range(int(a), int(b or a) + 1))


def parting(tree: SkillTree) -> tuple[int, list[int]]:
    """Shared skills from the goal back, and each demonstration's first step before them."""
    a, b = tree.assignment
    shared = 0
    while shared < min(len(a), len(b)) and a[-1 - shared] == b[-1 - shared]:
        shared += 1
    first = [tree.chains[k][len(ids) - shared].start if shared else tree.chains[k].length
             for k, ids in enumerate((a, b))]
    return shared, first


def main(argv=None) -> None:
    from envs.pinball import demonstrate

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-19")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    det = load_preset("pinball").detector()
    rows, panels = [], []
    t0 = time.perf_counter()
    for seed in seeds(args.seeds):
        demos = demonstrate(LAYOUT, n_per_start=1, seed=seed, dtype=torch.float64)
        obs = [td["observation"] for td in demos.trajectories]
        rew = [td["next", "reward"].reshape(-1) for td in demos.trajectories]
        row = {"seed": seed, "lengths": [len(o) for o in obs]}
        data_det = dataclasses.replace(det, prior=dataclasses.replace(det, prior=None).prior_for(obs, rew))
        data_chains = segment_aligned(data_det, obs, rew, variance=BIAS_VARIANCE, generator=torch.Generator().manual_seed(seed))
        for aligned in (True, False):
            gen = torch.Generator().manual_seed(seed)
            chains = (segment_aligned(det, obs, rew, variance=BIAS_VARIANCE, generator=gen) if aligned
                      else [det.segment(o, r, generator=gen) for o, r in zip(obs, rew)])
            if aligned:
                row["data_prior_same"] = ([[(s.start, s.end, s.model) for s in c] for c in data_chains]
                                          == [[(s.start, s.end, s.model) for s in c] for c in chains])
            for test, share in TESTS.items():
                tree = SkillTree.from_chains(chains, obs, det.models, rewards=rew, merge_order=3, prior=det.prior,
                                             overlap_share=share)
                row[test, aligned] = dict(skills=len(tree), merged=len(tree.roots) == 1, parting=parting(tree),
                                          segments=[len(c) for c in chains])
                if aligned and test == "library":
                    panels.append((seed, tree))
        rows.append(row)
        r = row["library", True]
        print(f"seed {seed}: segments {r['segments']}; skills touching/library {row['touching', True]['skills']}/"
              f"{r['skills']}; shared {row['touching', True]['parting'][0]}/{r['parting'][0]}", flush=True)
    elapsed = time.perf_counter() - t0
    u = platform.uname()

    def count(test, aligned, ids):
        return sum(rows[i][test, aligned]["merged"] for i in ids)

    paper = [i for i, r in enumerate(rows) if r["seed"] < 5]
    lines = [SECTION, "",
             f"`OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_pinball_trees.py --seeds {args.seeds}`, "
             f"{datetime.date.today().isoformat()}; `{u.system} {u.release} {u.machine}`, nproc {os.cpu_count()}, "
             f"torch {torch.__version__}; {elapsed:.0f} s. The planner's pair of {LAYOUT} per seed, the PinBall "
             "preset's segmentation (with the alignment bias 0.5^2 unless said), order-3 merging. *touching*: "
             "`overlap_share=0` (some pair of states within 0.05, the test before); *library*: the default "
             f"`overlap_share={TESTS['library']}`. *shared*: skills the two chains share from the goal back; "
             "*parts at*: each demonstration's first step before the shared skills.", "",
             "| seed | lengths | segments | skills (touching / library) | shared (touching / library) | "
             "parts at, library | merged without the bias (touching / library) |",
             "|---:|---|---|---:|---:|---|---|"]
    for r in rows:
        t, lib = r["touching", True], r["library", True]
        yn = lambda x: "yes" if x else "no"  # noqa: E731
        lines.append(f"| {r['seed']} | {r['lengths']} | {lib['segments']} | {t['skills']} / {lib['skills']} | "
                     f"{t['parting'][0]} / {lib['parting'][0]} | {lib['parting'][1]} | "
                     f"{yn(r['touching', False]['merged'])} / {yn(r['library', False]['merged'])} |")
    allr = range(len(rows))
    skills = sorted(r["library", True]["skills"] for r in rows)
    changed = [r["seed"] for r in rows if r["touching", True]["skills"] != r["library", True]["skills"]]
    lines += ["",
              f"- Pairs merged into one tree with the bias: touching {count('touching', True, allr)} / {len(rows)}, "
              f"library {count('library', True, allr)} / {len(rows)}; without it: touching "
              f"{count('touching', False, allr)}, library {count('library', False, allr)}.",
              f"- The paper's 5 pairs (seeds 0-4): with the bias {count('library', True, paper)} of {len(paper)}, "
              f"without {count('library', False, paper)} of {len(paper)} (library test; touching: "
              f"{count('touching', True, paper)} and {count('touching', False, paper)}; paper: 5 and 3).",
              f"- Skills per tree, library test: median {skills[len(skills) // 2]}, range {skills[0]}-{skills[-1]}; "
              f"the trees that differ from the touching test's: seeds {changed or 'none'}.",
              f"- The data-set prior (`EvidencePrior.fit`, here {data_det.prior}) segments "
              f"{sum(r['data_prior_same'] for r in rows)} of {len(rows)} pairs exactly as the preset's "
              f"{det.prior} does (with the bias).", ""]
    text = "\n".join(lines)
    print(text)
    if args.no_write:
        return
    from matplotlib.figure import Figure

    from envs.pinball.render import render_frame

    cols = 5
    fig = Figure(figsize=(2.6 * cols, 2.7 * ((len(panels) + cols - 1) // cols)))
    axes = fig.subplots((len(panels) + cols - 1) // cols, cols, squeeze=False).ravel()
    background = render_frame(LAYOUT, size=240)
    for ax, (seed, tree) in zip(axes, panels):
        img = render_frame(LAYOUT, trajectory=tree.observations[0], segments=tree.node_labels(0), size=240).copy()
        second = render_frame(LAYOUT, trajectory=tree.observations[1], segments=tree.node_labels(1), size=240)
        drawn = (second != background).any(-1)
        img[drawn] = second[drawn]
        ax.imshow(img)
        ax.set_title(f"seed {seed}: {len(tree)} skills", fontsize=8)
    for ax in axes:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(Path(__file__).with_name("pinball_trees.png"), dpi=100)
    write_section(SECTION, text)


if __name__ == "__main__":
    main()
