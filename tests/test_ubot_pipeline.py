"""The uBot experiment (``cst-torchrl ubot``) end to end on a small seeded set: segmentation a-f
against the ground-truth labels, the degraded flag, one merged chain, regressed skills that replay,
the written files; and its pieces (stopping conditions, idle steps, metrics) on hand-made data."""

import json
import math

import pytest
import torch

from cst_torchrl.cli import main
from cst_torchrl.experiments.compose import load_config
from cst_torchrl.experiments.ubot import data, run
from cst_torchrl.experiments.ubot.data import expand, idle_steps, regression_rows
from cst_torchrl.experiments.ubot.metrics import changepoint_errors, true_changepoints
from envs.ubot import ABSTRACTIONS, SKILL_ABSTRACTIONS, VISIBLE_COLS, abstraction, skill_stopped

SMALL = ["demos.n=4", "demos.degraded=1", "replay.trials=4", "replay.success=4", "replay.max_demos=2"]


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("ubot")
    return run(load_config("ubot", [*SMALL, f"out={out}"]), verbose=False), out


def test_config_is_the_papers_and_takes_overrides():
    cfg = load_config("ubot", ["demos.n=5", "seed=3"])
    assert cfg.demos.n == 5 and cfg.seed == 3
    det = data.detector(cfg)  # the uBot preset
    assert (det.expected_length, det.num_kept, det.max_particles, det.exact_below) == (50, 60, 120, 1000)
    assert len(det.models) == 6 and {m.num_features for m in det.models} == {4, 8}  # order-1 Fourier, 2-D and 3-D
    assert cfg.policy.order == 5 and cfg.policy.folds == 10
    assert main(["ubot", "no_such_key=1"]) == 2


def test_the_config_is_typed_by_its_schema():
    from cst_torchrl.experiments.config import PriorConfig, UBotConfig

    cfg = load_config("ubot", ["replay.extra_perturbations=null", "out=null", "quality.expected_segments=6"])
    assert isinstance(cfg, UBotConfig) and isinstance(cfg.merge.prior, PriorConfig)
    assert cfg.replay.extra_perturbations is None and cfg.out is None and cfg.quality.expected_segments == 6
    assert cfg.replay.start_pose == [0.7, 0.0, 0.0] and isinstance(cfg.replay.time_factor, float)


@pytest.mark.parametrize("override, message", [
    ("+demos.colour=red", "unknown key demos.colour (UBotDemosConfig has degraded, n)"),
    ("+merge.prior.w=1", "unknown key merge.prior.w (PriorConfig has u, v, weight_var)"),
    ("replay.trials=ten", "replay.trials=ten: Value 'ten' of type 'str' could not be converted to Integer"),
    ("replay.start_pose=3", "replay.start_pose=3: Invalid value assigned: int is not a ListConfig"),
    ("target.drop_idle=maybe", "target.drop_idle=maybe: Value 'maybe' is not a valid bool"),
])
def test_a_bad_key_or_value_is_one_line_before_any_work(tmp_path, capsys, override, message):
    assert main(["ubot", f"out={tmp_path / 'out'}", override]) == 2
    out, err = capsys.readouterr()
    assert message in err and len(err.strip().splitlines()) == 1 and err.startswith("cst-torchrl ubot: error:"), err
    assert out == "" and not (tmp_path / "out").exists()


def test_clean_demos_segment_into_a_to_f_and_the_degraded_one_is_flagged(result):
    res, _ = result
    demos = res["segmentation"]["demonstrations"]
    assert len(demos) == 4 and sum(d["degraded"] for d in demos) == 1
    for d in demos:
        assert d["flagged"] == d["degraded"]
        if not d["degraded"]:
            assert [s["abstraction"] for s in d["segments"]] == list(SKILL_ABSTRACTIONS)
            assert all(abs(e) <= 1.0 for e in d["changepoint_errors_s"])
            assert d["abstraction_accuracy"] >= 0.95


def test_clean_chains_merge_into_one_chain(result):
    m = result[0]["merged_chain"]
    assert m["merged_count"] == 3 and m["is_chain"] and m["num_nodes"] == 6
    assert [c["abstraction"] for c in m["chain"]] == list(SKILL_ABSTRACTIONS)
    assert [c["skill"] for c in m["chain"]] == list("abcdef")


def test_regressed_skills_replay(result):
    rp = result[0]["replay"]
    assert rp["trials"] == 4 and rp["full"]["success"] == [4] * 6
    assert all(len(c) == 2 for c in rp["success_by_demos"])
    assert len(result[0]["figure6"]) == 6
    (extra,) = rp["extra_perturbations"]
    assert extra["perturbation"] == [0.4, 0.5, 0.3] and len(extra["full"]["success"]) == 6


def test_written_files_and_segmentation_schema(result):
    _, out = result
    for name in ("segmentation.json", "merged_chain.json", "replay.json", "summary.json", "figure6.png", "demos.png",
                 "replay.png"):
        assert (out / name).stat().st_size > 0, name
    seg = json.loads((out / "segmentation.json").read_text())
    assert set(seg) == {"config", "demonstrations"}
    names = {a["name"] for a in ABSTRACTIONS}
    for i, d in enumerate(seg["demonstrations"]):
        assert d["index"] == i and len(d["labels"]) == d["length"] and set(d["labels"]) <= set("abcdef")
        assert d["segments"][0]["start"] == 0 and d["segments"][-1]["end"] == d["length"] - 1
        assert all(b["start"] == a["end"] + 1 for a, b in zip(d["segments"], d["segments"][1:]))
        assert all(s["abstraction"] in names for s in d["segments"])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["flag_correct"] and summary["clean_a_to_f"] == 3 and summary["merged"] == 3


def test_stop_conditions_read_the_observation():
    obs = torch.zeros(3, 19)
    p, o = VISIBLE_COLS[0], VISIBLE_COLS[1]
    obs[:, p] = torch.tensor([1.0, 1.0, 0.0])
    obs[:, abstraction("torso-purple")["columns"][0]] = torch.tensor([0.5, 0.7, 0.5])
    door, term = torch.zeros(3), torch.tensor([False, True, False])
    kw = dict(a_door=0.58, c_orange=1.48, e_panel=0.6, door_open_angle=math.pi / 2)

    def stopped(k, door=door):
        return skill_stopped(torch.full((3,), k), obs, door, term, **kw).tolist()

    assert stopped(0) == [True, False, False]  # door marker seen within 0.58 m
    assert stopped(3) == [True, True, False]  # the panel marker seen
    assert stopped(4) == [True, False, False]
    assert stopped(5) == [False, True, False]  # the press
    obs[:, o] = 1.0
    assert stopped(1, torch.tensor([math.pi / 2, 0.5, math.pi / 2])) == [True, False, True]  # door wide open, orange seen
    # per-robot distances and a different skill per robot
    per_robot = skill_stopped(torch.tensor([0, 4, 0]), obs, door, term, a_door=torch.tensor([0.4, 0.0, 0.6]),
                              c_orange=1.48, e_panel=0.8, door_open_angle=math.pi / 2)
    assert per_robot.tolist() == [False, True, False]


def test_idle_rows_leave_the_regression_but_keep_their_time():
    from tensordict import TensorDict

    from cst_torchrl.skills.chain import Segment, SkillChain

    moving, idle = [0.5, 0, 0, 0, 0], [0.0] * 5
    action = torch.tensor([moving, idle, idle, moving, moving, idle])
    td = TensorDict({"action": action, "next": {"reward": -torch.ones(6, 1)}}, batch_size=[6])
    assert idle_steps(action).tolist() == [False, True, True, False, False, True]
    rows, reward = regression_rows(td, drop_idle=True)
    assert rows.tolist() == [0, 3, 4] and reward.tolist() == [-1.0, -3.0, -2.0]  # the total time is kept
    assert reward.sum() == td["next", "reward"].sum()
    all_rows, own = regression_rows(td, drop_idle=False)
    assert all_rows.tolist() == list(range(6)) and own.tolist() == [-1.0] * 6
    # two segments over the rows [0] and [3, 4]: the idle rows 1-2 join the skill they delay
    chain = SkillChain([Segment(0, 0, 0, "m", 0.0), Segment(1, 2, 1, "n", 0.0)], 3, -1.0)
    full = expand(chain, rows, 6)
    assert [(s.start, s.end) for s in full] == [(0, 0), (1, 5)] and full.length == 6


def test_changepoint_error_matching():
    assert changepoint_errors([10, 52, 90], [12, 50, 95]) == [-2, 2, -5]
    assert changepoint_errors([], [3]) == [None]
    assert true_changepoints(torch.tensor([0, 0, 1, 1, 1, 2])) == [1, 4]
