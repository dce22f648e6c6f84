"""The paper's PinBall pipeline end to end (``make demo``, ``cst-torchrl pinball``).

demonstrations (automatic planner, or a recorded set) -> segmentation (the second demonstration
of each pair biased toward the first's changepoints) -> skill tree -> Figure 3 -> CST agents and
flat Sarsa agents trained from it -> learning curves (Figure 4 without its skill-chaining curves;
``figure4=true``: the whole Figure 4, :mod:`cst_torchrl.experiments.figure4`, which imports this
module and not the other way round).
Segmentation, merging and learning are ``cst-torchrl train``'s (:mod:`cst_torchrl.experiments.train`)
with PinBall's preset (:func:`preset`).

With :mod:`cst_torchrl.experiments.ubot`, the part of ``cst_torchrl`` that imports a domain
(``envs.pinball``, inside functions).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import torch

from cst_torchrl.experiments.config import EnvConfig, PinballConfig, TrainCommandConfig
from cst_torchrl.experiments.train import learn
from cst_torchrl.skills.tree import SkillTree

__all__ = ["run", "demonstrations", "build_tree", "figure3", "preset"]


def demonstrations(cfg: PinballConfig):
    """The configured demonstration set: ``demos.path`` (a saved set) or the automatic demonstrator."""
    from envs.pinball import demonstrate
    from envs.pinball.io import DemonstrationSet

    if cfg.demos.path:
        ds = DemonstrationSet.load(cfg.demos.path)
        if ds.layout != cfg.layout:
            raise ValueError(f"{cfg.demos.path}: demonstrations of {ds.layout!r}, the config's layout is {cfg.layout!r}")
        return ds
    return demonstrate(cfg.layout, n_per_start=cfg.demos.per_start, seed=cfg.seed, dtype=torch.float64)


def build_tree(cfg: PinballConfig, trajectories) -> SkillTree:
    """The demonstrations' skill tree (``cst-torchrl train``'s :func:`build_tree`, PinBall's preset)."""
    from cst_torchrl.experiments.train import build_tree as train_tree

    trajs = [{"observation": td["observation"].double(), "action": td["action"].reshape(-1).long(),
              "reward": td["next", "reward"].reshape(-1).double()} for td in trajectories]
    return train_tree(cfg.segment, trajs, cfg.seed)


def figure3(layout: str, tree: SkillTree, path: Path, pair=(0, 1)) -> None:
    """The paper's Figure 3: (a) the layout, (b, c) two segmented demonstrations, (d) the merged
    assignment (both demonstrations coloured by skill-tree node)."""
    from matplotlib.figure import Figure

    from envs.pinball.render import render_frame

    a, b = pair
    panels = [("(a) " + layout, render_frame(layout, size=360))]
    for k, tag in ((a, "(b)"), (b, "(c)")):
        o = tree.observations[k]
        panels.append((f"{tag} demonstration {k}: {len(tree.chains[k])} segments",
                       render_frame(layout, state=o[0], trajectory=o, segments=tree.chains[k].segment_ids(), size=360)))
    merged = render_frame(layout, trajectory=tree.observations[a], segments=tree.node_labels(a), size=360).copy()
    second = render_frame(layout, trajectory=tree.observations[b], segments=tree.node_labels(b), size=360)
    background = render_frame(layout, size=360)
    drawn = (second != background).any(-1)
    merged[drawn] = second[drawn]
    panels.append((f"(d) merged: {len(tree)} skills", merged))
    fig = Figure(figsize=(14, 3.9))
    axes = fig.subplots(1, 4)
    for ax, (title, img) in zip(axes, panels):
        ax.imshow(img)
        ax.set_title(title, fontsize=9)
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def preset(cfg: PinballConfig) -> TrainCommandConfig:
    """The ``cst-torchrl train`` settings of the PinBall pipeline's learning stage: the batched
    ``PinBallEnv`` of the layout (float64 observations), ``cfg.segment`` (its preset), ``cfg.train``,
    the engine."""
    env = EnvConfig(factory="envs.pinball:PinBallEnv", kwargs={"layout": cfg.layout, "dtype": "float64"}, batched=True)
    return TrainCommandConfig(env=env, seed=cfg.seed, out=cfg.out, segment=cfg.segment, train=cfg.train,
                              engine=cfg.engine, workers=cfg.workers, ray_address=cfg.ray_address)


def run(cfg: PinballConfig) -> dict:
    """The whole pipeline; returns a summary (also ``summary.json`` under ``cfg.out``). The
    Figure-4 experiment (``cfg.figure4``) is :func:`cst_torchrl.experiments.figure4.run`, which
    builds on this module (``cst-torchrl pinball figure4=true`` calls it)."""
    if cfg.figure4:
        raise ValueError("figure4=true: that is cst_torchrl.experiments.figure4.run(cfg)")
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    ds = demonstrations(cfg)
    print(f"[1/4] {len(ds)} demonstrations of {cfg.layout} ({ds.source}) in {time.perf_counter() - t0:.0f} s: "
          f"lengths {[len(td) for td in ds.trajectories]}")
    ds.save(out / "demonstrations")
    tree = build_tree(cfg, ds.trajectories)
    tree.save(out / "skill_tree.pt")
    print(f"[2/4] skill tree: {len(tree)} skills, {len(tree.roots)} root(s)\n{tree.describe()}")
    figure3(cfg.layout, tree, out / "figure3.png")
    print(f"[3/4] wrote {out / 'figure3.png'}")
    summary = {"demonstrations": [len(td) for td in ds.trajectories], "skills": len(tree),
               "roots": len(tree.roots), "assignment": tree.assignment}
    if cfg.train.episodes > 0:
        t = cfg.train
        print(f"[4/4] training {'CST and flat' if t.flat_baseline else 'CST'} agents: {t.runs} runs x {t.episodes} "
              f"episodes (cap {t.max_actions} actions)")
        summary["learning"] = learn(preset(cfg), out, f"PinBall ({cfg.layout}): CST vs flat Sarsa")
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    print(f"done in {time.perf_counter() - t0:.0f} s; outputs in {out}")
    return summary
