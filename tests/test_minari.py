"""Demonstrations from a Minari dataset (issue 24): a dataset the test writes with Minari's own
DataCollector around PinBall's gymnasium env reads back as the episodes collected, through
``load_minari``, ``cst-torchrl train``'s ``demos.minari`` and ``CSTTransform``; nothing is downloaded."""

import numpy as np
import pytest
import torch

pytest.importorskip("minari")
pytest.importorskip("jax")  # Minari's DataCollector records steps with jax (the [create] extra; in dev)

from cst_torchrl.experiments.config import DemoSourceConfig, TrainCommandConfig  # noqa: E402
from cst_torchrl.experiments.train import demonstrations  # noqa: E402
from cst_torchrl.trajectories import InputError, load_minari  # noqa: E402

DATASET = "cst/pinball-empty/random-v0"


@pytest.fixture
def dataset(tmp_path, monkeypatch):
    """Three episodes of seeded random thrusts on ``pinball_empty`` (30 actions each, the last one
    truncated), written as a Minari dataset under a tmp ``MINARI_DATASETS_PATH``; returns what the
    env gave, per episode: ``(observations [T + 1, 4], actions [T], rewards [T], terminated [T])``."""
    import gymnasium
    from minari import DataCollector

    import envs  # noqa: F401 - registers the PinBall ids
    from envs.registration import pinball_gym_id

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    env = DataCollector(gymnasium.make(pinball_gym_id("pinball_empty"), max_episode_steps=30))
    rng = np.random.default_rng(0)
    episodes = []
    for k in range(3):
        obs, _ = env.reset(seed=k)
        o, a, r, term = [obs], [], [], []
        done = False
        while not done:
            a.append(int(rng.integers(5)))
            obs, rew, terminated, truncated, _ = env.step(a[-1])
            o.append(obs), r.append(rew), term.append(terminated)
            done = terminated or truncated
        episodes.append((np.array(o), np.array(a), np.array(r), np.array(term)))
    env.create_dataset(DATASET, algorithm_name="random thrusts", author="cst-torchrl tests", author_email="-",
                       description="random thrusts on pinball_empty", code_permalink="tests/test_minari.py",
                       eval_env=pinball_gym_id("pinball_empty"))
    env.close()
    return episodes


def test_a_minari_dataset_reads_back_as_the_episodes_collected(dataset):
    tds = load_minari(DATASET)
    assert len(tds) == len(dataset)
    for td, (o, a, r, term) in zip(tds, dataset):
        T = len(a)
        assert td.batch_size == (T,) and T == 30  # pinball_empty is not reached by 30 random thrusts
        assert torch.equal(td["observation"], torch.as_tensor(o[:-1], dtype=torch.float64))
        assert torch.equal(td["next", "observation"], torch.as_tensor(o[1:], dtype=torch.float64))
        assert torch.equal(td["action"], torch.as_tensor(a))
        assert torch.equal(td["next", "reward"][:, 0], torch.as_tensor(r, dtype=torch.float64))
        assert torch.equal(td["next", "terminated"][:, 0], torch.as_tensor(term))
        assert td["next", "done"][:, 0].tolist() == [False] * (T - 1) + [True]  # truncated at 30


def test_train_reads_its_demonstrations_from_a_minari_dataset(dataset):
    demos = demonstrations(TrainCommandConfig(demos=DemoSourceConfig(minari=DATASET)))
    assert [len(d["action"]) for d in demos] == [len(a) for _, a, _, _ in dataset]
    for d, (o, a, r, _) in zip(demos, dataset):
        assert torch.equal(d["observation"], torch.as_tensor(o[:-1], dtype=torch.float64))
        assert torch.equal(d["action"], torch.as_tensor(a)) and d["action"].dtype == torch.long
        assert torch.equal(d["reward"], torch.as_tensor(r, dtype=torch.float64))
    with pytest.raises(ValueError, match="exactly one of path .*, demonstrator and minari"):
        demonstrations(TrainCommandConfig(demos=DemoSourceConfig(minari=DATASET, path="demos.npz")))


def test_cst_transform_segments_a_minari_dataset_and_keeps_its_actions(dataset):
    from cst_torchrl.basis import Abstraction, Model
    from cst_torchrl.changepoint import ChangepointDetector
    from cst_torchrl.regression import EvidencePrior
    from cst_torchrl.transform import CSTTransform

    state = Abstraction("state", (0, 1, 2, 3), (0.0, 0.0, -1.0, -1.0), (1.0, 1.0, 1.0, 1.0))
    det = ChangepointDetector([Model.fourier(state, 1)], expected_length=30, prior=EvidencePrior(1e4, 1.0, 1.0))
    t = CSTTransform(det, merge_order=2, generator=torch.Generator().manual_seed(0))
    for td in load_minari(DATASET):
        out = t.segment_batch(td)
        assert (out["skill_id"] >= 0).all()
    assert len(t.chains) == 3
    for actions, rewards, (_, a, r, _) in zip(t.tree.actions, t.tree.rewards, dataset):
        assert torch.equal(actions, torch.as_tensor(a)) and torch.equal(rewards, torch.as_tensor(r, dtype=torch.float64))


def test_a_missing_dataset_is_one_line_and_nothing_is_downloaded(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    with pytest.raises(InputError, match="'cst/none-v0': not found under .*nothing is downloaded") as e:
        load_minari("cst/none-v0")
    assert len(str(e.value).splitlines()) == 1


def test_a_dataset_of_continuous_actions_is_refused_in_one_line(tmp_path, monkeypatch):
    import gymnasium
    from minari import DataCollector

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    env = DataCollector(gymnasium.make("Pendulum-v1", max_episode_steps=5))
    env.reset(seed=0)
    for _ in range(5):
        env.step(env.action_space.sample())
    env.create_dataset("cst/pendulum-v0", algorithm_name="random", author="cst-torchrl tests", author_email="-",
                       description="five random torques", code_permalink="tests/test_minari.py", eval_env="Pendulum-v1")
    with pytest.raises(InputError, match=r"'cst/pendulum-v0': CST agents take Discrete actions, this one's are Box"):
        load_minari("cst/pendulum-v0")
