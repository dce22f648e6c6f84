"""PinBallEnv: TorchRL contract, batching, resets, seeding, truncation, gymnasium ids."""

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs, step_mdp

import envs
import envs.pinball as pinball
from envs.pinball import PINBALL_ABSTRACTIONS, PinBallEnv

F64 = torch.float64


def run(env, td, actions):
    """Step ``env`` from ``td`` with ``actions`` [T, *bs]; returns the next states [T, *bs, 4]."""
    out = []
    for a in actions:
        td = env.step(td.set("action", a))
        out.append(td["next", "state"])
        td = step_mdp(td)
    return torch.stack(out)


@pytest.mark.parametrize("batch_size, dtype", [((), torch.float32), ((4,), torch.float32), ((2, 3), F64)])
def test_check_env_specs(batch_size, dtype):
    env = PinBallEnv("pinball_hard_multi", batch_size=batch_size, max_steps=2, dtype=dtype, seed=0)
    check_env_specs(env)
    td = env.rollout(5, break_when_any_done=False)
    assert td["observation"].dtype == dtype and td["state"].dtype == F64
    assert td["action"].shape == (*batch_size, 5) and td["next", "reward"].shape == (*batch_size, 5, 1)
    assert td["next", "truncated"][..., 1, 0].all() and not td["next", "terminated"].any()
    assert env.abstractions == PINBALL_ABSTRACTIONS and env.abstractions is not PINBALL_ABSTRACTIONS


def test_batched_equals_each_ball_alone_and_unbatched():
    b, steps = 4, 100
    gen = torch.Generator().manual_seed(0)
    starts = torch.tensor([[0.055, 0.95, 0, 0], [0.945, 0.95, 0, 0]], dtype=F64).repeat(2, 1)
    actions = torch.randint(5, (steps, b), generator=gen)
    batched = PinBallEnv(batch_size=(b,), dtype=F64)
    states = run(batched, batched.reset_to(starts), actions)
    for k in range(b):
        for bs in ((), (1,)) if k == 0 else ((),):
            env = PinBallEnv(batch_size=bs, dtype=F64)
            alone = run(env, env.reset_to(starts[k].reshape(*bs, 4)), actions[:, k].reshape(steps, *bs))
            assert torch.equal(alone.reshape(steps, 4), states[:, k])
    assert (states[-1] - states[0]).abs().sum() > 0


def test_partial_reset_and_reset_to_state():
    env = PinBallEnv(batch_size=(4,), dtype=F64, seed=3)
    td = env.rollout(6, break_when_any_done=False)
    last = step_mdp(td[:, -1])
    mask = torch.tensor([[True], [False], [True], [False]])
    out = env.reset(last.set("_reset", mask))
    assert torch.equal(out["state"][1::2], last["state"][1::2]) and (out["step_count"][1::2] == 6).all()
    assert (out["state"][0::2, 2:] == 0).all() and (out["step_count"][0::2] == 0).all()
    starts = torch.tensor(env.layout.starts, dtype=F64)
    assert ((out["state"][0::2, None, :2] == starts).all(-1).any(-1)).all()

    target = torch.tensor([[0.3, 0.95, 0.1, -0.2]] * 4, dtype=F64)
    out = env.reset(TensorDict(state=target, batch_size=(4,)), set_state=True)
    assert torch.equal(out["state"], target) and torch.equal(out["observation"], target)
    assert torch.equal(env.reset_to(target)["state"], target)
    # partial reset to a given state: only the masked rows take it
    prev = last.clone().set("state", target.clone() + 0.01)
    out = env.reset(prev.set("_reset", mask).set("state", torch.where(mask, target, prev["state"])), set_state=True)
    assert torch.equal(out["state"][0::2], target[0::2]) and torch.equal(out["state"][1::2], target[1::2] + 0.01)
    # without set_state, a state in the input is ignored (rollout auto-resets stay random)
    fresh = env.reset(TensorDict(state=target, batch_size=(4,)))
    assert (fresh["state"][:, 2:] == 0).all()


def test_seeding_and_uniform_starts():
    def starts(seed):
        env = PinBallEnv(batch_size=(64,), seed=seed)
        return torch.stack([env.reset()["state"][:, 0] for _ in range(3)])

    assert torch.equal(starts(7), starts(7)) and not torch.equal(starts(7), starts(8))
    env = PinBallEnv(batch_size=(4000,))
    env.set_seed(1)
    first = env.reset()["state"][:, 0]
    assert set(first.tolist()) == {0.055, 0.945} and abs((first == 0.055).double().mean() - 0.5) < 0.05
    env.set_seed(1)
    assert torch.equal(env.reset()["state"][:, 0], first)


def test_terminated_balls_stay_put():
    env = PinBallEnv(batch_size=(2,), dtype=F64)
    near = torch.tensor([[0.5, 0.12, 0.0, -1.0], [0.5, 0.5, 0.0, 0.0]], dtype=F64)  # row 0 reaches the goal
    td, steps = env.reset_to(near), []
    for _ in range(4):  # plain steps, no auto-reset
        td = env.step(td.set("action", torch.tensor([3, 4])))
        steps.append(td["next"])
        td = step_mdp(td)
    nxt = torch.stack(steps, 1)
    assert nxt["terminated"][0, :, 0].tolist() == [False, True, True, True] and not nxt["terminated"][1].any()
    assert nxt["reward"][0, :, 0].tolist() == [-5.0, 10000.0, 0.0, 0.0]
    assert (nxt["state"][0, 2:] == nxt["state"][0, 1]).all() and nxt["step_count"][0, :, 0].tolist() == [1, 2, 2, 2]
    assert nxt["step_count"][1, :, 0].tolist() == [1, 2, 3, 4] and nxt["done"][0, 1:].all()


def test_gymnasium_ids():
    assert "PinBall-v0" in pinball.GYM_IDS and "PinBall-hard-single-v0" in pinball.GYM_IDS
    assert len(pinball.GYM_IDS) == 8 and pinball.GYM_IDS == envs.GYM_IDS
    for env_id in ("PinBall-v0", "PinBall-box-v0"):
        env = gymnasium.make(env_id)
        assert env.spec.max_episode_steps == 10_000
        check_env(env.unwrapped, skip_render_check=False)
        obs, _ = env.reset(seed=0)
        assert isinstance(obs, np.ndarray) and obs.shape == (4,) and obs.dtype == np.float32
        obs, reward, terminated, truncated, _ = env.step(0)
        assert reward == -5.0 and not terminated and not truncated and obs[2] > 0
        with pytest.raises(ValueError, match="0..4"):
            env.step(5)
    env = gymnasium.make("PinBall-hard-single-v0", max_episode_steps=2, render_mode="rgb_array")
    env.reset(seed=0)
    assert env.step(4)[3] is False and env.step(4)[3] is True
    assert env.render().shape == (400, 400, 3)


def test_gymnasium_env_matches_batched_env():
    """Same seed, same start, same actions: the gymnasium env and ``PinBallEnv`` agree exactly."""
    genv, env = gymnasium.make("PinBall-v0").unwrapped, PinBallEnv(dtype=F64)
    rng = np.random.default_rng(0)
    for seed in range(4):
        obs, _ = genv.reset(seed=seed)
        env.set_seed(seed)
        td = env.reset()
        assert obs.tolist() == td["observation"].float().tolist()
        for a in rng.integers(0, 5, 300):
            obs, reward, terminated, _, _ = genv.step(a)
            nxt = env.step(td.set("action", torch.tensor(a)))["next"]
            assert obs.tolist() == nxt["observation"].float().tolist() and reward == nxt["reward"].item()
            assert terminated == nxt["terminated"].item()
            if terminated:
                break
            td = nxt.exclude("reward", "done")


def test_random_episode_ends_at_the_cap():
    env = gymnasium.make("PinBall-empty-v0", max_episode_steps=50)
    env.reset(seed=1)
    env.action_space.seed(1)
    for t in range(1, 51):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            break
    assert t == 50 and truncated and not terminated


def test_step_from_bare_state_and_action():
    env = PinBallEnv(batch_size=(3,), dtype=F64)
    state = torch.tensor([[0.3, 0.95, 0.5, 0.1], [0.055, 0.95, 0, 0], [0.5, 0.3, -1, 1]], dtype=F64)
    action = torch.tensor([0, 3, 4])
    nxt = env.step(TensorDict(state=state, action=action, batch_size=(3,)))["next"]
    expected, _, reward = pinball.pinball_step(env.geometry, state, action)
    assert torch.equal(nxt["state"], expected) and torch.equal(nxt["reward"][:, 0], reward)
    assert (nxt["step_count"] == 1).all()
