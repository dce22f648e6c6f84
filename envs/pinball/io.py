"""Demonstration sets on disk.

Directory layout of ``DemonstrationSet.save(path)``::

    path/meta.json          {"layout", "source", "seed", "count"}
    path/traj_000/ ...      one TensorDict memmap per trajectory (``td.memmap``)

``.npz`` export (``to_npz``): for a set, one file with the trajectories concatenated,
``observation`` ``[N, 4]``, ``action`` ``[N]``, ``reward`` ``[N]`` (the reward of that action,
i.e. ``("next", "reward")``), and ``episode_start`` ``[count + 1]``: trajectory ``k`` is rows
``episode_start[k]:episode_start[k + 1]``. ``trajectory_to_npz`` writes one trajectory the same way.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict


@dataclass
class DemonstrationSet:
    """Trajectories (TensorDicts ``[T]`` in TorchRL rollout form) and where they came from."""

    layout: str
    source: str
    seed: int | None
    trajectories: list[TensorDict] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.trajectories)

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        for k, td in enumerate(self.trajectories):
            td.memmap(path / f"traj_{k:03d}")
        meta = dict(layout=self.layout, source=self.source, seed=self.seed, count=len(self))
        (path / "meta.json").write_text(json.dumps(meta, indent=1))
        return path

    @classmethod
    def load(cls, path: str | Path) -> "DemonstrationSet":
        path = Path(path)
        meta = json.loads((path / "meta.json").read_text())
        trajs = [TensorDict.load_memmap(path / f"traj_{k:03d}").clone() for k in range(meta["count"])]
        return cls(layout=meta["layout"], source=meta["source"], seed=meta["seed"], trajectories=trajs)

    def to_npz(self, path: str | Path) -> Path:
        arrays = [_arrays(td) for td in self.trajectories]
        lengths = [len(a["action"]) for a in arrays]
        np.savez(
            path,
            **{k: np.concatenate([a[k] for a in arrays]) for k in ("observation", "action", "reward")},
            episode_start=np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
        )
        return Path(path)


def as_trajectory(steps: list[TensorDict]) -> TensorDict:
    """Stack the outputs of ``env.step`` into a trajectory ``[T]``, adding a root ``"reward"``
    (a copy of ``("next", "reward")``)."""
    traj = torch.stack(steps)
    traj.set("reward", traj.get(("next", "reward")).clone())
    return traj


def _arrays(td: TensorDict) -> dict[str, np.ndarray]:
    return dict(
        observation=td["observation"].numpy(),
        action=td["action"].numpy().astype(np.int64),
        reward=td["next", "reward"].reshape(-1).numpy(),
    )


def trajectory_to_npz(td: TensorDict, path: str | Path) -> Path:
    """One trajectory ``[T]`` to ``.npz``: ``observation`` ``[T, 4]``, ``action`` ``[T]``, ``reward`` ``[T]``."""
    np.savez(path, **_arrays(td))
    return Path(path)
