"""UBotEnv: the batched TorchRL environment of the door-and-panel task."""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from . import noise
from .abstractions import FEATURE_DIM, OBS_DIM
from .perception import PerceptionParams, features, filter_update, measure, ticks, unseen_features, visible
from .robot import RobotParams, clamp_reach, drive, hand_to_world, move_hand, world_to_torso
from .world import World, point_segment_distance

__all__ = ["UBotEnv"]


class UBotEnv(EnvBase):
    """B simulated uBots, each on its own copy of the door-and-panel world, stepped in one tensor op.

    Control period ``dt`` = 0.1 s; reward -1 per step. The episode terminates when the hand presses
    the panel and is truncated after ``max_steps`` steps.

    Action keys (one motor abstraction is applied per step):
      - "action": float [*B, 5] in [-1, 1] = (v, omega, hand_vx, hand_vy, hand_vz), scaled by
        (v_max m/s, omega_max rad/s, hand_speed m/s x3). Only the part of the engaged motor is used.
      - "motor": int64 [*B], 0 = base drive (v, omega), 1 = hand end-point velocity (torso frame).
        The part not engaged is commanded to zero (the base decelerates, the hand holds).
    Observation keys:
      - "observation": float [*B, 19], see ``envs.ubot.abstractions`` for the column layout.
      - "true_observation": float [*B, 15], the 15 feature columns without noise, filtering, holding
        or occlusion (for measuring perception error; a policy must not read it).
      - "pose": [*B, 3] base (x m, y m, heading rad); "hand": [*B, 3] hand in the torso frame (m);
        "door_angle": [*B, 1] rad (the door has unlatched once it is >= world.door_unlatch_angle;
        it is wide open at world.door_open_angle, and from then on "purple" is the panel marker).
    Reset input (optional): "start_pose" [*B, 3]; otherwise the start pose is ``start_pose`` plus a
    uniform jitter of +-``start_jitter`` per coordinate.

    Randomness: ``set_seed`` seeds an env-owned torch.Generator, which draws one key per robot;
    every noise draw hashes (robot key, episode, time step), so robot 0 of a batched env equals an
    unbatched env with the same seed and actions. Perception quality per robot: ``noise_scale``
    (multiplies the sensor noise) and ``dropout`` (probability of missing a visible marker per tick),
    settable with ``set_perception_quality``.
    """

    def __init__(
        self,
        batch_size: tuple[int, ...] | torch.Size = (),
        device: str | torch.device = "cpu",
        seed: int = 0,
        max_steps: int = 1000,
        dt: float = 0.1,
        start_pose: tuple[float, float, float] = (0.7, 0.0, 0.0),
        start_jitter: tuple[float, float, float] = (0.2, 0.25, 0.15),
        noise_scale: float = 1.0,
        dropout: float = 0.0,
        world: World = World(),
        robot: RobotParams = RobotParams(),
        perception: PerceptionParams = PerceptionParams(),
    ):
        batch_size = torch.Size(batch_size)
        if len(batch_size) > 1:
            raise ValueError("batch_size must be () or (B,)")
        super().__init__(device=device, batch_size=batch_size)
        self.n = batch_size[0] if batch_size else 1
        self.dt, self.max_steps = dt, max_steps
        self.world, self.robot, self.perception = world, robot, perception
        self._start = torch.tensor(start_pose, device=self.device)
        self._jitter = torch.tensor(start_jitter, device=self.device)
        self._walls = world.static_walls(self.device)
        self._fixed_markers, self._fixed_normals = world.fixed_markers(self.device)
        self.rng = torch.Generator()
        self._make_specs()
        self._init_state()
        self.set_perception_quality(noise_scale, dropout)
        self.set_seed(seed)

    # --- specs and state --------------------------------------------------------------------
    def _make_specs(self) -> None:
        bs = self.batch_size
        self.observation_spec = Composite(
            observation=Unbounded((*bs, OBS_DIM)),
            true_observation=Unbounded((*bs, FEATURE_DIM)),
            pose=Unbounded((*bs, 3)),
            hand=Unbounded((*bs, 3)),
            door_angle=Unbounded((*bs, 1)),
            shape=bs,
        )
        self.full_action_spec = Composite(
            action=Bounded(-1.0, 1.0, (*bs, 5)), motor=Categorical(2, shape=bs, dtype=torch.int64), shape=bs
        )
        self.full_reward_spec = Composite(reward=Unbounded((*bs, 1)), shape=bs)
        self.full_done_spec = Composite(
            done=Categorical(2, (*bs, 1), dtype=torch.bool),
            terminated=Categorical(2, (*bs, 1), dtype=torch.bool),
            truncated=Categorical(2, (*bs, 1), dtype=torch.bool),
            shape=bs,
        )

    def _init_state(self) -> None:
        n, dev = self.n, self.device
        self._pose = torch.zeros(n, 3, device=dev)
        self._vel = torch.zeros(n, 2, device=dev)
        self._hand = torch.tensor(self.robot.hand_home, device=dev).repeat(n, 1)
        self._door = torch.zeros(n, device=dev)
        self._unlatched = torch.zeros(n, dtype=torch.bool, device=dev)
        self._door_depth = torch.full((n,), -1.0, device=dev)
        self._pressed = torch.zeros(n, dtype=torch.bool, device=dev)
        self._step_count = torch.zeros(n, dtype=torch.int64, device=dev)
        self._motor = torch.zeros(n, dtype=torch.int64, device=dev)
        self._est = torch.zeros(n, 3, 3, device=dev)
        self._tracked = torch.zeros(n, 3, dtype=torch.bool, device=dev)
        self._vis = torch.zeros(n, 3, dtype=torch.bool, device=dev)
        self._torso_f, self._end_f = unseen_features(n, self.perception, self.robot.hand_home, dev)
        self._torso_f, self._end_f = self._torso_f.clone(), self._end_f.clone()
        self._episode = torch.zeros(n, dtype=torch.int64, device=dev)
        self._key = torch.zeros(n, dtype=torch.int64, device=dev)

    def set_perception_quality(self, noise_scale: float | torch.Tensor = 1.0, dropout: float | torch.Tensor = 0.0) -> None:
        """Per-robot sensor noise multiplier and marker dropout probability (scalars or shape batch_size)."""
        self.noise_scale = torch.as_tensor(noise_scale, dtype=torch.float32, device=self.device).expand(self.batch_size).reshape(self.n).clone()
        self.dropout = torch.as_tensor(dropout, dtype=torch.float32, device=self.device).expand(self.batch_size).reshape(self.n).clone()

    def _set_seed(self, seed: int | None) -> None:
        self.rng.manual_seed(0 if seed is None else int(seed))
        base = torch.randint(-(2**62), 2**62, (1,), generator=self.rng, dtype=torch.int64)
        self._key = noise.mix(base + torch.arange(self.n, dtype=torch.int64)).to(self.device)
        self._episode.zero_()

    # --- world queries ----------------------------------------------------------------------
    def _occluders(self) -> torch.Tensor:
        """Walls and the door leaf of every robot's world, [N, S + 1, 2, 2]."""
        walls = self._walls.expand(self.n, -1, -1, -1)
        return torch.cat((walls, self.world.door_segment(self._door).unsqueeze(1)), 1)

    def _door_open(self) -> torch.Tensor:
        """Whether each robot's door has swung wide open, [N] bool."""
        return self._door >= self.world.door_open_angle - 1e-4

    def _markers(self) -> tuple[torch.Tensor, torch.Tensor]:
        """World positions [N, 3, 3] and face normals [N, 3, 2] of the purple, orange, yellow markers
        each robot attends to (purple: the door marker until the door is wide open, then the panel)."""
        door_xyz, door_n = self.world.door_marker(self._door)
        pos = self._fixed_markers.expand(self.n, -1, -1).clone()
        nrm = self._fixed_normals.expand(self.n, -1, -1).clone()
        u = self._door_open().unsqueeze(-1)
        pos[:, 0] = torch.where(u, pos[:, 0], door_xyz)
        nrm[:, 0] = torch.where(u, nrm[:, 0], door_n)
        return pos, nrm

    def _perceive(self, tick: torch.Tensor, t: torch.Tensor) -> None:
        """Refresh the perception state where the 8 Hz clock ticks (tick [N] bool, time index t [N])."""
        markers, normals = self._markers()
        rel = world_to_torso(self._pose, markers)
        vis = visible(self._pose, rel, markers, normals, self._occluders(), self.perception)
        eps = noise.normal(self._key, self._episode, t, 9, stream=2).view(self.n, 3, 3)
        missed = noise.uniform(self._key, self._episode, t, 3, stream=3) < self.dropout.unsqueeze(-1)
        measured = vis & ~missed & tick.unsqueeze(-1)
        meas = measure(rel, eps, self.noise_scale, self.perception, self.robot.camera_height)
        est, tracked = filter_update(self._est, self._tracked, meas, measured, self.perception)
        self._est = est
        self._tracked = torch.where(tick.unsqueeze(-1), tracked, self._tracked)
        self._vis = torch.where(tick.unsqueeze(-1), measured, self._vis)
        torso_f, end_f = features(est, self._hand)
        self._torso_f = torch.where(measured.unsqueeze(-1), torso_f, self._torso_f)
        self._end_f = torch.where(measured.unsqueeze(-1), end_f, self._end_f)

    def _output(self) -> TensorDict:
        markers, _ = self._markers()
        true_torso, true_end = features(world_to_torso(self._pose, markers), self._hand)
        obs = torch.cat(
            (self._torso_f.flatten(1), self._end_f.flatten(1), self._motor.unsqueeze(-1).float(), self._vis.float()), -1
        )
        bs = self.batch_size
        return TensorDict(
            observation=obs.view(*bs, OBS_DIM),
            true_observation=torch.cat((true_torso.flatten(1), true_end.flatten(1)), -1).view(*bs, FEATURE_DIM),
            pose=self._pose.view(*bs, 3).clone(),
            hand=self._hand.view(*bs, 3).clone(),
            door_angle=self._door.view(*bs, 1).clone(),
            batch_size=bs,
            device=self.device,
        )

    # --- EnvBase ----------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        n, dev = self.n, self.device
        mask = torch.ones(n, dtype=torch.bool, device=dev)
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict["_reset"].reshape(n).to(dev)
        self._episode = torch.where(mask, self._episode + 1, self._episode)
        zero_t = torch.zeros(n, dtype=torch.int64, device=dev)
        if tensordict is not None and "start_pose" in tensordict.keys():
            start = tensordict["start_pose"].reshape(n, 3).to(dev, torch.float32)
        else:
            u = noise.uniform(self._key, self._episode, zero_t, 3, stream=1)
            start = self._start + self._jitter * (2 * u - 1)
        m1 = mask.unsqueeze(-1)
        self._pose = torch.where(m1, start, self._pose)
        self._vel = torch.where(m1, torch.zeros_like(self._vel), self._vel)
        home = torch.tensor(self.robot.hand_home, device=dev).expand(n, 3)
        self._hand = torch.where(m1, home, self._hand)
        self._door = torch.where(mask, torch.zeros_like(self._door), self._door)
        self._unlatched &= ~mask
        depth, _, _ = self.world.door_contact(self._door, hand_to_world(self._pose, self._hand))
        self._door_depth = torch.where(mask, depth, self._door_depth)
        self._pressed &= ~mask
        self._step_count = torch.where(mask, zero_t, self._step_count)
        self._motor = torch.where(mask, zero_t, self._motor)
        self._tracked &= ~m1
        self._vis &= ~m1
        torso0, end0 = unseen_features(n, self.perception, self.robot.hand_home, dev)
        self._torso_f = torch.where(m1.unsqueeze(-1), torso0, self._torso_f)
        self._end_f = torch.where(m1.unsqueeze(-1), end0, self._end_f)
        self._perceive(mask, zero_t)
        out = self._output()
        false = torch.zeros((*self.batch_size, 1), dtype=torch.bool, device=dev)
        out.update({"done": false, "terminated": false.clone(), "truncated": false.clone()})
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        n, rp, dt = self.n, self.robot, self.dt
        act = tensordict["action"].reshape(n, 5).to(torch.float32).clamp(-1.0, 1.0)
        motor = tensordict["motor"].reshape(n).long()
        base_on, hand_on = (motor == 0).unsqueeze(-1), (motor == 1).unsqueeze(-1)

        base_cmd = torch.where(base_on, act[:, :2] * act.new_tensor([rp.v_max, rp.omega_max]), 0.0)
        pose, vel = drive(self._pose, self._vel, base_cmd, rp, dt)
        hits = point_segment_distance(pose[:, None, :2], self._occluders()).min(-1).values < rp.radius
        self._pose = torch.cat((torch.where(hits.unsqueeze(-1), self._pose[:, :2], pose[:, :2]), pose[:, 2:]), -1)
        self._vel = torch.stack((torch.where(hits, 0.0, vel[:, 0]), vel[:, 1]), -1)
        self._hand = torch.where(hand_on, move_hand(self._hand, act[:, 2:] * rp.hand_speed, rp, dt), clamp_reach(self._hand, rp))
        self._motor = motor

        hand_w = hand_to_world(self._pose, self._hand)
        was_open = self._door_open()
        self._door, self._unlatched, self._door_depth = self.world.step_door(self._door, self._unlatched, self._door_depth, hand_w, dt)
        switched = (self._door_open() & ~was_open).unsqueeze(-1)  # purple now means the panel marker
        self._tracked[:, 0] &= ~switched[:, 0]
        torso0, end0 = unseen_features(n, self.perception, rp.hand_home, self.device)
        self._torso_f[:, 0] = torch.where(switched, torso0[:, 0], self._torso_f[:, 0])
        self._end_f[:, 0] = torch.where(switched, end0[:, 0], self._end_f[:, 0])
        self._pressed |= self.world.panel_pressed(hand_w)

        tick = ticks(self._step_count, dt, self.perception.rate_hz)
        self._step_count = self._step_count + 1
        self._perceive(tick, self._step_count)

        out = self._output()
        bs = self.batch_size
        terminated = self._pressed.view(*bs, 1).clone()
        truncated = (self._step_count >= self.max_steps).view(*bs, 1) & ~terminated
        out.update(
            {
                "reward": torch.full((*bs, 1), -1.0, device=self.device),
                "done": terminated | truncated,
                "terminated": terminated,
                "truncated": truncated,
            }
        )
        return out
