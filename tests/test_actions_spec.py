"""The action encoding an agent was built for, checked against the env's (issue 24): an agent built
on PinBall's Categorical actions acts alike on its OneHot env and the other way round; another
number of actions, or a continuous spec, is refused in one line naming both."""

import pytest
import torch
from torchrl.data import Bounded, Categorical, OneHot

from cst_torchrl.actions import DiscreteActions, discrete_actions, env_actions
from cst_torchrl.agents import FlatAgent, FlatConfig, evaluate, load_agent, save_agent, train

from test_agents import FULL, small_cst

ENCODINGS = ("categorical", "one-hot")


def gym_pinball(kind: str, seed: int = 0):
    from torchrl.envs import GymEnv

    import envs  # noqa: F401 - registers PinBall-v0

    env = GymEnv("PinBall-v0", categorical_action_encoding=kind == "categorical")
    env.set_seed(seed)
    return env


@pytest.fixture(scope="module")
def trained():
    """A flat and a CST agent trained on each encoding of PinBall (the same seeds)."""
    out = {}
    for kind in ENCODINGS:
        for name, agent in (("flat", FlatAgent(FULL, FlatConfig(order=2))), ("cst", small_cst())):
            out[kind, name] = train(agent, gym_pinball(kind), episodes=2, runs=1, seed=1, max_episode_steps=150,
                                    progress=False).agent
    return out


@pytest.mark.parametrize("name", ["flat", "cst"])
def test_an_agent_built_on_one_encoding_acts_alike_on_the_other(trained, name):
    """Evaluated on the other encoding, the greedy episodes are those on the encoding it was built
    for (before: action 0 on every step, or a TypeError inside gym)."""
    results = {}
    for built in ENCODINGS:
        agent = trained[built, name]
        assert agent.manager.actions.one_hot == (built == "one-hot")  # the trained agent records its spec
        for kind in ENCODINGS:
            results[built, kind] = evaluate(agent, gym_pinball(kind, seed=3), episodes=2, max_episode_steps=150)
    matched = results["categorical", "categorical"]
    assert torch.equal(matched.returns, results["one-hot", "one-hot"].returns)  # the two trainings agree
    for built, kind in (("categorical", "one-hot"), ("one-hot", "categorical")):
        assert torch.equal(results[built, kind].returns, matched.returns), (built, kind)
        assert torch.equal(results[built, kind].steps, matched.steps)
    # the greedy episodes are not those of one constant thrust (action 0: what the mismatch sent)
    zero = DiscreteActions(5, False, torch.long)
    assert not torch.equal(_constant_action_returns(zero), matched.returns)


def _constant_action_returns(actions: DiscreteActions) -> torch.Tensor:
    """Returns of 2 episodes of 150 steps that send action 0 on every step, from the same starts."""
    env = gym_pinball("categorical", seed=3)
    out = []
    for _ in range(2):
        td, ret = env.reset(), 0.0
        for _ in range(150):
            td.set("action", actions.encode(torch.tensor(0)))
            td = env.step(td)
            ret += float(td["next", "reward"])
            if bool(td["next", "done"]):
                break
            td = env.step_mdp(td)
        out.append(ret)
    return torch.tensor([out], dtype=torch.float64)


def test_a_saved_agent_keeps_its_spec_and_load_agent_acts_in_the_envs_encoding(trained, tmp_path):
    agent = trained["categorical", "cst"]
    path = save_agent(tmp_path / "agent.pt", agent)
    back, manager = load_agent(path)
    assert manager.actions == DiscreteActions(5, False, torch.long)  # as built
    hot = gym_pinball("one-hot", seed=3)
    back, manager = load_agent(path, action_spec=hot.action_spec)
    assert manager.actions == discrete_actions(hot.action_spec)
    td = manager(hot.reset())  # the TorchRL face writes the env's encoding
    assert td["action"].shape == (5,)
    assert torch.equal(td["action"], torch.nn.functional.one_hot(td["cst", "action"], 5).to(td["action"].dtype))
    a = evaluate(back, gym_pinball("one-hot", seed=3), episodes=2, max_episode_steps=150)
    b = evaluate(agent, gym_pinball("categorical", seed=3), episodes=2, max_episode_steps=150)
    assert torch.equal(a.returns, b.returns)


@pytest.mark.parametrize("spec, message", [
    (Categorical(4), r"chooses among 5 primitive actions, the env's action_spec has 4 \(the agent was built for "
                     r"Categorical\(5, dtype=int64\), the env's action_spec is Categorical\(4, dtype=int64\)\)"),
    (OneHot(6), r"has 6 \(the agent was built for Categorical\(5, dtype=int64\), the env's action_spec is OneHot\(6"),
    (Bounded(-1.0, 1.0, (2,)), "CST agents take discrete actions.*Bounded"),
])
def test_another_spec_is_refused_in_one_line_naming_both(trained, tmp_path, spec, message):
    agent = trained["categorical", "flat"]
    path = save_agent(tmp_path / "agent.pt", agent)
    for call in (lambda: load_agent(path, action_spec=spec), lambda: env_actions(spec, agent)):
        with pytest.raises(ValueError, match=message) as e:
            call()
        assert len(str(e.value).splitlines()) == 1
    assert env_actions(OneHot(5), agent) == discrete_actions(OneHot(5))  # the other encoding of 5 passes
    assert env_actions(Categorical(4)) == discrete_actions(Categorical(4))  # an agent not built yet: any count


def test_train_refuses_a_trained_agent_on_another_number_of_actions(trained):
    from test_loop_envs import Chain

    with pytest.raises(ValueError, match="chooses among 5 primitive actions, the env's action_spec has 4"):
        train(trained["categorical", "flat"], Chain(1), episodes=1, runs=1, progress=False)
