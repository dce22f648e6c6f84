"""CSTTransform at scale: write throughput, tree size and changepoint accuracy as writes accumulate.

A replay buffer with ``CSTTransform`` receives writes of 20 complete episodes each, on three domains:

* ``waypoints``: the multi-phase ``WaypointsEnv`` (visit A, then B, then the goal), from a TorchRL
  ``Collector`` (``trajs_per_batch=20``) running the scripted demonstrator with 10% random actions,
  segmented with one order-1 model per distance-to-target abstraction
  (``envs.waypoints.ABSTRACTIONS``, ``k = 50``) and merged with order 3 (4 features). Per write,
  also the share of episodes whose changepoints fall within 5 steps of the true phase switches
  (both switches found, no other changepoint).
* ``pinball``: planner demonstrations of pinball_hard_multi (both starts), the PinBall preset, order-3
  merging (256 features).
* ``ubot``: clean uBot demonstrations, the uBot preset (its six abstractions, the motor key), order-5
  merging.

Per write: steps, seconds, steps/s (wall), the process's CPU seconds and steps per CPU second (the
machine may be shared: a write waiting for a core counts in the first only), and skills in the tree. The prior is the library's default (the
data-set prior of the first write) for Waypoints, the preset's for PinBall and uBot.

Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_transform.py [--domains waypoints,pinball,ubot]
[--writes 10] [--prior data|fixed|pinball|S2,U,V] [--no-write]``; it prints a table, replaces the
"## CSTTransform at scale" section of benchmarks/RESULTS.md and writes
``benchmarks/transform_scale.png`` (tree size and write time against episodes written, a line a domain).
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
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cst_torchrl.basis import Abstraction, Model  # noqa: E402
from cst_torchrl.changepoint import ChangepointDetector  # noqa: E402
from cst_torchrl.regression import EvidencePrior  # noqa: E402
from cst_torchrl.transform import CSTTransform  # noqa: E402
from envs.waypoints import ABSTRACTIONS, WaypointsEnv, scripted_action  # noqa: E402
from results import write_section  # noqa: E402

SECTION = "## CSTTransform at scale"
# "data": the library's default, the data-set prior of the first write (EvidencePrior.from_rewards);
# "fixed": EvidencePrior()'s defaults (the library's default before); PinBall's preset
PRIORS = {"data": None, "fixed": EvidencePrior(), "pinball": EvidencePrior(1e8, 100.0, 1.0)}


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


def waypoints(args, prior):
    """The transform and an iterator of ``(batch, accuracy(batch, transform, first))`` writes."""
    from torchrl.collectors import Collector

    env = WaypointsEnv(batch_size=(args.episodes,), seed=args.seed)
    models = [Model.fourier(Abstraction.from_dict(a), 1) for a in ABSTRACTIONS]
    detector = ChangepointDetector(models, expected_length=50, prior=prior)
    transform = CSTTransform(detector, merge_order=3, generator=torch.Generator().manual_seed(args.seed))
    collector = Collector(env, Demonstrator(env, 0.1, args.seed), frames_per_batch=args.episodes * env.max_steps,
                          trajs_per_batch=args.episodes, traj_format="cat", total_frames=-1)

    def writes():
        try:
            for _, batch in zip(range(args.writes), collector):
                yield batch, switch_accuracy
        finally:
            collector.shutdown()

    return transform, writes()


def concatenated(trajs: list[TensorDict], keys: list) -> TensorDict:
    """Whole trajectories as one flat write, ``("next", "done")`` true at each one's last step."""
    parts = []
    for td in trajs:
        done = torch.zeros(td.shape[0], 1, dtype=torch.bool)
        done[-1] = True
        part = TensorDict({k: td.get(k) for k in keys}, batch_size=td.shape[:1])
        parts.append(part.set(("next", "done"), done))
    return torch.cat(parts)


def demonstrations(args, name: str):
    """The transform and writes of ``args.episodes`` demonstrations each, from one generation."""
    n = args.episodes * args.writes
    if name == "pinball":
        from envs.pinball import demonstrate

        trajs = demonstrate("pinball_hard_multi", n_per_start=n // 2, seed=args.seed, dtype=torch.float64).trajectories
        transform = CSTTransform("pinball", merge_order=3, generator=torch.Generator().manual_seed(args.seed))
        keys = ["observation", "action", ("next", "reward")]
    else:
        from envs.ubot import generate_demonstrations

        trajs = generate_demonstrations(n, seed=args.seed)
        transform = CSTTransform("ubot", merge_order=5, motor_key="motor", action_key=None,
                                 generator=torch.Generator().manual_seed(args.seed))
        keys = ["observation", "motor", ("next", "reward")]
    batches = [concatenated(trajs[i : i + args.episodes], keys) for i in range(0, n, args.episodes)]
    return transform, ((b, None) for b in batches)


def run(name: str, transform: CSTTransform, writes) -> list[dict]:
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    rb = ReplayBuffer(storage=LazyTensorStorage(2_000_000), transform=transform)
    rows = []
    for w, (batch, accuracy) in enumerate(writes):
        first = len(transform.chains)
        t0, c0 = time.perf_counter(), time.process_time()
        rb.extend(batch)
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
        rows.append(dict(write=w + 1, steps=batch.shape[0], seconds=dt, cpu=cpu, skills=len(transform.tree),
                         accuracy=None if accuracy is None else accuracy(batch, transform, first)))
        r = rows[-1]
        acc = "" if r["accuracy"] is None else f", changepoints within 5 steps in {100 * r['accuracy']:.0f}% of episodes"
        print(f"{name} write {r['write']}: {r['steps']} steps in {dt:.1f} s ({r['steps'] / dt:,.0f} steps/s; "
              f"{cpu:.2f} CPU s, {r['steps'] / cpu:,.0f} steps a CPU second), "
              f"{r['skills']} skills{acc}", flush=True)
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--domains", default="waypoints,pinball,ubot")
    ap.add_argument("--writes", type=int, default=10)
    ap.add_argument("--episodes", type=int, default=20, help="episodes per write")
    ap.add_argument("--prior", default="data", help=f"Waypoints' prior: {sorted(PRIORS)} or WEIGHT_VAR,U,V")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    prior = PRIORS[args.prior] if args.prior in PRIORS else EvidencePrior(*map(float, args.prior.split(",")))
    results, priors = {}, {}
    for name in args.domains.split(","):
        transform, writes = waypoints(args, prior) if name == "waypoints" else demonstrations(args, name)
        results[name] = run(name, transform, writes)
        priors[name] = transform.detector.prior
    u = platform.uname()
    lines = [SECTION, "",
             f"`OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_transform.py --domains {args.domains} "
             f"--writes {args.writes} --prior {args.prior}`, {datetime.date.today().isoformat()}; "
             f"`{u.system} {u.release} {u.machine}`, nproc {os.cpu_count()}, torch {torch.__version__}; load average "
             f"at the end {os.getloadavg()[0]:.1f}. "
             f"{args.episodes} episodes a write (module docstring); priors: "
             + "; ".join(f"{k} {v}" for k, v in priors.items()) + ".", ""]
    for name, rows in results.items():
        accuracy = rows[0]["accuracy"] is not None
        lines += [f"**{name}**", "", "| write | steps | seconds | steps/s | CPU seconds | steps / CPU s | skills in the tree |"
                  + (" episodes with the true switches (+-5 steps) |" if accuracy else ""),
                  "|---:|---:|---:|---:|---:|---:|---:|" + ("---:|" if accuracy else "")]
        lines += [f"| {r['write']} | {r['steps']:,} | {r['seconds']:.2f} | {r['steps'] / r['seconds']:,.0f} | {r['cpu']:.2f} | "
                  f"{r['steps'] / r['cpu']:,.0f} | {r['skills']} |"
                  + (f" {100 * r['accuracy']:.0f}% |" if accuracy else "") for r in rows]
        rates = sorted(r["steps"] / r["seconds"] for r in rows)
        cpu_rates = sorted(r["steps"] / r["cpu"] for r in rows)
        later = sorted(r["steps"] / r["seconds"] for r in rows[1:]) or rates
        lines += ["", f"Median {rates[len(rates) // 2]:,.0f} steps/s ({cpu_rates[len(rates) // 2]:,.0f} a CPU second; "
                  f"{later[len(later) // 2]:,.0f} steps/s over the writes after the first, whose time includes compiling "
                  f"the kernels where their cache is cold); the last write costs "
                  f"{rows[-1]['seconds'] / rows[0]['seconds']:.2f}x the first; {rows[-1]['skills']} skills after "
                  f"{args.episodes * len(rows)} episodes.", ""]
    text = "\n".join(lines)
    print(text)
    if args.no_write:
        return
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9, 3.4))
    ax1, ax2 = fig.subplots(1, 2)
    for name, rows in results.items():
        episodes = [args.episodes * r["write"] for r in rows]
        ax1.plot(episodes, [r["skills"] for r in rows], "o-", label=name)
        ax2.plot(episodes, [r["seconds"] for r in rows], "o-", label=name)
    ax1.set(xlabel="episodes written", ylabel="skills in the tree", title="tree size")
    ax2.set(xlabel="episodes written", ylabel="seconds", title="time of each write")
    for ax in (ax1, ax2):
        ax.legend()
    fig.tight_layout()
    fig.savefig(Path(__file__).with_name("transform_scale.png"), dpi=110)
    write_section(SECTION, text)


if __name__ == "__main__":
    main()
