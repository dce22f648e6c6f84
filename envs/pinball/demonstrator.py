"""A demonstrator for PinBall: sampling-based MPC (cross-entropy method) over the batched physics.

The cost of a sampled action sequence is the geodesic distance to the target at its end, read
from a distance field: Dijkstra over a grid of free space (cells whose centre is at least
``inflate * r`` from every edge and outside every polygon), so the planner goes around obstacles
instead of pushing into them. All episodes and all samples are rolled out in one batch.
"""

from __future__ import annotations

import heapq
import math
from functools import lru_cache

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp

from .env import PinBallEnv
from .io import DemonstrationSet, as_trajectory
from .layout import Layout, edge_distance, inside_polygons, load_layout
from .physics import Geometry, pinball_rollout, pinball_step

BLOCKED_COST = 50.0


@lru_cache(maxsize=8)
def distance_field(layout: Layout, cells: int = 128, inflate: float = 0.8) -> np.ndarray:
    """Geodesic distance (unit-square units) from each cell centre to the target, ``[cells, cells]``
    indexed ``[row = y, col = x]``; entering a blocked cell costs ``BLOCKED_COST`` times more."""
    c = (np.arange(cells) + 0.5) / cells
    px, py = np.meshgrid(c, c)
    px, py = px.ravel(), py.ravel()
    polygons = layout.polygons
    blocked = inside_polygons(px, py, polygons) | (edge_distance(px, py, polygons) < inflate * layout.ball_radius)
    (tx, ty), tr = layout.target, layout.target_radius
    dist = np.full(cells * cells, np.inf)
    heap = []
    for k in np.flatnonzero(np.hypot(px - tx, py - ty) < max(tr, 1.0 / cells)):
        dist[k] = 0.0
        heap.append((0.0, int(k)))
    heapq.heapify(heap)
    h = 1.0 / cells
    moves = [(di, dj, h * math.hypot(di, dj)) for di in (-1, 0, 1) for dj in (-1, 0, 1) if di or dj]
    while heap:
        d, k = heapq.heappop(heap)
        if d > dist[k]:
            continue
        i, j = divmod(k, cells)
        for di, dj, w in moves:
            ni, nj = i + di, j + dj
            if 0 <= ni < cells and 0 <= nj < cells:
                nk = ni * cells + nj
                nd = d + w * (BLOCKED_COST if blocked[nk] else 1.0)
                if nd < dist[nk]:
                    dist[nk] = nd
                    heapq.heappush(heap, (nd, nk))
    return dist.reshape(cells, cells)


def _lookup(field: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """Bilinear read of ``field`` ``[G, G]`` at positions ``xy`` ``[N, 2]``, ``[N]``."""
    g = field.shape[0]
    u = (xy * g - 0.5).clamp(0, g - 1 - 1e-9)
    i0 = u.floor().long()
    f = u - i0
    (c0, r0), (fx, fy) = i0.unbind(-1), f.unbind(-1)
    c1, r1 = (c0 + 1).clamp(max=g - 1), (r0 + 1).clamp(max=g - 1)
    top = field[r0, c0] * (1 - fx) + field[r0, c1] * fx
    bottom = field[r1, c0] * (1 - fx) + field[r1, c1] * fx
    return top * (1 - fy) + bottom * fy


class CEMPlanner:
    """Receding-horizon cross-entropy planner over held actions.

    A plan is ``horizon // hold`` segments, each one action held for ``hold`` steps; per episode a
    categorical distribution per segment is refined ``iterations`` times on ``population`` samples
    (the best plan so far is always among them), then the first segment is executed.
    """

    def __init__(
        self,
        layout: str | Layout,
        population: int = 256,
        horizon: int = 30,
        hold: int = 3,
        iterations: int = 2,
        elite_frac: float = 0.1,
        smoothing: float = 0.7,
        max_steps: int = 3000,
        cells: int = 128,
    ):
        self.layout = load_layout(layout)
        self.geometry = Geometry(self.layout)
        self.field = torch.as_tensor(distance_field(self.layout, cells))
        self.population, self.hold, self.iterations = population, hold, iterations
        self.segments = horizon // hold
        self.n_elite = max(1, int(population * elite_frac))
        self.smoothing, self.max_steps = smoothing, max_steps

    def _costs(self, state: torch.Tensor, plans: torch.Tensor) -> torch.Tensor:
        """Cost ``[E, M]`` of plans ``[E, M, S]`` from states ``[E, 4]``: the field at the end,
        or ``t / H - 1`` (negative) when the goal is reached at step ``t`` of ``H``."""
        e, m, _ = plans.shape
        actions = plans.reshape(e * m, -1).repeat_interleave(self.hold, dim=1)
        final, reached_at = pinball_rollout(self.geometry, state.repeat_interleave(m, dim=0), actions)
        cost = torch.where(reached_at < 0, _lookup(self.field, final[:, :2]), reached_at / actions.shape[1] - 1.0)
        return cost.reshape(e, m)

    def solve(self, starts: torch.Tensor, generator: torch.Generator) -> list[list[int]]:
        """Action lists reaching the goal from each start state ``[E, 4]`` (float64)."""
        e, s, m = starts.shape[0], self.segments, self.population
        state = starts.to(torch.float64).clone()
        done = torch.zeros(e, dtype=torch.bool)
        probs = torch.full((e, s, 5), 0.2, dtype=torch.float64)
        best = torch.randint(5, (e, s), generator=generator)
        actions: list[list[int]] = [[] for _ in range(e)]
        for _ in range(0, self.max_steps, self.hold):
            best_cost = torch.full((e,), float("inf"), dtype=torch.float64)
            for _ in range(self.iterations):
                plans = torch.multinomial(probs.reshape(e * s, 5), m, replacement=True, generator=generator)
                plans = plans.reshape(e, s, m).transpose(1, 2).contiguous()
                plans[:, 0] = best
                cost = self._costs(state, plans)
                elite = plans.gather(1, cost.topk(self.n_elite, dim=1, largest=False).indices.unsqueeze(-1).expand(-1, -1, s))
                freq = torch.nn.functional.one_hot(elite, 5).to(torch.float64).mean(1)
                probs = self.smoothing * freq + (1 - self.smoothing) * probs
                c_min, i_min = cost.min(1)
                better = c_min < best_cost
                best = torch.where(better.unsqueeze(-1), plans[torch.arange(e), i_min], best)
                best_cost = torch.where(better, c_min, best_cost)
            for a in best[:, 0].repeat_interleave(self.hold).reshape(e, self.hold).T:
                for k in (~done).nonzero().flatten().tolist():
                    actions[k].append(int(a[k]))
                state, goal, _ = pinball_step(self.geometry, state, a, ~done)
                done = done | goal
            if done.all():
                return actions
            best = torch.cat([best[:, 1:], torch.randint(5, (e, 1), generator=generator)], 1)
            probs = torch.cat([probs[:, 1:], torch.full((e, 1, 5), 0.2, dtype=torch.float64)], 1)
        raise RuntimeError(f"planner did not reach the goal within {self.max_steps} steps from {starts[~done].tolist()}")


def replay(layout: str | Layout, start_state, actions, dtype: torch.dtype = torch.float32) -> TensorDict:
    """Roll ``actions`` out in a fresh ``PinBallEnv`` from ``start_state`` ``[4]``: a TensorDict ``[T]``
    in TorchRL rollout form, plus a root ``"reward"`` (= ``("next", "reward")``)."""
    env = PinBallEnv(layout, dtype=dtype)
    td = env.reset_to(torch.as_tensor(start_state, dtype=torch.float64))
    steps = []
    for a in actions:
        td = env.step(td.set("action", torch.tensor(int(a))))
        steps.append(td)
        td = step_mdp(td)
    return as_trajectory(steps)


def demonstrate(
    layout: str | Layout, n_per_start: int = 1, seed: int = 0, dtype: torch.dtype = torch.float32, **planner_kw
) -> DemonstrationSet:
    """``n_per_start`` planner demonstrations from every start of ``layout`` (all planned in one batch)."""
    layout = load_layout(layout)
    generator = torch.Generator().manual_seed(seed)
    starts = torch.tensor([[x, y, 0.0, 0.0] for x, y in layout.starts for _ in range(n_per_start)], dtype=torch.float64)
    plans = CEMPlanner(layout, **planner_kw).solve(starts, generator)
    trajs = [replay(layout, s, a, dtype) for s, a in zip(starts, plans)]
    return DemonstrationSet(layout=layout.name, source="planner", seed=seed, trajectories=trajs)
