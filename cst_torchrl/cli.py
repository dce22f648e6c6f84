"""The ``cst-torchrl`` command: ``segment``, ``train`` (CST from demonstrations on a configured env,
:mod:`cst_torchrl.experiments.train`) and ``pinball`` (the paper's pipeline).

``cst-torchrl segment DATA --models MODELS [options]`` segments trajectories and writes their
chains as JSON (and, with ``--plot``, a figure). ``DATA`` is

* an ``.npz`` file with ``observation [T, d]`` and ``reward [T]`` (or ``target [T]`` for direct
  regression), optionally ``motor [T]``. Several trajectories back to back are marked by
  ``episode_start`` (offsets ``[n + 1]`` from 0 to ``T``, as ``envs.pinball`` exports them, start
  indices ``[n]``, or a bool flag ``[T]`` of first steps), ``is_init [T]`` (first steps) or
  ``done [T]`` (last steps);
* or a directory with a saved TensorDict (``td.memmap(dir)``) ``[T]`` or ``[B, T]`` with
  ``observation`` and ``reward`` or ``("next", "reward")`` (and optionally ``motor``), each row a
  trajectory (split further at ``is_init`` / ``("next", "done")``), or a folder of such
  directories (a ``DemonstrationSet.save`` folder).

``MODELS`` is a preset (:mod:`cst_torchrl.presets`): a YAML file of models, optionally with the
detector settings and the evidence prior that go with them, or the name of a shipped one
(``pinball``, ``ubot``). The options ``--expected-length``, ``-M``, ``-N``, ``--gamma``,
``--weight-var``, ``--u``, ``--v`` override the preset's values.

Malformed input gets one error line naming the problem and exit status 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from importlib import resources
from pathlib import Path

import numpy as np
import torch

from cst_torchrl.presets import load_preset

__all__ = ["main", "load_trajectories"]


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
    """``[{observation [T, d], reward or target [T], motor [T]?}, ...]`` from an npz or a TensorDict dir."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file or directory")
    arrays = _tensordict_arrays(path) if path.is_dir() else _npz_arrays(path)
    if "observation" not in arrays:
        raise InputError(f"{path}: missing array 'observation' [T, d]")
    if "reward" not in arrays and "target" not in arrays:
        raise InputError(f"{path}: missing array 'reward' [T] (or 'target' [T] for direct regression)")
    t = {k: _as_tensor(v, k, str(path)) for k, v in arrays.items() if k in _DATA}
    obs = t["observation"]
    if obs.ndim != 2:
        raise InputError(f"{path}: 'observation' must be [T, d], got shape {tuple(obs.shape)}")
    for k in ("reward", "target", "motor"):
        if k in t:
            t[k] = t[k].reshape(t[k].shape[0], -1)[:, 0] if t[k].ndim == 2 and t[k].shape[-1] == 1 else t[k]
            if t[k].shape != obs.shape[:1]:
                raise InputError(f"{path}: '{k}' must be [T] = [{obs.shape[0]}], got shape {tuple(t[k].shape)}")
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


def _check_output(option: str, path: str | None) -> None:
    """Refuse an output path that cannot be written, before any work is done."""
    if path is None:
        return
    p = Path(path)
    if p.is_dir():
        raise InputError(f"{option} {path}: is a directory")
    if not p.parent.is_dir():
        raise InputError(f"{option} {path}: no such directory {p.parent}")


def _segment(args: argparse.Namespace) -> int:
    _check_output("--out", args.out)
    _check_output("--plot", args.plot)
    if args.plot:
        from matplotlib.backend_bases import FigureCanvasBase

        ext = Path(args.plot).suffix.lower().lstrip(".")
        if ext and ext not in FigureCanvasBase.get_supported_filetypes():
            raise InputError(f"--plot {args.plot}: unknown figure format '.{ext}' (png, pdf, svg, ...)")
    preset = load_preset(args.models).with_prior(weight_var=args.weight_var, u=args.u, v=args.v)
    models = preset.models
    trajs = load_trajectories(args.data)
    d = trajs[0]["observation"].shape[1]
    for m in models:
        bad = [c for c in m.abstraction.columns if c >= d]
        if bad:
            raise InputError(f"model '{m.name}': unknown column {bad[0]} (the observation has {d} columns)")
    detector = preset.detector(expected_length=args.expected_length, num_kept=args.num_kept,
                               max_particles=args.max_particles, gamma=args.gamma)
    gen = torch.Generator().manual_seed(args.seed)
    if detector.prior is None:  # one data-set prior for the whole set (EvidencePrior.from_rewards)
        direct = all("target" in t and "reward" not in t for t in trajs)
        detector = dataclasses.replace(detector, prior=detector.prior_for(
            [t["target"] if direct else t["reward"] for t in trajs], direct=direct))
        print(f"prior: {detector.prior} (from the data)", file=sys.stderr)
    chains = []
    for traj in trajs:
        direct = "target" in traj and "reward" not in traj
        kw = dict(target=traj["target"]) if direct else dict(reward=traj["reward"])
        chains.append(detector.segment(traj["observation"], motor=traj.get("motor"), generator=gen, **kw))
    doc = chains[0].to_dict() if len(chains) == 1 else {"trajectories": [c.to_dict() for c in chains]}
    text = json.dumps(doc, indent=1)
    if args.out:
        Path(args.out).write_text(text + "\n")
    else:
        print(text)
    if args.plot:
        from cst_torchrl.plotting import plot_segmentation
        from cst_torchrl.regression import discounted_returns

        traj, chain = trajs[0], chains[0]
        y = traj.get("target") if "reward" not in traj else torch.cat(
            [discounted_returns(traj["reward"][s.start : s.end + 1], detector.gamma) for s in chain])
        plot_segmentation(y, chain, path=args.plot, ylabel="target" if "reward" not in traj else "return to segment end",
                          title=f"{Path(args.data).name}: {len(chain)} segments")
    for k, c in enumerate(chains):
        summary = " | ".join(f"{s.start}-{s.end} {s.model_name}" for s in c)
        print(f"trajectory {k}: {len(c)} segments: {summary}", file=sys.stderr)
    return 0


def default_config_dir() -> Path:
    """The configs installed with the package (``cst_torchrl.configs``: the repository's ``configs/``)."""
    return Path(str(resources.files("cst_torchrl.configs")))


def load_config(name: str, overrides: list[str], config_dir: str | None = None):
    """The typed config (``cst_torchrl.experiments.config``; e.g. a :class:`PinballConfig`) of
    ``config_dir/name.yaml`` (default ``configs/``) with ``key=value`` overrides. An unknown key, a
    value of the wrong type or a bad init step is one :class:`InputError` line, before any work."""
    from hydra import compose, initialize_config_dir
    from hydra.errors import HydraException
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    import cst_torchrl.experiments.config  # noqa: F401 - registers the schemas

    cdir = Path(config_dir) if config_dir else default_config_dir()
    if not (cdir / f"{name}.yaml").exists():
        raise InputError(f"no config {name}.yaml in {cdir} (give --config-dir)")
    try:
        with initialize_config_dir(config_dir=str(cdir.resolve()), version_base=None):
            cfg = compose(config_name=name, overrides=overrides)
        _refuse_unknown_keys(cfg)
        typed = dataclasses.is_dataclass(OmegaConf.get_type(cfg))  # a config with a schema (pinball)
        return OmegaConf.to_object(cfg) if typed else cfg
    except (HydraException, OmegaConfBaseException, TypeError, ValueError) as e:
        lines = [str(e).splitlines()[0]] + ([str(e.__cause__).splitlines()[0]] if e.__cause__ else [])
        raise InputError(f"config {name}: " + ": ".join(ln.split(", set env var HYDRA_FULL_ERROR")[0] for ln in lines)) from None


def _refuse_unknown_keys(cfg, where: str = "") -> None:
    """Hydra's ``+key=value`` adds keys even to a typed (structured) node: refuse any key that the
    node's dataclass does not declare."""
    import dataclasses

    from omegaconf import DictConfig, ListConfig, OmegaConf

    if isinstance(cfg, DictConfig):
        typ = OmegaConf.get_type(cfg)
        if dataclasses.is_dataclass(typ):
            known = {f.name for f in dataclasses.fields(typ)}
            extra = sorted(str(k) for k in cfg.keys() if k not in known)
            if extra:
                raise ValueError(f"unknown key {where}{extra[0]} ({typ.__name__} has {', '.join(sorted(known))})")
        for k in cfg.keys():
            _refuse_unknown_keys(cfg._get_node(k), f"{where}{k}.")
    elif isinstance(cfg, ListConfig):
        for i in range(len(cfg)):
            _refuse_unknown_keys(cfg._get_node(i), f"{where}{i}.")


def _pinball(args: argparse.Namespace) -> int:
    from cst_torchrl.experiments.pinball import run

    cfg = load_config("pinball", args.overrides, args.config_dir)
    run(cfg)
    return 0


def _ubot(args: argparse.Namespace) -> int:
    from cst_torchrl.experiments.ubot import run

    cfg = load_config("ubot", args.overrides, args.config_dir)
    torch.set_num_threads(int(cfg.threads))
    run(cfg)
    return 0


def _train(args: argparse.Namespace) -> int:
    from cst_torchrl.experiments.train import run

    path = Path(args.config)
    if path.suffix in (".yaml", ".yml"):  # a config file
        if not path.exists():
            raise InputError(f"{path}: no such config file")
        cfg = load_config(path.stem, args.overrides, str(path.parent))
    else:  # a shipped config, by name
        cfg = load_config(args.config, args.overrides, args.config_dir)
    run(cfg)
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="cst-torchrl", description="CST: skill trees from demonstrations (TorchRL).")
    sub = ap.add_subparsers(dest="command", required=True)
    s = sub.add_parser("segment", help="segment trajectories into skill chains (online MAP changepoints)")
    s.add_argument("data", help=".npz file or saved-TensorDict directory")
    s.add_argument("--models", required=True,
                   help="a preset: YAML file of models (and optionally detector settings and prior), or a "
                        "shipped preset's name: pinball, ubot")
    s.add_argument("--out", help="write the chain(s) as JSON here (default: standard output)")
    s.add_argument("--plot", help="write a figure of the (first) trajectory's segmentation (PNG)")
    # the detector settings and the prior default to the preset's (else the library's, shown)
    s.add_argument("--expected-length", type=float, help="k, mean skill length in steps (100)")
    s.add_argument("--num-kept", "-M", type=int, help="M, particles kept by resampling (30)")
    s.add_argument("--max-particles", "-N", type=int, help="N, count that triggers resampling (50)")
    s.add_argument("--gamma", type=float, help="discount of the return target (1)")
    s.add_argument("--weight-var", type=float, help="prior weight variance s2, the paper's delta read as a ridge (1e4)")
    s.add_argument("--u", type=float, help="noise prior InvGamma(v/2, u/2): u (1)")
    s.add_argument("--v", type=float, help="noise prior InvGamma(v/2, u/2): v (1)")
    s.add_argument("--seed", type=int, default=0, help="seed of the resampling draws")
    s.set_defaults(func=_segment)
    p = sub.add_parser("pinball", help="the paper's PinBall pipeline: demonstrations, skill tree, Figure 3, learning")
    p.add_argument("overrides", nargs="*", help="Hydra overrides of configs/pinball.yaml, e.g. train.runs=4 seed=1")
    p.add_argument("--config-dir", help="directory holding pinball.yaml (default: the installed configs/)")
    p.set_defaults(func=_pinball)
    u = sub.add_parser("ubot", help="the paper's uBot pipeline: demonstrations, flagging, merged chain, replay, Figure 6")
    u.add_argument("overrides", nargs="*", help="Hydra overrides of configs/ubot.yaml, e.g. seed=3 demos.n=6")
    u.add_argument("--config-dir", help="directory holding ubot.yaml (default: the installed configs/)")
    u.set_defaults(func=_ubot)
    t = sub.add_parser("train", help="CST from demonstrations on any discrete-action env (gymnasium id or EnvBase "
                                     "factory): segment, build the tree, train CST (and flat Sarsa), save the agents")
    t.add_argument("config", help="a config YAML (env, demos, segment, train; see configs/mountaincar.yaml) "
                                  "or a shipped config's name: mountaincar")
    t.add_argument("overrides", nargs="*", help="Hydra overrides, e.g. train.runs=4 seed=1")
    t.add_argument("--config-dir", help="directory of a config given by name (default: the installed configs/)")
    t.set_defaults(func=_train)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except InputError as e:
        print(f"cst-torchrl {args.command}: error: {e}", file=sys.stderr)
        return 2
    except ValueError as e:  # the library's own checks (shapes, NaN, ...) name the problem too
        print(f"cst-torchrl {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
