"""The PinBall pipeline's configuration and its stages on a cheap layout."""

import json
import subprocess
import sys

import pytest

from cst_torchrl.cli import main
from cst_torchrl.experiments.compose import load_config


def test_config_overrides_and_bad_keys(capsys):
    cfg = load_config("pinball", ["train.runs=3", "segment.num_kept=20"])
    assert cfg.train.runs == 3 and cfg.segment.num_kept == 20 and cfg.layout == "pinball_hard_multi"
    assert main(["pinball", "no_such_key=1"]) == 2
    assert "unknown key no_such_key (PinballConfig has demos," in capsys.readouterr().err


@pytest.mark.parametrize("override, message", [
    ("train.runs=abc", "train.runs=abc: Value 'abc' of type 'str' could not be converted to Integer"),
    ("+train.foo=1", "unknown key train.foo"),
    ("train.cst.options.init=[{_target_: cst_torchrl.skills.option_init.Cloning}]",
     "init step 1: Error locating target 'cst_torchrl.skills.option_init.Cloning'"),
    ("train.cst.options.init.1.scope=subtree", "Imitation scope must be 'own' or 'children'"),
    ("train.cst.manager.replay=many", "could not be converted to Integer"),
])
def test_bad_settings_are_one_line_before_any_work(tmp_path, capsys, override, message):
    assert main(["pinball", f"out={tmp_path / 'out'}", override]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "out").exists()


def test_the_config_holds_the_library_types():
    from cst_torchrl.agents import CSTConfig
    from cst_torchrl.skills.option_init import Replay

    cfg = load_config("pinball", ["train.cst.options.init=[{_target_: cst_torchrl.skills.option_init.Replay}]"])
    assert isinstance(cfg.train.cst, CSTConfig) and cfg.train.cst.options.init == [Replay()]
    assert load_config("pinball", []).train.cst == CSTConfig()  # no restated defaults


def test_pipeline_stages_on_a_small_layout(tmp_path):
    """The command end to end, in a process of its own: its exit is clean too (no leaked semaphore)."""
    run = subprocess.run(
        [sys.executable, "-m", "cst_torchrl.cli", "pinball", "layout=pinball_simple_multi", f"out={tmp_path}",
         "segment.expected_length=40", "train.runs=2", "train.episodes=2", "train.max_actions=40"],
        capture_output=True, text=True, timeout=600,
    )
    assert run.returncode == 0, run.stderr
    assert "leaked" not in run.stderr and "Traceback" not in run.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    for agent in ("cst", "flat"):  # both agents trained, logged and summarised
        rows = (tmp_path / f"{agent}.csv").read_text().strip().splitlines()
        assert len(rows) == 1 + 2 * 2
        assert summary["learning"][agent]["mean_steps"] <= 40
    assert (tmp_path / "learning_curves.png").stat().st_size > 10_000
    assert (tmp_path / "goal_rate.png").stat().st_size > 10_000
    assert len(summary["demonstrations"]) == 3  # one per start of the layout
    assert (tmp_path / "figure3.png").stat().st_size > 10_000
    from cst_torchrl.skills.tree import SkillTree

    tree = SkillTree.load(tmp_path / "skill_tree.pt")
    assert len(tree) == summary["skills"] and tree.assignment == summary["assignment"]
    assert summary["roots"] == len(tree.roots)


def test_recorded_demonstrations_of_another_layout_are_refused(tmp_path):
    from envs.pinball import demonstrate
    from cst_torchrl.experiments.pinball import demonstrations

    demonstrate("pinball_empty", n_per_start=1, seed=0).save(tmp_path / "set")
    cfg = load_config("pinball", [f"demos.path={tmp_path / 'set'}"])
    with pytest.raises(ValueError, match="pinball_empty"):
        demonstrations(cfg)
