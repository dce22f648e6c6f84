"""The training loop on TorchRL envs: action specs (OneHot, Categorical(4), continuous refused),
unbatched envs, greedy evaluation under DETERMINISTIC exploration, and the per-episode logs."""

import csv

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, OneHot, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from cst_torchrl.actions import discrete_actions
from cst_torchrl.agents import FlatAgent, FlatConfig, evaluate, train
from cst_torchrl.basis import Abstraction
from cst_torchrl.manager import OptionManager, SarsaConfig

X = Abstraction("x", (0,), (0.0,), (1.0,))


class Chain(EnvBase):
    """A 1-D walk on [0, 1] from 0: action 3 steps +0.1, actions 0-2 step -0.05; the goal x >= 1
    terminates; reward -1 a step. Records every action it is sent. ``spec="continuous"`` gives it
    a Bounded action spec instead of Categorical(4)."""

    def __init__(self, batch=4, spec="categorical"):
        super().__init__(batch_size=torch.Size([batch]))
        self.observation_spec = Composite(observation=Bounded(0.0, 1.0, (batch, 1), dtype=torch.float64), shape=(batch,))
        self.action_spec = {"categorical": Categorical(4, shape=(batch,)), "one-hot": OneHot(4, shape=(batch, 4)),
                            "continuous": Bounded(-1.0, 1.0, (batch, 1))}[spec]
        self.reward_spec = Unbounded((batch, 1), dtype=torch.float64)
        self.sent = []

    def _reset(self, td):
        return TensorDict(observation=torch.zeros(*self.batch_size, 1, dtype=torch.float64), batch_size=self.batch_size)

    def _step(self, td):
        a = td.get("action")
        if isinstance(self.action_spec, OneHot):
            if a.shape != (*self.batch_size, 4):
                raise TypeError(f"a one-hot walk takes one-hot actions, got shape {tuple(a.shape)}")
            a = a.long().argmax(-1)
        self.sent.append(a.clone())
        x = (td.get("observation") + torch.where(a == 3, 0.1, -0.05).unsqueeze(-1)).clamp(0.0, 1.0)
        goal = x >= 1.0 - 1e-9
        return TensorDict(observation=x, reward=-torch.ones_like(x), terminated=goal, done=goal.clone(),
                          batch_size=self.batch_size)

    def _set_seed(self, seed):
        pass


def test_a_four_action_env_gets_its_own_actions_and_the_agent_learns_to_walk():
    env = Chain(4)
    ret = train(FlatAgent(X, FlatConfig(order=3, alpha=0.1)), env, episodes=30, runs=4, max_episode_steps=200,
                progress=False).returns
    sent = torch.cat(env.sent)
    assert sent.dtype == torch.long and set(sent.unique().tolist()) == {0, 1, 2, 3}  # only the env's 4 actions
    assert ret[:, -5:].mean() > -15  # 10 steps is the best walk; random walks take far longer
    assert ret[:, :3].mean() < -50


def test_a_continuous_action_spec_is_refused_before_any_work():
    with pytest.raises(ValueError, match="CST agents take discrete actions.*Bounded"):
        train(FlatAgent(X), Chain(2, spec="continuous"), episodes=1, runs=2, progress=False)
    assert discrete_actions(Categorical(4)).n == 4


def test_pinball_through_gymenv_one_hot_categorical_and_pinballenv_gives_the_same_returns():
    from torchrl.envs import GymEnv

    import envs  # noqa: F401 - registers PinBall-v0
    from envs.pinball import PinBallEnv

    from test_agents import FULL, small_cst

    returns = {}
    for kind in ("one-hot", "categorical", "pinballenv"):
        if kind == "pinballenv":
            env = PinBallEnv("pinball_hard_multi")  # unbatched, float32 observations like the gym env
            env.set_seed(0)
            env.reset()  # GymEnv.set_seed resets once with the seed: the same draw
        else:
            env = GymEnv("PinBall-v0", categorical_action_encoding=kind == "categorical")
            env.set_seed(0)
        assert discrete_actions(env.action_spec).one_hot == (kind == "one-hot")
        for name, agent in (("flat", FlatAgent(FULL, FlatConfig(order=2))), ("cst", small_cst())):
            returns[kind, name] = train(agent, env, episodes=2, runs=1, seed=1, max_episode_steps=300,
                                        progress=False).returns
    for name in ("flat", "cst"):
        assert torch.equal(returns["one-hot", name], returns["categorical", name]), returns
        assert torch.equal(returns["one-hot", name], returns["pinballenv", name]), returns
    assert len(set(returns["one-hot", "flat"].tolist()[0])) > 1  # not one constant thrust


def test_deterministic_exploration_is_greedy():
    man = OptionManager(None, X, 1, SarsaConfig(order=1, epsilon=0.5), actions=4, envs_per_run=500,
                        generator=torch.Generator().manual_seed(0))
    man.q.weight[0, 0, 2, 0] = 1.0  # action 2 best everywhere
    td = TensorDict(observation=torch.rand(500, 1, generator=torch.Generator().manual_seed(1)), batch_size=[500])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert (man(td.clone())["action"] == 2).all()
    explored = man(td.clone())["action"]
    assert 0.3 < float((explored != 2).float().mean()) < 0.45  # epsilon 0.5, 3 of 4 random draws differ


def test_per_episode_logs_reach_a_torchrl_logger(tmp_path):
    from torchrl.record.loggers import CSVLogger

    from test_agents import pinball, small_cst

    logger = CSVLogger(exp_name="run", log_dir=str(tmp_path))
    train(small_cst(), pinball("pinball_empty", 2), episodes=2, runs=2, max_episode_steps=60, logger=logger,
          log_path=tmp_path / "episodes.csv", progress=False)
    for key in ("return", "length", "reached_goal", "primitive_share", "option_0_starts", "option_1_successes"):
        rows = list(csv.reader(open(tmp_path / "run" / "scalars" / "cst" / f"{key}.csv")))
        assert len(rows) == 4  # one per episode of each run
    episodes = list(csv.DictReader(open(tmp_path / "episodes.csv")))
    assert len(episodes) == 4 and all(int(r["steps"]) <= 60 for r in episodes)


def test_evaluate_takes_the_agent_and_runs_greedy_episodes():
    agent = FlatAgent(X, FlatConfig(order=1, epsilon=1.0))  # training would act at random
    with pytest.raises(TypeError, match="takes the agent"):
        evaluate(agent.build(4, 4, torch.Generator()), Chain(4), episodes=1)
    agent.manager = agent.build(4, 4, torch.Generator().manual_seed(0))
    agent.manager.q.weight[:, 0, 3, 0] = 1.0  # action 3 (+0.1) best everywhere: the goal in 10 steps
    rng, weights = agent.manager.generator.get_state(), agent.manager.q.weight.clone()
    env = Chain(4)
    res = evaluate(agent, env, episodes=3, max_episode_steps=50)
    assert (res.returns == -10.0).all() and (res.steps == 10).all() and res.reached.all()
    assert (torch.cat(env.sent) == 3).all()  # greedy: epsilon 1 of the config is not used
    assert torch.equal(agent.manager.generator.get_state(), rng) and torch.equal(agent.manager.q.weight, weights)
    # an untrained agent is built for one run a row: zero values, ties broken at random, no goal in 20 steps
    fresh = evaluate(FlatAgent(X, FlatConfig(order=1)), Chain(4), episodes=1, max_episode_steps=20)
    assert (fresh.steps == 20).all() and not fresh.reached.any()


def test_a_resume_after_a_crash_logs_no_episode_twice(tmp_path, monkeypatch):
    """With a checkpoint, the logger gets the episodes at each checkpoint: a run that dies between
    two checkpoints (here a RuntimeError in a step) and is resumed repeats the episodes after the
    last one, and logs each of them once."""
    from torchrl.record.loggers import CSVLogger

    from cst_torchrl.agents import Trainer
    from test_agents import FULL, pinball

    def run(**kw):
        logger = CSVLogger(exp_name="run", log_dir=str(tmp_path / "logs"))
        return train(FlatAgent(FULL, FlatConfig(order=1)), pinball("pinball_empty", 2), episodes=6, runs=2, seed=0,
                     max_episode_steps=40, logger=logger, checkpoint_path=tmp_path / "run.ckpt", checkpoint_every=50,
                     progress=False, **kw)

    step, calls = Trainer.step, [0]

    def dies(self):
        calls[0] += 1
        if calls[0] == 150:  # after some episodes and checkpoints, before the run's end (240 steps)
            raise RuntimeError("the machine went down")
        step(self)

    monkeypatch.setattr(Trainer, "step", dies)
    with pytest.raises(RuntimeError, match="went down"):
        run()
    monkeypatch.setattr(Trainer, "step", step)
    logged = list(csv.reader(open(tmp_path / "logs" / "run" / "scalars" / "flat" / "return.csv")))
    assert 0 < len(logged) < 12  # the episodes up to the last checkpoint
    run(resume=True)
    rows = list(csv.reader(open(tmp_path / "logs" / "run" / "scalars" / "flat" / "return.csv")))
    steps = [int(r[0]) for r in rows]
    assert sorted(steps) == list(range(12))  # every (run, episode) once: 2 runs x 6 episodes


def test_an_agent_acts_in_the_envs_encoding_whatever_it_was_built_on():
    """Trained on the Categorical walk, evaluated on the OneHot one of the same 4 actions: the same
    greedy episodes (the action goes in the env's encoding); another number of actions is refused."""
    trained = train(FlatAgent(X, FlatConfig(order=3, alpha=0.1)), Chain(4), episodes=30, runs=4, max_episode_steps=200,
                    progress=False).agent
    cat, hot = Chain(4), Chain(4, spec="one-hot")
    a, b = (evaluate(trained, env, episodes=2, max_episode_steps=100) for env in (cat, hot))
    assert torch.equal(a.returns, b.returns) and (a.returns > -100).all()  # it walks to the goal
    assert torch.equal(torch.cat(cat.sent), torch.cat(hot.sent))
    with pytest.raises(ValueError, match="chooses among 4 primitive actions, the env's action_spec has 5"):
        evaluate(trained, ChainOf5(), episodes=1)


class ChainOf5(Chain):
    def __init__(self):
        super().__init__(4)
        self.action_spec = Categorical(5, shape=(4,))


class TwoEnds(Chain):
    """A walk on [-1, 1] from 0 (actions 2, 3: +0.25; 0, 1: -0.25) that terminates at either end: the
    right end is the task's goal (``"landed"`` true, reward +10), the left a failure (reward -10);
    -1 a step between."""

    def __init__(self, batch=4):
        super().__init__(batch)
        self.observation_spec = Composite(observation=Bounded(-1.0, 1.0, (batch, 1), dtype=torch.float64),
                                          landed=Categorical(2, (batch, 1), dtype=torch.bool), shape=(batch,))

    def _reset(self, td):
        z = torch.zeros(*self.batch_size, 1, dtype=torch.float64)
        return TensorDict(observation=z, landed=torch.zeros_like(z, dtype=torch.bool), batch_size=self.batch_size)

    def _step(self, td):
        a = td.get("action")
        x = (td.get("observation") + torch.where(a >= 2, 0.25, -0.25).unsqueeze(-1)).clamp(-1.0, 1.0)
        right, left = x >= 1.0 - 1e-9, x <= -1.0 + 1e-9
        r = torch.where(right, 10.0, torch.where(left, -10.0, -1.0)).double()
        return TensorDict(observation=x, landed=right, reward=r, terminated=right | left, done=right | left,
                          batch_size=self.batch_size)


@pytest.mark.parametrize("agent", ["flat", "skill chaining"])
def test_the_goal_is_the_success_key_where_failures_terminate_too(agent):
    """With ``success_key``, an episode reached the goal exactly where it ended at the right end
    (its last reward +10: the oracle is the return and length), in training and in evaluate;
    without it every terminated episode counts."""
    from cst_torchrl.agents import SkillChainingAgent, SkillChainingConfig, evaluate

    walk = Abstraction("x", (0,), (-1.0,), (1.0,))
    make = {"flat": lambda: FlatAgent(walk, FlatConfig(order=2)),
            "skill chaining": lambda: SkillChainingAgent(walk, SkillChainingConfig(order=2, step_cap=20))}[agent]
    for key in ("landed", None):
        res = train(make(), TwoEnds(4), episodes=12, runs=4, max_episode_steps=60, progress=False, success_key=key)
        ended_right = (res.returns + res.log.steps - 1) == 10  # -1 a step before the last, +10 or -10 at it
        assert ended_right.any() and (~ended_right).any()  # both ends happen
        assert torch.equal(res.log.reached, ended_right if key else torch.ones_like(ended_right))
    ev = evaluate(res.agent, TwoEnds(4), episodes=3, max_episode_steps=30, success_key="landed")
    done = ev.steps < 30
    assert torch.equal(ev.reached[done], ((ev.returns + ev.steps - 1) == 10)[done])


def test_a_success_key_the_env_does_not_have_is_refused_before_any_work():
    with pytest.raises(ValueError, match="success_key 'landing' is not among the env's keys"):
        train(FlatAgent(X), TwoEnds(2), episodes=1, runs=2, progress=False, success_key="landing")
