"""PinBall speed benchmark, and the two plain baselines it measures the compiled kernel against.

- ``ScalarPinBall`` (``envs.pinball.reference``): the scalar reference of the dynamics (one ball,
  Python floats, loops over polygons and edges). The tests check the kernel against it; every
  figure is also given as a ratio to its speed.
- ``TensorPinBall``: the same dynamics as float64 torch ops over all balls, one set of ops per
  sub-step (the library's physics before the kernel), the batched baseline.

Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_pinball.py`` (``--quick`` for a short run,
``--no-write`` to leave RESULTS.md alone). It prints a table and replaces the "## PinBall" section
of benchmarks/RESULTS.md.
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from envs.pinball.kernel import DRAG, GOAL_REWARD, IMPULSES, KAPPA2, NONE_ACTION, SUBSTEPS, edge_table  # noqa: E402
from envs.pinball.layout import load_layout  # noqa: E402
from envs.pinball.reference import ScalarPinBall  # noqa: E402
from results import write_section  # noqa: E402

LAYOUT = "pinball_hard_multi"


class TensorPinBall:
    """The dynamics as float64 torch ops over all balls, one set of ops per sub-step (the library's
    physics before the compiled kernel): the batched baseline. ``edges [7, P, Emax]`` (padded edges
    repeat a real one), ``edge_mask [P, Emax]``, ``box [4, P]``, ``impulse [2, 5]``.

    Broad phase (exact): once per action, the (ball, edge) pairs that can come within ``r`` in
    the action's reach ``r (1 + |v|)``; the sub-steps test only those.
    """

    def __init__(self, layout, device="cpu"):
        layout = load_layout(layout)
        table = edge_table(layout)
        emax = max((len(rows) for rows in table), default=1)
        padded = [rows + [rows[0]] * (emax - len(rows)) for rows in table]
        f64 = dict(dtype=torch.float64, device=device)
        self.edges = torch.tensor(padded, **f64).reshape(len(table), emax, 7).permute(2, 0, 1).contiguous()
        self.edge_mask = torch.tensor(
            [[k < len(rows) for k in range(emax)] for rows in table], dtype=torch.bool, device=device
        ).reshape(len(table), emax)
        self.box = torch.tensor(
            [
                [min(p[0] for p in poly) for poly in layout.polygons],
                [max(p[0] for p in poly) for poly in layout.polygons],
                [min(p[1] for p in poly) for poly in layout.polygons],
                [max(p[1] for p in poly) for poly in layout.polygons],
            ],
            **f64,
        )
        self.impulse = torch.tensor([[xc / 5 for xc, _ in IMPULSES], [yc / 5 for _, yc in IMPULSES]], **f64)
        self.r = layout.ball_radius
        self.target = layout.target
        self.target_r2 = layout.target_radius * layout.target_radius

    def _candidates(geom, x, y, vx, vy, active):
        """Broad phase for one action: the edges a ball may touch during its 20 sub-steps.

        A ball whose start centre is farther than ``r * (1 + |v|)`` from an edge cannot come within
        ``r`` of it in this action. Returns, for ``C`` candidate edges grouped into ``G`` (ball,
        polygon) pairs: ``ball [G]``, ``group [C]`` (its pair), ``edges [7, C]``, ``box [4, C]``.
        """
        r = geom.r
        minx, maxx, miny, maxy = geom.box
        reach = r * (1.0 + torch.sqrt(vx * vx + vy * vy)) + 1e-9
        xc, yc, rc = x.unsqueeze(-1), y.unsqueeze(-1), reach.unsqueeze(-1)
        near = (xc - rc <= maxx) & (xc + rc >= minx) & (yc - rc <= maxy) & (yc + rc >= miny)
        bi, pi = (near & active.unsqueeze(-1)).nonzero(as_tuple=True)
        edges = geom.edges.index_select(1, pi)
        p1x, p1y, dx, dy, dd = edges[:5]
        cx, cy = x.index_select(0, bi).unsqueeze(-1), y.index_select(0, bi).unsqueeze(-1)
        t = (((cx - p1x) * dx + (cy - p1y) * dy) / dd).clamp(0.0, 1.0)
        ux, uy = p1x + t * dx - cx, p1y + t * dy - cy
        rk = reach.index_select(0, bi).unsqueeze(-1)
        close = (ux * ux + uy * uy <= rk * rk) & geom.edge_mask.index_select(0, pi)
        pair, slot = close.nonzero(as_tuple=True)
        used, group = torch.unique_consecutive(pair, return_inverse=True)
        flat = edges.reshape(7, -1).index_select(1, pair * close.shape[1] + slot)
        return bi.index_select(0, used), group, flat, geom.box.index_select(1, pi.index_select(0, pair))

    def step(geom, state, action, active=None):
        """One action for ``N`` balls: ``state [N, 4]`` float64, ``action [N]``, ``active [N]`` bool;
        returns ``(next_state [N, 4], goal [N] bool, reward [N])``, as ``pinball_step``."""
        n = state.shape[0]
        r = geom.r
        if active is None:
            active = torch.ones(n, dtype=torch.bool, device=state.device)
        x, y, vx, vy = state.unbind(-1)
        ix, iy = geom.impulse.index_select(1, action)
        vx = torch.where(active, (vx + ix).clamp(-1.0, 1.0), vx)
        vy = torch.where(active, (vy + iy).clamp(-1.0, 1.0), vy)

        gball, group, (p1x, p1y, dx, dy, dd, ex, ey), (bminx, bmaxx, bminy, bmaxy) = geom._candidates(x, y, vx, vy, active)
        n_groups, eball = gball.numel(), gball.index_select(0, group)
        moving = active.clone()
        goal = torch.zeros_like(active)
        tx, ty = geom.target
        for j in range(SUBSTEPS):
            x = torch.where(moving, x + vx * r / 20, x)
            y = torch.where(moving, y + vy * r / 20, y)
            if n_groups:
                # narrow phase on candidate edges: bounding box, closest point, contact, moving toward
                cx, cy, cvx, cvy = (v.index_select(0, eball) for v in (x, y, vx, vy))
                inbox = (cx - r <= bmaxx) & (cx + r >= bminx) & (cy - r <= bmaxy) & (cy + r >= bminy) & moving.index_select(0, eball)
                t = (((cx - p1x) * dx + (cy - p1y) * dy) / dd).clamp(0.0, 1.0)
                ux = p1x + t * dx - cx
                uy = p1y + t * dy - cy
                uu = ux * ux + uy * uy
                dot = ux * cvx + uy * cvy
                toward = (dot >= 0) | (dot * dot <= KAPPA2 * uu * (cvx * cvx + cvy * cvy))
                hit = (uu <= r * r) & toward & inbox
                # per (ball, polygon): one edge -> mirror reflection on its unit direction e; a corner -> -v
                n_edges = torch.zeros(n_groups, dtype=torch.int64, device=x.device).index_add_(0, group, hit.long())
                sex = x.new_zeros(n_groups).index_add_(0, group, torch.where(hit, ex, 0.0))
                sey = x.new_zeros(n_groups).index_add_(0, group, torch.where(hit, ey, 0.0))
                gvx, gvy = vx.index_select(0, gball), vy.index_select(0, gball)
                ve2 = 2 * (gvx * sex + gvy * sey)
                poly_hit, corner = n_edges > 0, n_edges >= 2
                effx = torch.where(poly_hit, torch.where(corner, -gvx, ve2 * sex - gvx), 0.0)
                effy = torch.where(poly_hit, torch.where(corner, -gvy, ve2 * sey - gvy), 0.0)
                # per ball: one polygon -> its effect; more than one -> -v
                n_poly = torch.zeros(n, dtype=torch.int64, device=x.device).index_add_(0, gball, poly_hit.long())
                single, multi = n_poly == 1, n_poly > 1
                vx = torch.where(single, x.new_zeros(n).index_add_(0, gball, effx), torch.where(multi, -vx, vx))
                vy = torch.where(single, y.new_zeros(n).index_add_(0, gball, effy), torch.where(multi, -vy, vy))
                if j == SUBSTEPS - 1:
                    x = torch.where(single, x + vx * r / 20, x)
                    y = torch.where(single, y + vy * r / 20, y)
            gx, gy = x - tx, y - ty
            reached = moving & (gx * gx + gy * gy < geom.target_r2)
            goal = goal | reached
            moving = moving & ~reached

        vx = torch.where(moving, vx * DRAG, vx)
        vy = torch.where(moving, vy * DRAG, vy)
        stop = moving & ((x > 1) | (x < 0) | (y > 1) | (y < 0))
        x = torch.where(moving & (x > 1), 0.95, torch.where(moving & (x < 0), 0.05, x))
        y = torch.where(moving & (y > 1), 0.95, torch.where(moving & (y < 0), 0.05, y))
        vx = torch.where(stop, 0.0, vx)
        vy = torch.where(stop, 0.0, vy)
        step_cost = torch.where(action == NONE_ACTION, -1.0, -5.0).to(state.dtype)
        reward = torch.where(goal, GOAL_REWARD, torch.where(active, step_cost, 0.0))
        return torch.stack((x, y, vx, vy), -1), goal, reward


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _spread_states(b: int, gen: torch.Generator) -> torch.Tensor:
    """``[b, 4]`` states 20 random actions away from the layout's starts (balls spread out)."""
    from envs.pinball import Geometry, pinball_step

    lay = load_layout(LAYOUT)
    geom = Geometry(lay)
    s = torch.tensor([[*lay.starts[k % len(lay.starts)], 0.0, 0.0] for k in range(b)], dtype=torch.float64)
    for _ in range(20):
        s, _, _ = pinball_step(geom, s, torch.randint(5, (b,), generator=gen))
    return s


def bench_batched(sizes, steps: int, repeats: int) -> list[tuple[int, float, float, float]]:
    """Per batch size ``B``: ball-actions/s of ``PinBallEnv.step`` (+ ``step_mdp``), of the raw
    kernel (``pinball_step``) and of ``TensorPinBall``; random actions, fresh each step."""
    from torchrl.envs.utils import step_mdp

    from envs.pinball import Geometry, PinBallEnv, pinball_step

    geom, tensor = Geometry(load_layout(LAYOUT)), TensorPinBall(LAYOUT)
    rows = []
    for b in sizes:
        gen = torch.Generator().manual_seed(0)
        start = _spread_states(b, gen)
        env = PinBallEnv(LAYOUT, batch_size=(b,), dtype=torch.float64, seed=0)
        state = {"td": env.reset_to(start)}

        def run_env():
            td = state["td"]
            for _ in range(steps):
                td = step_mdp(env.step(td.set("action", torch.randint(5, (b,), generator=gen))))
            state["td"] = td

        def run(step, finals):
            def go():
                s, g = start, torch.Generator().manual_seed(b)
                for _ in range(steps):
                    s, _, _ = step(s, torch.randint(5, (b,), generator=g))
                finals.append(s)
            return go

        finals = {"kernel": [], "tensor": []}
        t_env = _median_time(run_env, repeats)
        t_kernel = _median_time(run(lambda s, a: pinball_step(geom, s, a), finals["kernel"]), repeats)
        t_tensor = _median_time(run(tensor.step, finals["tensor"]), repeats)
        if not torch.equal(finals["kernel"][-1], finals["tensor"][-1]):  # the baseline computes what the kernel does
            raise AssertionError(f"TensorPinBall and the kernel disagree at B = {b}")
        rows.append((b, b * steps / t_env, b * steps / t_kernel, b * steps / t_tensor))
    return rows


def bench_env_overhead(steps: int, repeats: int) -> tuple[float, float, float]:
    """Steps/s of an unbatched ``PinBallEnv`` and of two empty ``EnvBase``s with its specs and keys,
    whose ``_step`` computes nothing: one returns fresh copies of constant outputs (what any env
    that allocates its outputs pays), one the same tensors made in advance every step (TorchRL's
    cost alone). ``env.step`` + ``step_mdp``, random actions."""
    from tensordict import TensorDict
    from torchrl.envs.utils import step_mdp

    from envs.pinball import PinBallEnv

    class EmptyEnv(PinBallEnv):
        fresh = True

        def _step(self, tensordict):
            out = {key: t.clone() for key, t in self._next.items()} if self.fresh else self._next
            return TensorDict(out, batch_size=self.batch_size)

    envs = [PinBallEnv(LAYOUT, seed=0), EmptyEnv(LAYOUT, seed=0), EmptyEnv(LAYOUT, seed=0)]
    envs[2].fresh = False
    for empty in envs[1:]:
        first = empty.reset()
        empty._next = {k: first[k] for k in ("observation", "state", "step_count", "terminated", "truncated", "done")}
        empty._next["reward"] = torch.zeros(1)
    rates = []
    for env in envs:
        gen = torch.Generator().manual_seed(0)
        state = {"td": env.reset()}

        def go():
            td = state["td"]
            for _ in range(steps):
                td = step_mdp(env.step(td.set("action", torch.randint(5, (), generator=gen))))
                if td["done"].item():
                    td = env.reset()
            state["td"] = td

        rates.append(steps / _median_time(go, repeats))
    return tuple(rates)


def bench_gym(steps: int, repeats: int) -> float:
    """Steps/s of ``gymnasium.make("PinBall-v0")`` (its wrappers included), random actions drawn in advance."""
    import gymnasium
    import numpy as np

    import envs  # noqa: F401  (registers the ids)

    env = gymnasium.make("PinBall-v0")
    env.reset(seed=0)
    actions = np.random.default_rng(0).integers(0, 5, steps).tolist()

    def go():
        for a in actions:
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                env.reset()

    return steps / _median_time(go, repeats)


def bench_scalar(steps: int, repeats: int) -> float:
    """Actions per second of ``ScalarPinBall``, random actions."""
    import random

    ref = ScalarPinBall(LAYOUT)
    rng = random.Random(0)

    def run():
        s = (*ref.layout.starts[0], 0.0, 0.0)
        for _ in range(steps):
            s, _, goal = ref.step(s, rng.randrange(5))
            if goal:
                s = (*ref.layout.starts[0], 0.0, 0.0)

    return steps / _median_time(run, repeats)


_FIRST_CALLS = """
import time, numpy as np
from envs.pinball import kernel
from envs.pinball.layout import load_layout
arrays = kernel.kernel_arrays(load_layout("pinball_hard_multi"))
s, a = np.array([[0.5, 0.5, 0.0, 0.0]]), np.zeros(1, dtype=np.int64)
none_b, none_i = np.zeros(0, dtype=np.bool_), np.zeros(0, dtype=np.int64)
t = time.perf_counter()
kernel.step_batch(*arrays, s, a, none_b)
kernel.env_step(*arrays, s, a, none_b, none_i, -1)
kernel.step_one(*arrays, 0.5, 0.5, 0.0, 0.0, 0)
kernel.rollout(*arrays, s, a.reshape(1, 1))
print(time.perf_counter() - t)
"""


def bench_compile() -> tuple[float, float]:
    """Seconds of the kernels' first calls in a fresh process: with an empty numba cache (the
    compile), then in a second process reading that cache (what every later process pays)."""
    with tempfile.TemporaryDirectory() as cache:
        env = {**__import__("os").environ, "NUMBA_CACHE_DIR": cache, "PYTHONPATH": str(ROOT)}
        times = [float(subprocess.run([sys.executable, "-c", _FIRST_CALLS], env=env, capture_output=True, text=True,
                                      check=True).stdout) for _ in range(2)]
    return times[0], times[1]


def bench_demonstrator(seeds) -> tuple[float, list[int]]:
    """Median seconds per solution of ``demonstrate(LAYOUT)`` (both starts), and the lengths."""
    from envs.pinball.demonstrator import demonstrate

    per_solution, lengths = [], []
    for seed in seeds:
        t0 = time.perf_counter()
        demos = demonstrate(LAYOUT, n_per_start=1, seed=seed)
        per_solution.append((time.perf_counter() - t0) / len(demos))
        lengths += [len(t) for t in demos.trajectories]
    return statistics.median(per_solution), lengths


def main(argv=None) -> None:
    import argparse
    import datetime
    import os
    import platform

    parser = argparse.ArgumentParser(description="PinBall speed benchmark")
    parser.add_argument("--quick", action="store_true", help="fewer sizes, steps and repeats")
    parser.add_argument("--no-write", action="store_true", help="do not update RESULTS.md")
    args = parser.parse_args(argv)
    repeats = 3 if args.quick else 5
    sizes = [1, 10, 256, 4096] if args.quick else [1, 10, 64, 256, 1024, 4096]
    cold, warm = bench_compile()
    rows = bench_batched(sizes, steps=10 if args.quick else 20, repeats=repeats)
    scalar = bench_scalar(300 if args.quick else 1000, repeats)
    env_rate, fresh_rate, empty_rate = bench_env_overhead(1000 if args.quick else 3000, repeats)
    gym_rate = bench_gym(5000 if args.quick else 30000, repeats)
    demo_s, lengths = bench_demonstrator([0] if args.quick else [0, 1, 2])

    u = platform.uname()
    lines = [
        "## PinBall",
        "",
        f"`OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_pinball.py{' --quick' if args.quick else ''}`, "
        f"{datetime.date.today().isoformat()}; `{u.system} {u.release} {u.machine}`, nproc {os.cpu_count()}, "
        f"torch {torch.__version__}, torch threads {torch.get_num_threads()}. Medians of {repeats} repeats in one run; "
        f"layout {LAYOUT}, random actions. Ratios are to the scalar reference (`ScalarPinBall`, one ball, "
        f"Python floats): {scalar:,.0f} actions/s.",
        "",
        "| B | kernel (`pinball_step`) ball-actions/s | `PinBallEnv.step` + `step_mdp` | `TensorPinBall` (torch ops) | kernel / torch ops |",
        "|---:|---:|---:|---:|---:|",
        *[f"| {b} | {k:,.0f} ({k / scalar:,.1f}x) | {e:,.0f} ({e / scalar:,.1f}x) | {t:,.0f} ({t / scalar:,.2f}x) | {k / t:,.1f}x |"
          for b, e, k, t in rows],
        "",
        f"- `PinBallEnv` unbatched, `env.step` + `step_mdp`: {env_rate:,.0f} steps/s ({env_rate / scalar:.2f}x). Empty "
        f"`EnvBase`s with its specs and keys, whose `_step` computes nothing: {fresh_rate:,.0f} steps/s returning fresh "
        f"copies of constant outputs, {empty_rate:,.0f} returning the same tensors every step. A PinBall step costs "
        f"{fresh_rate / env_rate:.2f}x and {empty_rate / env_rate:.2f}x theirs",
        f"- `gymnasium.make(\"PinBall-v0\")` step (its wrappers included): {gym_rate:,.0f} steps/s ({gym_rate / scalar:.1f}x)",
        f"- kernel compile (first calls of all four kernels in a fresh process): {cold:.1f} s with an empty numba cache, "
        f"{warm:.2f} s in a later process that reads the cache",
        f"- demonstrator (CEM MPC, both starts planned in one batch, rollouts in the kernel): {demo_s:.2f} s per solution "
        f"(median over seeds), lengths {lengths} actions",
        "",
    ]
    text = "\n".join(lines)
    uname = subprocess.run(["uname", "-a"], capture_output=True, text=True).stdout.strip()
    print(text + f"\nuname -a: {uname}")
    if not args.no_write:
        write_section("## PinBall", text.replace("\n\n| B", f"\n\n`uname -a`: `{uname}`\n\n| B", 1))


if __name__ == "__main__":
    main()
