"""PinBall layouts: the ``.cfg`` format of Konidaris' Java PinBall, parsed into plain data.

One directive a line, split on whitespace (blank lines are skipped):
``ball R``, ``target X Y R``, ``start X1 Y1 [X2 Y2 ...]``, ``polygon X1 Y1 X2 Y2 ...``.
All coordinates lie in the unit square; a polygon closes back to its first vertex.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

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
    end = lineno if text.strip() else 0
    for what, value in (("ball", ball), ("target", target), ("start", starts or None)):
        if value is None:
            raise LayoutError(f"{source}:{end}: missing a '{what}' line")
    return Layout(
        name=name or Path(source).stem,
        ball_radius=ball,
        target=(target[0], target[1]),
        target_radius=target[2],
        starts=starts,
        polygons=tuple(polygons),
    )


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
