"""PinBall speed benchmark, and the plain scalar reference of the dynamics (one ball, Python floats).

``ScalarPinBall`` is the one reference implementation: the tests import it from here to check that
the batched torch physics gives the same trajectories.

Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_pinball.py`` (``--quick`` for a short run).
It prints a table and appends a "## PinBall" section to benchmarks/RESULTS.md.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from envs.pinball.layout import load_layout  # noqa: E402
from envs.pinball.physics import DRAG, GOAL_REWARD, IMPULSES, KAPPA2, SUBSTEPS, edge_table  # noqa: E402


class ScalarPinBall:
    """The dynamics of DYNAMICS.md for one ball, as plain loops over polygons and edges."""

    def __init__(self, layout):
        self.layout = load_layout(layout)
        self.r = self.layout.ball_radius
        self.edges = edge_table(self.layout)
        self.boxes = [
            (min(p[0] for p in q), max(p[0] for p in q), min(p[1] for p in q), max(p[1] for p in q))
            for q in self.layout.polygons
        ]

    def _polygon_effect(self, k, x, y, vx, vy):
        """``None`` if polygon ``k`` is not hit, else the velocity it gives."""
        r = self.r
        minx, maxx, miny, maxy = self.boxes[k]
        if x - r > maxx or x + r < minx or y - r > maxy or y + r < miny:
            return None
        hits = []
        for p1x, p1y, dx, dy, dd, ex, ey in self.edges[k]:
            t = ((x - p1x) * dx + (y - p1y) * dy) / dd
            t = min(max(t, 0.0), 1.0)
            ux = p1x + t * dx - x
            uy = p1y + t * dy - y
            uu = ux * ux + uy * uy
            if uu > r * r:
                continue
            dot = ux * vx + uy * vy
            if dot >= 0 or dot * dot <= KAPPA2 * uu * (vx * vx + vy * vy):
                hits.append((ex, ey))
        if not hits:
            return None
        if len(hits) > 1:
            return -vx, -vy
        ex, ey = hits[0]
        k2 = 2 * (vx * ex + vy * ey)
        return k2 * ex - vx, k2 * ey - vy

    def step(self, state, action):
        """``state`` = (x, y, xdot, ydot) floats; returns ``(next_state, reward, goal)``."""
        x, y, vx, vy = state
        r = self.r
        xc, yc = IMPULSES[action]
        vx = min(max(vx + xc / 5, -1.0), 1.0)
        vy = min(max(vy + yc / 5, -1.0), 1.0)
        (tx, ty), tr2 = self.layout.target, self.layout.target_radius * self.layout.target_radius
        for j in range(SUBSTEPS):
            x += vx * r / 20
            y += vy * r / 20
            effects = [e for k in range(len(self.edges)) if (e := self._polygon_effect(k, x, y, vx, vy))]
            if len(effects) == 1:
                vx, vy = effects[0]
                if j == SUBSTEPS - 1:
                    x += vx * r / 20
                    y += vy * r / 20
            elif len(effects) > 1:
                vx, vy = -vx, -vy
            if (x - tx) * (x - tx) + (y - ty) * (y - ty) < tr2:
                return (x, y, vx, vy), GOAL_REWARD, True
        vx *= DRAG
        vy *= DRAG
        out = False
        if x > 1:
            x, out = 0.95, True
        elif x < 0:
            x, out = 0.05, True
        if y > 1:
            y, out = 0.95, True
        elif y < 0:
            y, out = 0.05, True
        if out:
            vx = vy = 0.0
        return (x, y, vx, vy), (-1.0 if action == 4 else -5.0), False


def _median_time(fn, repeats: int) -> float:
    import statistics
    import time

    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench_batched(sizes, steps: int, repeats: int) -> list[tuple[int, float, float]]:
    """``(B, env ball-actions/s, raw physics ball-actions/s)`` on pinball_hard_multi, random actions."""
    import torch
    from torchrl.envs.utils import step_mdp

    from envs.pinball import PinBallEnv, pinball_step

    rows = []
    for b in sizes:
        env = PinBallEnv("pinball_hard_multi", batch_size=(b,), seed=0)
        gen = torch.Generator().manual_seed(0)
        td = env.reset()
        for _ in range(20):  # spread the balls out from the two starts
            td = step_mdp(env.step(td.set("action", torch.randint(5, (b,), generator=gen))))
        state = {"td": td}

        def run_env():
            td = state["td"]
            for _ in range(steps):
                td = step_mdp(env.step(td.set("action", torch.randint(5, (b,), generator=gen))))
            state["td"] = td

        def run_raw():
            s = td["state"]
            for _ in range(steps):
                s, _, _ = pinball_step(env.geometry, s, torch.randint(5, (b,), generator=gen))

        rows.append((b, b * steps / _median_time(run_env, repeats), b * steps / _median_time(run_raw, repeats)))
    return rows


def profile_top_ops(b: int = 4096, steps: int = 5, top: int = 4) -> str:
    """Where the time of ``pinball_step`` goes at batch ``b``: the top ops by self CPU time."""
    import torch
    from torch.profiler import ProfilerActivity, profile

    from envs.pinball import PinBallEnv, pinball_step

    env = PinBallEnv("pinball_hard_multi", batch_size=(b,), seed=0)
    gen = torch.Generator().manual_seed(0)
    s = env.reset()["state"]
    for _ in range(20):
        s, _, _ = pinball_step(env.geometry, s, torch.randint(5, (b,), generator=gen))
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(steps):
            s, _, _ = pinball_step(env.geometry, s, torch.randint(5, (b,), generator=gen))
    events = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
    total = sum(e.self_cpu_time_total for e in events)
    calls = sum(e.count for e in events) / steps
    shares = ", ".join(f"{e.key} {100 * e.self_cpu_time_total / total:.0f}%" for e in events[:top])
    return f"{calls:.0f} profiler op events per action ({calls / 20:.0f} per sub-step), {total / steps / 1e3:.1f} ms per action; {shares}"


def bench_scalar(steps: int, repeats: int) -> float:
    """Actions per second of ``ScalarPinBall`` on pinball_hard_multi, random actions."""
    import random

    ref = ScalarPinBall("pinball_hard_multi")
    rng = random.Random(0)

    def run():
        s = (*ref.layout.starts[0], 0.0, 0.0)
        for _ in range(steps):
            s, _, goal = ref.step(s, rng.randrange(5))

    return steps / _median_time(run, repeats)


def bench_unbatched_overhead(steps: int, repeats: int) -> tuple[float, float]:
    """Seconds per action of unbatched ``env.step`` (+ step_mdp) and of the raw physics on the same actions."""
    import torch
    from torchrl.envs.utils import step_mdp

    from envs.pinball import PinBallEnv, pinball_step

    env = PinBallEnv("pinball_hard_multi", dtype=torch.float64, seed=0)
    actions = torch.randint(5, (steps,), generator=torch.Generator().manual_seed(0))
    start = env.reset()

    def run_env():
        td = start.clone()
        for a in actions:
            td = step_mdp(env.step(td.set("action", a)))

    def run_raw():
        s = start["state"].reshape(1, 4)
        for a in actions:
            s, _, _ = pinball_step(env.geometry, s, a.reshape(1))

    return _median_time(run_env, repeats) / steps, _median_time(run_raw, repeats) / steps


def bench_demonstrator(seeds) -> tuple[float, list[int]]:
    """Median seconds per solution of ``demonstrate("pinball_hard_multi")`` (both starts), and lengths."""
    import statistics
    import time

    from envs.pinball.demonstrator import demonstrate

    per_solution, lengths = [], []
    for seed in seeds:
        t0 = time.perf_counter()
        demos = demonstrate("pinball_hard_multi", n_per_start=1, seed=seed)
        per_solution.append((time.perf_counter() - t0) / len(demos))
        lengths += [len(t) for t in demos.trajectories]
    return statistics.median(per_solution), lengths


def _write_results(text: str) -> None:
    """Replace this benchmark's own "## PinBall" section of RESULTS.md, or append it."""
    path = Path(__file__).with_name("RESULTS.md")
    old = path.read_text() if path.exists() else "# Benchmark results\n"
    start = old.find("\n## PinBall\n")
    if start >= 0:
        nxt = old.find("\n## ", start + 1)
        old = old[:start] + (old[nxt:] if nxt >= 0 else "\n")
    path.write_text(old.rstrip("\n") + "\n\n" + text)


def main(argv=None) -> None:
    import argparse
    import datetime
    import os
    import platform
    import subprocess

    import torch

    parser = argparse.ArgumentParser(description="PinBall speed benchmark")
    parser.add_argument("--quick", action="store_true", help="smaller sizes, fewer repeats, one demonstrator seed")
    parser.add_argument("--no-write", action="store_true", help="do not update RESULTS.md")
    args = parser.parse_args(argv)
    repeats = 3
    sizes = [1, 16, 256, 4096] if args.quick else [1, 4, 16, 64, 256, 1024, 4096]
    rows = bench_batched(sizes, steps=10 if args.quick else 20, repeats=repeats)
    scalar = bench_scalar(100 if args.quick else 300, repeats)
    env_s, raw_s = bench_unbatched_overhead(100 if args.quick else 300, repeats)
    demo_s, lengths = bench_demonstrator([0] if args.quick else [0, 1, 2])
    prof = profile_top_ops()

    best = max(rows, key=lambda r: r[1])
    lines = [
        "## PinBall",
        "",
        f"`OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_pinball.py{' --quick' if args.quick else ''}`, "
        f"{datetime.date.today().isoformat()}; `{platform.uname().system} {platform.uname().release} "
        f"{platform.uname().machine}`, nproc {os.cpu_count()}, torch {torch.__version__}, "
        f"torch threads {torch.get_num_threads()}. Medians of {repeats} repeats; layout pinball_hard_multi, random actions.",
        "",
        "| B | env.step ball-actions/s | raw physics ball-actions/s |",
        "|---:|---:|---:|",
        *[f"| {b} | {e:,.0f} | {r:,.0f} |" for b, e, r in rows],
        "",
        f"- scalar reference (`ScalarPinBall`, one ball, Python floats): {scalar:,.0f} actions/s; "
        f"best batched env ({best[0]} balls) / scalar = {best[1] / scalar:,.0f}x",
        f"- unbatched TorchRL step: env.step + step_mdp {env_s * 1e6:,.0f} us/action, raw physics {raw_s * 1e6:,.0f} us/action "
        f"(overhead {(env_s - raw_s) * 1e6:,.0f} us)",
        f"- profile of the raw physics at B=4096 (torch.profiler): {prof}",
        f"- demonstrator (CEM MPC, both starts planned in one batch): {demo_s:.1f} s per solution (median over seeds), "
        f"lengths {lengths} actions",
        "",
    ]
    text = "\n".join(lines)
    uname = subprocess.run(["uname", "-a"], capture_output=True, text=True).stdout.strip()
    print(text + f"\nuname -a: {uname}")
    if not args.no_write:
        _write_results(text.replace("\n\n| B", f"\n\n`uname -a`: `{uname}`\n\n| B", 1))


if __name__ == "__main__":
    main()
