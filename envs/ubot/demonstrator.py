"""A simulated operator: six feedback controllers, one per skill, run on B robots at once.

Skills (label, abstraction, motor)::

    0 a torso-purple     base  drive to the door, steering at the door marker
    1 b endpoint-purple  hand  push the door open (hand to 10 cm past the door marker)
    2 c torso-orange     base  drive toward the back wall, holding the orange marker at ~35 deg left
    3 d torso-yellow     base  turn right in place (yellow in view) until the panel comes into view
    4 e torso-purple     base  drive to the panel, steering at the panel marker
    5 f endpoint-purple  hand  press the panel (hand to 6 cm past the panel marker)

Each controller computes its action from its own abstraction's columns of "observation" only
(a marker out of view is steered by where it was last seen: the held features). A skill switches
to the next where its stopping condition holds (``envs.ubot.skills.skill_stopped``, with this
demonstration's stop distances); the door's wide-open state is read from "door_angle".
At each switch the label and the motor abstraction change at once, then the operator idles
(zero action) for a random reaction delay before the new controller acts.

Per-demonstration variation: start pose (the env's reset jitter), speeds, gains, set points,
reaction delays, Gaussian action jitter, and the sensor noise scale. Degraded demonstrations
(like the paper's 3 discarded ones) multiply the sensor noise and drop markers at random.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp

from .env import UBotEnv
from .skills import SKILL_MOTORS, skill_stopped

__all__ = ["DemoParams", "Operator", "generate_demonstrations", "demonstration_set"]


@dataclass(frozen=True)
class DemoParams:
    """Ranges (low, high) from which each demonstration draws its operator constants (SI units)."""

    speed_a: tuple[float, float] = (0.25, 0.35)  # m/s
    speed_c: tuple[float, float] = (0.15, 0.22)
    turn_d: tuple[float, float] = (0.16, 0.22)  # rad/s
    speed_e: tuple[float, float] = (0.26, 0.36)
    hand_b: tuple[float, float] = (0.08, 0.12)  # m/s
    hand_f: tuple[float, float] = (0.07, 0.10)
    steer_gain: tuple[float, float] = (1.5, 2.5)  # (rad/s) per rad of marker angle
    hand_gain: tuple[float, float] = (1.5, 2.5)  # 1/s
    stop_a: tuple[float, float] = (0.52, 0.58)  # m, torso to door marker
    stop_c: tuple[float, float] = (1.42, 1.48)  # m, torso to orange marker
    bearing_c: tuple[float, float] = (math.radians(33), math.radians(36))
    stop_e: tuple[float, float] = (0.8, 0.86)  # m, torso to panel marker
    push_b: float = 0.10  # m past the door marker
    push_f: float = 0.06  # m past the panel marker
    delay: tuple[int, int] = (2, 6)  # reaction delay at a switch, steps (inclusive)
    jitter: float = 0.02  # std of the action noise (action units)
    noise_scale: tuple[float, float] = (0.8, 1.25)  # per-demonstration sensor noise multiplier
    degraded_noise_scale: float = 6.0  # degraded demonstrations multiply their noise by this
    degraded_dropout: float = 0.3  # ... and miss a visible marker at a tick with this probability


class Operator:
    """The batched operator policy: per-robot constants, current skill and reaction-delay counter.

    ``act(td)`` writes "action", "motor" and "skill_label" into a tensordict holding "observation";
    ``observe(next_td)`` advances the skill where its stopping condition holds.
    """

    def __init__(self, env: UBotEnv, params: DemoParams, generator: torch.Generator):
        self.env, self.p, self.g = env, params, generator
        n, dev = env.n, env.device
        self.dev = dev

        def draw(rng: tuple[float, float]) -> torch.Tensor:
            return (rng[0] + (rng[1] - rng[0]) * torch.rand(n, generator=generator)).to(dev)

        p = params
        self.speed = {"a": draw(p.speed_a), "c": draw(p.speed_c), "d": draw(p.turn_d), "e": draw(p.speed_e)}
        self.hand_speed = {"b": draw(p.hand_b), "f": draw(p.hand_f)}
        self.steer, self.hand_gain = draw(p.steer_gain), draw(p.hand_gain)
        self.stop = {"a": draw(p.stop_a), "c": draw(p.stop_c), "e": draw(p.stop_e)}
        self.bearing_c = draw(p.bearing_c)
        self.noise_scale = draw(p.noise_scale)
        self.skill = torch.zeros(n, dtype=torch.int64, device=dev)
        self.delay = torch.zeros(n, dtype=torch.int64, device=dev)
        self.finished = torch.zeros(n, dtype=torch.bool, device=dev)
        self._motors = torch.tensor(SKILL_MOTORS, device=dev)

    def _base(self, v: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        rp = self.env.robot
        zeros = torch.zeros(v.shape[0], 3, device=self.dev)
        return torch.cat(((v / rp.v_max).unsqueeze(-1), (w.clamp(-0.5, 0.5) / rp.omega_max).unsqueeze(-1), zeros), -1)

    def _reach(self, diff: torch.Tensor, push: float, speed: torch.Tensor) -> torch.Tensor:
        """Hand velocity toward ``push`` m past the marker, straight line, saturated at ``speed``."""
        err = diff + diff.new_tensor([push, 0.0, 0.0])
        dist = err.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        vel = err / dist * torch.minimum(speed.unsqueeze(-1), self.hand_gain.unsqueeze(-1) * dist)
        return torch.cat((torch.zeros(diff.shape[0], 2, device=self.dev), vel / self.env.robot.hand_speed), -1)

    def _controllers(self, obs: torch.Tensor) -> torch.Tensor:
        """Actions of all six controllers for every robot, [N, 6, 5]; each reads only its own columns."""
        th_p, th_o = obs[:, 1], obs[:, 3]
        zero = torch.zeros_like(th_p)
        steer_p = self.steer * th_p
        return torch.stack(
            (
                self._base(self.speed["a"], steer_p),
                self._reach(obs[:, 6:9], self.p.push_b, self.hand_speed["b"]),
                self._base(self.speed["c"], self.steer * (th_o - self.bearing_c)),
                self._base(zero, -self.speed["d"]),
                self._base(self.speed["e"], steer_p),
                self._reach(obs[:, 6:9], self.p.push_f, self.hand_speed["f"]),
            ),
            1,
        )

    def act(self, td: TensorDict) -> TensorDict:
        """Write "action" [*B, 5], "motor" [*B] and "skill_label" [*B] for the current observation."""
        n, bs = self.env.n, self.env.batch_size
        obs = td["observation"].reshape(n, -1)
        action = self._controllers(obs).gather(1, self.skill.view(n, 1, 1).expand(n, 1, 5)).squeeze(1)
        jitter = self.p.jitter * torch.randn(n, 5, generator=self.g).to(self.dev)
        motor = self._motors[self.skill]
        active = torch.where((motor == 0).unsqueeze(-1), torch.tensor([1.0, 1, 0, 0, 0], device=self.dev), torch.tensor([0.0, 0, 1, 1, 1], device=self.dev))
        idle = (self.delay > 0) | self.finished
        action = torch.where(idle.unsqueeze(-1), 0.0, (action + jitter * active).clamp(-1.0, 1.0))
        td.set("action", action.view(*bs, 5))
        td.set("motor", motor.view(*bs))
        td.set("skill_label", self.skill.clone().view(*bs))
        return td

    def observe(self, next_td: TensorDict) -> None:
        """Count down reaction delays and switch skills whose stopping condition holds."""
        n = self.env.n
        obs = next_td["observation"].reshape(n, -1)
        door = next_td["door_angle"].reshape(n)
        self.finished |= next_td["done"].reshape(n)
        stop = skill_stopped(self.skill, obs, door, next_td["terminated"].reshape(n), a_door=self.stop["a"],
                             c_orange=self.stop["c"], e_panel=self.stop["e"],
                             door_open_angle=self.env.world.door_open_angle)
        acting = self.delay == 0
        switch = stop & acting & ~self.finished
        self.delay = torch.where(acting, self.delay, self.delay - 1)
        lo, hi = self.p.delay
        new_delay = torch.randint(lo, hi + 1, (n,), generator=self.g).to(self.dev)
        self.delay = torch.where(switch, new_delay, self.delay)
        self.skill = torch.where(switch, self.skill + 1, self.skill)


def generate_demonstrations(
    n: int,
    seed: int = 0,
    degraded: torch.Tensor | list[bool] | None = None,
    params: DemoParams = DemoParams(),
    max_steps: int = 1000,
    device: str | torch.device = "cpu",
) -> list[TensorDict]:
    """Roll out ``n`` demonstrations in one batched env and return them, each trimmed at its end.

    seed: seeds both the env (start poses, sensor noise) and the operator (its constants, delays,
    jitter). degraded: bool per demonstration (default none); degraded ones get
    ``params.degraded_noise_scale`` times the noise and ``params.degraded_dropout`` marker dropout.
    Returns a list of n TensorDicts of shape [T_i] with the env's keys ("observation",
    "true_observation", "pose", "hand", "door_angle", "action", "motor", "done", "terminated",
    "truncated", "next": {...same observation keys..., "reward", "done", "terminated", "truncated"})
    plus "skill_label" (int64, 0..5 = a..f). T_i runs up to and including the step that pressed the
    panel (or max_steps if it never did).
    """
    env = UBotEnv(batch_size=(n,), device=device, seed=seed, max_steps=max_steps)
    gen = torch.Generator().manual_seed(seed + 7919)
    op = Operator(env, params, gen)
    bad = torch.zeros(n, dtype=torch.bool) if degraded is None else torch.as_tensor(degraded, dtype=torch.bool)
    scale = op.noise_scale.cpu() * torch.where(bad, params.degraded_noise_scale, 1.0)
    env.set_perception_quality(scale, torch.where(bad, params.degraded_dropout, 0.0))
    td = env.reset()
    steps = []
    for _ in range(max_steps):
        td = env.step(op.act(td))
        steps.append(td)
        op.observe(td["next"])
        if bool(td["next", "done"].all()):
            break
        td = step_mdp(td, keep_other=False, exclude_action=True)
    traj = torch.stack(steps, 1)
    done = traj["next", "done"].squeeze(-1)
    first = torch.where(done.any(1), done.float().argmax(1), torch.full((n,), done.shape[1] - 1)) + 1
    return [traj[i, : int(first[i])] for i in range(n)]


def demonstration_set(n: int = 12, n_degraded: int = 3, seed: int = 0, params: DemoParams = DemoParams()) -> tuple[list[TensorDict], torch.Tensor]:
    """The paper's setting: ``n`` demonstrations, ``n_degraded`` of them (at seeded random
    positions) degraded. Returns (demonstrations, degraded mask [n] bool)."""
    g = torch.Generator().manual_seed(seed + 104729)
    mask = torch.zeros(n, dtype=torch.bool)
    mask[torch.randperm(n, generator=g)[:n_degraded]] = True
    return generate_demonstrations(n, seed=seed, degraded=mask, params=params), mask
