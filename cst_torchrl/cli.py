"""The ``cst-torchrl`` command; each subcommand parses its arguments and dispatches to an experiment:

* ``segment DATA --models MODELS [options]``: :mod:`cst_torchrl.experiments.segment` (``DATA``:
  :mod:`cst_torchrl.trajectories`; ``MODELS``: a preset, :mod:`cst_torchrl.presets`);
* ``train CONFIG [key=value ...]``: CST from demonstrations on a configured env,
  :mod:`cst_torchrl.experiments.train`;
* ``pinball [key=value ...]``, ``ubot [key=value ...]``: the paper's pipelines
  (:mod:`cst_torchrl.experiments.pinball`, :mod:`cst_torchrl.experiments.ubot`).

The configs are composed by :func:`cst_torchrl.experiments.compose.load_config`. Malformed input
gets one error line naming the problem and exit status 2; Ctrl-C one line naming the checkpoints
written and the override that resumes from them (:data:`RESUME`), and exit status 130.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cst_torchrl.trajectories import InputError

__all__ = ["main", "build_parser", "interrupted"]


def _segment(args: argparse.Namespace) -> int:
    from cst_torchrl.experiments.segment import run

    from cst_torchrl.engine import Engine, EngineConfig

    engine = None  # the command's rule (cst_torchrl.experiments.segment): the default engine for large data
    if (args.engine, args.workers, args.ray_address) != (None, None, None):
        default = EngineConfig()
        kind = args.engine or ("ray" if args.ray_address else default.engine)
        engine = EngineConfig(Engine(kind), default.workers if args.workers is None else args.workers,
                              args.ray_address)
    run(args.data, args.models, out=args.out, plot=args.plot, expected_length=args.expected_length,
        num_kept=args.num_kept, max_particles=args.max_particles, gamma=args.gamma, weight_var=args.weight_var,
        u=args.u, v=args.v, seed=args.seed, engine=engine)
    return 0


def _pinball(args: argparse.Namespace) -> int:
    from cst_torchrl.experiments import figure4, pinball
    from cst_torchrl.experiments.compose import load_config
    from cst_torchrl.experiments.config import PinballConfig

    cfg = load_config("pinball", args.overrides, args.config_dir, PinballConfig)
    (figure4.run if cfg.figure4 else pinball.run)(cfg)
    return 0


def _ubot(args: argparse.Namespace) -> int:
    import torch

    from cst_torchrl.experiments.compose import load_config
    from cst_torchrl.experiments.config import UBotConfig
    from cst_torchrl.experiments.ubot import run

    cfg = load_config("ubot", args.overrides, args.config_dir, UBotConfig)
    torch.set_num_threads(int(cfg.threads))
    run(cfg)
    return 0


def _train(args: argparse.Namespace) -> int:
    from cst_torchrl.experiments.compose import load_config
    from cst_torchrl.experiments.config import TrainCommandConfig
    from cst_torchrl.experiments.train import run

    path = Path(args.config)
    if path.suffix == ".yml":
        raise InputError(f"{path}: name the config file .yaml (Hydra reads no .yml)")
    if path.suffix == ".yaml":  # a config file
        if not path.exists():
            raise InputError(f"{path}: no such config file")
        cfg = load_config(path.stem, args.overrides, str(path.parent), TrainCommandConfig)
    else:  # a shipped config, by name
        cfg = load_config(args.config, args.overrides, args.config_dir, TrainCommandConfig)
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
    # where the trajectories are segmented (cst_torchrl.engine); the chains are the same on every engine
    s.add_argument("--engine", choices=["local", "ray"],
                   help="segment on spawned local processes or Ray tasks (default: in this process, or local "
                        "processes for data of 10^6 trajectory-steps or more)")
    s.add_argument("--workers", type=int, help="local processes, or a local Ray instance's CPUs (2)")
    s.add_argument("--ray-address", help="the Ray cluster of --engine ray (default: a local instance)")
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


#: The override that continues an interrupted run, per subcommand that writes checkpoints.
RESUME = {"train": "train.resume=true", "pinball": "train.resume=true"}


def interrupted(command: str, e: KeyboardInterrupt) -> str:
    """The line for Ctrl-C: the checkpoints written (``TrainingInterrupted.checkpoint``, or
    ``RunInterrupted.checkpoints``) and how to resume from them."""
    written = getattr(e, "checkpoints", None) or [c for c in [getattr(e, "checkpoint", None)] if c is not None]
    if not written:
        return f"cst-torchrl {command}: interrupted; no checkpoint was written"
    line = f"cst-torchrl {command}: interrupted; checkpoint{'s' * (len(written) > 1)} written to " + ", ".join(
        map(str, written))
    return line + (f"; resume with the same command and {RESUME[command]}" if command in RESUME else "")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ValueError as e:  # InputError, and the library's own checks (shapes, NaN, ...): they name the problem
        print(f"cst-torchrl {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:  # Ctrl-C; training wrote its checkpoints first
        print(interrupted(args.command, e), file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
