"""WaypointsEnv: the TorchRL contract, the three phases in order, the demonstrator's episodes."""

import torch
from torchrl.envs.utils import check_env_specs, step_mdp

from envs.waypoints import WaypointsEnv, scripted_action


def test_specs_and_phases_in_order_under_the_demonstrator():
    env = WaypointsEnv(batch_size=(8,), seed=0)
    check_env_specs(env)
    g, td = torch.Generator().manual_seed(0), env.reset()
    phases, done, lengths = [td["phase"]], torch.zeros(8, dtype=torch.bool), torch.zeros(8, dtype=torch.long)
    for t in range(env.max_steps):
        td = env.step(scripted_action(td, env, eps=0.1, generator=g))
        finished = td["next", "terminated"].squeeze(-1) & ~done
        assert (td["next", "reward"].squeeze(-1)[finished] == 100).all()
        lengths[finished], done = t + 1, done | finished
        td = step_mdp(td)
        phases.append(torch.where(done, 2, td["phase"]))
        if done.all():
            break
    phases = torch.stack(phases)  # [T, 8]: never back, never skipped, ends at the goal's phase
    assert done.all() and ((phases.diff(dim=0) >= 0) & (phases.diff(dim=0) <= 1)).all()
    assert (130 <= lengths).all() and (lengths <= 190).all()


def test_moves_clip_to_the_unit_square_and_reward_minus_one():
    env = WaypointsEnv(start=(0.99, 0.5), start_jitter=0.0)
    td = env.step(env.reset().set("action", torch.tensor(0)))
    assert td["next", "position"][0] == 1.0 and td["next", "reward"].item() == -1
    obs = td["next", "observation"]
    assert obs[:2].tolist() == [1.0, 0.5]
    # the distances to A (0.15, 0.85), B (0.85, 0.85) and the goal (0.85, 0.15), over sqrt 2
    expect = torch.tensor([[0.85, 0.35], [0.15, 0.35], [0.15, 0.35]]).norm(dim=-1) / 2**0.5
    assert torch.allclose(obs[2:], expect.to(obs.dtype), atol=1e-6)
