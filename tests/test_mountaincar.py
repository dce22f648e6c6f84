"""CST on a domain nobody here wrote: Gymnasium's MountainCar-v0 through TorchRL's GymEnv, from the
scripted energy-pumping demonstrator, via `cst-torchrl train mountaincar`."""

import json

import pytest

from cst_torchrl.cli import main
from envs.mountain_car import demonstrate, energy_pumping


def test_the_demonstrator_reaches_the_goal_by_energy_pumping():
    demos = demonstrate(3, seed=0)
    for td in demos:
        assert td["next", "terminated"][-1] and 100 < len(td) < 200
        assert all(int(a) == energy_pumping(o) for o, a in zip(td["observation"], td["action"]))


def test_cst_beats_flat_sarsa_on_mountain_car(tmp_path, capsys):
    out = tmp_path / "mc"
    assert main(["train", "mountaincar", f"out={out}", "train.runs=3", "train.episodes=4"]) == 0
    s = json.loads((out / "summary.json").read_text())
    cst, flat = s["learning"]["cst"], s["learning"]["flat"]
    assert len(s["demonstrations"]) == 4 and s["skills"] >= 1
    assert cst["goal_rate"] >= 0.5 and flat["goal_rate"] == 0.0  # flat Sarsa never reaches it in 4 episodes
    assert cst["mean_return"] > flat["mean_return"] + 30
    for name in ("cst", "flat"):
        assert (out / f"{name}_agent.pt").exists() and (out / f"{name}.csv").exists()
    assert (out / "learning_curves.png").stat().st_size > 10_000


@pytest.mark.parametrize("override, message", [
    ("env.id=NoSuchEnv-v0", "env NoSuchEnv-v0"),
    ("train.runs=abc", "could not be converted to Integer"),
    ("+train.cst.foo=1", "unknown key train.cst.foo"),
    ("train.logger=foo", "Invalid value 'foo'"),
    ("train.logger=wandb", "needs the wandb package"),
])
def test_bad_train_settings_are_one_line_before_any_work(tmp_path, capsys, override, message):
    assert main(["train", "mountaincar", f"out={tmp_path / 'out'}", override]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "out").exists()


def test_the_managers_untried_choices_start_below_the_lowest_demonstrated_return():
    from types import SimpleNamespace

    import torch

    from cst_torchrl.agents import ManagerConfig

    tree = SimpleNamespace(rewards=[-torch.ones(124, 1, dtype=torch.float64), -torch.ones(114, 1, dtype=torch.float64)])
    assert ManagerConfig().for_tree(tree).initial_value == -248.0  # -1 a step: twice the longer demonstration's
    assert ManagerConfig(untried_returns=1.0).for_tree(tree).initial_value == -124.0
    goal = SimpleNamespace(rewards=[torch.tensor([-1.0, -2.0, 10_000.0])])
    assert ManagerConfig().for_tree(goal).initial_value == 0.0  # positive returns: the paper's 0
    assert ManagerConfig(initial_value=-7.0).for_tree(tree).initial_value == -7.0  # a set value is kept
    with pytest.raises(ValueError, match="initial_value"):
        ManagerConfig().for_tree(SimpleNamespace(rewards=[]))
