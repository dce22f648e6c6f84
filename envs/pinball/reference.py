"""The PinBall dynamics of ``docs/pinball.md`` as plain scalar Python: one ball, Python floats,
loops over polygons and edges. For reading, and for checking the compiled kernel
(``tests/test_pinball_physics.py``) and timing it (``benchmarks/bench_pinball.py``)."""

from __future__ import annotations

from .kernel import DRAG, GOAL_REWARD, IMPULSES, KAPPA2, SUBSTEPS, edge_table
from .layout import load_layout


class ScalarPinBall:
    """The dynamics for one ball (``step``), as plain loops over polygons and edges."""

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
