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
