"""``cst-torchrl segment``: trajectories from disk (:mod:`cst_torchrl.trajectories`) segmented
with a preset's models and detector (:mod:`cst_torchrl.presets`); their chains as JSON, and
optionally a figure of the first one's segmentation. Imports no domain.

The trajectories are segmented as one batch (:func:`segment_all`), each with its own seed (drawn in
turn from ``seed``'s generator, as one call per trajectory would draw them), in this process or on an engine
(:mod:`cst_torchrl.engine`; the same chains either way): the one given (``--engine``, ``--workers``,
``--ray-address``), or else, for data of at least :data:`ENGINE_MIN_STEPS` trajectory-steps, the
default local engine (two spawned processes). Below that a worker's start (importing torch and
loading the compiled kernels, 3-7 s here) costs more than the work saves.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import torch

from cst_torchrl.engine import EngineConfig, check_engine
from cst_torchrl.presets import load_preset
from cst_torchrl.trajectories import InputError, load_trajectories

__all__ = ["run", "check_output", "segment_all", "ENGINE_MIN_STEPS"]

#: Trajectory-steps from which ``run`` segments on the default engine when none is given (at the
#: PinBall preset's ~10^5 steps a second a core, about 10 s of work, against a worker's start).
ENGINE_MIN_STEPS = 1_000_000


def check_output(option: str, path: str | None) -> None:
    """Refuse an output path that cannot be written, before any work is done."""
    if path is None:
        return
    p = Path(path)
    if p.is_dir():
        raise InputError(f"{option} {path}: is a directory")
    if not p.parent.is_dir():
        raise InputError(f"{option} {path}: no such directory {p.parent}")


def _check_plot(plot: str | None) -> None:
    check_output("--plot", plot)
    if plot:
        from matplotlib.backend_bases import FigureCanvasBase

        ext = Path(plot).suffix.lower().lstrip(".")
        if ext and ext not in FigureCanvasBase.get_supported_filetypes():
            raise InputError(f"--plot {plot}: unknown figure format '.{ext}' (png, pdf, svg, ...)")


def run(data: str, models: str, *, out: str | None = None, plot: str | None = None, expected_length=None,
        num_kept=None, max_particles=None, gamma=None, weight_var=None, u=None, v=None, seed: int = 0,
        engine: EngineConfig | None = None) -> list:
    """Segment the trajectories in ``data`` with the preset ``models`` (its settings overridden by
    the keyword arguments given) on ``engine`` (``None``: the rule of the module docstring); write
    the chains as JSON to ``out`` (default: standard output) and the first one's figure to ``plot``;
    return the chains."""
    check_output("--out", out)
    _check_plot(plot)
    if engine is not None:
        check_engine(engine)
    preset = load_preset(models).with_prior(weight_var=weight_var, u=u, v=v)
    trajs = load_trajectories(data)
    d = trajs[0]["observation"].shape[1]
    for m in preset.models:
        bad = [c for c in m.abstraction.columns if c >= d]
        if bad:
            raise InputError(f"model '{m.name}': unknown column {bad[0]} (the observation has {d} columns)")
    detector = preset.detector(expected_length=expected_length, num_kept=num_kept, max_particles=max_particles,
                               gamma=gamma)
    direct = all("target" in t and "reward" not in t for t in trajs)
    if detector.prior is None:  # one data-set prior for the whole set (EvidencePrior.fit)
        detector = dataclasses.replace(detector, prior=detector.prior_for(
            [t["observation"] for t in trajs], [t["target"] if direct else t["reward"] for t in trajs], direct=direct))
        print(f"prior: {detector.prior} (from the data)", file=sys.stderr)
    if engine is None and len(trajs) > 1 and sum(len(t["observation"]) for t in trajs) >= ENGINE_MIN_STEPS:
        engine = EngineConfig()
    chains = segment_all(detector, trajs, torch.Generator().manual_seed(seed), engine)
    doc = chains[0].to_dict() if len(chains) == 1 else {"trajectories": [c.to_dict() for c in chains]}
    text = json.dumps(doc, indent=1)
    if out:
        Path(out).write_text(text + "\n")
    else:
        print(text)
    if plot:
        _plot(plot, Path(data).name, trajs[0], chains[0], detector.gamma)
    for k, c in enumerate(chains):
        summary = " | ".join(f"{s.start}-{s.end} {s.model_name}" for s in c)
        print(f"trajectory {k}: {len(c)} segments: {summary}", file=sys.stderr)
    return chains


def segment_all(detector, trajs: list[dict], generator: torch.Generator, engine: EngineConfig | None = None) -> list:
    """The chains of ``trajs`` (:func:`~cst_torchrl.trajectories.load_trajectories`' dicts: all with
    ``reward`` or all with ``target``, ``motor`` for all or none) in one batched
    ``detector.segment`` call on ``engine`` (the same chains on every engine). Each trajectory's
    seed is drawn from ``generator`` in turn, as a ``segment`` call per trajectory draws it, so the
    exact DP's chains (trajectories under the preset's ``exact_below`` steps) are those of such
    calls, and the particle filter's those of one batched call."""
    direct = "target" in trajs[0] and "reward" not in trajs[0]
    seeds = torch.cat([torch.randint(0, 2**62, (1,), generator=generator) for _ in trajs])
    lengths = torch.tensor([len(t["observation"]) for t in trajs])
    steps = torch.arange(int(lengths.max()))
    index = torch.minimum(steps[None], lengths[:, None] - 1)  # padding repeats each one's last step

    def batch(key):
        return torch.stack([t[key][index[k]] for k, t in enumerate(trajs)])

    kw = {"target": batch("target")} if direct else {"reward": batch("reward")}
    motor = batch("motor") if "motor" in trajs[0] else None
    return detector.segment(batch("observation"), lengths=lengths, motor=motor, seeds=seeds, engine=engine, **kw)


def _plot(path: str, name: str, traj: dict, chain, gamma: float) -> None:
    """The figure of one trajectory's segmentation: its target, or its returns to each segment's end."""
    from cst_torchrl.plotting import plot_segmentation
    from cst_torchrl.regression import discounted_returns

    y = traj.get("target") if "reward" not in traj else torch.cat(
        [discounted_returns(traj["reward"][s.start : s.end + 1], gamma) for s in chain])
    plot_segmentation(y, chain, path=path, ylabel="target" if "reward" not in traj else "return to segment end",
                      title=f"{name}: {len(chain)} segments")
