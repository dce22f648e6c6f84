"""PinBall rendering, demonstrator, demonstration sets on disk, keyboard teleoperation."""

import imageio.v3 as iio
import numpy as np
import pytest
import torch

from envs.pinball.demonstrator import demonstrate, distance_field, replay
from envs.pinball.io import DemonstrationSet, trajectory_to_npz
from envs.pinball.layout import LAYOUT_DIR, load_layout, parse_layout
from envs.pinball.render import BALL, OBSTACLE, PALETTE, TARGET, episode_frames, render_frame, save_gif

KEYS = ["observation", "action", "reward", ("next", "observation"), ("next", "reward"), ("next", "done"),
        ("next", "terminated"), ("next", "truncated"), "done"]


@pytest.fixture(scope="module")
def box_demos():
    return demonstrate("pinball_box", n_per_start=2, seed=0)


def test_render_frame_places_ball_target_obstacles():
    lay = load_layout("pinball_hard_multi")
    frame = render_frame(lay, state=(0.3, 0.95, 0, 0), size=200)
    assert frame.shape == (200, 200, 3) and frame.dtype == np.uint8
    assert tuple(frame[190, 60]) == BALL  # row = y * size, col = x * size
    assert tuple(frame[12, 100]) == TARGET and tuple(frame[1, 100]) == OBSTACLE  # target (0.5, 0.06), top wall
    assert not (frame == BALL).all(-1)[:150].any()
    traj = np.array([[0.2, 0.5], [0.4, 0.5], [0.6, 0.5]])
    lines = render_frame("pinball_empty", trajectory=traj, segments=[0, 1], size=100)
    assert tuple(lines[50, 30]) == PALETTE[0] and tuple(lines[50, 50]) == PALETTE[1]


def test_episode_gif(tmp_path, box_demos):
    obs = box_demos.trajectories[0]["observation"][::8][:5]  # far enough apart that no frames repeat
    frames = episode_frames("pinball_box", obs, size=64)
    assert len(frames) == 5 and frames[0].shape == (64, 64, 3)
    path = save_gif(tmp_path / "ep.gif", frames, fps=10)
    assert iio.imread(path).shape == (5, 64, 64, 3)


def test_distance_field_goes_around_obstacles():
    field = distance_field(load_layout("pinball_box"), 64)
    assert field.shape == (64, 64) and field[13, 57] == 0  # target (0.9, 0.2)
    assert np.isfinite(field).all() and field[32, 32] > field[25, 32] + 1  # inside the box costs more
    walls = "".join(line + "\n" for line in (LAYOUT_DIR / "pinball_empty.cfg").read_text().splitlines() if line.startswith("polygon"))
    wall = parse_layout("ball 0.02\ntarget 0.9 0.5 0.04\nstart 0.3 0.5\npolygon 0.5 0.1 0.52 0.1 0.52 1 0.5 1\n" + walls)
    field = distance_field(wall, 64)
    row, col = int(0.5 * 64), int(0.3 * 64)  # the way to the target goes round the wall's top end
    euclid = np.hypot((col + 0.5) / 64 - 0.9, (row + 0.5) / 64 - 0.5)
    assert euclid + 0.3 < field[row, col] < euclid + 0.6


def test_demonstrator_reaches_goal_and_replays(box_demos):
    assert len(box_demos) == 2 and box_demos.layout == "pinball_box" and box_demos.source == "planner"
    for traj in box_demos.trajectories:
        assert traj.ndim == 1 and all(k in traj.keys(True) for k in KEYS)
        assert traj["next", "terminated"][-1].item() and not traj["next", "done"][:-1].any()
        assert traj["next", "reward"][-1].item() == 10000 and torch.equal(traj["reward"], traj["next", "reward"])
        assert torch.equal(traj["observation"][1:], traj["next", "observation"][:-1])
        again = replay("pinball_box", traj["state"][0], traj["action"].tolist())
        assert torch.equal(again["next", "state"], traj["next", "state"])
    a, b = (t["action"] for t in box_demos.trajectories)
    assert a.shape != b.shape or not torch.equal(a, b)  # variety within a seed
    other = demonstrate("pinball_box", n_per_start=1, seed=1).trajectories[0]["action"]
    assert other.shape != a.shape or not torch.equal(other, a)  # and across seeds


@pytest.mark.slow
@pytest.mark.parametrize("name", ["pinball_empty", "pinball_medium", "pinball_simple_multi", "pinball_hard_single"])
def test_demonstrator_every_start_of_other_layouts(name):
    demos = demonstrate(name, n_per_start=1, seed=5)
    assert len(demos) == len(load_layout(name).starts)
    assert all(t["next", "terminated"][-1].item() for t in demos.trajectories)


@pytest.mark.slow
def test_demonstrator_hard_multi_both_starts():
    demos = demonstrate("pinball_hard_multi", n_per_start=1, seed=0)
    assert [tuple(t["state"][0, :2].tolist()) for t in demos.trajectories] == [(0.055, 0.95), (0.945, 0.95)]
    assert all(t["next", "terminated"][-1].item() for t in demos.trajectories)


def test_save_load_npz_round_trip(tmp_path, box_demos):
    box_demos.save(tmp_path / "set")
    back = DemonstrationSet.load(tmp_path / "set")
    assert (back.layout, back.source, back.seed, len(back)) == ("pinball_box", "planner", 0, 2)
    for t0, t1 in zip(box_demos.trajectories, back.trajectories):
        assert (t0 == t1).all()
    data = np.load(box_demos.to_npz(tmp_path / "set.npz"))
    lengths = [len(t) for t in box_demos.trajectories]
    assert data["episode_start"].tolist() == [0, lengths[0], sum(lengths)]
    assert data["observation"].shape == (sum(lengths), 4) and data["action"].shape == data["reward"].shape == (sum(lengths),)
    one = np.load(trajectory_to_npz(box_demos.trajectories[1], tmp_path / "one.npz"))
    np.testing.assert_array_equal(one["observation"], data["observation"][lengths[0]:])
    np.testing.assert_array_equal(one["reward"], box_demos.trajectories[1]["next", "reward"].reshape(-1).numpy())


def test_teleop_headless(monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    pygame = pytest.importorskip("pygame")
    from envs.pinball.teleop import record_teleop

    script = {0: [(pygame.KEYDOWN, pygame.K_RIGHT)], 3: [(pygame.KEYUP, pygame.K_RIGHT)],
              5: [(pygame.KEYDOWN, pygame.K_DOWN)], 6: [(pygame.KEYDOWN, pygame.K_LEFT)],
              7: [(pygame.KEYUP, pygame.K_LEFT)], 8: [(pygame.KEYDOWN, pygame.K_UP)], 9: [(pygame.KEYDOWN, pygame.K_ESCAPE)]}

    def post(frame):
        for kind, key in script.get(frame, []):
            pygame.event.post(pygame.event.Event(kind, key=key))

    traj = record_teleop("pinball_hard_multi", seed=0, fps=None, size=120, on_frame=post)
    assert traj["action"].tolist() == [0, 0, 0, 4, 4, 1, 2, 1, 3]
    assert all(k in traj.keys(True) for k in KEYS)
    again = replay("pinball_hard_multi", traj["state"][0], traj["action"].tolist())
    assert torch.equal(again["next", "state"], traj["next", "state"])
