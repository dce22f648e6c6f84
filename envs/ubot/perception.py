"""Stereo-like marker perception at 8 Hz: visibility, distance-dependent noise, filtering.

Three marker kinds are perceived, in this order: purple, orange, yellow (K = 3). For each, the
perceived quantity is the marker's 3-D position in the torso frame (x forward, y left, z height,
metres). Noise is stereo-like: along the line of sight the standard deviation is
``sigma_range0 + sigma_range_k * d**2`` (d = camera-to-marker distance), across it
``sigma_bearing * d``; both are multiplied by a per-robot ``noise_scale``. A marker is measured only
when it is within ``half_fov`` of the torso's heading, within its kind's ``max_range`` (the yellow
marker is a small disc that the blob detector finds only within 1.6 m), seen from the front of
the surface it is painted on, and no wall or the door leaf is in the way; a visible marker may still
be missed with probability ``dropout`` (per robot; 0 by default).

Measurements are smoothed by an exponential filter (gain ``alpha`` per 8 Hz tick, re-initialised
when a marker is re-acquired after a miss). The features derived from the estimate (torso distance
and angle, hand-to-marker difference) are refreshed only when the 8 Hz clock ticks and the marker is
measured; otherwise they hold their last value. Before a marker is first seen its features read
``unseen_features``: straight ahead at ``unseen_distance``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .world import segments_block

__all__ = ["PerceptionParams", "ticks", "visible", "measure", "features", "unseen_features", "filter_update"]

K = 3  # marker kinds: purple, orange, yellow


@dataclass(frozen=True)
class PerceptionParams:
    """Camera and filter constants (SI units)."""

    rate_hz: float = 8.0
    half_fov: float = math.radians(40.0)
    max_range: tuple[float, float, float] = (7.0, 7.0, 1.6)  # per kind; the yellow disc is small
    unseen_distance: float = 4.0  # a never-seen marker reads as this far straight ahead
    sigma_range0: float = 0.005  # m
    sigma_range_k: float = 0.004  # 1/m: range std grows with distance squared
    sigma_bearing: float = 0.004  # rad
    alpha: float = 0.5  # exponential filter gain per tick


def ticks(step: torch.Tensor, dt: float, rate_hz: float) -> torch.Tensor:
    """Whether the perception clock ticks during control step ``step`` -> ``step + 1``.

    step: [B] int64 (steps since reset). With dt = 0.1 s and 8 Hz this is 4 steps out of 5.
    """
    per_step = round(dt * rate_hz * 1_000_000)
    return ((step + 1) * per_step) // 1_000_000 > (step * per_step) // 1_000_000


def visible(
    pose: torch.Tensor, rel: torch.Tensor, markers: torch.Tensor, normals: torch.Tensor, occluders: torch.Tensor, p: PerceptionParams
) -> torch.Tensor:
    """Which markers the camera can see.

    pose: [B, 3]; rel: [B, K, 3] torso-frame marker positions; markers: [B, K, 3] world; normals:
    [B, K, 2] world face normals; occluders: [B, S, 2, 2] wall and door segments. Returns [B, K] bool.
    """
    bearing = torch.atan2(rel[..., 1], rel[..., 0])
    dist = rel[..., :2].norm(dim=-1)
    to_cam = pose[:, None, :2] - markers[..., :2]
    facing = (to_cam * normals).sum(-1) > 0
    cam = pose[:, None, None, :2].expand(-1, markers.shape[1], occluders.shape[1], -1)
    tgt = markers[:, :, None, :2].expand_as(cam)
    blocked = segments_block(cam, tgt, occluders[:, None]).any(-1)
    return (bearing.abs() <= p.half_fov) & (dist <= dist.new_tensor(p.max_range)) & facing & ~blocked


def measure(rel: torch.Tensor, eps: torch.Tensor, noise_scale: torch.Tensor, p: PerceptionParams, camera_height: float) -> torch.Tensor:
    """Noisy torso-frame marker positions.

    rel: [B, K, 3] true positions; eps: [B, K, 3] standard normals (along the sight line, across it
    horizontally, across it vertically); noise_scale: [B]. Returns [B, K, 3].
    """
    sight = rel - rel.new_tensor([0.0, 0.0, camera_height])
    d = sight.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    u = sight / d
    horiz = torch.stack((-u[..., 1], u[..., 0], torch.zeros_like(u[..., 0])), -1)
    horiz = horiz / horiz.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    vert = torch.cross(u, horiz, dim=-1)
    s = noise_scale[:, None, None]
    sig_r = s * (p.sigma_range0 + p.sigma_range_k * d**2)
    sig_b = s * p.sigma_bearing * d
    return rel + u * sig_r * eps[..., 0:1] + (horiz * eps[..., 1:2] + vert * eps[..., 2:3]) * sig_b


def features(est: torch.Tensor, hand: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Torso features [B, K, 2] (planar distance m, angle rad, left positive) and endpoint
    features [B, K, 3] (marker minus hand, torso frame, m) of estimates est [B, K, 3], hand [B, 3]."""
    torso = torch.stack((est[..., :2].norm(dim=-1), torch.atan2(est[..., 1], est[..., 0])), -1)
    return torso, est - hand[:, None, :]


def unseen_features(batch: int, p: PerceptionParams, hand_home: tuple[float, float, float], device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Features of a never-seen marker: straight ahead at unseen_distance, at the home hand's height."""
    est = torch.tensor([p.unseen_distance, 0.0, hand_home[2]], device=device).expand(batch, K, 3)
    return features(est, torch.tensor(hand_home, device=device).expand(batch, 3))


def filter_update(
    est: torch.Tensor, tracked: torch.Tensor, meas: torch.Tensor, measured: torch.Tensor, p: PerceptionParams
) -> tuple[torch.Tensor, torch.Tensor]:
    """Exponential filter over one tick.

    est, meas: [B, K, 3]; tracked (measured at the previous tick), measured: [B, K] bool.
    Returns the new estimate (held where not measured) and the new tracked flags.
    """
    blended = torch.where(tracked.unsqueeze(-1), est + p.alpha * (meas - est), meas)
    return torch.where(measured.unsqueeze(-1), blended, est), measured
