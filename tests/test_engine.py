"""The engine (cst_torchrl.engine): the same numbers in this process, in spawned processes and on a
2-worker local Ray instance, for `cst-torchrl train`'s agents, `cst-torchrl segment`'s trajectories
and CSTTransform's writes; and its Ctrl-C protocol."""

import dataclasses
import json
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from cst_torchrl import engine
from cst_torchrl.cli import main
from cst_torchrl.engine import Engine, EngineConfig, Interrupted, check_engine, imap, map_list
from cst_torchrl.presets import load_preset

LOCAL = EngineConfig(Engine.local, workers=2)
RAY = EngineConfig(Engine.ray, workers=2)
HERE = Path(__file__).resolve().parent


def square(x):
    return x * x


def fails(x):
    if x == 2:
        raise ValueError("item 2 is bad")
    return x


def fails_or_sleeps(x):
    if x == 1:
        raise ValueError("item 1 is bad")
    time.sleep(120)
    return x


def sleepy(work):
    """Marks its start with a file, then runs until Ctrl-C (or 60 s), which it turns into a result."""
    x, marks = work
    try:
        (Path(marks) / str(x)).touch()
        for _ in range(600):
            time.sleep(0.1)
        return "finished"
    except KeyboardInterrupt:
        return f"stopped {x}"


@pytest.fixture(scope="module", autouse=True)
def release_kept_workers():
    """The tests share the workers the engine keeps (``keep=True``); released at the end."""
    yield
    engine.shutdown()


@pytest.fixture(scope="module")
def walk_dir(tmp_path_factory):
    """`cst-torchrl train`'s test env (tests/test_cli.py's Walk) as a module in a directory of its own."""
    from test_cli import WALK_ENV

    d = tmp_path_factory.mktemp("walk")
    (d / "walk_env.py").write_text(WALK_ENV)
    return d


@pytest.fixture(scope="module")
def ray_local(walk_dir):
    """A 2-CPU local Ray instance whose workers import this directory's modules and the Walk env."""
    ray = pytest.importorskip("ray", reason="engine=ray needs the [ray] extra (pip install -e '.[ray]')")
    path = os.pathsep.join([str(walk_dir), str(HERE), os.environ.get("PYTHONPATH", "")])
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": path, "OMP_NUM_THREADS": "1"}})
    yield RAY
    ray.shutdown()


# ------------------------------------------------------------------ the engine itself
def test_map_in_process_and_on_local_processes():
    items = list(range(7))
    assert map_list(square, items) == [x * x for x in items]
    assert map_list(square, items, LOCAL, keep=True) == [x * x for x in items]
    got = dict(imap(square, items, LOCAL, keep=True))  # the same workers again
    assert got == {i: i * i for i in items}
    assert map_list(square, [], LOCAL) == []
    with pytest.raises(ValueError, match="item 2 is bad"):  # a worker's error, raised here
        map_list(fails, range(4), LOCAL, keep=True)


def test_an_error_abandons_the_other_items_at_once():
    """A worker's error is raised here without waiting for the item still running, whose worker ends."""
    import multiprocessing as mp

    t0 = time.time()
    with pytest.raises(ValueError, match="item 1 is bad"):
        map_list(fails_or_sleeps, [0, 1], LOCAL)
    assert time.time() - t0 < 100  # the sleeping item takes 120 s
    for p in mp.active_children():
        p.join(timeout=10)
    assert not [p for p in mp.active_children() if "Process" in type(p).__name__ and p.is_alive()]


def test_settings_that_cannot_run_are_one_line(monkeypatch):
    with pytest.raises(ValueError, match=r"workers=0: give at least 1"):
        check_engine(EngineConfig(workers=0))
    monkeypatch.setitem(sys.modules, "ray", None)  # as if the [ray] extra were not installed
    with pytest.raises(ValueError, match=r"engine=ray needs the ray package \(pip install -e '.\[ray\]'\)"):
        check_engine(RAY)


def ctrl_c_when_running(marks, n=2):
    """SIGINT to this process only (not its group), from a thread, once ``n`` items have started."""
    import threading

    def send():
        t0 = time.time()
        while len(list(marks.iterdir())) < n and time.time() - t0 < 120:
            time.sleep(0.1)
        os.kill(os.getpid(), signal.SIGINT)

    threading.Thread(target=send, daemon=True).start()


def test_ctrl_c_to_this_process_alone_reaches_every_worker_and_each_item_gives_its_outcome(tmp_path):
    """The engine passes the SIGINT on; the two running items turn it into a result, the third never starts."""
    ctrl_c_when_running(tmp_path)
    with pytest.raises(Interrupted) as e:
        map_list(sleepy, [(x, str(tmp_path)) for x in range(3)], LOCAL)
    outcomes = e.value.outcomes
    assert sorted(outcomes) == [0, 1, 2]
    assert {outcomes[0], outcomes[1]} == {"stopped 0", "stopped 1"}
    assert isinstance(outcomes[2], BaseException) and sorted(p.name for p in tmp_path.iterdir()) == ["0", "1"]


def test_ctrl_c_cancels_the_ray_tasks_and_each_item_gives_its_outcome(ray_local, tmp_path):
    ctrl_c_when_running(tmp_path)
    with pytest.raises(Interrupted) as e:
        map_list(sleepy, [(x, str(tmp_path)) for x in range(3)], ray_local)
    outcomes = e.value.outcomes
    assert sorted(outcomes) == [0, 1, 2]
    running = sorted(p.name for p in tmp_path.iterdir())
    assert len(running) == 2 and {outcomes[int(x)] for x in running} == {f"stopped {x}" for x in running}
    (queued,) = {"0", "1", "2"} - set(running)
    assert isinstance(outcomes[int(queued)], BaseException)


# ------------------------------------------------------------------ the same numbers on every engine
def synthetic_set(B, T, seed=0):
    """``B`` trajectories of 4-D PinBall-like observations of ``T // 2 .. T`` steps, a reward switch each."""
    g = torch.Generator().manual_seed(seed)
    lengths = torch.randint(T // 2, T + 1, (B,), generator=g)
    out = []
    for n in lengths.tolist():
        x = (torch.rand(n, 4, generator=g, dtype=torch.float64) - 0.5).cumsum(0) / n + 0.5
        r = torch.where(torch.arange(n) < n // 2, -1.0, -5.0).double()
        out.append({"observation": x.clamp(0, 1), "reward": r})
    return out


def same_chains(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x.to_dict() == y.to_dict()
        for s, t in zip(x, y):
            for k in ("A", "b", "S", "n"):
                assert torch.equal(getattr(s.stats, k), getattr(t.stats, k)), k


@pytest.mark.parametrize("exact_below", [1000, 120, 0])  # the preset's exact DP, both, the particle filter
def test_detector_chains_in_process_and_on_local_processes(exact_below):
    """Bit for bit, statistics included; with chunks of 4 rows, so a part holds several."""
    from cst_torchrl.experiments.segment import segment_all

    det = load_preset("pinball").detector(exact_below=exact_below, batch_chunk=4)
    trajs = synthetic_set(14, 160)
    det = dataclasses.replace(det, prior=det.prior_for([t["observation"] for t in trajs], [t["reward"] for t in trajs]))
    here = segment_all(det, trajs, torch.Generator().manual_seed(3))
    there = segment_all(det, trajs, torch.Generator().manual_seed(3), LOCAL)
    same_chains(here, there)
    if exact_below == 1000:  # the DP's chains are those of one call per trajectory, as the command made them
        gen = torch.Generator().manual_seed(3)
        same_chains(here, [det.segment(t["observation"], t["reward"], generator=gen) for t in trajs])


def test_segment_command_on_ray_gives_the_in_process_chains(ray_local, tmp_path):
    trajs = synthetic_set(10, 150, seed=1)
    starts = np.cumsum([0] + [len(t["reward"]) for t in trajs])
    np.savez(tmp_path / "set.npz", observation=torch.cat([t["observation"] for t in trajs]).numpy(),
             reward=torch.cat([t["reward"] for t in trajs]).numpy(), episode_start=starts)
    args = ["segment", str(tmp_path / "set.npz"), "--models", "pinball", "--seed", "5"]
    assert main([*args, "--out", str(tmp_path / "here.json")]) == 0
    assert main([*args, "--engine", "ray", "--workers", "2", "--out", str(tmp_path / "ray.json")]) == 0
    here, there = (json.loads((tmp_path / f).read_text()) for f in ("here.json", "ray.json"))
    assert len(here["trajectories"]) == 10 and here == there


@pytest.mark.slow  # about 40 s here: two spawned workers, then two Ray tasks
def test_train_agents_on_ray_give_the_local_numbers(ray_local, walk_dir, tmp_path, monkeypatch):
    from cst_torchrl.experiments.compose import load_config
    from cst_torchrl.experiments.config import TrainCommandConfig
    from cst_torchrl.experiments.train import build_tree, demonstrations, train_agents
    from test_cli import WALK_CONFIG

    monkeypatch.syspath_prepend(str(walk_dir))
    (tmp_path / "models.yaml").write_text("models:\n  - {name: x, columns: [0], low: [0], high: [1], order: 1}\n")
    (tmp_path / "walk.yaml").write_text(WALK_CONFIG.replace("MODELS", str(tmp_path / "models.yaml")))
    records = {}
    for kind in ("local", "ray"):
        out = tmp_path / kind
        out.mkdir()
        cfg = load_config("walk", [f"out={out}", f"engine={kind}", "workers=2", "train.episodes=4"], str(tmp_path),
                          TrainCommandConfig)
        build_tree(cfg.segment, demonstrations(cfg), cfg.seed).save(out / "skill_tree.pt")
        records[kind] = train_agents(cfg, ["cst", "flat"], out)
    for here, there in zip(records["local"], records["ray"]):
        for k in ("returns", "steps", "reached", "option_starts", "option_successes", "primitive_share"):
            assert here[k] == there[k], k
    assert (tmp_path / "ray" / "cst_agent.pt").exists() and (tmp_path / "ray" / "flat_agent.pt").exists()


def writes(n, per, T=150):
    """``n`` flat writes of ``per`` complete trajectories each (PinBall-like, for the PinBall preset)."""
    trajs = synthetic_set(n * per, T, seed=2)
    out = []
    for w in range(n):
        parts = []
        for t in trajs[w * per : (w + 1) * per]:
            k = len(t["reward"])
            done = torch.zeros(k, 1, dtype=torch.bool)
            done[-1] = True
            parts.append(TensorDict({"observation": t["observation"], "action": torch.zeros(k, dtype=torch.long),
                                     ("next", "reward"): t["reward"][:, None], ("next", "done"): done}, [k]))
        out.append(torch.cat(parts))
    return out


def test_transform_on_ray_gives_the_in_process_labels_and_tree(ray_local):
    from cst_torchrl.transform import CSTTransform

    results = {}
    for name, eng in (("here", None), ("ray", ray_local)):
        t = CSTTransform("pinball", merge_order=2, generator=torch.Generator().manual_seed(4), alignment_variance=0.25,
                         engine=eng, engine_min_steps=0)
        labelled = [t.segment_batch(w.clone()) for w in writes(2, 6)]
        results[name] = (t, labelled)
    (a, la), (b, lb) = results["here"], results["ray"]
    for x, y in zip(la, lb):
        for k in ("skill_id", "model_id", "changepoint"):
            assert torch.equal(x[k], y[k]), k
    same_chains(a.chains, b.chains)
    assert a.tree.assignment == b.tree.assignment and len(a.tree) == len(b.tree)
