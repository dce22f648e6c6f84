"""Does the online detector find the exact MAP segmentation on real demonstrations?

For each domain's preset, the particle filter at several particle counts (M kept, N trigger;
``exact_below=0``, whatever the preset says) against the exact DP (``exact_map_segmentation``, with the motor constraint for uBot) on real demonstrations:
PinBall planner demonstrations of pinball_hard_multi (seeds 1..P, one per start) and clean uBot
demonstrations (``envs.ubot.generate_demonstrations``). A miss is a segmentation other than the
DP's; its gap is the DP's log-probability minus the detector's (nats). Detector and DP run through
both backends in the same run (``"torch"``: the block recursion and the torch DP; ``"numba"``: the
compiled kernels), each backend's detector against its own DP; the DPs' segmentations are checked equal.

Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_map.py`` (``--quick``: fewer
demonstrations; ``--no-write``: leave RESULTS.md alone). It prints a table and replaces the
"## Exact MAP on demonstrations" section of benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cst_torchrl.changepoint import exact_map_segmentation  # noqa: E402
from cst_torchrl.presets import load_preset  # noqa: E402
from results import write_section  # noqa: E402

SECTION = "## Exact MAP on demonstrations"


def pinball_demos(pairs: int) -> list[dict]:
    from envs.pinball import demonstrate

    out = []
    for seed in range(1, pairs + 1):
        for td in demonstrate("pinball_hard_multi", n_per_start=1, seed=seed, dtype=torch.float64).trajectories:
            out.append(dict(observation=td["observation"], reward=td["next", "reward"].reshape(-1), motor=None))
    return out


def ubot_demos(n: int) -> list[dict]:
    from envs.ubot import generate_demonstrations

    return [dict(observation=td["observation"].double(), reward=td["next", "reward"].reshape(-1).double(),
                 motor=td["motor"]) for td in generate_demonstrations(n, seed=0)]


BACKENDS = ("torch", "numba")


def exact_maps(preset, demos: list[dict], kw: dict) -> tuple[dict, dict]:
    """Per backend: the DP's ``(path, log_prob)`` of every demonstration and its median time."""
    exact, dp = {}, {}
    for backend in BACKENDS:
        exact_map_segmentation(list(preset.models), demos[0]["observation"][:20], demos[0]["reward"][:20],
                               backend=backend, **kw)  # warm-up (the kernels' compile or cache load)
        exact[backend], times = [], []
        for d in demos:
            t0 = time.perf_counter()
            exact[backend].append(exact_map_segmentation(list(preset.models), d["observation"], d["reward"],
                                                         motor=d["motor"], backend=backend, **kw))
            times.append(time.perf_counter() - t0)
        dp[backend] = statistics.median(times)
    if [p for p, _ in exact["torch"]] != [p for p, _ in exact["numba"]]:
        raise AssertionError("the two backends' exact DPs disagree")
    return exact, dp


def compare(preset_name: str, demos: list[dict], counts: list[tuple[int, int]]) -> tuple[list[dict], dict]:
    """Per particle count and backend: misses, their gaps, the detector's time; and each DP's median time."""
    preset = load_preset(preset_name)
    kw = dict(gamma=preset.detector_kw.get("gamma", 1.0), expected_length=preset.detector_kw.get("expected_length", 100.0),
              prior=preset.prior)
    exact, dp = exact_maps(preset, demos, kw)
    rows = []
    for m, n in counts:
        row = dict(M=m, N=n)
        for backend in BACKENDS:
            # the particle filter itself
            det = preset.detector(num_kept=m, max_particles=n, exact_below=0, backend=backend)
            gaps, t0 = [], time.perf_counter()
            for k, (d, (path, log_prob)) in enumerate(zip(demos, exact[backend])):
                chain = det.segment(d["observation"], d["reward"], motor=d["motor"],
                                    generator=torch.Generator().manual_seed(k))
                if [(s.start, s.model) for s in chain] != path:
                    gaps.append(log_prob - chain.log_prob)
            row[backend] = dict(misses=len(gaps), max_gap=max(gaps, default=0.0),
                                seconds=(time.perf_counter() - t0) / len(demos))
        rows.append(row)
    return rows, dp


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    domains = [
        ("pinball", pinball_demos(3 if args.quick else 12), [(30, 50), (60, 100), (120, 200)]),
        ("ubot", ubot_demos(6 if args.quick else 24), [(30, 60), (60, 120), (120, 240)]),
    ]
    u = platform.uname()
    lines = [SECTION, "",
             f"`OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_map.py{' --quick' if args.quick else ''}`, "
             f"{datetime.date.today().isoformat()}; `{u.system} {u.release} {u.machine}`, nproc {os.cpu_count()}, "
             f"torch {torch.__version__}. The detector (each preset's settings, at several particle counts) against "
             "the exact DP; a miss is any other segmentation, its gap the DP's log-probability minus the detector's "
             "(negative: the detector reports more than the MAP, rounding in its evidences). Each cell: torch / numba "
             "(the same run; each backend's detector against its own DP, the two DPs' segmentations equal).",
             "", "| preset | demonstrations (lengths) | M, N | misses | largest gap (nats) | detector s/demo | exact DP s/demo |",
             "|---|---|---|---:|---:|---:|---:|"]
    for name, demos, counts in domains:
        rows, dp = compare(name, demos, counts)
        lengths = [d["observation"].shape[0] for d in demos]
        for r in rows:
            t, n = r["torch"], r["numba"]
            lines.append(f"| {name} | {len(demos)} ({min(lengths)}-{max(lengths)} steps) | {r['M']}, {r['N']} | "
                         f"{t['misses']} / {n['misses']} | {t['max_gap']:.2f} / {n['max_gap']:.2f} | "
                         f"{t['seconds']:.3f} / {n['seconds']:.4f} | {dp['torch']:.3f} / {dp['numba']:.4f} |")
            print(lines[-1], flush=True)
    text = "\n".join(lines) + "\n"
    print(text)
    if not args.no_write:
        write_section(SECTION, text)


if __name__ == "__main__":
    main()
