"""Kinematics of the robot: a differential-drive base and a hand with reach limits.

Frames: the base pose is (x, y, heading) in the world (m, m, rad; heading 0 faces +x). The hand is
a 3-D point in the torso frame (x forward, y left, z height above the floor, metres).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["RobotParams", "drive", "move_hand", "clamp_reach", "hand_to_world", "world_to_torso"]


@dataclass(frozen=True)
class RobotParams:
    """Physical limits of the robot (SI units)."""

    radius: float = 0.25  # base footprint (m)
    v_max: float = 0.5  # forward speed (m/s)
    omega_max: float = 1.0  # turn rate (rad/s)
    accel_max: float = 1.0  # forward acceleration (m/s^2)
    alpha_max: float = 3.0  # angular acceleration (rad/s^2)
    hand_speed: float = 0.15  # end-point speed per axis (m/s)
    shoulder: tuple[float, float, float] = (0.15, 0.0, 1.0)  # torso frame (m)
    reach: float = 0.8  # the hand stays within this distance of the shoulder (m)
    hand_x_min: float = 0.1  # ... and in front of the torso (m)
    hand_z: tuple[float, float] = (0.2, 1.6)  # ... and between these heights (m)
    hand_home: tuple[float, float, float] = (0.25, 0.0, 0.9)  # start posture (m)
    camera_height: float = 1.2  # stereo head on the torso (m)


def drive(pose: torch.Tensor, vel: torch.Tensor, cmd: torch.Tensor, p: RobotParams, dt: float) -> tuple[torch.Tensor, torch.Tensor]:
    """One control period of the base, ignoring obstacles.

    pose: [B, 3] (x, y, heading); vel: [B, 2] current (v m/s, omega rad/s); cmd: [B, 2] commanded
    (v, omega), clipped to the speed limits and reached under the acceleration limits.
    Returns the new pose and velocity (midpoint integration of the unicycle).
    """
    lim = cmd.new_tensor([p.v_max, p.omega_max])
    acc = cmd.new_tensor([p.accel_max, p.alpha_max]) * dt
    target = torch.maximum(torch.minimum(cmd, lim), -lim)
    new_vel = vel + torch.maximum(torch.minimum(target - vel, acc), -acc)
    v, w = new_vel.unbind(-1)
    mid = pose[:, 2] + 0.5 * w * dt
    new_pose = torch.stack((pose[:, 0] + v * torch.cos(mid) * dt, pose[:, 1] + v * torch.sin(mid) * dt, pose[:, 2] + w * dt), -1)
    heading = torch.remainder(new_pose[:, 2] + torch.pi, 2 * torch.pi) - torch.pi
    return torch.cat((new_pose[:, :2], heading.unsqueeze(-1)), -1), new_vel


def clamp_reach(hand: torch.Tensor, p: RobotParams) -> torch.Tensor:
    """Project torso-frame hand positions [..., 3] into the reachable set (sphere around the
    shoulder, intersected with x >= hand_x_min and hand_z[0] <= z <= hand_z[1])."""
    shoulder = hand.new_tensor(p.shoulder)
    off = hand - shoulder
    norm = off.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    hand = shoulder + off * (p.reach / norm).clamp_max(1.0)
    lo = hand.new_tensor([p.hand_x_min, -p.reach, p.hand_z[0]])
    hi = hand.new_tensor([p.shoulder[0] + p.reach, p.reach, p.hand_z[1]])
    return torch.maximum(torch.minimum(hand, hi), lo)


def move_hand(hand: torch.Tensor, vel: torch.Tensor, p: RobotParams, dt: float) -> torch.Tensor:
    """Integrate an end-point velocity [B, 3] (m/s, clipped per axis to hand_speed) for one period."""
    vel = vel.clamp(-p.hand_speed, p.hand_speed)
    return clamp_reach(hand + vel * dt, p)


def hand_to_world(pose: torch.Tensor, hand: torch.Tensor) -> torch.Tensor:
    """Torso-frame hand [B, 3] to world coordinates [B, 3] for base poses [B, 3]."""
    c, s = torch.cos(pose[:, 2]), torch.sin(pose[:, 2])
    x = pose[:, 0] + c * hand[:, 0] - s * hand[:, 1]
    y = pose[:, 1] + s * hand[:, 0] + c * hand[:, 1]
    return torch.stack((x, y, hand[:, 2]), -1)


def world_to_torso(pose: torch.Tensor, xyz: torch.Tensor) -> torch.Tensor:
    """World points [B, K, 3] to the torso frame of poses [B, 3] (z unchanged)."""
    c, s = torch.cos(pose[:, 2]).unsqueeze(-1), torch.sin(pose[:, 2]).unsqueeze(-1)
    dx, dy = xyz[..., 0] - pose[:, 0:1], xyz[..., 1] - pose[:, 1:2]
    return torch.stack((c * dx + s * dy, -s * dx + c * dy, xyz[..., 2]), -1)
