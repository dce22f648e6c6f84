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
