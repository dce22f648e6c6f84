"""UBotEnv: specs, kinematics, door and panel mechanics, perception, batching and seeding."""
import math
import pathlib

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from envs.ubot import ABSTRACTIONS, OBS_DIM, PerceptionParams, RobotParams, UBotEnv, World
from envs.ubot.perception import measure, ticks
from envs.ubot.robot import clamp_reach, drive, move_hand

RP = RobotParams()


def _env(pose, batch=(), **kw):
    env = UBotEnv(batch_size=batch, **kw)
    pose = torch.as_tensor(pose, dtype=torch.float32).expand(*env.batch_size, 3)
    td = env.reset(TensorDict({"start_pose": pose}, batch_size=env.batch_size))
    return env, td


def _act(env, td, action, motor):
    td["action"] = torch.as_tensor(action, dtype=torch.float32).expand(*env.batch_size, 5).clone()
    td["motor"] = torch.full(env.batch_size, motor, dtype=torch.int64)
    out = env.step(td)
    return out, out["next"]


@pytest.mark.parametrize("batch", [(), (3,)])
def test_check_env_specs(batch):
    env = UBotEnv(batch_size=batch)
    check_env_specs(env)
    td = env.rollout(5)
    assert td["next", "observation"].shape == (*batch, 5, OBS_DIM)


def test_abstractions_are_column_views():
    names = [a["name"] for a in ABSTRACTIONS]
    assert names == ["torso-purple", "torso-orange", "torso-yellow", "endpoint-purple", "endpoint-orange", "endpoint-yellow"]
    cols = [c for a in ABSTRACTIONS for c in a["columns"]]
    assert cols == list(range(15))
    for a in ABSTRACTIONS:
        assert len(a["low"]) == len(a["high"]) == len(a["columns"]) == (2 if a["motor"] == 0 else 3)
        assert all(lo < hi for lo, hi in zip(a["low"], a["high"]))


def test_envs_never_import_the_algorithm():
    for f in pathlib.Path(__file__).parents[1].joinpath("envs", "ubot").glob("*.py"):
        assert "cst_torchrl" not in f.read_text(), f


def test_drive_straight_with_bounded_acceleration():
    pose, vel = torch.tensor([[1.0, 0.0, 0.0]]), torch.zeros(1, 2)
    xs = []
    for _ in range(20):
        new_pose, new_vel = drive(pose, vel, torch.tensor([[1.0, 0.0]]), RP, 0.1)
        assert abs(float(new_vel[0, 0] - vel[0, 0])) <= RP.accel_max * 0.1 + 1e-6
        pose, vel = new_pose, new_vel
        xs.append(float(pose[0, 0]))
    assert float(vel[0, 0]) == pytest.approx(RP.v_max)  # commanded 1.0 m/s is clipped to v_max
    assert float(pose[0, 1]) == 0.0 and float(pose[0, 2]) == 0.0
    v = [min(RP.v_max, RP.accel_max * 0.1 * (k + 1)) for k in range(20)]
    assert xs[-1] == pytest.approx(1.0 + 0.1 * sum(v), abs=1e-5)


def test_turn_in_place():
    pose, vel = torch.tensor([[2.0, 0.3, 0.0]]), torch.zeros(1, 2)
    for _ in range(10):
        pose, vel = drive(pose, vel, torch.tensor([[0.0, 0.5]]), RP, 0.1)
    assert pose[0, :2].tolist() == pytest.approx([2.0, 0.3])
    w = [min(0.5, RP.alpha_max * 0.1 * (k + 1)) for k in range(10)]
    assert float(pose[0, 2]) == pytest.approx(0.1 * sum(w), abs=1e-5)


def test_env_drives_and_walls_block():
    env, td = _env([2.5, 0.0, 0.0])
    for _ in range(60):
        td, nxt = _act(env, td, [1, 0, 0, 0, 0], 0)
        td = nxt
    x = float(td["pose"][0])
    assert x == pytest.approx(World().door_x - RP.radius, abs=0.06)  # stopped by the closed door
    assert float(td["door_angle"]) == 0.0


def test_reach_limits_clamp_the_hand():
    hand = torch.tensor([[0.25, 0.0, 0.9]])
    for _ in range(200):
        hand = move_hand(hand, torch.tensor([[1.0, 0.5, 1.0]]), RP, 0.1)
    off = hand - torch.tensor(RP.shoulder)
    assert float(off.norm()) <= RP.reach + 1e-5
    assert RP.hand_z[0] - 1e-6 <= float(hand[0, 2]) <= RP.hand_z[1] + 1e-6
    assert torch.allclose(clamp_reach(hand, RP), hand)
    far = clamp_reach(torch.tensor([[5.0, -3.0, -2.0]]), RP)
    assert float((far - torch.tensor(RP.shoulder)).norm()) <= RP.reach + 1e-5
    assert float(far[0, 2]) >= RP.hand_z[0] - 1e-6
    # the speed is bounded per axis
    step = move_hand(torch.tensor([[0.3, 0.0, 1.0]]), torch.tensor([[9.0, 0.0, 0.0]]), RP, 0.1)
    assert float(step[0, 0]) == pytest.approx(0.3 + RP.hand_speed * 0.1)


def _push(pose, steps=60, hand=(1, 0, 0.15)):
    env, td = _env(pose)
    angles = []
    for _ in range(steps):
        td, nxt = _act(env, td, [0, 0, *hand], 1)
        td = nxt
        angles.append(float(td["door_angle"]))
    return env, td, angles


def test_pushing_opens_the_door():
    w = World()
    env, td, angles = _push([3.45, 0.0, 0.0])
    first = next(i for i, a in enumerate(angles) if a >= w.door_unlatch_angle)
    assert angles[:first] == sorted(angles[:first])  # pushed gradually while latched
    assert angles[-1] == pytest.approx(w.door_open_angle)
    assert first + 8 < len(angles)
    # the way through is now visible: orange marker seen, purple is the panel (out of view)
    assert td["observation"][17] == 1.0


def test_door_stays_closed_without_push_or_from_far_or_from_behind():
    env, td = _env([3.45, 0.0, 0.0])
    for _ in range(40):
        td, nxt = _act(env, td, [0.0, 0.0, 0.0, 0.0, 0.0], 0)
        td = nxt
    assert float(td["door_angle"]) == 0.0
    _, _, far = _push([2.0, 0.0, 0.0])
    assert max(far) == 0.0
    _, _, behind = _push([4.6, 0.0, math.pi])
    assert max(behind) == 0.0


def test_a_released_latched_door_springs_back():
    env, td = _env([3.45, 0.0, 0.0])
    for _ in range(200):  # creep the hand forward until the leaf has moved a little
        td, nxt = _act(env, td, [0, 0, 0.2, 0, 0], 1)
        td = nxt
        if float(td["door_angle"]) > 0.02:
            break
    assert 0.0 < float(td["door_angle"]) < World().door_unlatch_angle
    for _ in range(10):
        td, nxt = _act(env, td, [0, 0, -1, 0, 0], 1)
        td = nxt
    assert float(td["door_angle"]) < 0.001


def test_panel_press_terminates():
    w = World()
    env, td = _env([w.panel_x, w.end_wall_y + 0.75, -math.pi / 2], max_steps=200)
    target = torch.tensor([0.78, 0.0, w.panel_center[2]])
    for t in range(150):
        err = (target - td["hand"]) / (RP.hand_speed * 0.1)
        out, nxt = _act(env, td, torch.cat((torch.zeros(2), err.clamp(-1, 1))), 1)
        assert float(nxt["reward"]) == -1.0
        if bool(nxt["terminated"]):
            break
        assert not bool(nxt["done"])
        td = nxt
    assert bool(nxt["terminated"]) and bool(nxt["done"]) and not bool(nxt["truncated"])


def test_step_limit_truncates():
    env = UBotEnv(max_steps=5)
    td = env.rollout(10, break_when_any_done=True)
    assert td.shape == (5,)
    assert bool(td["next", "truncated"][-1]) and not bool(td["next", "terminated"][-1])


def test_perception_clock_is_8hz():
    t = ticks(torch.arange(100), 0.1, 8.0)
    assert int(t.sum()) == 80
    assert t[:5].tolist().count(True) == 4


def test_noise_std_grows_with_distance_squared():
    p = PerceptionParams()
    g = torch.Generator().manual_seed(0)
    stds = []
    for d in (1.0, 2.0, 4.0):
        rel = torch.tensor([d, 0.0, 1.2]).expand(4000, 1, 3)
        m = measure(rel, torch.randn(4000, 1, 3, generator=g), torch.ones(4000), p, camera_height=1.2)
        stds.append(float((m[:, 0, 0] - d).std()))
        assert stds[-1] == pytest.approx(p.sigma_range0 + p.sigma_range_k * d**2, rel=0.1)
    assert stds[0] < stds[1] < stds[2]


def test_env_noise_grows_with_distance():
    env = UBotEnv(batch_size=(400,), seed=1)
    pose = torch.tensor([[3.0, 0.0, 0.0]] * 200 + [[0.8, 0.0, 0.0]] * 200)
    td = env.reset(TensorDict({"start_pose": pose}, batch_size=[400]))
    err = td["observation"][:, 0] - td["true_observation"][:, 0]  # first tick: the raw measurement
    assert err[200:].std() > 4 * err[:200].std()


def test_visibility_field_of_view_and_occlusion():
    env, td = _env([2.0, 0.0, math.pi])  # facing away from the door
    assert td["observation"][16] == 0.0
    assert td["observation"][0] == PerceptionParams().unseen_distance
    env, td = _env([2.0, 0.0, 0.0])  # facing the closed door: the markers behind it are hidden
    assert td["observation"][16:].tolist() == [1.0, 0.0, 0.0]
    env, td = _env([3.0, -0.2, 0.25])  # orange in view angle, but behind the closed door
    true = td["true_observation"]
    assert abs(float(true[3])) < PerceptionParams().half_fov and td["observation"][17] == 0.0
    env, td = _env([2.0, 0.0, 0.0], perception=PerceptionParams(half_fov=math.radians(1.0)))
    assert td["observation"][16] == 1.0  # dead ahead is still in a 2-degree field of view
    env, td = _env([2.0, 0.5, 0.0], perception=PerceptionParams(half_fov=math.radians(1.0)))
    assert td["observation"][16] == 0.0


def _hold_still(alpha, steps=60):
    env, td = _env([2.0, 0.0, 0.0], seed=3, perception=PerceptionParams(alpha=alpha))
    vals = []
    for _ in range(steps):
        td, nxt = _act(env, td, [0.0] * 5, 0)
        td = nxt
        vals.append(float(td["observation"][0]))
    return torch.tensor(vals[10:])


def test_filtering_reduces_variance():
    assert _hold_still(0.4).var() < 0.5 * _hold_still(1.0).var()


def test_batched_equals_unbatched_and_seeding():
    g = torch.Generator().manual_seed(0)
    acts = torch.rand(40, 3, 5, generator=g) * 2 - 1
    motors = torch.randint(0, 2, (40, 3), generator=g)

    def roll(batch, seed):
        env = UBotEnv(batch_size=batch, seed=seed)
        td, obs = env.reset(), []
        for t in range(40):
            td["action"] = acts[t] if batch else acts[t, 0]
            td["motor"] = motors[t] if batch else motors[t, 0]
            td = env.step(td)["next"]
            obs.append(td["observation"].clone())
        return torch.stack(obs)

    single, batched = roll((), 7), roll((3,), 7)
    assert torch.equal(single, batched[:, 0])
    assert torch.equal(roll((3,), 7), batched)
    assert not torch.equal(roll((3,), 8), batched)


def test_partial_reset_keeps_other_robots():
    env = UBotEnv(batch_size=(2,))
    td = env.reset()
    for _ in range(5):
        td["action"], td["motor"] = torch.ones(2, 5), torch.zeros(2, dtype=torch.int64)
        td = env.step(td)["next"]
    pose = td["pose"].clone()
    td["_reset"] = torch.tensor([[False], [True]])
    out = env.reset(td)
    assert torch.equal(out["pose"][0], pose[0])
    assert not torch.equal(out["pose"][1], pose[1])
    out["action"], out["motor"] = torch.zeros(2, 5), torch.zeros(2, dtype=torch.int64)
    nxt = env.step(out)["next"]  # the robot that was not reset keeps its internal state
    assert float(nxt["pose"][0, 0]) > float(pose[0, 0])
