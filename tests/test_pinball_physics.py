"""PinBall dynamics: hand-computed cases (each checked on the kernel and on the scalar reference),
the kernel against the scalar reference on long random runs on every shipped layout, and the
rollout kernel and the env against the kernel."""

import math
import random

import pytest
import torch

from envs.pinball import PinBallEnv
from envs.pinball.layout import Layout, layout_names, load_layout
from envs.pinball.physics import Geometry, pinball_rollout, pinball_step
from envs.pinball.reference import ScalarPinBall


R = 0.02  # ball radius of the test layouts; a speed of 0.5 moves 0.0005 per sub-step
NONE, ACC_X, DEC_Y = 4, 0, 3


def make_layout(*polygons, target="0.9 0.9 0.01"):
    """A raw ``Layout`` (no walls, so no parser checks): polygons as "x1 y1 x2 y2 ..." strings."""
    tx, ty, tr = map(float, target.split())
    polys = tuple(tuple(zip(v[0::2], v[1::2])) for v in ([float(w) for w in p.split()] for p in polygons))
    return Layout("test", ball_radius=R, target=(tx, ty), target_radius=tr, starts=((0.5, 0.5),), polygons=polys)


def both(layout, state, action=NONE):
    """One action on the batched physics and on the scalar reference; checks they agree."""
    state_t, goal, reward = pinball_step(Geometry(layout), torch.tensor([state], dtype=torch.float64), torch.tensor([action]))
    ref_state, ref_reward, ref_goal = ScalarPinBall(layout).step(state, action)
    assert state_t[0].tolist() == pytest.approx(ref_state, abs=1e-15)
    assert (reward.item(), goal.item()) == (ref_reward, ref_goal)
    return ref_state, ref_reward, ref_goal


def close(a, b):
    assert a == pytest.approx(b, abs=1e-12)


BOX_TOP = "0.3 0.5 0.7 0.5 0.7 0.6 0.3 0.6"  # its top edge is horizontal at y = 0.5


def test_bounce_on_horizontal_edge():
    y0 = 0.5 - R - 0.0002  # first sub-step brings the centre within R of the edge
    s, reward, _ = both(make_layout(BOX_TOP), (0.5, y0, 0.0, 0.5))
    close(s, (0.5, y0 + 0.0005 - 19 * 0.0005, 0.0, -0.5 * 0.995))
    assert reward == -1.0


def test_bounce_on_vertical_edge():
    x0 = 0.5 - R - 0.0002
    s, _, _ = both(make_layout("0.5 0.3 0.5 0.7 0.6 0.7 0.6 0.3"), (x0, 0.5, 0.5, 0.0))
    close(s, (x0 + 0.0005 - 19 * 0.0005, 0.5, -0.5 * 0.995, 0.0))


def test_bounce_on_diagonal_edge():
    # edge (0.5, 0.5) -> (0.7, 0.3); v = (0.5, 0) mirrors on e = (1, -1)/sqrt2 to (0, -0.5)
    off = (R + 0.0002) / math.sqrt(2)
    x0, y0 = 0.6 - off, 0.4 - off
    s, _, _ = both(make_layout("0.5 0.5 0.7 0.3 0.7 0.5"), (x0, y0, 0.5, 0.0))
    close(s, (x0 + 0.0005, y0 - 19 * 0.0005, 0.0, -0.5 * 0.995))


def test_corner_hit_reverses_velocity():
    off = (R + 0.0002) / math.sqrt(2)
    x0 = y0 = 0.5 - off  # heading into the corner (0.5, 0.5): two edges of one polygon in contact
    s, _, _ = both(make_layout("0.5 0.5 0.6 0.5 0.6 0.6 0.5 0.6"), (x0, y0, 0.5, 0.5))
    close(s, (x0 - 18 * 0.0005, y0 - 18 * 0.0005, -0.5 * 0.995, -0.5 * 0.995))


def test_two_polygons_hit_at_once_reverse_velocity():
    # overlapping boxes, both top edges at y = 0.5: one polygon alone would give (0.3, -0.5)
    lay = make_layout("0.3 0.5 0.5 0.5 0.5 0.6 0.3 0.6", "0.48 0.5 0.7 0.5 0.7 0.6 0.48 0.6")
    x0, y0 = 0.49 - 0.0003, 0.5 - R - 0.0002
    s, _, _ = both(lay, (x0, y0, 0.3, 0.5))
    close(s, (x0 - 18 * 0.0003, y0 - 18 * 0.0005, -0.3 * 0.995, -0.5 * 0.995))
    single, _, _ = both(make_layout("0.3 0.5 0.5 0.5 0.5 0.6 0.3 0.6"), (x0, y0, 0.3, 0.5))
    close(single[2:], (0.3 * 0.995, -0.5 * 0.995))


def test_bounce_on_last_substep_moves_once_more():
    y0 = 0.48 - 19.5 * 0.0005  # contact first at the 20th move (j == 19)
    s, _, _ = both(make_layout(BOX_TOP), (0.5, y0, 0.0, 0.5))
    close(s, (0.5, y0 + 20 * 0.0005 - 0.0005, 0.0, -0.5 * 0.995))


def test_overlapping_ball_moving_away_is_not_reflected():
    y0 = 0.5 - 0.015  # centre closer than R to the edge, moving up and away from it
    s, _, _ = both(make_layout(BOX_TOP), (0.5, y0, 0.0, -0.5))
    close(s, (0.5, y0 - 20 * 0.0005, 0.0, -0.5 * 0.995))


@pytest.mark.parametrize(
    "state, expected",
    [
        ((0.999, 0.5, 1.0, 0.3), (0.95, 0.5 + 0.3 * R, 0.0, 0.0)),
        ((0.001, 0.5, -1.0, 0.3), (0.05, 0.5 + 0.3 * R, 0.0, 0.0)),
        ((0.5, 0.999, 0.3, 1.0), (0.5 + 0.3 * R, 0.95, 0.0, 0.0)),
        ((0.5, 0.001, 0.3, -1.0), (0.5 + 0.3 * R, 0.05, 0.0, 0.0)),
    ],
)
def test_bounds_reset_sets_velocity_to_zero(state, expected):
    s, _, _ = both(make_layout(), state)
    close(s, expected)


def test_goal_inside_a_substep_stops_the_ball():
    # target radius 0.02 at (0.5, 0.5); at speed 1 the ball moves 0.001 per sub-step, so the
    # centre is first strictly inside after 11 sub-steps; then no more moves, no drag, no step cost
    lay = make_layout(target="0.5 0.5 0.02")
    s, reward, goal = both(lay, (0.4695, 0.5, 1.0, 0.0))
    close(s, (0.4695 + 11 * 0.001, 0.5, 1.0, 0.0))
    assert goal and reward == 10000.0


def test_impulse_clip_and_drag():
    lay = make_layout()
    s, reward, _ = both(lay, (0.5, 0.5, 0.9, -0.95), ACC_X)  # vx: 0.9 + 0.2 clipped to 1
    close(s, (0.5 + 1.0 * R, 0.5 - 0.95 * R, 0.995, -0.95 * 0.995))
    assert reward == -5.0
    s, _, _ = both(lay, (0.5, 0.5, 0.3, -0.95), DEC_Y)  # vy: -0.95 - 0.2 clipped to -1
    close(s, (0.5 + 0.3 * R, 0.5 - 1.0 * R, 0.3 * 0.995, -0.995))
    s, reward, _ = both(lay, (0.5, 0.5, 0.3, 0.0), NONE)
    close(s[2:], (0.3 * 0.995, 0.0))
    assert reward == -1.0


def test_inactive_balls_do_not_move():
    geom = Geometry(load_layout("pinball_hard_multi"))
    state = torch.tensor([[0.3, 0.95, 0.5, 0.1], [0.3, 0.95, 0.5, 0.1]], dtype=torch.float64)
    out, goal, reward = pinball_step(geom, state, torch.tensor([0, 0]), torch.tensor([True, False]))
    assert torch.equal(out[1], state[1]) and reward[1] == 0 and not goal[1]
    assert not torch.equal(out[0], state[0]) and reward[0] == -5


def _free_flight(v, a):
    """The velocity an action gives without a collision: impulse, clip, drag."""
    impulse = (0.2 * (a == 0) - 0.2 * (a == 2), 0.2 * (a == 1) - 0.2 * (a == 3))
    return tuple(min(max(v[k] + impulse[k], -1.0), 1.0) * 0.995 for k in (0, 1))


@pytest.mark.parametrize("name", layout_names())
def test_kernel_matches_scalar_reference_on_every_layout(name):
    """Three balls from each start of every shipped layout, 1,500 random actions each, stepped
    together through the kernel: every state component within 1e-12 of the scalar reference at
    every step, rewards and goals equal, finished balls left in place."""
    lay = load_layout(name)
    ref, geom = ScalarPinBall(lay), Geometry(lay)
    ref_states = [(*start, 0.0, 0.0) for start in lay.starts for _ in range(3)]
    n, rng = len(ref_states), random.Random(name)
    state, active = torch.tensor(ref_states, dtype=torch.float64), torch.ones(n, dtype=torch.bool)
    bounces = 0
    for _ in range(1500):
        actions = [rng.randrange(5) for _ in range(n)]
        prev = state
        state, goal, reward = pinball_step(geom, state, torch.tensor(actions), active)
        for i, a in enumerate(actions):
            if not active[i]:
                assert torch.equal(state[i], prev[i]) and reward[i] == 0 and not goal[i]
                continue
            s_new, r_ref, g_ref = ref.step(ref_states[i], a)
            assert max(abs(p - q) for p, q in zip(s_new, state[i].tolist())) <= 1e-12
            assert (reward[i].item(), goal[i].item()) == (r_ref, g_ref)
            bounces += not g_ref and s_new[2:] != pytest.approx(_free_flight(ref_states[i][2:], a)) and s_new[2:] != (0.0, 0.0)
            ref_states[i] = s_new
        active &= ~goal
    assert bounces > 20  # the runs exercised collisions


def test_rollout_equals_stepping():
    geom = Geometry(load_layout("pinball_simple_single"))
    gen = torch.Generator().manual_seed(1)
    start = torch.tensor([[0.2, 0.9, 0.0, 0.0], [0.5, 0.2, 0.5, -0.5], [0.8, 0.2, 0.0, 0.0]], dtype=torch.float64)
    actions = torch.randint(5, (3, 400), generator=gen)
    actions[1], actions[2, :5] = 3, 0  # ball 1 thrusts into the bottom wall, ball 2 toward the target (0.9, 0.2)
    final, reached_at = pinball_rollout(geom, start, actions)
    s, active, first = start, torch.ones(3, dtype=torch.bool), torch.full((3,), -1)
    for t in range(400):
        s, goal, _ = pinball_step(geom, s, actions[:, t], active)
        first = torch.where(goal & (first < 0), t, first)
        active &= ~goal
    assert torch.equal(final, s) and torch.equal(reached_at, first) and reached_at[2] >= 0 > reached_at[1]


def test_actions_outside_the_five_are_refused():
    geom = Geometry(load_layout("pinball_empty"))
    with pytest.raises(ValueError, match="0..4"):
        pinball_step(geom, torch.tensor([[0.5, 0.5, 0.0, 0.0]], dtype=torch.float64), torch.tensor([5]))
    with pytest.raises(ValueError, match="0..4"):
        pinball_step(geom, torch.tensor([[0.5, 0.5, 0.0, 0.0]], dtype=torch.float64), torch.tensor([-1]))


def test_env_matches_scalar_reference_unbatched():
    """``PinBallEnv`` (one ball, TorchRL stepping) against the scalar reference, from both starts."""
    lay = load_layout("pinball_hard_multi")
    ref, env = ScalarPinBall(lay), PinBallEnv(lay, dtype=torch.float64)
    for start in (0, 1):
        s = (*lay.starts[start], 0.0, 0.0)
        td = env.reset_to(torch.tensor(s, dtype=torch.float64))
        rng = random.Random(start)
        for _ in range(300):
            a = rng.randrange(5)
            s, reward, goal = ref.step(s, a)
            td = env.step(td.set("action", torch.tensor(a)))
            assert max(abs(p - q) for p, q in zip(s, td["next", "state"].tolist())) <= 1e-12
            assert td["next", "reward"].item() == reward and td["next", "terminated"].item() == goal
            if goal:
                break
            td = td["next"].exclude("reward", "done", "terminated", "truncated")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_env_on_cuda_matches_cpu():
    gen = torch.Generator().manual_seed(0)
    actions = torch.randint(5, (50, 8), generator=gen)
    out = []
    for device in ("cpu", "cuda"):
        env = PinBallEnv(batch_size=(8,), dtype=torch.float64, device=device, seed=0)
        td = env.reset()
        for a in actions:
            td = env.step(td.set("action", a.to(device)))["next"].exclude("reward", "done")
        assert td["state"].device.type == device
        out.append(td["state"].cpu())
    assert torch.equal(*out)
