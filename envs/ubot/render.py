"""Top-view rendering of the world, robots and demonstration paths (matplotlib, Agg backend)."""
from __future__ import annotations

import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle
from PIL import Image

from .robot import RobotParams, hand_to_world
from .world import World

__all__ = ["SKILL_COLORS", "render", "save_png"]

SKILL_COLORS = ("tab:purple", "tab:pink", "tab:orange", "gold", "tab:blue", "tab:green")
_MARKER_COLORS = ("purple", "purple", "darkorange", "gold")


def render(
    pose: torch.Tensor | None = None,
    hand: torch.Tensor | None = None,
    door_angle: float = 0.0,
    path: torch.Tensor | None = None,
    labels: torch.Tensor | None = None,
    world: World = World(),
    robot: RobotParams = RobotParams(),
    title: str | None = None,
    dpi: int = 100,
) -> np.ndarray:
    """Draw the world (walls, door at ``door_angle`` rad, panel, markers) from above.

    pose: [3] base (x, y, heading) and hand: [3] torso-frame hand, drawn as the robot if given;
    path: [T, 2 or 3] base positions, coloured by ``labels`` [T] (skill 0..5) if given.
    Returns an RGB image, uint8 [H, W, 3].
    """
    fig = Figure(figsize=(6.4, 5.0), dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    ax = fig.subplots()
    for seg in world.static_walls().numpy():
        ax.plot(seg[:, 0], seg[:, 1], color="black", lw=3)
    door = world.door_segment(torch.tensor(float(door_angle))).numpy()
    ax.plot(door[:, 0], door[:, 1], color="saddlebrown", lw=5, solid_capstyle="butt")
    px, py = world.panel_x, world.end_wall_y
    ax.plot([px - world.panel_half_width, px + world.panel_half_width], [py, py], color="dimgray", lw=7)
    door_marker, _ = world.door_marker(torch.tensor(float(door_angle)))
    fixed, _ = world.fixed_markers()
    for xyz, c in zip(torch.cat((door_marker[None], fixed)).numpy(), _MARKER_COLORS):
        ax.scatter(xyz[0], xyz[1], s=90, color=c, edgecolors="black", zorder=5)
    if path is not None:
        xy = path[:, :2].cpu().numpy()
        if labels is None:
            ax.plot(xy[:, 0], xy[:, 1], color="gray", lw=1.5)
        else:
            lab = labels.cpu().numpy()
            for k in np.unique(lab):
                sel = lab == k
                ax.scatter(xy[sel, 0], xy[sel, 1], s=4, color=SKILL_COLORS[int(k) % 6], label="abcdef"[int(k)])
            ax.legend(loc="lower left", fontsize=7, markerscale=3, title="skill")
    if pose is not None:
        x, y, h = (float(v) for v in pose)
        ax.add_patch(Circle((x, y), robot.radius, color="steelblue", alpha=0.6))
        ax.arrow(x, y, 0.4 * np.cos(h), 0.4 * np.sin(h), width=0.03, color="navy")
        if hand is not None:
            hw = hand_to_world(pose.view(1, 3).float(), hand.view(1, 3).float())[0].numpy()
            ax.plot([x, hw[0]], [y, hw[1]], color="navy", lw=1.5)
            ax.scatter(hw[0], hw[1], s=30, color="red", zorder=6)
    ax.set_aspect("equal")
    ax.set_xlim(-0.3, world.back_wall_x + 0.3)
    ax.set_ylim(world.end_wall_y - 0.3, world.corridor_half_width + 0.5)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    if title:
        ax.set_title(title)
    fig.tight_layout()
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def save_png(image: np.ndarray, path: str) -> None:
    """Write an RGB uint8 image [H, W, 3] to a PNG file."""
    Image.fromarray(image).save(path)
