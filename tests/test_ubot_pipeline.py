"""The uBot example end to end on a small seeded set: segmentation a-f, the degraded flag, one merged
chain, regressed skills that replay, and the schema of the written JSON."""

import importlib.util
import json
import math
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("ubot_skill_chain", ROOT / "examples" / "ubot_skill_chain.py")
U = importlib.util.module_from_spec(spec)
sys.modules.setdefault("ubot_skill_chain", U)
spec.loader.exec_module(U)

SMALL = dict(demos__n=4, demos__degraded=1, replay__trials=4, replay__success=4, replay__max_demos=2)


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("ubot")
    cfg = U.load_config(ROOT / "configs" / "ubot.yaml", **SMALL)
    return U.run(cfg, out, log=lambda *a: None), out


def test_config_loads_with_overrides():
    cfg = U.load_config(demos__n=5, seed=3)
    assert cfg["demos"]["n"] == 5 and cfg["seed"] == 3
    assert cfg["detector"]["expected_length"] == 50 and cfg["detector"]["num_kept"] == 60
    assert cfg["detector"]["max_particles"] == 120 and cfg["policy"]["order"] == 5 and cfg["policy"]["folds"] == 10


def test_clean_demos_segment_into_a_to_f_and_the_degraded_one_is_flagged(result):
    res, _ = result
    demos = res["segmentation"]["demonstrations"]
    assert len(demos) == 4 and sum(d["degraded"] for d in demos) == 1
    for d in demos:
        assert d["flagged"] == d["degraded"]
        if not d["degraded"]:
            assert [s["abstraction"] for s in d["segments"]] == list(U.SKILL_ABSTRACTIONS)
            assert all(abs(e) <= 1.0 for e in d["changepoint_errors_s"])
            assert d["abstraction_accuracy"] >= 0.95


def test_clean_chains_merge_into_one_chain(result):
    res, _ = result
    m = res["merged_chain"]
    assert m["merged_count"] == 3 and m["is_chain"] and m["num_nodes"] == 6
    assert [c["abstraction"] for c in m["chain"]] == list(U.SKILL_ABSTRACTIONS)
    assert [c["skill"] for c in m["chain"]] == list("abcdef")


def test_regressed_skills_replay(result):
    res, _ = result
    rp = res["replay"]
    assert rp["trials"] == 4 and len(rp["full"]["success"]) == 6
    assert sum(s == 4 for s in rp["full"]["success"]) >= 3  # at least some skills replay every time
    assert all(len(c) == 2 for c in rp["success_by_demos"])
    assert any(n is not None for n in rp["demos_needed"])
    assert len(res["figure6"]) == 6
    (extra,) = rp["extra_perturbations"]
    assert extra["perturbation"] == [0.4, 0.5, 0.3] and len(extra["full"]["success"]) == 6


def test_written_files_and_segmentation_schema(result):
    _, out = result
    for name in ("segmentation.json", "merged_chain.json", "replay.json", "figure6.png", "demos.png", "replay.png"):
        assert (out / name).stat().st_size > 0, name
    seg = json.loads((out / "segmentation.json").read_text())
    assert set(seg) == {"config", "demonstrations"}
    for i, d in enumerate(seg["demonstrations"]):
        assert d["index"] == i and isinstance(d["degraded"], bool) and isinstance(d["flagged"], bool)
        assert len(d["labels"]) == d["length"] and set(d["labels"]) <= set("abcdef")
        assert d["segments"][0]["start"] == 0 and d["segments"][-1]["end"] == d["length"] - 1
        for a, b in zip(d["segments"], d["segments"][1:]):
            assert b["start"] == a["end"] + 1
        for s in d["segments"]:
            assert set(s) >= {"start", "end", "abstraction"} and s["abstraction"] in {a["name"] for a in U.ABSTRACTIONS}
        assert {"trustworthy", "z", "reasons"} <= set(d["quality"])
    rp = json.loads((out / "replay.json").read_text())
    assert {"full", "success_by_demos", "demos_needed", "time_limits", "config"} <= set(rp)


def test_stop_conditions_read_observations():
    cfg = U.load_config()
    obs = torch.zeros(3, 19)
    obs[:, U.VIS_P] = torch.tensor([1.0, 1.0, 0.0])
    obs[:, U.COL_DIST_P] = torch.tensor([0.5, 0.7, 0.5])
    door, term = torch.zeros(3), torch.tensor([False, True, False])
    assert U.stop_condition(0, obs, door, term, cfg, math.pi / 2).tolist() == [True, False, False]
    assert U.stop_condition(3, obs, door, term, cfg, math.pi / 2).tolist() == [True, True, False]
    assert U.stop_condition(4, obs, door, term, cfg, math.pi / 2).tolist() == [True, True, False]
    assert U.stop_condition(5, obs, door, term, cfg, math.pi / 2).tolist() == [False, True, False]
    obs[:, U.VIS_O] = 1.0
    assert U.stop_condition(1, obs, torch.tensor([math.pi / 2, 0.5, math.pi / 2]), term, cfg, math.pi / 2).tolist() == [True, False, True]


def test_changepoint_error_matching():
    assert U.changepoint_errors([10, 52, 90], [12, 50, 95]) == [-2, 2, -5]
    assert U.changepoint_errors([], [3]) == [None]
    assert U.true_changepoints(torch.tensor([0, 0, 1, 1, 1, 2])) == [1, 4]
