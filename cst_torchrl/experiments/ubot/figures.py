"""The uBot figures: Figure 6 (the merged chain's skills and the demonstrations each needed), the
demonstrations coloured by skill, and the replayed paths. PNG, drawn without pyplot."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from matplotlib.figure import Figure
from tensordict import TensorDict

from cst_torchrl.skills.chain import SkillChain
from envs.ubot.render import render, save_png

__all__ = ["figure6", "demo_grid", "replay_figure"]


def figure6(rows: list[dict], path: Path) -> None:
    """The paper's Figure 6 as a table: ``rows`` of {skill, abstraction, description, demos_needed, paper}."""
    fig = Figure(figsize=(7.6, 0.3 * len(rows) + 0.6), dpi=120)
    ax = fig.subplots()
    ax.axis("off")
    cells = [[r["skill"], r["abstraction"], r["description"],
              "> max" if r["demos_needed"] is None else str(r["demos_needed"]), str(r["paper"])] for r in rows]
    table = ax.table(cellText=cells, colLabels=["#", "Abstraction", "Description", "Trajectories required", "paper"],
                     colWidths=[0.06, 0.25, 0.27, 0.28, 0.12], loc="center", cellLoc="center")
    table.auto_set_font_size(False)
    table.set_fontsize(9)
    table.scale(1.0, 1.4)
    ax.set_title("Figure 6 (simulated uBot): skills of the merged chain", fontsize=10)
    fig.savefig(path, bbox_inches="tight")


def demo_grid(demos: list[TensorDict], chains: list[SkillChain], node_letter: dict, flagged: list[bool],
              degraded: list[bool], path: Path, cols: int = 4) -> None:
    """Every demonstration's path coloured by the chain skill its segment joined (``node_letter[(i, j)]``:
    0..5 for demonstration i's segment j; segments off the chain cycle through the colours)."""
    imgs = []
    for i, (td, c) in enumerate(zip(demos, chains)):
        labels = torch.tensor([node_letter.get((i, j), j % 6) for j in c.segment_ids().tolist()])
        tag = ("degraded" if degraded[i] else "clean") + (", FLAGGED" if flagged[i] else "")
        imgs.append(render(path=td["pose"], labels=labels, title=f"demo {i} ({tag}): {len(c)} segments", dpi=55))
    imgs += [np.full_like(imgs[0], 255)] * (-len(imgs) % cols)
    save_png(np.concatenate([np.concatenate(imgs[r : r + cols], 1) for r in range(0, len(imgs), cols)], 0), str(path))


def replay_figure(paths: torch.Tensor, labels: torch.Tensor, path: Path) -> None:
    """Replayed base paths ``[R, t, 3]`` coloured by the running skill ``[R, t]`` (-1: stopped, not drawn)."""
    on = labels >= 0
    save_png(render(path=paths[on], labels=labels[on], door_angle=math.pi / 2,
                    title=f"replay from {paths.shape[0]} perturbed starts, coloured by skill"), str(path))
