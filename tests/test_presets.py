"""Segmentation presets: the shipped ones, overrides, bad files, and the CLI, configs and transform using them."""

import json

import numpy as np
import pytest
import torch

from cst_torchrl.cli import main
from cst_torchrl.presets import PresetError, load_preset, shipped_presets
from cst_torchrl.regression import EvidencePrior
from cst_torchrl.transform import CSTTransform


def test_shipped_presets_carry_their_detector_and_prior():
    assert set(shipped_presets()) >= {"pinball", "ubot"}
    det = load_preset("pinball").detector()
    assert (det.expected_length, det.num_kept, det.max_particles, det.gamma) == (100, 30, 50, 1.0)
    assert det.prior == EvidencePrior(1e8, 100.0, 1.0) and [m.name for m in det.models] == ["full"]
    ubot = load_preset("ubot").detector()
    assert (ubot.expected_length, ubot.num_kept, ubot.max_particles) == (50, 60, 120) and len(ubot.models) == 6
    assert {m.abstraction.motor for m in ubot.models} == {0, 1}


def test_a_name_is_a_shipped_preset_even_beside_a_folder_of_that_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "pinball").mkdir()  # e.g. an output folder `out=pinball`
    assert load_preset("pinball").prior == EvidencePrior(1e8, 100.0, 1.0)
    (tmp_path / "mine.yaml").write_text("models: [{name: a, columns: [0], low: [0], high: [1]}]\n")
    assert [m.name for m in load_preset("mine.yaml").models] == ["a"]


def test_overrides_replace_only_what_they_name():
    preset = load_preset("pinball")
    det = preset.with_prior(u=1.0, v=None).detector(num_kept=40, max_particles=None, exact_below=0)
    assert (det.num_kept, det.max_particles, det.exact_below) == (40, 50, 0)
    assert det.prior == EvidencePrior(1e8, 1.0, 1.0) and preset.prior.u == 100.0


@pytest.mark.parametrize(
    "text, message",
    [
        ("models: []\n", "at least one model"),
        ("detecter: {}\nmodels: [{name: a, columns: [0], low: [0], high: [1]}]\n", "unknown section"),
        ("detector: {k: 3}\nmodels: [{name: a, columns: [0], low: [0], high: [1]}]\n", "unknown detector field"),
        ("prior: {u: abc}\nmodels: [{name: a, columns: [0], low: [0], high: [1]}]\n", "could not convert"),
        ("models: [{name: a, columns: [0], low: [0]}]\n", "missing high"),
    ],
)
def test_bad_presets_name_the_file(tmp_path, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(PresetError, match=f"bad.yaml.*{message}"):
        load_preset(path)
    with pytest.raises(PresetError, match="nosuch.*shipped preset"):
        load_preset("nosuch")


@pytest.fixture(scope="module")
def planner_demo(tmp_path_factory):
    from envs.pinball import demonstrate, trajectory_to_npz

    d = tmp_path_factory.mktemp("demo")
    traj = demonstrate("pinball_hard_multi", n_per_start=1, seed=3, dtype=torch.float64).trajectories[0]
    trajectory_to_npz(traj, d / "demo.npz")
    return d / "demo.npz", traj


def test_cli_segments_with_the_preset_and_flags_override_it(planner_demo, tmp_path):
    path, traj = planner_demo
    assert main(["segment", str(path), "--models", "pinball", "--out", str(tmp_path / "p.json")]) == 0
    got = [s["start"] for s in json.loads((tmp_path / "p.json").read_text())["segments"]]
    chain = load_preset("pinball").detector().segment(traj["observation"], traj["next", "reward"].squeeze(-1),
                                                      generator=torch.Generator().manual_seed(0))
    assert got == [s.start for s in chain] and 2 <= len(got) <= 5
    # the library's default prior on PinBall returns: the goal step becomes a segment of its own
    assert main(["segment", str(path), "--models", "pinball", "--weight-var", "1e4", "--u", "1",
                 "--out", str(tmp_path / "d.json")]) == 0
    narrow = json.loads((tmp_path / "d.json").read_text())["segments"]
    assert len(narrow) > len(got) and narrow[-1]["start"] == narrow[-1]["end"]


def test_transform_takes_a_preset(planner_demo):
    _, traj = planner_demo
    transform = CSTTransform("pinball", merge_order=3, done_key=("next", "terminated"))
    out = transform.segment_batch(traj.clone())
    assert transform.detector.prior == load_preset("pinball").prior and len(transform.tree) >= 1
    assert np.array_equal(out["changepoint"].nonzero().flatten().numpy() + 1,
                          np.array([s.start for s in transform.chains[0]][1:]))


@pytest.mark.parametrize("preset, published", [("ubot", "envs.ubot:ABSTRACTIONS"),
                                               ("pinball", "envs.pinball:PINBALL_ABSTRACTIONS")])
def test_shipped_models_are_the_abstractions_the_domain_publishes(preset, published):
    """configs/models/<domain>.yaml copies the domain's abstractions: the same ones, in the same
    order, with the same columns, bounds and motor abstraction."""
    import importlib

    import yaml

    module, _, name = published.partition(":")
    domain = getattr(importlib.import_module(module), name)
    fields = ("name", "columns", "low", "high", "motor")
    models = yaml.safe_load(shipped_presets()[preset].read_text())["models"]
    assert [{k: m.get(k) for k in fields} for m in models] == [{k: a.get(k) for k in fields} for a in domain]
    loaded = [m.abstraction for m in load_preset(preset).models]
    assert loaded == [type(loaded[0]).from_dict(a) for a in domain]
