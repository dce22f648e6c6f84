"""Keyboard teleoperation: a person flies the ball and the episode is recorded as a demonstration.

Arrow keys: right = ACC_X, down = ACC_Y (y grows downward), left = DEC_X, up = DEC_Y; no key = NONE
(with several keys held, the last pressed wins). Escape or closing the window stops.
pygame is an optional extra (``pip install .[teleop]``) and is imported only here, when called.

Run: ``python -m envs.pinball.teleop --layout pinball_hard_multi --episodes 2 --out demos/teleop``.
"""

from __future__ import annotations

import argparse
from typing import Callable

import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp

from .env import PinBallEnv
from .io import DemonstrationSet, as_trajectory
from .render import render_frame


def record_teleop(
    layout: str = "pinball_hard_multi",
    start=None,
    seed: int | None = None,
    max_steps: int = 5000,
    fps: float | None = 15.0,
    size: int = 600,
    on_frame: Callable[[int], None] | None = None,
    dtype: torch.dtype = torch.float32,
) -> TensorDict | None:
    """Record one episode; returns a trajectory ``[T]`` (rollout form) or ``None`` if no step was taken.

    Args:
        start: optional start state ``[4]``; otherwise a start of the layout drawn with ``seed``.
        fps: actions per second (``None``: as fast as possible, for scripted use).
        on_frame: called with the frame index before the events of that frame are read (tests post
            scripted key events from it).
    """
    import pygame

    keys = {pygame.K_RIGHT: 0, pygame.K_DOWN: 1, pygame.K_LEFT: 2, pygame.K_UP: 3}
    env = PinBallEnv(layout, dtype=dtype, seed=seed)
    td = env.reset() if start is None else env.reset_to(torch.as_tensor(start, dtype=torch.float64))
    pygame.display.init()
    screen = pygame.display.set_mode((size, size))
    pygame.display.set_caption(f"PinBall teleop: {env.layout.name}")
    clock = pygame.time.Clock()
    held: list[int] = []
    steps: list[TensorDict] = []
    path = [td["state"][:2].tolist()]
    try:
        for frame in range(max_steps):
            if on_frame is not None:
                on_frame(frame)
            events = pygame.event.get()
            if any(ev.type == pygame.QUIT or (ev.type == pygame.KEYDOWN and ev.key == pygame.K_ESCAPE) for ev in events):
                break
            for ev in events:
                if ev.type == pygame.KEYDOWN and ev.key in keys:
                    held.append(ev.key)
                elif ev.type == pygame.KEYUP and ev.key in held:
                    held.remove(ev.key)
            td = env.step(td.set("action", torch.tensor(keys[held[-1]] if held else 4)))
            steps.append(td)
            path.append(td["next", "state"][:2].tolist())
            image = render_frame(env.layout, td["next", "state"], path, size=size)
            screen.blit(pygame.image.frombuffer(image.tobytes(), (size, size), "RGB"), (0, 0))
            pygame.display.flip()
            if td["next", "done"].item():
                break
            td = step_mdp(td)
            if fps:
                clock.tick(fps)
    finally:
        pygame.display.quit()
    return as_trajectory(steps) if steps else None


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layout", default="pinball_hard_multi")
    parser.add_argument("--episodes", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", required=True, help="directory of the demonstration set")
    args = parser.parse_args(argv)
    trajs = [record_teleop(args.layout, seed=args.seed + k) for k in range(args.episodes)]
    demos = DemonstrationSet(layout=args.layout, source="teleop", seed=args.seed, trajectories=[t for t in trajs if t is not None])
    print(f"saved {len(demos)} trajectories to {demos.save(args.out)}")


if __name__ == "__main__":
    main()
