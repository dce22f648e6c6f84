"""The ``cst-torchrl`` command.

``cst-torchrl segment DATA --models MODELS.yaml [options]`` segments trajectories and writes their
chains as JSON (and, with ``--plot``, a figure). ``DATA`` is

* an ``.npz`` file with ``observation [T, d]`` and ``reward [T]`` (or ``target [T]`` for direct
  regression), optionally ``motor [T]``; with ``episode_start [n + 1]`` it holds ``n`` trajectories
  back to back (rows ``episode_start[k]:episode_start[k+1]``), as ``envs.pinball`` exports them;
* or a directory with a saved TensorDict (``td.memmap(dir)``) of one trajectory ``[T]`` with
  ``observation`` and ``reward`` or ``("next", "reward")`` (and optionally ``motor``).

``MODELS.yaml``::

    models:
      - name: full            # label in the output
        columns: [0, 1, 2, 3] # observation columns of the abstraction
        low: [0, 0, -1, -1]   # their bounds (scaled to [0, 1])
        high: [1, 1, 1, 1]
        basis: fourier        # or polynomial
        order: 1
        prior: 1.0            # optional
        motor: null           # optional motor abstraction

Malformed input gets one error line naming the problem and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from cst_torchrl.basis import Abstraction, Model, make_basis
from cst_torchrl.changepoint import ChangepointDetector
from cst_torchrl.regression import EvidencePrior

__all__ = ["main", "load_models", "load_trajectories"]


class InputError(ValueError):
    """Bad user input: reported as one line, exit status 2."""


def load_models(path: str | Path) -> list[Model]:
    """Models from a YAML file (see the module docstring)."""
    import yaml

    try:
        spec = yaml.safe_load(Path(path).read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: no such models file") from None
    except yaml.YAMLError as e:
        raise InputError(f"{path}: not valid YAML ({str(e).splitlines()[0]})") from None
    if not isinstance(spec, dict) or not isinstance(spec.get("models"), list) or not spec["models"]:
        raise InputError(f"{path}: expected a top-level 'models:' list with at least one model")
    models = []
    for k, m in enumerate(spec["models"]):
        where = f"{path}: model {k + 1}"
        if not isinstance(m, dict):
            raise InputError(f"{where}: expected a mapping")
        missing = [f for f in ("name", "columns", "low", "high") if f not in m]
        if missing:
            raise InputError(f"{where}: missing {', '.join(missing)}")
        unknown = set(m) - {"name", "columns", "low", "high", "basis", "order", "prior", "motor"}
        if unknown:
            raise InputError(f"{where}: unknown field(s) {', '.join(sorted(unknown))}")
        try:
            ab = Abstraction(str(m["name"]), tuple(m["columns"]), tuple(m["low"]), tuple(m["high"]), m.get("motor"))
            basis = make_basis(m.get("basis", "fourier"), ab.dim, int(m.get("order", 1)))
            models.append(Model(ab, basis, float(m.get("prior", 1.0))))
        except (TypeError, ValueError) as e:
            raise InputError(f"{where}: {e}") from None
    return models


def _as_tensor(x, name: str, source: str) -> torch.Tensor:
    try:
        return torch.as_tensor(np.asarray(x, dtype=np.float64))
    except (TypeError, ValueError):
        raise InputError(f"{source}: array '{name}' is not numeric") from None


def load_trajectories(path: str | Path) -> list[dict[str, torch.Tensor]]:
    """``[{observation [T, d], reward or target [T], motor [T]?}, ...]`` from an npz or a TensorDict dir."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file or directory")
    if path.is_dir():
        from tensordict import TensorDict

        try:
            td = TensorDict.load_memmap(path)
        except Exception as e:  # noqa: BLE001 - any failure to read is the user's input problem
            raise InputError(f"{path}: not a saved TensorDict ({type(e).__name__}: {e})") from None
        arrays = {k: td.get(k) for k in ("observation", "reward", "target", "motor") if k in td.keys()}
        if "reward" not in arrays and ("next", "reward") in td.keys(True):
            arrays["reward"] = td.get(("next", "reward"))
        starts = None
    else:
        try:
            with np.load(path, allow_pickle=False) as f:
                arrays = {k: f[k] for k in f.files}
        except Exception as e:  # noqa: BLE001
            raise InputError(f"{path}: not a readable .npz file ({type(e).__name__})") from None
        starts = arrays.pop("episode_start", None)
    if "observation" not in arrays:
        raise InputError(f"{path}: missing array 'observation' [T, d]")
    if "reward" not in arrays and "target" not in arrays:
        raise InputError(f"{path}: missing array 'reward' [T] (or 'target' [T] for direct regression)")
    t = {k: _as_tensor(v, k, str(path)) for k, v in arrays.items() if k in ("observation", "reward", "target", "motor")}
    obs = t["observation"]
    if obs.ndim != 2:
        raise InputError(f"{path}: 'observation' must be [T, d], got shape {tuple(obs.shape)}")
    for k in ("reward", "target", "motor"):
        if k in t:
            t[k] = t[k].reshape(t[k].shape[0], -1)[:, 0] if t[k].ndim == 2 and t[k].shape[-1] == 1 else t[k]
            if t[k].shape != obs.shape[:1]:
                raise InputError(f"{path}: '{k}' must be [T] = [{obs.shape[0]}], got shape {tuple(t[k].shape)}")
    if starts is None:
        starts = np.array([0, obs.shape[0]])
    starts = np.asarray(starts, dtype=np.int64)
    if starts.ndim != 1 or starts[0] != 0 or starts[-1] != obs.shape[0] or (np.diff(starts) < 0).any():
        raise InputError(f"{path}: 'episode_start' must rise from 0 to T = {obs.shape[0]}")
    out = []
    for k, (a, b) in enumerate(zip(starts[:-1], starts[1:])):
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


def _segment(args: argparse.Namespace) -> int:
    models = load_models(args.models)
    trajs = load_trajectories(args.data)
    d = trajs[0]["observation"].shape[1]
    for m in models:
        bad = [c for c in m.abstraction.columns if c >= d]
        if bad:
            raise InputError(f"model '{m.name}': unknown column {bad[0]} (the observation has {d} columns)")
    detector = ChangepointDetector(
        models, expected_length=args.expected_length, num_kept=args.num_kept, max_particles=args.max_particles,
        gamma=args.gamma, prior=EvidencePrior(args.weight_var, args.u, args.v),
    )
    gen = torch.Generator().manual_seed(args.seed)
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
            [discounted_returns(traj["reward"][s.start : s.end + 1], args.gamma) for s in chain])
        plot_segmentation(y, chain, path=args.plot, ylabel="target" if "reward" not in traj else "return to segment end",
                          title=f"{Path(args.data).name}: {len(chain)} segments")
    for k, c in enumerate(chains):
        summary = " | ".join(f"{s.start}-{s.end} {s.model_name}" for s in c)
        print(f"trajectory {k}: {len(c)} segments: {summary}", file=sys.stderr)
    return 0


def default_config_dir() -> Path:
    """``configs/`` beside the package (an editable or source checkout)."""
    return Path(__file__).resolve().parents[1] / "configs"


def load_config(name: str, overrides: list[str], config_dir: str | None = None):
    """A Hydra config from ``config_dir`` (default ``configs/``) with ``key=value`` overrides."""
    from hydra import compose, initialize_config_dir
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    cdir = Path(config_dir) if config_dir else default_config_dir()
    if not (cdir / f"{name}.yaml").exists():
        raise InputError(f"no config {name}.yaml in {cdir} (give --config-dir)")
    try:
        with initialize_config_dir(config_dir=str(cdir.resolve()), version_base=None):
            return compose(config_name=name, overrides=overrides)
    except (HydraException, OmegaConfBaseException) as e:
        raise InputError(f"config {name}: {str(e).splitlines()[0]}") from None


def _pinball(args: argparse.Namespace) -> int:
    from cst_torchrl.experiments.pinball import run

    cfg = load_config("pinball", args.overrides, args.config_dir)
    run(cfg)
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="cst-torchrl", description="CST: skill trees from demonstrations (TorchRL).")
    sub = ap.add_subparsers(dest="command", required=True)
    s = sub.add_parser("segment", help="segment trajectories into skill chains (online MAP changepoints)")
    s.add_argument("data", help=".npz file or saved-TensorDict directory")
    s.add_argument("--models", required=True, help="YAML file of models (abstraction + basis)")
    s.add_argument("--out", help="write the chain(s) as JSON here (default: standard output)")
    s.add_argument("--plot", help="write a figure of the (first) trajectory's segmentation (PNG)")
    s.add_argument("--expected-length", type=float, default=100.0, help="k, mean skill length in steps")
    s.add_argument("--num-kept", "-M", type=int, default=30, help="M, particles kept by resampling")
    s.add_argument("--max-particles", "-N", type=int, default=50, help="N, count that triggers resampling")
    s.add_argument("--gamma", type=float, default=1.0, help="discount of the return target")
    s.add_argument("--weight-var", type=float, default=1e4, help="prior weight variance s2 (paper's 1/delta)")
    s.add_argument("--u", type=float, default=1.0, help="noise prior InvGamma(v/2, u/2): u")
    s.add_argument("--v", type=float, default=1.0, help="noise prior InvGamma(v/2, u/2): v")
    s.add_argument("--seed", type=int, default=0, help="seed of the resampling draws")
    s.set_defaults(func=_segment)
    p = sub.add_parser("pinball", help="the paper's PinBall pipeline: demonstrations, skill tree, Figure 3, learning")
    p.add_argument("overrides", nargs="*", help="Hydra overrides of configs/pinball.yaml, e.g. train.runs=4 seed=1")
    p.add_argument("--config-dir", help="directory holding pinball.yaml (default: the repository's configs/)")
    p.set_defaults(func=_pinball)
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
