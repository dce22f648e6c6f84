"""Pictures of PinBall (PIL, no matplotlib): RGB frames and animated GIFs.

Pixel convention: column = x * width, row = y * height (y grows downward, row 0 is y = 0).
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from .layout import Layout, load_layout

BACKGROUND = (255, 255, 255)
OBSTACLE = (70, 70, 70)
TARGET = (220, 40, 40)
BALL = (30, 90, 220)
#: Colours of trajectory segments, cycled by segment id.
PALETTE = (
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (148, 103, 189), (140, 86, 75),
    (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207), (214, 39, 40),
)


@lru_cache(maxsize=16)
def _background(layout: Layout, size: int) -> Image.Image:
    img = Image.new("RGB", (size, size), BACKGROUND)
    draw = ImageDraw.Draw(img)
    for poly in layout.polygons:
        draw.polygon([(x * size, y * size) for x, y in poly], fill=OBSTACLE)
    (tx, ty), tr = layout.target, layout.target_radius
    draw.ellipse([(tx - tr) * size, (ty - tr) * size, (tx + tr) * size, (ty + tr) * size], fill=TARGET)
    return img


def render_frame(
    layout: str | Layout,
    state=None,
    trajectory=None,
    segments=None,
    size: int = 400,
) -> np.ndarray:
    """An RGB frame ``[size, size, 3]`` uint8.

    Args:
        layout: layout name, path or ``Layout``.
        state: optional ball state (at least ``x, y``) to draw the ball.
        trajectory: optional ``[T, >=2]`` positions drawn as a polyline.
        segments: optional ``[T]`` or ``[T - 1]`` int segment ids; the piece from point ``t`` to
            ``t + 1`` takes colour ``PALETTE[segments[t] % len(PALETTE)]`` (default: one colour).
    """
    layout = load_layout(layout)
    img = _background(layout, size).copy()
    draw = ImageDraw.Draw(img)
    if trajectory is not None:
        pts = np.asarray(trajectory, dtype=np.float64)[:, :2] * size
        ids = np.zeros(len(pts), dtype=np.int64) if segments is None else np.asarray(segments).astype(np.int64)
        for t in range(len(pts) - 1):
            draw.line([tuple(pts[t]), tuple(pts[t + 1])], fill=PALETTE[ids[t] % len(PALETTE)], width=2)
    if state is not None:
        x, y = float(state[0]) * size, float(state[1]) * size
        rad = max(layout.ball_radius * size, 2.0)
        draw.ellipse([x - rad, y - rad, x + rad, y + rad], fill=BALL)
    return np.asarray(img)


def episode_frames(layout: str | Layout, observations, segments=None, size: int = 400, trail: bool = True):
    """One frame per observation ``[T, 4]``, with the path so far drawn when ``trail``."""
    obs = np.asarray(observations, dtype=np.float64)
    return [
        render_frame(layout, obs[t], obs[: t + 1] if trail else None, None if segments is None else segments[: t + 1], size)
        for t in range(len(obs))
    ]


def save_gif(path: str | Path, frames, fps: float = 20.0) -> Path:
    """Write frames ``[H, W, 3]`` uint8 to an animated, looping GIF."""
    import imageio.v3 as iio

    path = Path(path)
    iio.imwrite(path, np.stack(frames), duration=1000.0 / fps, loop=0)
    return path
