"""Geometry of the door-and-panel world (top view, metres) and its two mechanisms.

Layout (x east, y north, z up; the robot starts at the west end facing east)::

        y=0.8 +-------------------------+door hinge (4, 0.8)---+ junction top wall
              | corridor 1              |                      |  back wall x = 6:
  start wall  |  robot ->               |door (closed: x = 4)  |  orange (6, 0.5)
              |                         |                      |  yellow (6, -1.12)
       y=-0.8 +-------------------------+ (4, -0.8)            |
                                        |   new corridor       |
                                        |   x in [4, 6]        |
                                 y=-3.3 +------panel (5, -3.3)-+

The door is a 1.6 m leaf hinged at (4, 0.8). Its angle ``theta`` (rad) turns it counter-clockwise
(away from the robot): 0 is closed (leaf along -y), pi/2 is wide open (leaf along the junction's
top wall). The panel is a button on the end wall of the new corridor, facing +y.

Markers (3-D points, each with the unit normal of the face it is painted on): purple on the door
(the leaf's centroid, moving with it) and on the panel; orange at the beginning of the back wall;
yellow in the middle of the back wall (the stretch of the x = 6 wall that faces the doorway,
y in [-3.0, 0.8]).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

__all__ = ["World", "point_segment_distance", "segments_block"]


@dataclass(frozen=True)
class World:
    """All geometric constants of the world and the door / panel mechanics.

    Lengths in metres, angles in radians, rates per second.
    """

    corridor_half_width: float = 0.8
    door_x: float = 4.0
    back_wall_x: float = 6.0
    end_wall_y: float = -3.3
    door_length: float = 1.6
    door_height: float = 2.0
    door_unlatch_angle: float = 0.06  # the latch gives once the leaf is pushed this far (~5 cm)
    door_spring: float = 0.5  # per step, a latched leaf that is not pushed springs back by this factor
    door_swing_rate: float = 3.0  # an unlatched leaf swings open at this rate
    door_open_angle: float = math.pi / 2
    door_contact_tol: float = 0.02  # the hand counts as touching the leaf within this distance
    panel_x: float = 5.0
    panel_half_width: float = 0.25
    panel_z: tuple[float, float] = (0.45, 0.75)
    press_depth: float = 0.02  # the panel registers a press when pushed in this far
    press_max_depth: float = 0.2  # deeper than this the hand is not on the button's face
    marker_z: float = 1.0
    orange_xy: tuple[float, float] = (6.0, 0.5)
    yellow_xy: tuple[float, float] = (6.0, -1.12)

    @property
    def hinge(self) -> tuple[float, float]:
        """Door hinge (x, y)."""
        return (self.door_x, self.corridor_half_width)

    @property
    def panel_center(self) -> tuple[float, float, float]:
        """Centre of the panel button (x, y, z): the panel marker."""
        return (self.panel_x, self.end_wall_y, 0.5 * (self.panel_z[0] + self.panel_z[1]))

    def static_walls(self, device=None) -> torch.Tensor:
        """Wall segments that never move, shape [S, 2, 2] (segment, endpoint, xy)."""
        w, dx, bx, ey = self.corridor_half_width, self.door_x, self.back_wall_x, self.end_wall_y
        segs = [
            ((0.0, -w), (0.0, w)),  # start wall
            ((0.0, w), (dx, w)),  # corridor 1, north
            ((0.0, -w), (dx, -w)),  # corridor 1, south
            ((dx, w), (bx, w)),  # junction, north
            ((bx, w), (bx, ey)),  # back wall, continuing as the new corridor's east side
            ((dx, -w), (dx, ey)),  # new corridor, west side
            ((dx, ey), (bx, ey)),  # end wall (holds the panel)
        ]
        return torch.tensor(segs, dtype=torch.float32, device=device)

    # --- door -------------------------------------------------------------------------------
    def door_axes(self, angle: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Unit vectors along the leaf (hinge to free end) and its normal toward the far side.

        angle: [...] rad. Returns two tensors [..., 2].
        """
        s, c = torch.sin(angle), torch.cos(angle)
        along = torch.stack((s, -c), -1)
        normal = torch.stack((c, s), -1)
        return along, normal

    def door_segment(self, angle: torch.Tensor) -> torch.Tensor:
        """The leaf as a segment, [..., 2, 2] (hinge, free end)."""
        hinge = angle.new_tensor(self.hinge).expand(*angle.shape, 2)
        along, _ = self.door_axes(angle)
        return torch.stack((hinge, hinge + self.door_length * along), -2)

    def door_marker(self, angle: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Purple door marker: leaf centroid [..., 3] and its face normal [..., 2] (toward the robot)."""
        hinge = angle.new_tensor(self.hinge)
        along, normal = self.door_axes(angle)
        xy = hinge + 0.5 * self.door_length * along
        z = torch.full_like(angle, self.marker_z).unsqueeze(-1)
        return torch.cat((xy, z), -1), -normal

    def door_contact(self, angle: torch.Tensor, hand_xyz: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Where the hand is relative to the leaf.

        angle: [B]; hand_xyz: [B, 3] world. Returns (signed depth past the leaf's near face [B] m,
        positive on the far side; lever arm from the hinge [B] m; whether the hand is over the leaf [B]).
        """
        along, normal = self.door_axes(angle)
        rel = hand_xyz[..., :2] - hand_xyz.new_tensor(self.hinge)
        lever = (rel * along).sum(-1)
        depth = (rel * normal).sum(-1)
        over = (lever > 0.05) & (lever < self.door_length) & (hand_xyz[..., 2] > 0.05) & (hand_xyz[..., 2] < self.door_height)
        return depth, lever, over

    def step_door(
        self, angle: torch.Tensor, unlatched: torch.Tensor, prev_depth: torch.Tensor, hand_xyz: torch.Tensor, dt: float
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Advance the door by one control period.

        A latched leaf follows a hand that pushes it from the near side (the hand was at or before
        the leaf's face last step and is over the leaf); released, it springs back. Once pushed past
        ``door_unlatch_angle`` it unlatches and swings open at ``door_swing_rate``. A hand on the far
        side, or out of reach, does nothing.

        angle, prev_depth: [B] (rad, m); unlatched: [B] bool; hand_xyz: [B, 3] world.
        Returns (angle, unlatched, depth of the hand past the leaf after the update).
        """
        depth, lever, over = self.door_contact(angle, hand_xyz)
        pushing = ~unlatched & over & (prev_depth <= self.door_contact_tol) & (depth > 0)
        pushed_angle = angle + torch.atan2(depth, lever.clamp_min(0.05))
        latched_angle = torch.where(pushing, pushed_angle, angle * self.door_spring)
        new_unlatched = unlatched | (latched_angle >= self.door_unlatch_angle)
        swung = (angle + self.door_swing_rate * dt).clamp_max(self.door_open_angle)
        new_angle = torch.where(unlatched, swung, torch.where(new_unlatched, latched_angle.clamp_max(self.door_open_angle), latched_angle))
        depth_after, _, _ = self.door_contact(new_angle, hand_xyz)
        return new_angle, new_unlatched, depth_after

    # --- panel ------------------------------------------------------------------------------
    def panel_pressed(self, hand_xyz: torch.Tensor) -> torch.Tensor:
        """Whether the hand pushes the panel button in by at least ``press_depth``; [..., 3] -> [...] bool."""
        depth = self.end_wall_y - hand_xyz[..., 1]
        on_face = ((hand_xyz[..., 0] - self.panel_x).abs() <= self.panel_half_width) & (
            hand_xyz[..., 2] >= self.panel_z[0]
        ) & (hand_xyz[..., 2] <= self.panel_z[1])
        return on_face & (depth >= self.press_depth) & (depth <= self.press_max_depth)

    # --- markers ----------------------------------------------------------------------------
    def fixed_markers(self, device=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Panel, orange and yellow markers: positions [3, 3] and face normals [3, 2]."""
        z = self.marker_z
        pos = torch.tensor(
            [list(self.panel_center), [*self.orange_xy, z], [*self.yellow_xy, z]], dtype=torch.float32, device=device
        )
        normals = torch.tensor([[0.0, 1.0], [-1.0, 0.0], [-1.0, 0.0]], dtype=torch.float32, device=device)
        return pos, normals


def point_segment_distance(p: torch.Tensor, seg: torch.Tensor) -> torch.Tensor:
    """Distance from points to segments: p [..., 2], seg [..., 2, 2] (broadcast) -> [...] m."""
    a, b = seg[..., 0, :], seg[..., 1, :]
    ab = b - a
    t = (((p - a) * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-12)).clamp(0.0, 1.0)
    return (p - (a + t.unsqueeze(-1) * ab)).norm(dim=-1)


def segments_block(p: torch.Tensor, q: torch.Tensor, seg: torch.Tensor, end_margin: float = 0.03) -> torch.Tensor:
    """Whether the sight line p -> q crosses a segment, ignoring the last ``end_margin`` m before q.

    p, q: [..., 2]; seg: [..., 2, 2] (broadcast). Returns [...] bool. The margin lets a marker
    painted on a wall be seen despite that wall.
    """
    r = q - p
    a = seg[..., 0, :]
    s = seg[..., 1, :] - a
    denom = r[..., 0] * s[..., 1] - r[..., 1] * s[..., 0]
    ap = a - p
    t = (ap[..., 0] * s[..., 1] - ap[..., 1] * s[..., 0]) / denom
    u = (ap[..., 0] * r[..., 1] - ap[..., 1] * r[..., 0]) / denom
    t_max = 1.0 - end_margin / r.norm(dim=-1).clamp_min(1e-9)
    return (denom.abs() > 1e-12) & (t > 0) & (t < t_max) & (u >= 0) & (u <= 1)
