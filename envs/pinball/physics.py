"""Batched PinBall dynamics (the Java semantics of DYNAMICS.md), in float64 torch ops.

State ``[N, 4]`` = ``(x, y, xdot, ydot)``; one action is 20 sub-steps. All balls and all polygon
edges are handled in one set of tensor ops per sub-step; the only Python loop is the sub-step loop.

Broad phase (exact, a speed-up only): within one action the speed ``s = |v|`` is fixed (reflections
and ``-v`` keep it), so the ball centre stays within ``r * s`` of where the action began. Once per
action, the padded ``[P, Emax]`` edge table is cut down to the (ball, edge) pairs that can come
within ``r`` in that reach; the sub-steps test only those (and still apply every test of the
reference, bounding box included).
"""

from __future__ import annotations

import math

import torch

from .layout import Layout

SUBSTEPS = 20
DRAG = 0.995
#: ``cos(pi / 1.99) ** 2``: the moving-toward test ``angle(q - c, v) <= pi / 1.99`` is
#: ``u.v >= 0`` or ``(u.v)^2 <= KAPPA2 |u|^2 |v|^2`` (cosine is decreasing on [0, pi]).
KAPPA2 = math.cos(math.pi / 1.99) ** 2
GOAL_REWARD = 10000.0
#: Impulse ``(xc, yc)`` of actions 0..4 = ACC_X, ACC_Y, DEC_X, DEC_Y, NONE.
IMPULSES = ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0), (0.0, 0.0))
NONE_ACTION = 4


def edge_table(layout: Layout) -> list[list[tuple[float, ...]]]:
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


class Geometry:
    """A layout as tensors on ``device``.

    ``edges`` ``[7, P, Emax]`` (p1x, p1y, dx, dy, d.d, ex, ey; padded edges repeat a real one),
    ``edge_mask`` ``[P, Emax]`` bool, ``box`` ``[4, P]`` (minx, maxx, miny, maxy),
    ``impulse`` ``[2, 5]`` (``xc / 5``, ``yc / 5`` per action); scalars ``r``, ``target``,
    ``target_r2`` (squared target radius).
    """

    def __init__(self, layout: Layout, device: torch.device | str = "cpu"):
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


def _candidates(geom: Geometry, x, y, vx, vy, active):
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


def pinball_step(
    geom: Geometry, state: torch.Tensor, action: torch.Tensor, active: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One action for ``N`` balls.

    Args:
        state: ``[N, 4]`` float64 ``(x, y, xdot, ydot)``.
        action: ``[N]`` int64 in 0..4.
        active: ``[N]`` bool; inactive balls (e.g. already at the goal) do not move and get reward 0.

    Returns:
        ``(next_state [N, 4] float64, goal [N] bool, reward [N] float64)``.
    """
    n = state.shape[0]
    r = geom.r
    if active is None:
        active = torch.ones(n, dtype=torch.bool, device=state.device)
    x, y, vx, vy = state.unbind(-1)
    ix, iy = geom.impulse.index_select(1, action)
    vx = torch.where(active, (vx + ix).clamp(-1.0, 1.0), vx)
    vy = torch.where(active, (vy + iy).clamp(-1.0, 1.0), vy)

    gball, group, (p1x, p1y, dx, dy, dd, ex, ey), (bminx, bmaxx, bminy, bmaxy) = _candidates(geom, x, y, vx, vy, active)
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
