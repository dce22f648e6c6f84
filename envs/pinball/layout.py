"""PinBall layouts: the ``.cfg`` format of Konidaris' Java PinBall, parsed into plain data.

One directive a line, split on whitespace (blank lines are skipped):
``ball R``, ``target X Y R``, ``start X1 Y1 [X2 Y2 ...]``, ``polygon X1 Y1 X2 Y2 ...``.
All coordinates lie in the unit square; a polygon closes back to its first vertex.
``parse_layout`` also checks the geometry (see ``check_layout``) and names the offending line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

LAYOUT_DIR = Path(__file__).with_name("layouts")


class LayoutError(ValueError):
    """A malformed layout file; the message names the file and the line."""


@dataclass(frozen=True)
class Layout:
    """A parsed layout. Points are ``(x, y)`` tuples of floats."""

    name: str
    ball_radius: float
    target: tuple[float, float]
    target_radius: float
    starts: tuple[tuple[float, float], ...]
    polygons: tuple[tuple[tuple[float, float], ...], ...]


def layout_names() -> list[str]:
    """Names of the shipped layouts (file stems in ``envs/pinball/layouts``)."""
    return sorted(p.stem for p in LAYOUT_DIR.glob("*.cfg"))


def _points(values: list[float], source: str, lineno: int, what: str):
    if len(values) % 2:
        raise LayoutError(f"{source}:{lineno}: {what} needs an even number of coordinates, got {len(values)}")
    return tuple(zip(values[0::2], values[1::2]))


def parse_layout(text: str, source: str = "<string>", name: str | None = None) -> Layout:
    """Parse the text of a ``.cfg`` file; ``source`` names it in error messages."""
    ball = target = None
    starts: tuple = ()
    polygons = []
    lines: dict = {"polygon": []}
    for lineno, line in enumerate(text.splitlines(), start=1):
        words = line.split()
        if not words:
            continue
        key, args = words[0], words[1:]
        try:
            values = [float(a) for a in args]
        except ValueError as err:
            raise LayoutError(f"{source}:{lineno}: not a number in {line.strip()!r} ({err})") from None
        if key == "ball":
            if len(values) != 1:
                raise LayoutError(f"{source}:{lineno}: 'ball' takes one radius, got {len(values)} values")
            ball = values[0]
        elif key == "target":
            if len(values) != 3:
                raise LayoutError(f"{source}:{lineno}: 'target' takes X Y R, got {len(values)} values")
            target = values
        elif key == "start":
            starts = _points(values, source, lineno, "'start'")
            if not starts:
                raise LayoutError(f"{source}:{lineno}: 'start' needs at least one position")
        elif key == "polygon":
            pts = _points(values, source, lineno, "'polygon'")
            if len(pts) < 3:
                raise LayoutError(f"{source}:{lineno}: a polygon needs at least 3 vertices, got {len(pts)}")
            polygons.append(pts)
        else:
            raise LayoutError(f"{source}:{lineno}: unknown directive {key!r}")
        if key == "polygon":
            lines["polygon"].append(lineno)
        else:
            lines[key] = lineno
    end = lineno if text.strip() else 0
    for what, value in (("ball", ball), ("target", target), ("start", starts or None)):
        if value is None:
            raise LayoutError(f"{source}:{end}: missing a '{what}' line")
    layout = Layout(
        name=name or Path(source).stem,
        ball_radius=ball,
        target=(target[0], target[1]),
        target_radius=target[2],
        starts=starts,
        polygons=tuple(polygons),
    )
    check_layout(layout, source, lines)
    return layout


def edge_distance(px, py, polygons) -> np.ndarray:
    """Distance of points ``px, py`` ``[N]`` to the nearest edge of ``polygons``, ``[N]``
    (``inf`` when there are none). ``polygons`` is a sequence of ``((x, y), ...)`` vertex tuples."""
    best = np.full(np.shape(px), np.inf)
    for poly in polygons:
        a = np.asarray(poly)
        b = np.roll(a, -1, axis=0)
        d = b - a
        length2 = (d * d).sum(1).clip(min=1e-300)  # a repeated vertex makes a zero-length edge
        t = (((px[:, None] - a[:, 0]) * d[:, 0] + (py[:, None] - a[:, 1]) * d[:, 1]) / length2).clip(0, 1)
        qx, qy = a[:, 0] + t * d[:, 0], a[:, 1] + t * d[:, 1]
        best = np.minimum(best, np.hypot(px[:, None] - qx, py[:, None] - qy).min(1))
    return best


def inside_polygons(px, py, polygons) -> np.ndarray:
    """Whether points ``px, py`` ``[N]`` lie inside any of ``polygons`` (even-odd rule per polygon), ``[N]`` bool."""
    inside = np.zeros(np.shape(px), dtype=bool)
    for poly in polygons:
        a = np.asarray(poly)
        b = np.roll(a, -1, axis=0)
        crosses = (a[:, 1] > py[:, None]) != (b[:, 1] > py[:, None])
        with np.errstate(divide="ignore", invalid="ignore"):
            xs = a[:, 0] + (py[:, None] - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
        inside |= (crosses & (px[:, None] < xs)).sum(1) % 2 == 1
    return inside


def _in_unit_box(x: float, y: float) -> bool:
    return 0.0 <= x <= 1.0 and 0.0 <= y <= 1.0  # False for NaN


def _escapes(polygons, ball_radius: float, starts, cells: int = 128) -> np.ndarray:
    """For each start, whether a ball can roll from it to the border of the unit square, ``[S]`` bool.

    A ``cells x cells`` grid cell is blocked when its centre is inside a polygon or closer than
    ``max(ball_radius, 1 / cells)`` to an edge; the start cells count as free. Flooding the free
    cells 4-connected inward from the outermost ring marks exactly the cells whose own fill would
    reach the ring, so one flood answers for every start."""
    c = (np.arange(cells) + 0.5) / cells  # cell centres; the grid is indexed [row = y, col = x]
    near = max(ball_radius, 1.0 / cells)
    free = np.ones((cells, cells), dtype=bool)
    for poly in polygons:  # a polygon only blocks cells near its bounding box: test just those
        c0, r0 = np.clip(((np.min(poly, 0) - near) * cells).astype(int), 0, cells)
        c1, r1 = np.clip(((np.max(poly, 0) + near) * cells).astype(int) + 1, 0, cells)
        x, y = (g.ravel() for g in np.meshgrid(c[c0:c1], c[r0:r1]))
        hit = inside_polygons(x, y, [poly]) | (edge_distance(x, y, [poly]) < near)
        free[r0:r1, c0:c1] &= ~hit.reshape(r1 - r0, c1 - c0)
    cols, rows = np.minimum((np.array(starts) * cells).astype(int), cells - 1).T
    free[rows, cols] = True
    ring = np.ones_like(free)
    ring[1:-1, 1:-1] = False
    reach = free & ring
    while True:
        grown = reach.copy()
        grown[1:] |= reach[:-1]
        grown[:-1] |= reach[1:]
        grown[:, 1:] |= reach[:, :-1]
        grown[:, :-1] |= reach[:, 1:]
        grown &= free
        if np.array_equal(grown, reach):
            return reach[rows, cols]
        reach = grown


@lru_cache(maxsize=64)
def _start_problem(polygons, ball_radius: float, starts) -> str | None:
    """What is wrong with the first bad start (inside an obstacle, or not enclosed), else ``None``.
    Memoised on the layout's tuples: envs load the same layouts again and again."""
    xs, ys = np.array(starts).T
    for start, inside in zip(starts, inside_polygons(xs, ys, polygons)):
        if inside:
            return f"the start {start} is inside an obstacle"
    for start, escapes in zip(starts, _escapes(polygons, ball_radius, starts)):
        if escapes:
            return f"the ball can leave the unit square from the start {start} (no enclosing walls)"
    return None


def check_layout(layout: Layout, source: str, lines: dict) -> None:
    """Raise ``LayoutError`` at the first problem, naming ``source`` and the line of the directive.

    ``lines`` maps ``"ball"``, ``"target"``, ``"start"`` to their line numbers and ``"polygon"``
    to a list, one per polygon. Checks: finite numbers; positive radii; target centre and starts
    in the unit square; no start inside a polygon; walls that keep the ball in (see ``_escapes``)."""

    def fail(key: str, message: str):
        raise LayoutError(f"{source}:{lines[key]}: {message}")

    r, tr = layout.ball_radius, layout.target_radius
    if not 0.0 < r < math.inf:
        fail("ball", f"the ball radius must be positive and finite, got {r}")
    if not 0.0 < tr < math.inf:
        fail("target", f"the target radius must be positive and finite, got {tr}")
    if not _in_unit_box(*layout.target):
        fail("target", f"the target centre {layout.target} is outside the unit square")
    for lineno, poly in zip(lines["polygon"], layout.polygons):
        if not np.isfinite(poly).all():
            raise LayoutError(f"{source}:{lineno}: a polygon vertex is not a finite number")
    for start in layout.starts:
        if not _in_unit_box(*start):
            fail("start", f"the start {start} is outside the unit square")
    problem = _start_problem(layout.polygons, r, layout.starts)
    if problem:
        fail("start", problem)


def load_layout(layout: str | Path | Layout) -> Layout:
    """A layout by shipped name (``"pinball_hard_multi"``), by ``.cfg`` path, or passed through."""
    if isinstance(layout, Layout):
        return layout
    path = Path(layout)
    if not path.suffix and not path.exists():
        path = LAYOUT_DIR / f"{layout}.cfg"
        if not path.exists():
            raise LayoutError(f"unknown layout {str(layout)!r}; shipped: {', '.join(layout_names())}")
    return parse_layout(path.read_text(), source=str(path), name=path.stem)
