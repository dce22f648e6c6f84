"""Figures: a segmented target over time, and learning curves. Matplotlib with the Agg backend."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import matplotlib
import numpy as np
import torch
from matplotlib.figure import Figure

from cst_torchrl.skills.chain import SkillChain

__all__ = ["model_colors", "plot_segmentation", "plot_learning_curves"]


def model_colors(names: Sequence[str]) -> dict[str, tuple]:
    """A stable colour per model name (tab10, in first-seen order)."""
    cmap = matplotlib.colormaps["tab10"]
    out: dict[str, tuple] = {}
    for n in names:
        out.setdefault(n, cmap(len(out) % 10))
    return out


def plot_segmentation(target: torch.Tensor, chain: SkillChain, *, ax=None, title: str | None = None,
                      ylabel: str = "target", path: str | Path | None = None):
    """The target ``[T]`` over time, each segment coloured by its model, changepoints dashed.

    Returns the axes; with ``path`` the figure is also saved (PNG, 120 dpi).
    """
    y = torch.as_tensor(target).detach().cpu().double().numpy()
    own = ax is None
    if own and path is None:  # a figure to show: pyplot's, in the user's backend
        import matplotlib.pyplot as plt

        ax = plt.figure(figsize=(8, 3.2)).subplots()
    elif own:  # written to a file: no pyplot, no backend
        ax = Figure(figsize=(8, 3.2)).subplots()
    labels = chain.model_names
    colors = model_colors(labels)
    seen = set()
    for s, lab in zip(chain, labels):
        t = np.arange(s.start, s.end + 1)
        ax.plot(t, y[s.start : s.end + 1], color=colors[lab], lw=1.6, label=None if lab in seen else lab)
        seen.add(lab)
    for c in chain.changepoints:
        ax.axvline(c + 0.5, color="0.4", ls="--", lw=0.8)
    ax.set_xlabel("step")
    ax.set_ylabel(ylabel)
    ax.set_xlim(0, max(len(y) - 1, 1))
    ax.legend(loc="best", fontsize=8, frameon=False)
    if title:
        ax.set_title(title, fontsize=10)
    if own and path is not None:
        ax.figure.tight_layout()
        ax.figure.savefig(path, dpi=120)
    return ax


def plot_learning_curves(curves: dict[str, np.ndarray], *, path: str | Path, ylabel: str = "return",
                         xlabel: str = "episode", title: str | None = None, band: bool = True):
    """Mean and (``band``) interquartile band of each ``[runs, episodes]`` array, one line per name;
    the legend sits to the right of the axes, off the curves."""
    fig = Figure(figsize=(7.5, 3.6))
    ax = fig.subplots()
    for name, c in curves.items():
        c = np.asarray(c, dtype=float)
        x = np.arange(1, c.shape[1] + 1)
        ax.plot(x, c.mean(0), lw=1.8, label=f"{name} ({c.shape[0]} runs)")
        if band:
            ax.fill_between(x, np.percentile(c, 25, 0), np.percentile(c, 75, 0), alpha=0.25)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title, fontsize=10)
    ax.legend(frameon=False, fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=120, bbox_inches="tight")
