"""The PinBall physics as one compiled kernel (numba, float64), exact to ``docs/pinball.md``.

Every stepping path of the package goes through :func:`advance` (one ball, one action):
:func:`step_batch` (``N`` balls, what ``pinball_step`` and ``PinBallEnv`` call), :func:`step_one`
(Python floats in and out, the gymnasium env) and :func:`rollout` (``N`` balls through ``H``
actions each, the demonstrator's planner). No Python object is touched inside the loops.

A layout is handed to the kernel as four arrays (:func:`kernel_arrays`): ``edges [E, 7]``
(``p1x, p1y, dx, dy, d.d, ex, ey`` per edge ``p1 -> p2``, ``e`` the unit direction), ``offsets
[P + 1]`` (polygon ``p`` owns edges ``offsets[p]:offsets[p + 1]``), ``boxes [P, 4]`` (``minx, maxx,
miny, maxy``) and ``params [4]`` (``r, target x, target y, target radius squared``).

Broad phase (exact, a speed-up only): within one action the speed ``|v|`` is fixed (a reflection
and ``-v`` keep it), so the centre stays within ``r |v|`` of where the action began. Once per
action the edges that can come within ``r`` in that reach are listed; the 20 sub-steps test only
those, and still apply every test of the reference (bounding box included).

Compiled on first use (``cache=True``: the machine code is kept in ``__pycache__`` and reused by
later processes, so only the first process after an edit pays the compile).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

SUBSTEPS = 20
DRAG = 0.995
#: ``cos(pi / 1.99) ** 2``: the moving-toward test ``angle(q - c, v) <= pi / 1.99`` is
#: ``u.v >= 0`` or ``(u.v)^2 <= KAPPA2 |u|^2 |v|^2`` (cosine is decreasing on [0, pi]).
KAPPA2 = math.cos(math.pi / 1.99) ** 2
GOAL_REWARD = 10000.0
#: Impulse ``(xc, yc)`` of actions 0..4 = ACC_X, ACC_Y, DEC_X, DEC_Y, NONE.
IMPULSES = ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0), (0.0, 0.0))
NONE_ACTION = 4
N_ACTIONS = len(IMPULSES)
_IX = np.array([xc / 5 for xc, _ in IMPULSES])
_IY = np.array([yc / 5 for _, yc in IMPULSES])


def edge_table(layout) -> list[list[tuple[float, ...]]]:
    """Per polygon, per edge ``p1 -> p2``: ``(p1x, p1y, dx, dy, d.d, ex, ey)`` in Python floats."""
    table = []
    for poly in layout.polygons:
        rows = []
        for k, (p1x, p1y) in enumerate(poly):
            p2x, p2y = poly[(k + 1) % len(poly)]
            dx, dy = p2x - p1x, p2y - p1y
            dd = dx * dx + dy * dy
            norm = math.sqrt(dd)
            rows.append((p1x, p1y, dx, dy, dd, dx / norm, dy / norm))
        table.append(rows)
    return table


def kernel_arrays(layout) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(edges [E, 7], offsets [P + 1] int64, boxes [P, 4], params [4])`` of a ``Layout``."""
    table = edge_table(layout)
    edges = np.array([row for rows in table for row in rows], dtype=np.float64).reshape(-1, 7)
    offsets = np.cumsum([0] + [len(rows) for rows in table]).astype(np.int64)
    boxes = np.array(
        [(min(p[0] for p in q), max(p[0] for p in q), min(p[1] for p in q), max(p[1] for p in q)) for q in layout.polygons],
        dtype=np.float64,
    ).reshape(-1, 4)
    (tx, ty), tr = layout.target, layout.target_radius
    params = np.array([layout.ball_radius, tx, ty, tr * tr], dtype=np.float64)
    return edges, offsets, boxes, params


@njit(cache=True)
def advance(edges, offsets, boxes, params, x, y, vx, vy, action, cand, cpoly):
    """One action for one ball: ``(x, y, vx, vy, goal)``. ``cand``, ``cpoly`` ``[E]`` int64 scratch."""
    if action < 0 or action >= N_ACTIONS:
        raise ValueError("PinBall actions are 0..4 (ACC_X, ACC_Y, DEC_X, DEC_Y, NONE)")
    r, tx, ty, tr2 = params[0], params[1], params[2], params[3]
    vx = min(max(vx + _IX[action], -1.0), 1.0)
    vy = min(max(vy + _IY[action], -1.0), 1.0)
    # broad phase: the edges within reach of this action's path
    reach = r * (1.0 + math.sqrt(vx * vx + vy * vy)) + 1e-9
    n = 0
    for p in range(boxes.shape[0]):
        if x - reach <= boxes[p, 1] and x + reach >= boxes[p, 0] and y - reach <= boxes[p, 3] and y + reach >= boxes[p, 2]:
            for e in range(offsets[p], offsets[p + 1]):
                p1x, p1y, dx, dy, dd = edges[e, 0], edges[e, 1], edges[e, 2], edges[e, 3], edges[e, 4]
                t = min(max(((x - p1x) * dx + (y - p1y) * dy) / dd, 0.0), 1.0)
                ux, uy = p1x + t * dx - x, p1y + t * dy - y
                if ux * ux + uy * uy <= reach * reach:
                    cand[n], cpoly[n] = e, p
                    n += 1
    for j in range(SUBSTEPS):
        x += vx * r / 20
        y += vy * r / 20
        n_hit, hvx, hvy = 0, 0.0, 0.0  # polygons hit, and the last one's effect
        k = 0
        while k < n:
            p = cpoly[k]
            end = k
            while end < n and cpoly[end] == p:
                end += 1
            if x - r <= boxes[p, 1] and x + r >= boxes[p, 0] and y - r <= boxes[p, 3] and y + r >= boxes[p, 2]:
                edges_hit, ex, ey = 0, 0.0, 0.0
                for c in range(k, end):
                    e = cand[c]
                    p1x, p1y, dx, dy, dd = edges[e, 0], edges[e, 1], edges[e, 2], edges[e, 3], edges[e, 4]
                    t = min(max(((x - p1x) * dx + (y - p1y) * dy) / dd, 0.0), 1.0)
                    ux = p1x + t * dx - x
                    uy = p1y + t * dy - y
                    uu = ux * ux + uy * uy
                    if uu <= r * r:
                        dot = ux * vx + uy * vy
                        if dot >= 0 or dot * dot <= KAPPA2 * uu * (vx * vx + vy * vy):
                            edges_hit += 1
                            ex, ey = edges[e, 5], edges[e, 6]
                if edges_hit == 1:  # mirror reflection on the edge's unit direction
                    k2 = 2 * (vx * ex + vy * ey)
                    n_hit, hvx, hvy = n_hit + 1, k2 * ex - vx, k2 * ey - vy
                elif edges_hit > 1:  # a corner
                    n_hit, hvx, hvy = n_hit + 1, -vx, -vy
            k = end
        if n_hit == 1:
            vx, vy = hvx, hvy
            if j == SUBSTEPS - 1:
                x += vx * r / 20
                y += vy * r / 20
        elif n_hit > 1:
            vx, vy = -vx, -vy
        if (x - tx) * (x - tx) + (y - ty) * (y - ty) < tr2:
            return x, y, vx, vy, True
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
    return x, y, vx, vy, False


@njit(cache=True)
def step_reward(action, goal):
    """The reward of one action: the goal's, else -1 (NONE) or -5 (thrust)."""
    if goal:
        return GOAL_REWARD
    return -1.0 if action == NONE_ACTION else -5.0


@njit(cache=True)
def step_batch(edges, offsets, boxes, params, state, action, active):
    """One action for ``N`` balls: ``state [N, 4]`` float64, ``action [N]`` int64, ``active [N]``
    bool (an inactive ball does not move and gets reward 0; an empty mask: all active). Returns ``(next [N, 4], goal [N] bool,
    reward [N] float64)``."""
    n = state.shape[0]
    nxt = state.copy()
    goal = np.zeros(n, dtype=np.bool_)
    reward = np.zeros(n, dtype=np.float64)
    cand = np.empty(edges.shape[0], dtype=np.int64)
    cpoly = np.empty(edges.shape[0], dtype=np.int64)
    every = active.shape[0] == 0
    for i in range(n):
        if every or active[i]:
            a = action[i]
            x, y, vx, vy, g = advance(edges, offsets, boxes, params, state[i, 0], state[i, 1], state[i, 2], state[i, 3], a, cand, cpoly)
            nxt[i, 0], nxt[i, 1], nxt[i, 2], nxt[i, 3] = x, y, vx, vy
            goal[i] = g
            reward[i] = step_reward(a, g)
    return nxt, goal, reward


@njit(cache=True)
def step_one(edges, offsets, boxes, params, x, y, vx, vy, action):
    """One action for one ball in Python floats: ``(x, y, vx, vy, goal, reward)``."""
    cand = np.empty(edges.shape[0], dtype=np.int64)
    cpoly = np.empty(edges.shape[0], dtype=np.int64)
    x, y, vx, vy, g = advance(edges, offsets, boxes, params, x, y, vx, vy, action, cand, cpoly)
    return x, y, vx, vy, g, step_reward(action, g)


@njit(cache=True)
def rollout(edges, offsets, boxes, params, state, actions):
    """``N`` balls through ``actions [N, H]`` each, stopping at the goal: ``(final [N, 4],
    reached_at [N] int64)``, the action index at which the goal was reached, ``-1`` if never."""
    n, horizon = actions.shape
    final = state.copy()
    reached_at = np.full(n, -1, dtype=np.int64)
    cand = np.empty(edges.shape[0], dtype=np.int64)
    cpoly = np.empty(edges.shape[0], dtype=np.int64)
    for i in range(n):
        x, y, vx, vy = state[i, 0], state[i, 1], state[i, 2], state[i, 3]
        for t in range(horizon):
            x, y, vx, vy, g = advance(edges, offsets, boxes, params, x, y, vx, vy, actions[i, t], cand, cpoly)
            if g:
                reached_at[i] = t
                break
        final[i, 0], final[i, 1], final[i, 2], final[i, 3] = x, y, vx, vy
    return final, reached_at


@njit(cache=True)
def env_step(edges, offsets, boxes, params, state, action, was_done, count, max_steps):
    """``PinBallEnv``'s step for ``N`` balls: :func:`step_batch`, with a ball whose ``was_done [N]``
    is set (an empty mask: none) left in place, ``count [N]`` actions taken so far (empty: zeros) and
    truncation at ``max_steps`` (negative: never). Returns ``(next [N, 4], count [N, 1], terminated
    [N, 1], truncated [N, 1], done [N, 1], reward [N, 1] float64)``."""
    n = state.shape[0]
    active = np.ones(n, dtype=np.bool_) if was_done.shape[0] == 0 else ~was_done
    nxt, goal, reward = step_batch(edges, offsets, boxes, params, state, action, active)
    steps = np.empty((n, 1), dtype=np.int64)
    terminated = np.empty((n, 1), dtype=np.bool_)
    truncated = np.empty((n, 1), dtype=np.bool_)
    for i in range(n):
        steps[i, 0] = (count[i] if count.shape[0] else 0) + active[i]
        terminated[i, 0] = goal[i] or not active[i]
        truncated[i, 0] = not terminated[i, 0] and 0 <= max_steps <= steps[i, 0]
    return nxt, steps, terminated, truncated, terminated | truncated, reward.reshape(n, 1)
