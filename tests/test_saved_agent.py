"""A trained agent in one sealed file, greedy evaluation, and the transform's tree as an agent."""

import pytest
import torch
from tensordict import TensorDict

from cst_torchrl.agents import (CSTAgent, FlatAgent, FlatConfig, evaluate, load_agent,
                                save_agent, train)
from cst_torchrl.basis import Model
from cst_torchrl.changepoint import ChangepointDetector
from cst_torchrl.regression import EvidencePrior
from cst_torchrl.skills.option_init import Imitation, Replay
from cst_torchrl.transform import CSTTransform

from test_agents import FULL, pinball, small_cst


def trained(kind="cst"):
    agent = small_cst(init=[Replay(passes=2), Imitation(margin=100.0)]) if kind == "cst" else \
        FlatAgent(FULL, FlatConfig(order=2))
    trained = train(agent, pinball("pinball_empty", 2), episodes=2, runs=2, max_episode_steps=80, progress=False).agent
    return trained, trained.manager


@pytest.mark.parametrize("kind", ["cst", "flat"])
def test_a_saved_agent_loads_with_its_weights_settings_and_tree_and_acts_alike(tmp_path, kind):
    agent, manager = trained(kind)
    back, man = load_agent(save_agent(tmp_path / "agent.pt", agent, manager))
    assert type(back) is type(agent) and back.config == agent.config and back.abstraction == agent.abstraction
    sd, sd2 = manager.state_dict(), man.state_dict()
    assert sd.keys() == sd2.keys() and all(torch.equal(sd[k], sd2[k]) for k in sd)
    if kind == "cst":
        assert back.tree.describe() == agent.tree.describe()
        assert all(torch.equal(a, b) for a, b in zip(back.tree.actions, agent.tree.actions))
    # greedy episodes from the same starts: the same returns from the original and the loaded agent
    assert back.manager is man and agent.manager is manager  # the agents train and load_agent return hold them
    a = evaluate(agent, pinball("pinball_empty", 2, seed=4), episodes=2, max_episode_steps=80)
    b = evaluate(back, pinball("pinball_empty", 2, seed=4), episodes=2, max_episode_steps=80)
    assert torch.equal(a.returns, b.returns) and torch.equal(a.steps, b.steps)
    assert not torch.isnan(a.returns).any() and (a.steps <= 80).all()


def test_a_flipped_byte_or_a_truncated_agent_file_is_one_clear_error(tmp_path):
    agent, manager = trained()
    path = save_agent(tmp_path / "agent.pt", agent, manager)
    data = bytearray(path.read_bytes())
    w = manager.options.groups[0].q.weight
    at = bytes(data).find(w.flatten()[w.flatten() != 0][:4].numpy().tobytes())  # some trained weights
    assert at > 0
    data[at + 1] ^= 0x10
    (tmp_path / "flipped.pt").write_bytes(bytes(data))
    with pytest.raises(ValueError, match="agent fails its checksum"):
        load_agent(tmp_path / "flipped.pt")
    (tmp_path / "short.pt").write_bytes(path.read_bytes()[: len(data) // 3])
    with pytest.raises(ValueError, match="not a readable cst-torchrl agent"):
        load_agent(tmp_path / "short.pt")


def test_a_tree_built_by_the_transform_becomes_an_agent_in_one_call():
    from test_agents import small_tree

    tree, acts, rews = small_tree()
    obs = tree.observations[0]
    done = torch.zeros(60, 1, dtype=torch.bool)
    done[-1] = True
    td = TensorDict({"observation": obs, "action": torch.nn.functional.one_hot(acts, 5),
                     "next": {"reward": rews[:, None], "done": done}}, [60])
    det = ChangepointDetector([Model.fourier(FULL, 1)], expected_length=30, prior=EvidencePrior(1e8, 100.0, 1.0))
    t = CSTTransform(det, merge_order=3, generator=torch.Generator().manual_seed(0))
    t.segment_batch(td)
    assert torch.equal(t.tree.actions[0], acts) and torch.equal(t.tree.rewards[0], rews.double())
    agent = CSTAgent(t.tree)  # the default settings: least squares + imitation + manager replay
    manager = agent.build(1, 5, torch.Generator().manual_seed(0))
    assert manager.num_options == len(t.tree) and manager.q.weight.abs().sum() > 0  # replayed


@pytest.mark.parametrize("record, message", [
    ({"n": 5, "one_hot": False, "dtype": "nonsense"}, "bad action record"),
    ({"n": 0, "one_hot": False, "dtype": "int64"}, "bad action record"),
    (None, "KeyError"),  # no record at all
])
def test_a_saved_agent_restores_its_action_spec_or_a_bad_record_is_one_line(tmp_path, record, message):
    from cst_torchrl.actions import DiscreteActions
    from cst_torchrl.agents.saved import AGENT_FORMAT, AGENT_VERSION
    from cst_torchrl.sealed import read_sealed, write_sealed

    agent, manager = trained("flat")
    path = save_agent(tmp_path / "agent.pt", agent, manager)
    assert load_agent(path)[1].actions == manager.actions == DiscreteActions(5, False, torch.long)  # PinBallEnv's
    meta, tensors = read_sealed(path, AGENT_FORMAT, AGENT_VERSION, "agent")
    meta = {k: v for k, v in meta.items() if k != "actions"} | ({} if record is None else {"actions": record})
    write_sealed(tmp_path / "bad.pt", AGENT_FORMAT, AGENT_VERSION, meta, tensors)  # sealed anew: only the record is bad
    with pytest.raises(ValueError, match=f"corrupt cst-torchrl agent .*{message}") as e:
        load_agent(tmp_path / "bad.pt")
    assert len(str(e.value).splitlines()) == 1
