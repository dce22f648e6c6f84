"""The paper's section 4.2 merge experiment: 5 pairs of PinBall demonstrations (one per start of
`pinball_hard_multi`), each pair segmented and merged into a skill tree, with and without the
alignment bias (isotropic Gaussians of variance 0.5^2 at the first demonstration's changepoints).

A pair "merges into a tree" when its two chains share their final skill (one root): the chains
then join from the goal backwards and branch where they part. The paper: 5 of 5 with the bias,
3 of 5 without.

    .venv/bin/python examples/pinball_merge_pairs.py [--pairs 5] [--seed 0] [--out outputs/merge]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from cst_torchrl.changepoint import ChangepointDetector, segment_aligned
from cst_torchrl.presets import load_preset
from cst_torchrl.skills.tree import SkillTree

BIAS_VARIANCE = 0.5**2


def merge_pair(det: ChangepointDetector, obs: list, rew: list, aligned: bool, seed: int) -> tuple[SkillTree, list]:
    gen = torch.Generator().manual_seed(seed)
    if aligned:
        chains = segment_aligned(det, obs, rew, variance=BIAS_VARIANCE, generator=gen)
    else:
        chains = [det.segment(o, r, generator=gen) for o, r in zip(obs, rew)]
    return SkillTree.from_chains(chains, obs, det.models, rewards=rew, merge_order=3, prior=det.prior), chains


def main() -> None:
    from envs.pinball import demonstrate

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="outputs/merge")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    det = load_preset("pinball").detector()  # the PinBall preset (the trees merge with the learner's order 3)
    rows, merged = [], {True: 0, False: 0}
    for p in range(args.pairs):
        t0 = time.perf_counter()
        demos = demonstrate("pinball_hard_multi", n_per_start=1, seed=args.seed + p, dtype=torch.float64)
        obs = [td["observation"] for td in demos.trajectories]
        rew = [td["next", "reward"].squeeze(-1) for td in demos.trajectories]
        row = {"pair": p, "lengths": [len(o) for o in obs]}
        for aligned in (False, True):
            tree, chains = merge_pair(det, obs, rew, aligned, args.seed + p)
            ok = len(tree.roots) == 1
            merged[aligned] += ok
            key = "aligned" if aligned else "plain"
            row[key] = {"merged": ok, "skills": len(tree), "assignment": tree.assignment,
                        "chains": [[(s.start, s.end) for s in c] for c in chains]}
        rows.append(row)
        print(f"pair {p} ({time.perf_counter() - t0:.0f} s): lengths {row['lengths']}; "
              f"without bias: {row['plain']['chains']} -> {'merged' if row['plain']['merged'] else 'separate'}; "
              f"with bias: {row['aligned']['chains']} -> {'merged' if row['aligned']['merged'] else 'separate'}")
    print(f"pairs merged into trees: {merged[True]} of {args.pairs} with the alignment bias, "
          f"{merged[False]} of {args.pairs} without (paper: 5 of 5, 3 of 5)")
    (out / "merge_pairs.json").write_text(json.dumps({"pairs": rows, "merged_with_bias": merged[True],
                                                      "merged_without_bias": merged[False]}, indent=1))


if __name__ == "__main__":
    main()
