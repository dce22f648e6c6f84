"""The uBot operator: skill labels, switching, episode end, seeding, degraded demos, rendering."""
import math

import pytest
import torch

from envs.ubot import SKILL_MOTORS, DemoParams, UBotEnv, demonstration_set, generate_demonstrations
from envs.ubot.demonstrator import Operator
from envs.ubot.render import render, save_png

P = DemoParams()


@pytest.fixture(scope="module")
def demos():
    return generate_demonstrations(6, seed=3)


def _switches(lab):
    return ((lab[1:] != lab[:-1]).nonzero().squeeze(-1) + 1).tolist()


def test_keys_and_shapes(demos):
    d = demos[0]
    for key in ["observation", "true_observation", "pose", "hand", "door_angle", "action", "motor", "done", "skill_label",
                ("next", "observation"), ("next", "reward"), ("next", "done"), ("next", "terminated")]:
        assert key in d.keys(include_nested=True), key
    assert d["observation"].shape == (d.shape[0], 19) and d["action"].shape == (d.shape[0], 5)
    assert d["skill_label"].dtype == torch.int64
    assert torch.all(d["next", "reward"] == -1.0)


def test_six_skills_in_order(demos):
    for d in demos:
        lab = d["skill_label"]
        assert lab[0] == 0 and lab[-1] == 5
        assert set(torch.diff(lab).tolist()) <= {0, 1}
        counts = torch.bincount(lab, minlength=6)
        assert torch.all(counts >= 25) and torch.all(counts <= 150), counts
        assert 250 <= d.shape[0] <= 600


def test_episode_ends_at_the_panel_press(demos):
    for d in demos:
        term = d["next", "terminated"].squeeze(-1)
        assert bool(term[-1]) and not bool(term[:-1].any())
        assert not bool(d["next", "truncated"].any())


def test_motor_is_hand_exactly_during_b_and_f(demos):
    for d in demos:
        hand = torch.isin(d["skill_label"], torch.tensor([1, 5]))
        assert torch.equal(d["motor"] == 1, hand)
        assert torch.equal(d["observation"][1:, 15] == 1.0, hand[:-1])  # engaged motor, seen next step


def test_labels_switch_where_the_controller_switches(demos):
    lo_hi = {1: (P.stop_a, 0), 3: (P.stop_c, 2), 5: (P.stop_e, 0)}  # new skill -> (stop range, column)
    for d in demos:
        obs, door = d["observation"], d["door_angle"].squeeze(-1)
        for s in _switches(d["skill_label"]):
            k = int(d["skill_label"][s])
            # the stopping condition holds on the observation the switch was decided on ...
            if k in lo_hi:
                (lo, hi), col = lo_hi[k]
                assert obs[s, col] <= hi and obs[s - 1, col] > lo
            elif k == 2:
                assert door[s] >= math.pi / 2 - 1e-4 and obs[s, 17] == 1.0 and door[s - 1] < math.pi / 2 - 1e-4
            elif k == 4:
                assert obs[s, 16] == 1.0 and obs[s - 1, 16] == 0.0
            # ... and the new controller starts with its reaction delay (idle)
            assert torch.all(d["action"][s : s + P.delay[0]] == 0.0)
            assert d["motor"][s] == SKILL_MOTORS[k]


def test_operator_switches_on_its_condition():
    env = UBotEnv(batch_size=(2,))
    op = Operator(env, P, torch.Generator().manual_seed(0))
    td = env.reset()
    nxt = td.clone()
    nxt["observation"][:, 0] = torch.tensor([0.3, 2.0])  # robot 0 reached the door, robot 1 not
    nxt["observation"][:, 16] = 1.0
    op.observe(nxt)
    assert op.skill.tolist() == [1, 0]
    assert P.delay[0] <= int(op.delay[0]) <= P.delay[1]


def test_seeded_and_reproducible(demos):
    again = generate_demonstrations(6, seed=3)
    for a, b in zip(demos, again):
        assert torch.equal(a["observation"], b["observation"]) and torch.equal(a["action"], b["action"])
    other = generate_demonstrations(2, seed=4)
    assert other[0].shape != demos[0].shape or not torch.equal(other[0]["observation"], demos[0]["observation"][: other[0].shape[0]])


def test_degraded_demos_have_larger_perception_error():
    clean, bad = generate_demonstrations(2, seed=5, degraded=[False, True])

    def err(d):
        a = (d["skill_label"] == 0) & (d["observation"][:, 16] == 1.0)  # door in view while driving to it
        return (d["observation"][a, :2] - d["true_observation"][a, :2]).abs().mean(0)

    e_clean, e_bad = err(clean), err(bad)
    assert e_bad[0] > 2 * e_clean[0]  # distance (the clean error is mostly filter lag)
    assert e_bad[1] > 3 * e_clean[1]  # angle


def test_demonstration_set_flags_its_degraded_demos():
    demos, mask = demonstration_set(n=4, n_degraded=1, seed=2)
    assert len(demos) == 4 and int(mask.sum()) == 1


def test_render(demos, tmp_path):
    d = demos[0]
    img = render(d["pose"][-1], d["hand"][-1], float(d["door_angle"][-1]), path=d["pose"], labels=d["skill_label"])
    assert img.dtype.name == "uint8"
    assert img.ndim == 3 and img.shape[2] == 3 and img.std() > 0
    save_png(img, str(tmp_path / "demo.png"))
    assert (tmp_path / "demo.png").stat().st_size > 1000
