"""The `cst-torchrl segment` command: its output on known data and one clear line per bad input."""

import json

import numpy as np
import pytest
import torch

from cst_torchrl.cli import main

MODELS = """models:
  - name: x0
    columns: [0]
    low: [0]
    high: [1]
    basis: polynomial
    order: 1
  - name: x1
    columns: [1]
    low: [0]
    high: [1]
    basis: polynomial
    order: 1
"""


@pytest.fixture()
def data(tmp_path):
    g = np.random.default_rng(0)
    T = 90
    x = g.random((T, 2))
    col = np.repeat([0, 1, 0], 30)
    y = np.repeat([2.0, -3.0, 1.5], 30) * x[np.arange(T), col] + 0.05 * g.standard_normal(T)
    (tmp_path / "models.yaml").write_text(MODELS)
    np.savez(tmp_path / "d.npz", observation=x, target=y)
    return tmp_path, x, y


def test_segment_writes_the_chain_and_a_figure(data, capsys):
    d, _, _ = data
    rc = main(["segment", str(d / "d.npz"), "--models", str(d / "models.yaml"), "--expected-length", "30",
               "--out", str(d / "chain.json"), "--plot", str(d / "fig.png")])
    assert rc == 0
    doc = json.loads((d / "chain.json").read_text())
    assert [(s["start"], s["end"], s["model"]) for s in doc["segments"]] == [(0, 29, "x0"), (30, 59, "x1"), (60, 89, "x0")]
    assert (d / "fig.png").stat().st_size > 1000
    assert "3 segments" in capsys.readouterr().err


def test_segment_reads_sets_and_saved_tensordicts(data, capsys):
    d, x, y = data
    np.savez(d / "set.npz", observation=np.concatenate([x, x]), reward=np.concatenate([y, y]),
             episode_start=np.array([0, 90, 180]))
    assert main(["segment", str(d / "set.npz"), "--models", str(d / "models.yaml"), "--out", str(d / "s.json")]) == 0
    assert len(json.loads((d / "s.json").read_text())["trajectories"]) == 2
    from tensordict import TensorDict

    td = TensorDict({"observation": torch.tensor(x), ("next", "reward"): torch.tensor(y)[:, None]}, batch_size=[90])
    td.memmap(d / "td")
    assert main(["segment", str(d / "td"), "--models", str(d / "models.yaml"), "--out", str(d / "t.json")]) == 0
    assert json.loads((d / "t.json").read_text())["length"] == 90


@pytest.mark.parametrize(
    "arrays, models_edit, message",
    [
        (dict(observation=np.zeros((5, 2))), None, "missing array 'reward'"),
        (dict(reward=np.zeros(5)), None, "missing array 'observation'"),
        (dict(observation=np.zeros((5, 2)), reward=np.array([0, 0, np.nan, 0, 0])), None, "NaN or infinite"),
        (dict(observation=np.zeros((5, 2)), reward=np.array([0, 0, np.inf, 0, 0])), None, "NaN or infinite"),
        (dict(observation=np.zeros((5, 2)), reward=np.zeros(4)), None, "must be \\[T\\] = \\[5\\]"),
        (dict(observation=np.zeros(5), reward=np.zeros(5)), None, "must be \\[T, d\\]"),
        (dict(observation=np.zeros((0, 2)), reward=np.zeros(0)), None, "is empty"),
        (dict(observation=np.zeros((5, 2)), reward=np.zeros(5), target=np.zeros(5)), None, "both 'reward' and 'target'"),
        (dict(observation=np.zeros((5, 2)), reward=np.zeros(5), motor=np.array([0, 0, 0.5, 1, 1])), None,
         "'motor' must hold integer motor abstractions, step 2 has 0.5"),
        (dict(observation=np.zeros((5, 2)), reward=np.zeros(5)), ("columns: [1]", "columns: [7]"), "unknown column 7"),
        (dict(observation=np.zeros((5, 2)), reward=np.zeros(5)), ("order: 1\n", "order: 1\n    colour: red\n"), "unknown field"),
        (dict(observation=np.zeros((5, 2)), reward=np.zeros(5)), ("high: [1]", "high: [0]"), "high must exceed"),
    ],
)
def test_bad_input_is_one_clear_line_and_exit_2(tmp_path, capsys, arrays, models_edit, message):
    text = MODELS if models_edit is None else MODELS.replace(*models_edit, 1)
    (tmp_path / "m.yaml").write_text(text)
    np.savez(tmp_path / "bad.npz", **arrays)
    assert main(["segment", str(tmp_path / "bad.npz"), "--models", str(tmp_path / "m.yaml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("cst-torchrl segment: error:")
    assert __import__("re").search(message, err[0])


def test_missing_files_are_named(tmp_path, capsys):
    (tmp_path / "m.yaml").write_text(MODELS)
    assert main(["segment", str(tmp_path / "none.npz"), "--models", str(tmp_path / "m.yaml")]) == 2
    assert "none.npz: no such file" in capsys.readouterr().err
    np.savez(tmp_path / "ok.npz", observation=np.zeros((5, 2)), reward=np.zeros(5))
    assert main(["segment", str(tmp_path / "ok.npz"), "--models", str(tmp_path / "nomodels.yaml")]) == 2
    assert "no such models file" in capsys.readouterr().err


@pytest.mark.parametrize("option, target, message", [
    ("--out", "missing/chain.json", "--out .*missing/chain.json: no such directory"),
    ("--plot", "missing/fig.png", "--plot .*missing/fig.png: no such directory"),
    ("--plot", "fig.xyz", "unknown figure format '.xyz'"),
    ("--out", ".", "is a directory"),
])
def test_unwritable_outputs_are_refused_before_any_work(data, capsys, option, target, message):
    d, _, _ = data
    assert main(["segment", str(d / "d.npz"), "--models", str(d / "models.yaml"), option, str(d / target)]) == 2
    out, err = capsys.readouterr()
    assert out == "" and len(err.strip().splitlines()) == 1
    assert __import__("re").search(message, err)


T5 = dict(observation=np.zeros((5, 2)), reward=np.zeros(5))


@pytest.mark.parametrize("boundaries", [
    dict(episode_start=np.array([0, 3, 5])),                       # offsets [n + 1]
    dict(episode_start=np.array([0, 3])),                          # start indices [n]
    dict(episode_start=np.array([1, 0, 0, 1, 0], dtype=bool)),     # per-step flag
    dict(episode_start=np.array([1, 0, 0, 1, 0])),                 # 0/1 flag
    dict(is_init=np.array([[1], [0], [0], [1], [0]], dtype=bool)),  # TorchRL's is_init [T, 1]
    dict(is_init=np.array([0, 0, 0, 1, 0])),                       # step 0 always starts one
    dict(done=np.array([0, 0, 1, 0, 1], dtype=bool)),              # TorchRL's ("next", "done")
    dict(episode_start=np.array([0, 3]), done=np.array([0, 0, 1, 0, 0])),  # several: their union
])
def test_trajectory_boundaries_in_their_common_forms(tmp_path, boundaries):
    from cst_torchrl.trajectories import load_trajectories

    np.savez(tmp_path / "set.npz", **T5, **boundaries)
    assert [len(t["observation"]) for t in load_trajectories(tmp_path / "set.npz")] == [3, 2]


@pytest.mark.parametrize("boundaries, message", [
    (dict(episode_start=np.array([0, 3, 3, 5])), "'episode_start' must be offsets .* start indices .* flag \\[T\\]"),
    (dict(episode_start=np.array([1, 3])), "'episode_start' must be offsets"),
    (dict(episode_start=np.array([0, 3, 6])), "'episode_start' must be offsets"),
    (dict(done=np.array([0, 2, 0, 0, 0])), "'done' must be a bool or 0/1 flag \\[T\\] = \\[5\\]"),
    (dict(is_init=np.ones(4, dtype=bool)), "'is_init' must be a bool or 0/1 flag"),
])
def test_bad_boundaries_name_the_expected_forms(tmp_path, capsys, boundaries, message):
    (tmp_path / "m.yaml").write_text(MODELS)
    np.savez(tmp_path / "bad.npz", **T5, **boundaries)
    assert main(["segment", str(tmp_path / "bad.npz"), "--models", str(tmp_path / "m.yaml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and __import__("re").search(message, err[0])


def test_saved_demonstration_sets_and_batched_rollouts_are_sets_of_trajectories(data, capsys):
    from tensordict import TensorDict

    from envs.pinball.io import DemonstrationSet

    d, x, y = data
    models = ["--models", str(d / "models.yaml")]

    def rollout(*shape, done_at=()):
        done = torch.zeros(*shape, 1, dtype=torch.bool)
        done[..., list(done_at), :] = True
        obs, rew = torch.tensor(x).expand(*shape, 2), torch.tensor(y)[:, None].expand(*shape, 1)
        return TensorDict({"observation": obs, ("next", "reward"): rew, ("next", "done"): done}, batch_size=shape)

    def segmented(path):
        assert main(["segment", str(path), *models, "--out", str(d / "o.json")]) == 0
        doc = json.loads((d / "o.json").read_text())
        return [t["length"] for t in doc["trajectories"]]

    DemonstrationSet("none", "test", 0, [rollout(90, done_at=[89]), rollout(90)[:60]]).save(d / "set")
    assert segmented(d / "set") == [90, 60]
    rollout(2, 90).memmap(d / "batch")
    assert segmented(d / "batch") == [90, 90]
    rollout(2, 90, done_at=[29]).memmap(d / "reset")  # an episode ends inside each row
    assert segmented(d / "reset") == [30, 60, 30, 60]


def test_configs_ship_with_the_package(data, capsys):
    tomllib = pytest.importorskip("tomllib")
    from pathlib import Path

    from setuptools import find_packages

    from cst_torchrl.experiments.compose import default_config_dir

    root = Path(__file__).resolve().parents[1]
    listed = set(tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    assert set(find_packages(str(root), include=["cst_torchrl*", "envs*"])) <= listed  # none left behind
    assert (default_config_dir() / "pinball.yaml").read_text() == (root / "configs" / "pinball.yaml").read_text()
    d, _, _ = data
    assert main(["segment", str(d / "d.npz"), "--models", "pinball"]) == 2  # the shipped model set, by name
    assert "unknown column 2" in capsys.readouterr().err


def one_error_line(capsys, command: str) -> str:
    """The one line a refused command wrote (standard error; nothing on standard output)."""
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert out == "" and len(lines) == 1 and lines[0].startswith(f"cst-torchrl {command}: error: "), err
    return lines[0]


SCHEMA_OF = {"pinball": "pinball_schema", "ubot": "ubot_schema", "train": "train_schema"}


def config_args(command: str, folder) -> list[str]:
    """``command``'s arguments that read the config in ``folder`` (``train`` takes a file, ``cfg.yaml``)."""
    return ["train", str(folder / "cfg.yaml")] if command == "train" else [command, "--config-dir", str(folder)]


@pytest.mark.parametrize("command", ["pinball", "ubot", "train"])
def test_a_config_file_that_is_not_yaml_is_one_line(tmp_path, capsys, command):
    name = "cfg" if command == "train" else command
    (tmp_path / f"{name}.yaml").write_text(f"defaults:\n  - {SCHEMA_OF[command]}\n  - _self_\ntrain: [unclosed\n")
    assert main([*config_args(command, tmp_path), f"out={tmp_path / 'out'}"]) == 2
    line = one_error_line(capsys, command)
    assert f"{tmp_path / name}.yaml: not valid YAML: expected ',' or ']'" in line and "(line 5, column 1)" in line
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("command", ["pinball", "ubot", "train"])
def test_a_config_without_its_schema_is_one_line(tmp_path, capsys, command):
    name = "cfg" if command == "train" else command
    (tmp_path / f"{name}.yaml").write_text("seed: 0\ntrain:\n  runs: 2\n")  # no defaults list: untyped
    assert main([*config_args(command, tmp_path), f"out={tmp_path / 'out'}"]) == 2
    line = one_error_line(capsys, command)
    assert f"{name}.yaml: names no schema in its defaults list (it should begin with defaults: " \
           f"[{SCHEMA_OF[command]}, _self_])" in line
    other = "ubot_schema" if command != "ubot" else "pinball_schema"
    (tmp_path / f"{name}.yaml").write_text(f"defaults:\n  - {other}\n  - _self_\n")  # another command's config
    assert main([*config_args(command, tmp_path), f"out={tmp_path / 'out'}"]) == 2
    assert "this command reads a " in one_error_line(capsys, command)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("args, message", [
    (["train", "mountaincar", "env.idd=3"], "unknown key env.idd (EnvConfig has batched, factory, id, imports, kwargs)"),
    (["train", "mountaincar", "train.cst.options.ordr=3"], "unknown key train.cst.options.ordr (OptionConfig has "),
    (["pinball", "train.rnus=2"], "unknown key train.rnus (TrainConfig has cst, episodes, flat, "),
    (["pinball", "+train.rnus=2"], "unknown key train.rnus (TrainConfig has cst, episodes, flat, "),
    (["pinball", "fig4.skill_chaining.ordr=2"], "unknown key fig4.skill_chaining.ordr (SkillChainingConfig has "),
    (["ubot", "merge.prior.w=1"], "unknown key merge.prior.w (PriorConfig has u, v, weight_var)"),
    (["pinball", "engine=spark"], "engine=spark: Invalid value 'spark', expected one of [local, ray]"),
    (["pinball", "train"], "Error parsing override 'train': missing EQUAL"),
])
def test_an_unknown_key_is_named_in_full(tmp_path, capsys, args, message):
    assert main([*args, f"out={tmp_path / 'out'}"]) == 2
    line = one_error_line(capsys, args[0])
    assert message in line, line
    assert not (tmp_path / "out").exists()


def missing_logger() -> str:
    import importlib.util

    missing = [k for k in ("tensorboard", "wandb", "mlflow") if importlib.util.find_spec(k) is None]
    if not missing:
        pytest.skip("every logger backend is installed")
    return missing[0]


@pytest.mark.parametrize("args", [["train", "mountaincar"], ["pinball"], ["pinball", "figure4=true"]])
def test_a_logger_that_cannot_be_made_is_refused_before_any_work(tmp_path, capsys, monkeypatch, args):
    import cst_torchrl.experiments.pinball as pinball
    import cst_torchrl.experiments.train as train

    def no_work(*a, **k):
        raise AssertionError("work began")

    monkeypatch.setattr(pinball, "demonstrations", no_work)
    monkeypatch.setattr(train, "demonstrations", no_work)
    kind = missing_logger()
    assert main([*args, f"out={tmp_path / 'out'}", f"train.logger={kind}"]) == 2
    line = one_error_line(capsys, args[0])
    assert f"train.logger={kind} needs the {kind} package (pip install {kind})" in line
    assert not (tmp_path / "out").exists()


WALK_ENV = '''
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase


class Walk(EnvBase):
    """x in [0, 1] from 0: action 1 steps +0.1, action 0 -0.05; x >= 1 ends the episode; -1 a step.
    Its ``interrupt_at``-th step raises KeyboardInterrupt, as Ctrl-C would arrive there."""

    def __init__(self, batch_size=(2,), interrupt_at=None):
        super().__init__(batch_size=torch.Size(batch_size))
        bs = tuple(self.batch_size)
        self.observation_spec = Composite(observation=Bounded(0.0, 1.0, (*bs, 1), dtype=torch.float64), shape=bs)
        self.action_spec = Categorical(2, shape=bs)
        self.reward_spec = Unbounded((*bs, 1), dtype=torch.float64)
        self.interrupt_at, self.steps = interrupt_at, 0

    def _reset(self, td):
        return TensorDict(observation=torch.zeros(*self.batch_size, 1, dtype=torch.float64), batch_size=self.batch_size)

    def _step(self, td):
        self.steps += 1
        if self.steps == self.interrupt_at:
            raise KeyboardInterrupt
        x = (td.get("observation") + torch.where(td.get("action") == 1, 0.1, -0.05).unsqueeze(-1)).clamp(0.0, 1.0)
        goal = x >= 1.0 - 1e-9
        return TensorDict(observation=x, reward=-torch.ones_like(x), terminated=goal, done=goal.clone(),
                          batch_size=self.batch_size)

    def _set_seed(self, seed):
        pass


def demonstrate(n=2):
    x = torch.arange(10, dtype=torch.float64)[:, None] / 10
    return [TensorDict({"observation": x, "action": torch.ones(10, dtype=torch.long),
                        ("next", "reward"): -torch.ones(10, 1, dtype=torch.float64)}, batch_size=[10])
            for _ in range(n)]
'''

WALK_CONFIG = """defaults:
  - train_schema
  - _self_
env: {factory: "walk_env:Walk", kwargs: {interrupt_at: null}, batched: true}
demos: {demonstrator: "walk_env:demonstrate"}
segment: {preset: MODELS, merge_order: 3, alignment_variance: 0}
train: {runs: 2, episodes: 6, max_actions: 15, flat_baseline: false}
"""


@pytest.fixture()
def walk(tmp_path, monkeypatch):
    """A config for `cst-torchrl train` on :class:`Walk` (its module importable here and in the
    spawned workers, which take this process's ``sys.path``)."""
    (tmp_path / "walk_env.py").write_text(WALK_ENV)
    monkeypatch.syspath_prepend(str(tmp_path))
    (tmp_path / "models.yaml").write_text("models:\n  - {name: x, columns: [0], low: [0], high: [1], order: 1}\n")
    (tmp_path / "walk.yaml").write_text(WALK_CONFIG.replace("MODELS", str(tmp_path / "models.yaml")))
    return ["train", str(tmp_path / "walk.yaml"), f"out={tmp_path / 'out'}"]


def test_ctrl_c_while_training_names_the_checkpoint_and_the_run_resumes_from_it(walk, tmp_path, capfd):
    out = tmp_path / "out"
    assert main([*walk, "env.kwargs.interrupt_at=40"]) == 130  # in the worker's 40th step: 2 or more episodes done
    lines = capfd.readouterr().err.strip().splitlines()
    assert lines[-1] == (f"cst-torchrl train: interrupted; checkpoint written to {out / 'cst.ckpt'}; resume with the "
                         f"same command and train.resume=true")
    done = (out / "cst.csv").read_text().splitlines()
    assert (out / "cst.ckpt").exists() and 2 < len(done) < 1 + 2 * 6 and not (out / "summary.json").exists()
    assert main([*walk, "train.resume=true"]) == 0
    rows = (out / "cst.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 6 and set(done) <= set(rows)  # the episodes before Ctrl-C are kept ...
    bar = next(b for b in capfd.readouterr().err.split("\r") if "episodes" in b)  # the worker's bar as it starts
    assert f"| {len(done) - 1}/12 " in bar, bar  # ... not rerun
    assert (out / "summary.json").exists() and (out / "cst_agent.pt").exists()


@pytest.mark.slow
def test_a_real_ctrl_c_stops_every_process_after_its_checkpoint(walk, tmp_path):
    """SIGINT to the command's process group, as the terminal sends it, while both agents train."""
    import os
    import re
    import signal
    import subprocess
    import sys
    import threading
    import time

    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]))
    cmd = [sys.executable, "-m", "cst_torchrl.cli", *walk, "train.episodes=100000", "train.flat_baseline=true"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env, start_new_session=True)
    err = []
    reader = threading.Thread(target=lambda: err.extend(iter(lambda: proc.stderr.read1(4096), b"")), daemon=True)
    reader.start()
    t0 = time.time()
    while not all(re.search(rb"%s episodes: +\d+%%\|[^|]*\| *[1-9]" % a, b"".join(err)) for a in (b"cst", b"flat")):
        assert proc.poll() is None and time.time() - t0 < 300, b"".join(err).decode()  # both agents ...
        time.sleep(0.2)  # ... have finished an episode: both are in the training loop
    os.killpg(proc.pid, signal.SIGINT)
    assert proc.wait(timeout=120) == 130
    reader.join(timeout=10)
    last = b"".join(err).decode().strip().splitlines()[-1]
    out = tmp_path / "out"
    assert last == (f"cst-torchrl train: interrupted; checkpoints written to {out / 'cst.ckpt'}, {out / 'flat.ckpt'}; "
                    f"resume with the same command and train.resume=true")
    assert (out / "cst.ckpt").exists() and (out / "flat.ckpt").exists()


@pytest.mark.parametrize("command, target", [
    (["segment", "d.npz", "--models", "pinball"], "cst_torchrl.experiments.segment.run"),
    (["ubot"], "cst_torchrl.experiments.ubot.run"),
    (["pinball", "figure4=true"], "cst_torchrl.experiments.figure4.run"),
])
def test_ctrl_c_outside_training_is_one_line_too(monkeypatch, capsys, command, target):
    def ctrl_c(*a, **k):
        raise KeyboardInterrupt

    module, _, name = target.rpartition(".")
    monkeypatch.setattr(module + "." + name, ctrl_c)
    assert main(command) == 130
    out, err = capsys.readouterr()
    assert err == f"cst-torchrl {command[0]}: interrupted; no checkpoint was written\n"
