"""CSTTransform at scale: write throughput, tree size and changepoint accuracy as writes accumulate.

A replay buffer with ``CSTTransform`` (``merge_order=3``) receives writes of 20 complete episodes
each from a TorchRL ``Collector`` (``trajs_per_batch=20``) on the multi-phase ``WaypointsEnv``
(visit A, then B, then the goal; the scripted demonstrator with 10% random actions), segmented with
one order-1 model per distance-to-target abstraction (``envs.waypoints.ABSTRACTIONS``). Per write:
steps, seconds, steps/s, skills in the tree, and the share of episodes whose changepoints fall
within 5 steps of the true phase switches (both switches found, no other changepoint).

Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_transform.py [--writes 10]
[--prior default|pinball] [--no-write]``; it prints a table, replaces the "## CSTTransform at
scale" section of benchmarks/RESULTS.md and writes ``benchmarks/transform_scale.png`` (tree size and
write time against episodes written).
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cst_torchrl.basis import Abstraction, Model  # noqa: E402
from cst_torchrl.changepoint import ChangepointDetector  # noqa: E402
from cst_torchrl.regression import EvidencePrior  # noqa: E402
from cst_torchrl.transform import CSTTransform  # noqa: E402
from envs.waypoints import ABSTRACTIONS, WaypointsEnv, scripted_action  # noqa: E402
from results import write_section  # noqa: E402

SECTION = "## CSTTransform at scale"
# the library's default; PinBall's preset; the noise floor that finds Waypoints' switches (u = 100, as uBot's)
PRIORS = {"default": EvidencePrior(), "pinball": EvidencePrior(1e8, 100.0, 1.0), "waypoints": EvidencePrior(1e4, 100.0, 1.0)}


class Demonstrator:
    """``scripted_action`` as a collector policy (``td -> td`` with ``"action"``)."""

    def __init__(self, env: WaypointsEnv, eps: float, seed: int):
        self.env, self.eps, self.generator = env, eps, torch.Generator().manual_seed(seed)

    def __call__(self, td):
        return scripted_action(td, self.env, self.eps, self.generator)


def switch_accuracy(batch, transform: CSTTransform, first_chain: int, tol: int = 5) -> float:
    """Share of the write's episodes whose changepoints are the true phase switches, each within ``tol``."""
    ids = batch["collector", "traj_ids"]
    hits, n = 0, 0
    for k, traj in enumerate(torch.unique_consecutive(ids).tolist()):
        phase = batch["phase"][ids == traj]
        true = (torch.nonzero(phase[1:] != phase[:-1]).flatten()).tolist()  # last step of each phase
        found = transform.chains[first_chain + k].changepoints
        hits += len(found) == len(true) and all(abs(a - b) <= tol for a, b in zip(found, true))
        n += 1
    return hits / max(n, 1)


def main(argv=None) -> None:
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--writes", type=int, default=10)
    ap.add_argument("--episodes", type=int, default=20, help="episodes per write")
    ap.add_argument("--prior", default="default", help=f"{sorted(PRIORS)} or WEIGHT_VAR,U,V")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    if args.prior not in PRIORS:
        PRIORS[args.prior] = EvidencePrior(*map(float, args.prior.split(",")))
    env = WaypointsEnv(batch_size=(args.episodes,), seed=args.seed)
    models = [Model.fourier(Abstraction.from_dict(a), 1) for a in ABSTRACTIONS]
    detector = ChangepointDetector(models, expected_length=50, prior=PRIORS[args.prior])
    transform = CSTTransform(detector, merge_order=3, generator=torch.Generator().manual_seed(args.seed), done_key=("next", "done"))
    rb = ReplayBuffer(storage=LazyTensorStorage(1_000_000), transform=transform)
    collector = Collector(env, Demonstrator(env, 0.1, args.seed), frames_per_batch=args.episodes * env.max_steps,
                          trajs_per_batch=args.episodes, traj_format="cat", total_frames=-1)
    rows = []
    try:
        for w, batch in zip(range(args.writes), collector):
            first = len(transform.chains)
            t0 = time.perf_counter()
            rb.extend(batch)
            dt = time.perf_counter() - t0
            rows.append(dict(write=w + 1, steps=batch.shape[0], seconds=dt, skills=len(transform.tree),
                             accuracy=switch_accuracy(batch, transform, first)))
            r = rows[-1]
            print(f"write {r['write']}: {r['steps']} steps in {dt:.1f} s ({r['steps'] / dt:,.0f} steps/s), "
                  f"{r['skills']} skills, changepoints within 5 steps in {100 * r['accuracy']:.0f}% of episodes", flush=True)
    finally:
        collector.shutdown()
    u = platform.uname()
    lines = [SECTION, "",
             f"`OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_transform.py --writes {args.writes} --prior {args.prior}`, "
             f"{datetime.date.today().isoformat()}; `{u.system} {u.release} {u.machine}`, nproc {os.cpu_count()}, torch "
             f"{torch.__version__}. WaypointsEnv (5-D observations: position and distances to the three targets), {args.episodes} scripted episodes "
             f"(10% random actions) a write; three abstractions (the distance to each target), order-1 Fourier "
             f"segmentation (k = 50), order-3 merging (4 features); "
             f"prior {PRIORS[args.prior]}.", "",
             "| write | steps | seconds | steps/s | skills in the tree | episodes with the true switches (+-5 steps) |",
             "|---:|---:|---:|---:|---:|---:|",
             *[f"| {r['write']} | {r['steps']:,} | {r['seconds']:.1f} | {r['steps'] / r['seconds']:,.0f} | {r['skills']} | "
               f"{100 * r['accuracy']:.0f}% |" for r in rows], ""]
    text = "\n".join(lines)
    print(text)
    if args.no_write:
        return
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9, 3.4))
    ax1, ax2 = fig.subplots(1, 2)
    episodes = [args.episodes * r["write"] for r in rows]
    ax1.plot(episodes, [r["skills"] for r in rows], "o-", label="waypoints")
    ax1.set(xlabel="episodes written", ylabel="skills in the tree", title="tree size")
    ax2.plot(episodes, [r["seconds"] for r in rows], "o-", label="waypoints")
    ax2.set(xlabel="episodes written", ylabel="seconds", title="time of each write")
    for ax in (ax1, ax2):
        ax.legend()
    fig.tight_layout()
    fig.savefig(Path(__file__).with_name("transform_scale.png"), dpi=110)
    write_section(SECTION, text)

if __name__ == "__main__":
    main()
