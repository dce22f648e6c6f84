"""PinBall dynamics: hand-computed cases (each checked on the batched physics and on the scalar
reference) and the batched env against the scalar reference on long random runs."""

import importlib.util
import math
import random
from pathlib import Path

import pytest
import torch

from envs.pinball import PinBallEnv
from envs.pinball.layout import Layout, load_layout
from envs.pinball.physics import Geometry, pinball_step

_spec = importlib.util.spec_from_file_location("bench_pinball", Path(__file__).parents[1] / "benchmarks" / "bench_pinball.py")
bench_pinball = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench_pinball)
ScalarPinBall = bench_pinball.ScalarPinBall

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


@pytest.mark.parametrize("start", [0, 1])
def test_env_matches_scalar_reference_on_random_runs(start):
    lay = load_layout("pinball_hard_multi")
    ref = ScalarPinBall(lay)
    env = PinBallEnv(lay, dtype=torch.float64)
    s = (*lay.starts[start], 0.0, 0.0)
    td = env.reset_to(torch.tensor(s, dtype=torch.float64))
    rng = random.Random(start)
    bounces = 0
    for _ in range(500):
        a = rng.randrange(5)
        s_new, reward, goal = ref.step(s, a)
        td = env.step(td.set("action", torch.tensor(a)))
        assert max(abs(p - q) for p, q in zip(s_new, td["next", "state"].tolist())) < 1e-9
        assert td["next", "reward"].item() == reward and td["next", "terminated"].item() == goal
        free = [min(max(s[2 + k] + (1 - 2 * (a // 2)) * (a % 2 == k) * 0.2 * (a < 4), -1), 1) * 0.995 for k in (0, 1)]
        bounces += s_new[2:] != pytest.approx(free) and s_new[2:] != (0.0, 0.0)
        s = s_new
        if goal:
            break
        td = td["next"].exclude("reward", "done", "terminated", "truncated")
    assert bounces > 5  # the run exercised collisions
