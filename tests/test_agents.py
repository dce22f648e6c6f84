"""The training loop: checkpoint/resume, logs, and a flat agent that learns on a tiny layout."""

import csv
import math

import pytest
import torch

from cst_torchrl.agents import (CSTAgent, CSTConfig, FlatAgent, FlatConfig, ManagerConfig, OptionConfig,
                                SkillChainingConfig, train)
from cst_torchrl.agents.loop import CHECKPOINT_FORMAT, CHECKPOINT_VERSION
from cst_torchrl.basis import Abstraction, Model
from cst_torchrl.regression import EvidencePrior, SufficientStats
from cst_torchrl.sealed import read_checkpoint
from cst_torchrl.skills import Segment, SkillChain
from cst_torchrl.skills.option_init import Imitation, LeastSquares, Replay
from cst_torchrl.skills.tree import SkillTree

FULL = Abstraction("full", (0, 1, 2, 3), (0.0, 0.0, -1.0, -1.0), (1.0, 1.0, 1.0, 1.0))


def pinball(layout, rows=None, seed=0, **kw):
    """A PinBallEnv of ``rows`` balls (unbatched for ``None``), seeded."""
    from envs.pinball import PinBallEnv

    return PinBallEnv(layout, batch_size=() if rows is None else (rows,), seed=seed, dtype=torch.float64, **kw)


def small_tree():
    """A two-skill chain cut from a scripted pinball_empty trajectory (accelerate right, then down)."""
    from envs.pinball import Geometry, load_layout, pinball_step

    geom = Geometry(load_layout("pinball_empty"))
    s = torch.tensor([[0.2, 0.9, 0.0, 0.0]], dtype=torch.float64)
    obs, acts, rews = [], [], []
    for t in range(60):
        a = torch.tensor([0 if t < 30 else 3])
        obs.append(s[0])
        s, _, r = pinball_step(geom, s, a)
        acts.append(a[0])
        rews.append(r[0])
    obs, acts, rews = torch.stack(obs), torch.stack(acts), torch.stack(rews)
    lo = Model.fourier(FULL, 1)
    segs = []
    for st, en in ((0, 29), (30, 59)):
        x, r = obs[st:en + 1], rews[st:en + 1]
        segs.append(Segment(st, en, 0, "full", 0.0, SufficientStats.from_rewards(lo.features(x), r, 1.0)))
    tree = SkillTree.from_chains([SkillChain(segs, 60, 0.0)], [obs], [lo], merge_order=3,
                                 prior=EvidencePrior(1e8, 100.0, 1.0), actions=[acts], rewards=[rews])
    return tree, acts, rews


def small_cst(manager_order=2, option_order=2, init=(), replay=0, **options):
    """A CST agent on :func:`small_tree` (small bases and step caps, so that short runs exercise it)."""
    tree, acts, rews = small_tree()
    options = dict(min_step_cap=10, max_step_cap=20) | options
    return CSTAgent(tree, CSTConfig(ManagerConfig(order=manager_order, replay=replay),
                                    OptionConfig(init=list(init), order=option_order, **options)), FULL)


@pytest.mark.parametrize("kind", ["flat", "cst"])
def test_resume_from_a_checkpoint_equals_an_uninterrupted_run(tmp_path, kind):
    if kind == "flat":
        agent = FlatAgent(FULL, FlatConfig(order=2))
    else:
        agent = small_cst(init=[Replay()])
    kw = dict(episodes=3, runs=2, seed=3, max_episode_steps=60, progress=False)
    ref_run = train(agent, pinball("pinball_empty", 2), log_path=tmp_path / "ref.csv",
                    checkpoint_path=tmp_path / "ref.pt", **kw)
    ref, man_ref = ref_run.returns, ref_run.manager
    part = train(agent, pinball("pinball_empty", 2), log_path=tmp_path / "run.csv",
                 checkpoint_path=tmp_path / "run.pt", stop_after_steps=70, **kw).returns
    assert torch.isnan(part).any()  # interrupted before the end
    payload = read_checkpoint(tmp_path / "run.pt", CHECKPOINT_FORMAT, CHECKPOINT_VERSION)
    assert payload["total_steps"] == 70
    res = train(agent, pinball("pinball_empty", 2, seed=9), log_path=tmp_path / "run.csv",
                checkpoint_path=tmp_path / "run.pt", resume=True, **kw)
    out, man = res.returns, res.manager
    assert res.agent is not agent and res.agent.manager is man and agent.manager is None  # a trained copy
    assert not torch.isnan(ref).any()
    assert torch.equal(out, ref)
    for (name, a), (_, b) in zip(man_ref.state_dict().items(), man.state_dict().items()):
        assert torch.equal(a, b), name
    rows = list(csv.DictReader(open(tmp_path / "run.csv")))
    assert rows == list(csv.DictReader(open(tmp_path / "ref.csv")))
    assert len(rows) == 6 and set(rows[0]) == {"run", "episode", "return", "steps", "reached_goal"}


def test_a_checkpoint_of_another_configuration_is_refused(tmp_path):
    agent = FlatAgent(FULL, FlatConfig(order=1))
    kw = dict(episodes=1, seed=0, max_episode_steps=5, progress=False, checkpoint_path=tmp_path / "c.pt")
    train(agent, pinball("pinball_empty", 1), runs=1, **kw)
    with pytest.raises(ValueError, match="checkpoint of"):
        train(agent, pinball("pinball_empty", 2), runs=2, resume=True, **kw)
    # a truncated checkpoint is one clear line
    data = (tmp_path / "c.pt").read_bytes()
    (tmp_path / "c.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="c.pt: .*checkpoint fails its checksum"):
        train(agent, pinball("pinball_empty", 1), runs=1, resume=True, **kw)


def test_cst_loop_runs_options_and_refines_their_initiation_sets():
    agent = small_cst(option_order=3, init=[Replay()], update_inside_only=False)
    res = train(agent, pinball("pinball_empty", 2), episodes=2, runs=2, seed=0, max_episode_steps=150, progress=False)
    man, log = res.manager, res.log
    assert log.option_starts.sum() > 0
    assert (log.option_starts.sum((0, 1)) >= log.option_successes.sum((0, 1))).all()
    assert (log.choices >= log.primitive_choices).all() and (log.choices > 0).all()
    init = man.options.groups[0].initiation
    first = 30 + math.ceil(30 * agent.config.options.initiation.negative_ratio)  # 30 segment states + pseudo-negatives
    assert (init.size > first).any()  # refinement added points to the first fit's


@pytest.mark.slow  # about 25 s; `make test` and CI run the slow set too
def test_flat_sarsa_learns_on_a_tiny_layout():
    # pinball_empty (no obstacle), order 3, and ten times the paper's step size so that 12 episodes
    # show it (with alpha = 0.0005 flat Sarsa needs far more episodes: the point of the paper);
    # the reference is the same agent, seeds and starts with alpha = 0 (it never learns)
    late = {}
    for alpha in (0.005, 0.0):
        ret = train(FlatAgent(FULL, FlatConfig(order=3, alpha=alpha)), pinball("pinball_empty", 8), episodes=12,
                    runs=8, seed=0, max_episode_steps=800, progress=False).returns
        late[alpha] = ret[:, 6:].mean()
    assert late[0.005] > late[0.0] + 1000, late


def test_the_default_cst_agent_is_the_measured_one():
    # the measured winners (benchmarks/RESULTS.md, docs/deviations.md): least squares + imitation over
    # own and children's segments at margin 10,000, option policies that keep it (alpha 0) and act on
    # it greedily (epsilon 0), 100 passes of manager replay; for options that learn, inside their sets
    # and with the large margin
    c = CSTConfig()
    assert c.options.init == [LeastSquares(), Imitation(margin=None, ridge=1e-4, scope="children")]
    assert c.options.update_inside_only and c.manager.replay == 100
    assert (c.manager.order, c.options.order, c.options.alpha, c.options.epsilon) == (5, 3, 0.0, 0.0)
    # the termination reward, the large margin and the imitation margin follow the demonstrations'
    # reward scale (PinBall: its goal reward, 10,000): unit-free, no domain number in the library
    tree, _, rews = small_tree()
    assert c.options.termination_reward is None and c.options.large_margin is None
    scale = float(rews.abs().max())
    assert scale == 5.0 and c.options.for_tree(tree).termination_reward == scale == c.options.for_tree(tree).large_margin
    tree.rewards[0] = tree.rewards[0] * 2000.0  # a goal reward of 10,000 at the PinBall scale
    assert c.options.for_tree(tree).large_margin == 10000.0
    explicit = OptionConfig(termination_reward=3.0, large_margin=0.0)
    assert explicit.for_tree(tree) is explicit
    assert (c.manager.alpha, c.manager.epsilon) == (0.0005, 0.01)
    assert c.options.initiation.negative_ratio == 0.25  # first fits wide enough for the segments' ends
    sc = SkillChainingConfig()
    assert (sc.alpha, sc.epsilon) == (0.0005, 0.01)  # skill chaining's options learn, and explore
    assert sc.initiation.negative_ratio == 1.0


def test_manager_replay_learns_the_demonstrations_returns_of_their_option_chains():
    agent = small_cst(option_order=3, replay=3000)
    rews = agent.tree.rewards[0]
    s0, choice, G, k, s1, c1, term = agent.demonstrated_choices(5)
    # the chain: option 1 (steps 0-29, target: option 0) then the root (steps 30-59, ends the demo)
    assert choice.tolist() == [5 + 1, 5 + 0] and c1.tolist() == [5, 5] and term.tolist() == [False, True]
    assert k.tolist() == [30, 30] and torch.allclose(G, torch.stack([rews[:30].sum(), rews[30:].sum()]).double())
    manager = agent.build(2, 5, torch.Generator().manual_seed(0))
    q = manager.q.q_values(manager.features(s0), torch.tensor([1, 1]), torch.zeros(2, dtype=torch.long))
    # converged replay = the Monte-Carlo returns from each segment start (gamma = 1), in every run
    mc = torch.stack([rews.sum(), rews[30:].sum()]).to(q.dtype)
    assert torch.allclose(q.gather(1, choice.unsqueeze(1)).squeeze(1), mc, rtol=1e-3)
    untried = min(0.0, 2.0 * float(rews.sum()))  # ManagerConfig.for_tree: twice the demonstrations' lowest return
    assert untried < 0 and torch.allclose(q[:, :5], torch.full_like(q[:, :5], untried))  # primitives untouched
