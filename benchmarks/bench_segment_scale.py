"""Segmenting a large demonstration set through the engine (issue 26): throughput and memory.

``--count`` (default 10^5) PinBall-like trajectories of ``--steps`` (default 200) steps
(``bench_segmentation.synthetic``: a ball's random walk in [0,1]^2 x [-1,1]^2, rewards -1 or -5 a
step) are segmented with the PinBall preset (one order-1 Fourier model over the full state, 16
features; trajectories under 1,000 steps take the exact MAP, the DP, as the preset's
demonstrations do) in one ``ChangepointDetector.segment(..., engine=EngineConfig(workers=N))``
call on ``--workers`` (default 2) spawned local processes, through :mod:`cst_torchrl.engine`: the
set split into parts, the parts' chains sent back as arrays and rebuilt here.

Reported: wall time and throughput (trajectory-steps/s) of the whole call (the workers' start,
the transfers and the rebuilding of the chains included), the same for a warm second call on a
slice (the workers kept), the in-process rate on a slice for comparison (and the check that its
chains are the engine's), and the peak resident memory of each worker (``VmHWM``) and of this
process (``ru_maxrss``). With ``--count`` below 10^5 the 10^5 figure is extrapolated from the
warm rate, and the table says so.

Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_segment_scale.py [--count 100000]
[--steps 200] [--workers 2] [--compare 2000]``; it prints a markdown section for
benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import resource
import sys
import time
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

from bench_segmentation import synthetic  # noqa: E402

from cst_torchrl import engine  # noqa: E402
from cst_torchrl.engine import EngineConfig  # noqa: E402
from cst_torchrl.presets import load_preset  # noqa: E402

FULL = 100_000


def vm_hwm_mb(pid: int) -> float:
    """Peak resident memory of process ``pid`` (Linux ``/proc/<pid>/status`` ``VmHWM``), MB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` so far (Linux ``/proc/<pid>/stat``)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def same(a, b) -> bool:
    return all(x.to_dict() == y.to_dict() and all(torch.equal(s.stats.A, t.stats.A) for s, t in zip(x, y))
               for x, y in zip(a, b)) and len(a) == len(b)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=FULL, help="trajectories (default 10^5)")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--compare", type=int, default=2000, help="trajectories of the in-process and warm runs")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    det = load_preset("pinball").detector()
    eng = EngineConfig(workers=args.workers)
    N, T = args.count, args.steps
    t0 = time.perf_counter()
    obs, reward = synthetic(N, T, seed=0)
    print(f"{N:,} trajectories x {T} steps generated in {time.perf_counter() - t0:.0f} s", flush=True)
    lengths = torch.full((N,), T)

    t0, c0 = time.perf_counter(), time.process_time()
    chains = det.segment(obs, reward, lengths=lengths, generator=torch.Generator().manual_seed(0), engine=eng)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    peaks = [vm_hwm_mb(p) for p in engine.kept_workers()]
    busy = [cpu_seconds(p) for p in engine.kept_workers()]  # the workers' CPU: were the cores theirs?
    segments = sum(len(c) for c in chains)
    print(f"engine, cold: {wall:.1f} s, {N * T / wall:,.0f} trajectory-steps/s; this process {cpu:.1f} s CPU; "
          f"{segments / N:.2f} segments a trajectory; worker peaks {[round(p) for p in peaks]} MB, CPU "
          f"{[round(b) for b in busy]} s", flush=True)
    del chains

    n = min(args.compare, N)
    # the warm rate: the kept workers again, on a slice (the same seeds as the first n of the full call)
    sub_obs, sub_rew, sub_len = obs[:n].clone(), reward[:n].clone(), lengths[:n]
    t0 = time.perf_counter()
    there = det.segment(sub_obs, sub_rew, lengths=sub_len, generator=torch.Generator().manual_seed(1), engine=eng)
    warm = time.perf_counter() - t0
    peaks = [vm_hwm_mb(p) for p in engine.kept_workers()] or peaks
    engine.shutdown()
    t0, c0 = time.perf_counter(), time.process_time()
    here = det.segment(sub_obs, sub_rew, lengths=sub_len, generator=torch.Generator().manual_seed(1))
    local, local_cpu = time.perf_counter() - t0, time.process_time() - c0
    ok = same(here, there)
    print(f"engine, warm, {n:,} trajectories: {warm:.1f} s ({n * T / warm:,.0f} steps/s); in-process: {local:.1f} s "
          f"({n * T / local:,.0f} steps/s, {n * T / local_cpu:,.0f} a CPU second); same chains: {ok}", flush=True)
    parent = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    u = platform.uname()
    load = os.getloadavg()
    lines = [f"## Segmenting a large demonstration set ({datetime.date.today().isoformat()})", "",
             f"`OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_segment_scale.py --count {N} --steps {T} "
             f"--workers {args.workers} --compare {args.compare}`; `{u.system} {u.release} {u.machine}`, nproc "
             f"{os.cpu_count()}, torch {torch.__version__}; load average at the end {load[0]:.1f} / {load[1]:.1f} / "
             f"{load[2]:.1f} (the machine is shared). {N:,} PinBall-like trajectories of {T} steps "
             f"(`bench_segmentation.synthetic`), the PinBall preset (16 features; the exact MAP under 1,000 steps), "
             f"one `ChangepointDetector.segment(..., engine=EngineConfig(workers={args.workers}))` call: "
             f"{args.workers} spawned processes.", "",
             "| run | trajectories | seconds | trajectory-steps/s |", "|---|---:|---:|---:|",
             f"| engine, cold (workers' start, transfers and rebuilding the chains included) | {N:,} | {wall:.1f} | "
             f"{N * T / wall:,.0f} |",
             f"| engine, warm (the kept workers) | {n:,} | {warm:.1f} | {n * T / warm:,.0f} |",
             f"| in this process, one thread | {n:,} | {local:.1f} | {n * T / local:,.0f} |", "",
             f"The workers' CPU time in the cold call: {', '.join(f'{b:,.0f} s' for b in busy)} of its {wall:,.0f} s "
             f"({', '.join(f'{100 * b / wall:.0f}%' for b in busy)} of a core each: the rest they waited for a core, or "
             f"for work). Peak resident memory: {', '.join(f'{p:,.0f} MB' for p in peaks)} per worker, {parent:,.0f} MB this "
             f"process (the set itself: {obs.numel() * 8 / 2**20 + reward.numel() * 8 / 2**20:,.0f} MB). The warm "
             f"call's chains equal the in-process ones: {ok}. {segments / N:.2f} segments a trajectory."]
    if N < FULL:
        lines += ["", f"Scaled run: {N:,} of {FULL:,} trajectories; at the warm rate the full set would take about "
                  f"{FULL * T / (n * T / warm):.0f} s (extrapolated, not measured)."]
    print("\n".join(lines))


if __name__ == "__main__":
    main()
