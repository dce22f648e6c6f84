"""The Figure-4 experiment (``cst-torchrl pinball figure4=true``) on a tiny config, in-process and on Ray."""

import csv
import json
import subprocess
import sys

import numpy as np
import pytest

from cst_torchrl.cli import main

AGENTS = ["cst", "skill_chaining", "prelearned", "replay_skill_chaining", "flat"]
PER_PAIR = {"cst"}
RUNS, EPISODES, CAP, PAIRS = 3, 2, 60, 2


def tiny(out, *extra):
    return ["figure4=true", "layout=pinball_simple_multi", f"out={out}", f"fig4.pairs={PAIRS}", f"train.runs={RUNS}",
            f"train.episodes={EPISODES}", f"train.max_actions={CAP}", "fig4.prelearn_episodes=1",
            f"fig4.cache_dir={out}/cache", *extra]


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    """The command end to end, in a process of its own (the default engine: spawned processes)."""
    out = tmp_path_factory.mktemp("figure4")
    run = subprocess.run([sys.executable, "-m", "cst_torchrl.cli", "pinball", *tiny(out)], capture_output=True,
                         text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    assert "Traceback" not in run.stderr and "leaked" not in run.stderr
    return out, run.stdout


def read_csv(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def test_outputs_and_one_csv_row_per_agent_run_episode(local_run):
    out, stdout = local_run
    for name in ("figure4.png", "goal_rate.png", "cst_pairs.png", "cst_pairs_goal_rate.png", "pair0/figure3.png",
                 "pair1/figure3.png"):
        assert (out / name).stat().st_size > 10_000, name
    rows = read_csv(out / "figure4.csv")
    assert len(rows) == len(AGENTS) * RUNS * EPISODES
    assert {(r["agent"], int(r["run"]), int(r["episode"])) for r in rows} == {
        (a, r, e) for a in AGENTS for r in range(RUNS) for e in range(1, EPISODES + 1)}
    # CST's runs 0-1 on pair 0 and run 2 on pair 1 (contiguous blocks); the others in one shard
    for r in rows:
        want = str(0 if int(r["run"]) < 2 else 1) if r["agent"] in PER_PAIR else ""
        assert r["pair"] == want, r
    assert all(1 <= int(r["steps"]) <= CAP for r in rows)
    # the summary's per-episode means are the CSV's
    summary = json.loads((out / "summary.json").read_text())
    for a in AGENTS + ["cst pair 0", "cst pair 1"]:
        agent, pair = (a, None) if " pair " not in a else ("cst", a[-1])
        sel = [r for r in rows if r["agent"] == agent and (pair is None or r["pair"] == pair)]
        for e in range(1, EPISODES + 1):
            ret = [float(r["return"]) for r in sel if int(r["episode"]) == e]
            assert summary["agents"][a]["mean_return_per_episode"][e - 1] == pytest.approx(np.mean(ret))
    table = (out / "figure4.md").read_text().splitlines()
    assert len(table) == 2 + len(AGENTS) + PAIRS and all(line.startswith("|") for line in table)
    shards = len(AGENTS) - len(PER_PAIR) + len(PER_PAIR) * PAIRS
    assert stdout.count("done (") == shards  # a progress line per finished shard
    # and, from the workers, a line per tenth of each shard's episodes (and of the pre-learning)
    assert stdout.count(f"{RUNS * EPISODES}/{RUNS * EPISODES} episodes") == len(AGENTS) - len(PER_PAIR)
    assert "pre-learning: " in stdout


def test_shards_longest_first_cst_per_pair():
    from cst_torchrl.experiments.compose import load_config
    from cst_torchrl.experiments.figure4 import shards

    work = shards(load_config("pinball", tiny("unused")))
    assert work == [("prelearned", None, [0, 1, 2]), ("skill_chaining", None, [0, 1, 2]),
                    ("replay_skill_chaining", None, [0, 1, 2]),
                    ("flat", None, [0, 1, 2]), ("cst", 0, [0, 1]), ("cst", 1, [2])]


def test_bad_figure4_settings_are_one_line(tmp_path, capsys):
    assert main(["pinball", *tiny(tmp_path / "out", "fig4.agents=[cst,options_only]")]) == 2
    err = capsys.readouterr().err
    assert "unknown agent 'options_only'" in err and len(err.strip().splitlines()) == 1
    assert main(["pinball", *tiny(tmp_path / "out", "engine=spark")]) == 2
    assert main(["pinball", *tiny(tmp_path / "out", "fig4.agents=[cst,cst]")]) == 2
    assert not (tmp_path / "out").exists()


def test_ray_engine_without_ray_is_one_line_before_any_work(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # as if the [ray] extra were not installed
    assert main(["pinball", *tiny(tmp_path / "out", "engine=ray")]) == 2
    err = capsys.readouterr().err
    assert "engine=ray needs the ray package (pip install -e '.[ray]')" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_ray_gives_the_same_numbers(local_run):
    """The same shards on a 2-worker local Ray instance: exactly the in-process numbers."""
    pytest.importorskip("ray", reason="engine=ray needs the [ray] extra (pip install -e '.[ray]')")
    from cst_torchrl.experiments.compose import load_config
    from cst_torchrl.experiments.figure4 import map_shards, shards
    from cst_torchrl.skills.tree import SkillTree

    out, _ = local_run
    cfg = load_config("pinball", tiny(out, "engine=ray", "workers=2"))
    work = shards(cfg)
    trees = {p: SkillTree.load(out / f"pair{p}" / "skill_tree.pt") for p in range(PAIRS)}
    got = {}
    for rec in map_shards(cfg, work, trees):
        for i, run in enumerate(rec["runs"]):
            for e in range(EPISODES):
                got[rec["agent"], run, e + 1] = (rec["returns"][i][e], rec["steps"][i][e], bool(rec["reached"][i][e]))
    want = {(r["agent"], int(r["run"]), int(r["episode"])): (float(r["return"]), int(r["steps"]), r["reached"] == "1")
            for r in read_csv(out / "figure4.csv")}
    assert got == want
