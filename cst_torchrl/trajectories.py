"""Trajectories from disk for segmentation and ``cst-torchrl train``: :func:`load_trajectories`
(files) and :func:`load_minari` (a Minari dataset).

A trajectory file is

* an ``.npz`` file with ``observation [T, d]`` and ``reward [T]`` (or ``target [T]`` for direct
  regression), optionally ``motor [T]`` and ``action [T]`` (or ``[T, n]`` one-hot). Several
  trajectories back to back are marked by ``episode_start`` (offsets ``[n + 1]`` from 0 to ``T``,
  as ``envs.pinball`` exports them, start indices ``[n]``, or a bool flag ``[T]`` of first steps),
  ``is_init [T]`` (first steps) or ``done [T]`` (last steps);
* or a directory with a saved TensorDict (``td.memmap(dir)``) ``[T]`` or ``[B, T]`` with
  ``observation`` and ``reward`` or ``("next", "reward")`` (optionally ``motor``, ``action``), each
  row a trajectory (split further at ``is_init`` / ``("next", "done")``), or a folder of such
  directories (a ``DemonstrationSet.save`` folder).

A Minari dataset (the optional ``minari`` package, ``pip install 'cst-torchrl[minari]'``) is read
from ``MINARI_DATASETS_PATH`` (default ``~/.minari/datasets``) by its id, never downloaded.

Anything else is an :class:`InputError` of one line naming the file and the problem.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

__all__ = ["InputError", "load_trajectories", "load_minari"]


class InputError(ValueError):
    """Bad user input: reported as one line, exit status 2."""


def _as_tensor(x, name: str, source: str) -> torch.Tensor:
    try:
        return torch.as_tensor(np.asarray(x, dtype=np.float64))
    except (TypeError, ValueError):
        raise InputError(f"{source}: array '{name}' is not numeric") from None


_DATA = ("observation", "reward", "target", "motor", "action")
_BOUNDARIES = ("episode_start", "is_init", "done")


def _npz_arrays(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as f:
            return {k: f[k] for k in f.files}
    except Exception as e:  # noqa: BLE001 - any failure to read is the user's input problem
        raise InputError(f"{path}: not a readable .npz file ({type(e).__name__})") from None


def _load_memmap(path: Path):
    from tensordict import TensorDict

    try:
        return TensorDict.load_memmap(path)
    except Exception as e:  # noqa: BLE001
        raise InputError(f"{path}: not a saved TensorDict ({type(e).__name__}: {e})") from None


def _tensordict_arrays(path: Path) -> dict[str, np.ndarray]:
    """The arrays of the saved TensorDict ``[T]`` or ``[B, T]`` in ``path``, or of those in its
    subdirectories (name order; a ``DemonstrationSet.save`` folder), every row a trajectory and all
    rows back to back: ``observation [N, d]``, ``reward [N]`` (or ``("next", "reward")``),
    ``target``, ``motor``, and as boundaries ``episode_start [N]`` (the rows' first steps),
    ``is_init [N]`` and ``done [N]`` (from ``("next", "done")``)."""
    try:
        tds = [_load_memmap(path)]
    except InputError:
        subdirs = sorted(p for p in path.iterdir() if p.is_dir())
        if not subdirs:
            raise
        tds = [_load_memmap(p) for p in subdirs]
    parts = []
    for td in tds:
        if td.batch_dims not in (1, 2):
            raise InputError(f"{path}: expected TensorDicts [T] or [B, T], got batch size {tuple(td.batch_size)}")
        T = td.shape[-1]
        flat = td.reshape(-1)
        keys = set(flat.keys(True))
        a = {k: flat.get(k) for k in (*_DATA, "is_init") if k in keys}
        if "reward" not in a and ("next", "reward") in keys:
            a["reward"] = flat.get(("next", "reward"))
        if ("next", "done") in keys:
            a["done"] = flat.get(("next", "done"))
        a["episode_start"] = np.arange(flat.numel()) % max(T, 1) == 0
        parts.append({k: np.asarray(v) for k, v in a.items()})
    keys = set().union(*parts)
    partial = sorted(k for k in keys if any(k not in a for a in parts))
    if partial:
        raise InputError(f"{path}: '{partial[0]}' is in some of the saved TensorDicts only")
    return {k: np.concatenate([a[k] for a in parts]) for k in keys}


def _flag(x: np.ndarray, T: int) -> np.ndarray | None:
    """``x`` as a per-step bool flag ``[T]`` if it is one (bool or 0/1 values, ``[T]`` or ``[T, 1]``)."""
    return x.reshape(T).astype(bool) if x.shape in ((T,), (T, 1)) and np.isin(x, (0, 1)).all() else None


def _summary(x: np.ndarray) -> str:
    return f"{np.array2string(x.ravel(), threshold=8)} (shape {x.shape})"


def _trajectory_starts(boundaries: dict[str, np.ndarray], T: int, source: str) -> np.ndarray:
    """The first steps of the trajectories, ``[n]`` rising from 0, from the boundary arrays given
    (a trajectory starts at each boundary any of them marks, and at step 0):

    * ``episode_start``: offsets ``[n + 1]`` from 0 to ``T``, start indices ``[n]`` from 0, or a
      per-step flag ``[T]`` (bool, or 0/1 with the first step 1) true at each first step;
    * ``is_init``: a per-step flag ``[T]`` (bool or 0/1) true at each first step (TorchRL's);
    * ``done``: a per-step flag ``[T]`` true at each last step (TorchRL's ``("next", "done")``).
    """
    starts = [np.zeros(1, dtype=np.int64)]
    for key, x in boundaries.items():
        x = np.asarray(x)
        if x.dtype.kind == "f" and np.array_equal(x, np.round(x)):
            x = x.astype(np.int64)
        as_flag = key != "episode_start" or x.dtype == bool or (x.size > 0 and x.flat[0] == 1)
        flag = _flag(x, T) if as_flag else None
        rising = x.ndim == 1 and x.dtype.kind in "iu" and x.size > 0 and x[0] == 0 and (np.diff(x) > 0).all()
        if flag is not None:
            starts.append(np.flatnonzero(flag[:-1]) + 1 if key == "done" else np.flatnonzero(flag))
        elif key == "episode_start" and rising and x[-1] <= T:  # offsets (ending at T), start indices (below T)
            starts.append(x[:-1] if x[-1] == T else x)
        elif key == "episode_start":
            raise InputError(
                f"{source}: 'episode_start' must be offsets [n + 1] rising from 0 to T = {T}, start indices "
                f"[n] rising from 0 below T, or a bool flag [T] of the first steps; got {_summary(x)}"
            )
        else:
            raise InputError(f"{source}: '{key}' must be a bool or 0/1 flag [T] = [{T}], got {_summary(x)}")
    return np.unique(np.concatenate(starts))


def load_trajectories(path: str | Path) -> list[dict[str, torch.Tensor]]:
    """``[{observation [T, d], reward or target [T], motor [T]?, action?}, ...]`` (float64) from an
    ``.npz`` file or a saved-TensorDict directory (module docstring)."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file or directory")
    arrays = _tensordict_arrays(path) if path.is_dir() else _npz_arrays(path)
    if "observation" not in arrays:
        raise InputError(f"{path}: missing array 'observation' [T, d]")
    if "reward" not in arrays and "target" not in arrays:
        raise InputError(f"{path}: missing array 'reward' [T] (or 'target' [T] for direct regression)")
    if "reward" in arrays and "target" in arrays:
        raise InputError(f"{path}: both 'reward' and 'target': keep one (the reward's returns, or a target to regress)")
    t = {k: _as_tensor(v, k, str(path)) for k, v in arrays.items() if k in _DATA}
    obs = t["observation"]
    if obs.ndim != 2:
        raise InputError(f"{path}: 'observation' must be [T, d], got shape {tuple(obs.shape)}")
    for k in ("reward", "target", "motor"):
        if k in t:
            t[k] = t[k].reshape(t[k].shape[0], -1)[:, 0] if t[k].ndim == 2 and t[k].shape[-1] == 1 else t[k]
            if t[k].shape != obs.shape[:1]:
                raise InputError(f"{path}: '{k}' must be [T] = [{obs.shape[0]}], got shape {tuple(t[k].shape)}")
    if "motor" in t and not bool((t["motor"] == t["motor"].round()).all()):
        step = int(torch.nonzero(t["motor"] != t["motor"].round())[0][0])
        raise InputError(f"{path}: 'motor' must hold integer motor abstractions, step {step} has "
                         f"{float(t['motor'][step])}")
    starts = _trajectory_starts({k: arrays[k] for k in _BOUNDARIES if k in arrays}, obs.shape[0], str(path))
    out = []
    for k, (a, b) in enumerate(zip(starts, [*starts[1:], obs.shape[0]])):
        if b == a:
            raise InputError(f"{path}: trajectory {k} is empty")
        traj = {key: v[a:b] for key, v in t.items()}
        for key, v in traj.items():
            bad = ~torch.isfinite(v)
            if bad.any():
                step = int(torch.nonzero(bad)[0][0])
                raise InputError(f"{path}: '{key}' has a NaN or infinite value (trajectory {k}, step {step})")
        out.append(traj)
    return out


def load_minari(dataset_id: str) -> list["TensorDict"]:
    """The episodes of the local Minari dataset ``dataset_id`` as TensorDicts ``[T]``, as an env
    rollout holds them (for ``CSTTransform.segment_batch``, a replay buffer, or ``cst-torchrl train``'s
    ``demos.minari``): ``observation [T, d]`` and ``("next", "observation")`` (float64),
    ``action [T]`` (long indices from 0), ``("next", "reward")`` (float64), ``("next", "terminated")``,
    ``("next", "truncated")`` and ``("next", "done")`` (bool), each ``[T, 1]``. The dataset needs a
    flat ``Box`` observation space and a ``Discrete`` action space."""
    from tensordict import TensorDict

    try:
        import minari
        from gymnasium import spaces
    except ImportError:
        raise InputError(f"Minari dataset {dataset_id!r}: reading it needs the minari package "
                         f"(pip install 'cst-torchrl[minari]')") from None
    try:
        ds = minari.load_dataset(dataset_id)
    except FileNotFoundError:
        raise InputError(f"Minari dataset {dataset_id!r}: not found under {minari.storage.get_dataset_path()} "
                         f"(MINARI_DATASETS_PATH); nothing is downloaded (`minari download` fetches one)") from None
    except Exception as e:  # noqa: BLE001 - any failure to read is the user's input problem
        raise InputError(f"Minari dataset {dataset_id!r}: not readable ({type(e).__name__}: {e})") from None
    obs_space, act_space = ds.observation_space, ds.action_space
    if not (isinstance(obs_space, spaces.Box) and len(obs_space.shape) == 1):
        raise InputError(f"Minari dataset {dataset_id!r}: CST reads flat Box observations, this one's are {obs_space}")
    if not isinstance(act_space, spaces.Discrete):
        raise InputError(f"Minari dataset {dataset_id!r}: CST agents take Discrete actions, this one's are {act_space}")
    out = []
    for ep in ds.iterate_episodes():
        obs = torch.as_tensor(np.asarray(ep.observations, dtype=np.float64))
        T = len(ep.rewards)
        flags = {k: torch.as_tensor(np.asarray(v, dtype=bool)).reshape(T, 1)
                 for k, v in (("terminated", ep.terminations), ("truncated", ep.truncations))}
        reward = torch.as_tensor(np.asarray(ep.rewards, dtype=np.float64)).reshape(T, 1)
        if T == 0 or not (torch.isfinite(obs).all() and torch.isfinite(reward).all()):
            raise InputError(f"Minari dataset {dataset_id!r}: episode {ep.id} is empty or has a NaN or infinite value")
        nxt = {"observation": obs[1:], "reward": reward, "done": flags["terminated"] | flags["truncated"]} | flags
        out.append(TensorDict({"observation": obs[:-1], "action": torch.as_tensor(ep.actions).long().reshape(T) - int(act_space.start),
                               "next": nxt}, [T]))
    return out
