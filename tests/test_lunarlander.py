"""CST on Gymnasium's LunarLander-v3 (envs/lunar_lander.py, configs/lunarlander.yaml): gymnasium's
own heuristic as the demonstrator, the landing signal, and `cst-torchrl train lunarlander` end to
end at tiny size. Needs the [box2d] extra (the dev extra installs it)."""

import csv
import json

import pytest

pytest.importorskip("Box2D", reason="LunarLander needs Box2D: pip install -e '.[box2d]'")

import gymnasium  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from gymnasium.envs.box2d.lunar_lander import heuristic  # noqa: E402
from torchrl.envs.utils import step_mdp  # noqa: E402

from cst_torchrl.cli import main  # noqa: E402
from envs.lunar_lander import demonstrate, make_env  # noqa: E402


def test_the_demonstrations_are_the_heuristics_landings_replayed_exactly():
    demos = demonstrate(3, seed=0)
    env = gymnasium.make("LunarLander-v3")
    # seeds 0, 1, 2 land (gymnasium's heuristic, measured in envs/lunar_lander.py); replay each from its seed
    for seed, td in zip(range(3), demos):
        o, _ = env.reset(seed=seed)
        for t, (obs, a) in enumerate(zip(td["observation"], td["action"])):
            assert np.allclose(obs.numpy(), o) and int(a) == heuristic(env, o)
            o, r, term, trunc, _ = env.step(int(a))
            assert r == pytest.approx(float(td["next", "reward"][t]))
            assert term == bool(td["next", "terminated"][t]) == bool(td["next", "success"][t])
        assert term and r == 100.0 and abs(o[0]) <= 0.2  # at rest (gymnasium's +100) between the flags


def _heuristic_episode(seed: int):
    """The heuristic flown through the TorchRL env (seeded by ``set_seed``): each step's next
    (reward, success) and, at the end, Box2D's own truth: the lander asleep, its centre over the pad."""
    env = make_env()
    env.set_seed(seed)
    td, game, out = env.reset(), env.base_env._env.unwrapped, []
    while True:
        a = heuristic(game, td["observation"].numpy())
        td = env.step(td.set("action", torch.nn.functional.one_hot(torch.tensor(a), 4)))
        out.append((float(td["next", "reward"]), bool(td["next", "success"])))
        if td["next", "done"]:
            at_rest = not game.lander.awake
            return out, at_rest, at_rest and game.helipad_x1 <= game.lander.position.x <= game.helipad_x2
        td = step_mdp(td)


@pytest.mark.parametrize("seed, ending", [(0, "lands"), (2, "rests off the pad"), (29, "crashes"),
                                          (22, "times out")])
def test_success_is_the_lander_at_rest_on_the_pad_and_nothing_else(seed, ending):
    # the heuristic from these set_seed seeds of the TorchRL env: lands; comes to rest at x 0.32
    # (beyond the flag at 0.2); crashes (-100); hovers until the 1,000-step limit
    steps, at_rest, on_pad = _heuristic_episode(seed)
    success = [s for _, s in steps]
    assert not any(success[:-1]) and success[-1] == on_pad == (ending == "lands")
    assert at_rest == (ending in ("lands", "rests off the pad")) == (steps[-1][0] == 100.0)
    assert (len(steps) == 1000) == (ending == "times out")


def test_train_lunarlander_runs_end_to_end_at_tiny_size(tmp_path):
    out, cap = tmp_path / "ll", 60
    assert main(["train", "lunarlander", f"out={out}", "demos.kwargs.n=2", "train.runs=2", "train.episodes=2",
                 f"train.max_actions={cap}"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["demonstrations"] == [len(d) for d in demonstrate(2, seed=0)] and s["skills"] >= 1
    for name in ("cst", "flat"):
        rows = list(csv.DictReader((out / f"{name}.csv").open()))
        assert len(rows) == 4 and all(0 < int(r["steps"]) <= cap for r in rows)
        assert np.mean([float(r["return"]) for r in rows]) == pytest.approx(s["learning"][name]["mean_return"])
        assert (out / f"{name}_agent.pt").exists()
    assert (out / "learning_curves.png").stat().st_size > 10_000 and (out / "goal_rate.png").exists()


def test_the_continuous_lander_is_refused_in_one_line():
    with pytest.raises(ValueError, match="continuous=True has no discrete actions"):
        make_env(continuous=True)
