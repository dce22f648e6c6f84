"""Segmentation speed and memory (issues 2 and 26). Prints a table and appends it to RESULTS.md.

    python benchmarks/bench_segmentation.py            # all figures (about 3 minutes here)
    python benchmarks/bench_segmentation.py --quick    # smaller sizes, no 10^6-step run
    python benchmarks/bench_segmentation.py --no-write # leave RESULTS.md alone

Figures, each through the torch path (``backend="torch"``, the block recursion and the torch DP:
the reference) and the compiled kernels (``backend="numba"``, the default on the CPU) in the same
run: steps/s of one trajectory (1 model, order-1 Fourier in 4-D = 16 features, M=30, N=50,
T=10,000); trajectory-steps/s of 128 trajectories x 1,000 steps in one batched call (whether the
two backends give the same chains); the exact MAP DP of one 1,000-step trajectory; the speed-up
over the plain per-particle reference (same output checked); the peak memory of one 10^6-step
trajectory (default backend; a separate process, its max RSS); this machine's float64 matmul rate.
Medians over repeats, each cell as wall time and, in brackets, the process's CPU time (the machine
is shared: a single-threaded run waiting for a core counts in the first only); ratios measured in
the same run are what count.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))
from reference_detector import reference_segment  # noqa: E402  (the plain per-particle reference, a test helper)

from cst_torchrl.basis import Abstraction, Model  # noqa: E402
from cst_torchrl.changepoint import ChangepointDetector, exact_map_segmentation  # noqa: E402
from cst_torchrl.regression import EvidencePrior  # noqa: E402

FULL = Abstraction("pinball-state", (0, 1, 2, 3), (0.0, 0.0, -1.0, -1.0), (1.0, 1.0, 1.0, 1.0))
PRIOR = EvidencePrior(weight_var=1e4, u=1e2, v=1.0)


def synthetic(B: int, T: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """PinBall-like data: a ball's random walk in [0,1]^2 x [-1,1]^2, rewards -1 or -5 a step."""
    g = torch.Generator().manual_seed(seed)
    vel = torch.cumsum(0.02 * torch.randn(B, T, 2, generator=g, dtype=torch.float64), 1).clamp(-1, 1)
    pos = (0.5 + torch.cumsum(0.01 * vel, 1)).remainder(2.0)
    pos = torch.where(pos > 1, 2 - pos, pos)
    obs = torch.cat([pos, vel], -1)
    reward = torch.where(torch.rand(B, T, generator=g) < 0.6, -5.0, -1.0).double()
    return obs, reward


def detector(**kw) -> ChangepointDetector:
    return ChangepointDetector([Model.fourier(FULL, 1)], expected_length=100, num_kept=30, max_particles=50,
                               prior=PRIOR, **kw)


def timed(fn, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def medians(fn, repeats: int) -> tuple[float, float]:
    """Median wall and median CPU seconds of ``repeats`` calls (the process's CPU time: on a shared
    machine a single-threaded run waits for the CPU, which the wall time counts and this does not)."""
    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return statistics.median(wall), statistics.median(cpu)


def _rate(work: float, seconds: tuple[float, float]) -> str:
    return f"{work / seconds[0]:,.0f} ({work / seconds[1]:,.0f})"


def matmul_gflops() -> float:
    a = torch.randn(1024, 1024, dtype=torch.float64)
    a @ a
    ts = timed(lambda: a @ a, 5)
    return 2 * 1024**3 / statistics.median(ts) / 1e9


def _status_mb(field: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    return float("nan")


def peak_memory_child(T: int) -> None:
    """Peak RSS of segmenting one T-step trajectory: the whole process, and above the RSS it had
    with the data in memory (the kernel's peak counter is reset just before the call)."""
    obs, reward = synthetic(1, T)
    Path("/proc/self/clear_refs").write_text("5")  # reset VmHWM (peak RSS) to the current RSS
    base = _status_mb("VmRSS")
    t = time.perf_counter()
    chain = detector().segment(obs[0], reward[0], generator=torch.Generator().manual_seed(0))
    dt = time.perf_counter() - t
    peak = _status_mb("VmHWM")
    print(f"{peak:.1f} {peak - base:.1f} {dt:.1f} {len(chain)}")


def _chains(chains) -> list:
    return [[(c.start, c.model) for c in chain] for chain in chains]


def speed_rows(quick: bool) -> list[tuple[str, ...]]:
    """The detector and the DP through both backends: ``(figure, torch, numba, target)`` rows, each
    cell the median wall figure and, in brackets, the median CPU one."""
    T1 = 2_000 if quick else 10_000
    B, T = (64, 500) if quick else (128, 1_000)
    obs, rew = synthetic(1, T1)
    obs_b, rew_b = synthetic(B, T, seed=1)
    obs_m, rew_m = synthetic(1, 1_000, seed=2)
    single, batched, dp, chains = {}, {}, {}, {}
    for backend in ("torch", "numba"):
        det = detector(backend=backend)
        det.segment(obs[0, :200], rew[0, :200])  # warm-up (and the kernels' compile or cache load)
        single[backend] = _rate(T1, medians(lambda: det.segment(obs[0], rew[0],
                                                                generator=torch.Generator().manual_seed(0)), 3))
        batched[backend] = medians(lambda: chains.__setitem__(backend, det.segment(
            obs_b, rew_b, generator=torch.Generator().manual_seed(0))), 2 if quick or backend == "torch" else 3)
        exact_map_segmentation(det.models, obs_m[0, :50], rew_m[0, :50], prior=PRIOR, backend=backend)
        wall, cpu = medians(lambda: exact_map_segmentation(det.models, obs_m[0], rew_m[0], prior=PRIOR,
                                                           backend=backend), 3)
        dp[backend] = f"{wall:.3f} ({cpu:.3f})"
    same = sum(a == b for a, b in zip(_chains(chains["torch"]), _chains(chains["numba"])))
    return [
        (f"one trajectory, T={T1}: steps/s", single["torch"], single["numba"], ">= 20,000"),
        (f"{B} x {T} batched: trajectory-steps/s", _rate(B * T, batched["torch"]), _rate(B * T, batched["numba"]),
         ">= 100,000"),
        ("  the same chains, numba as torch", "", f"{same} / {B}", f"{B} / {B}"),
        ("exact MAP DP, T=1000, 16 features: s", dp["torch"], dp["numba"], "<= 0.05"),
        ("  at ~75 kflop a trajectory-step: GFLOP/s (wall)", f"{75_000 * B * T / batched['torch'][0] / 1e9:.2f}",
         f"{75_000 * B * T / batched['numba'][0] / 1e9:.2f}", f"matmul peak here {matmul_gflops():.1f}"),
    ]


def reference_rows(quick: bool) -> list[tuple[str, ...]]:
    """The plain per-particle reference against both backends (the same output checked)."""
    Tr = 600 if quick else 2_000
    obs_r, rew_r = synthetic(1, Tr, seed=2)
    t = time.perf_counter()
    ref_path, ref_lp = reference_segment(detector().models, obs_r[0], rew_r[0], expected_length=100, num_kept=30,
                                         max_particles=50, prior=PRIOR, generator=torch.Generator().manual_seed(7))
    t_ref = time.perf_counter() - t
    speed, same = {}, {}
    for backend in ("torch", "numba"):
        det = detector(backend=backend)
        ts = timed(lambda: det.segment(obs_r[0], rew_r[0], generator=torch.Generator().manual_seed(7)), 3)
        chain = det.segment(obs_r[0], rew_r[0], generator=torch.Generator().manual_seed(7))
        same[backend] = [(s.start, s.model) for s in chain] == ref_path and abs(chain.log_prob - ref_lp) < 1e-6
        speed[backend] = f"{t_ref / statistics.median(ts):.1f}x"
    return [(f"plain reference, T={Tr}: steps/s", f"{Tr / t_ref:,.0f}", "", "baseline"),
            (f"  speed-up of the detector (same output: {same['torch']} / {same['numba']})", speed["torch"],
             speed["numba"], ">= 10x")]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument("--peak-child", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.peak_child:
        peak_memory_child(args.peak_child)
        return
    threads = torch.get_num_threads()
    rows = speed_rows(args.quick) + reference_rows(args.quick)
    if not args.quick:
        out = subprocess.run([sys.executable, __file__, "--peak-child", "1000000"], capture_output=True,
                             text=True, check=True).stdout.split()
        rows.append(("one 10^6-step trajectory (numba): peak RSS MB (above the data)", "", f"{out[0]} ({out[1]})",
                     "< 500"))
        rows.append(("  its time s / segments", "", f"{out[2]} / {out[3]}", ""))

    width = max(len(r[0]) for r in rows)
    lines = [f"| {'figure':{width}} | torch | numba | target |", f"|{'-' * (width + 2)}|------:|------:|--------|"]
    lines += [f"| {a:{width}} | {b} | {c} | {d} |" for a, b, c, d in rows]
    stamp = (f"{datetime.date.today()} · {platform.node()} · {platform.processor() or platform.machine()} · "
             f"torch {torch.__version__} · {threads} threads · load average {os.getloadavg()[0]:.1f} on "
             f"{os.cpu_count()} cores{' · quick' if args.quick else ''}")
    text = "\n".join(lines)
    print(stamp)
    print(text)
    if args.no_write:
        return
    cmd = f"OMP_NUM_THREADS=1 python benchmarks/bench_segmentation.py{' --quick' if args.quick else ''}"
    results = HERE / "RESULTS.md"
    prev = results.read_text() if results.exists() else "# Benchmark results\n"
    results.write_text(prev.rstrip() + f"\n\n## Segmentation ({stamp})\n\n`{cmd}`\n\n{text}\n")


if __name__ == "__main__":
    main()
