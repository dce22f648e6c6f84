"""Options: termination = the parent's initiation set, replay initialisation, refinement."""

from types import SimpleNamespace

import pytest
import torch

from cst_torchrl.basis import Abstraction, FourierBasis, abstract_features
from cst_torchrl.learners.ridge import ridge
from cst_torchrl.regression import EvidencePrior, SufficientStats
from cst_torchrl.learners import Observed
from cst_torchrl.skills.option import Option, OptionConfig, OptionLearning, OptionSet, Transition, demonstrated_pairs
from cst_torchrl.skills.option_init import Imitation, LeastSquares, Replay


def demos(obs, actions=None, rewards=None, **kw):
    """The part of a skill tree that the init steps read: one demonstration."""
    return SimpleNamespace(observations=[obs], actions=[] if actions is None else [actions],
                           rewards=[] if rewards is None else [rewards], **kw)

X = Abstraction("x", (0,), (0.0,), (1.0,))


def option_set(runs, groups, parents, step_caps, dtype=torch.float32, **kw):
    """Options over ``X`` with three actions and the learners' settings ``kw`` (:class:`OptionLearning`)."""
    return OptionSet(runs, [X], groups, parents, step_caps, OptionLearning(**kw), num_actions=3, dtype=dtype)


def two_options(**kw):
    """Option 0 targets the goal, option 1 targets option 0's initiation set {x >= 0.5}."""
    opts = option_set(1, [0, 0], [-1, 0], [5, 7], **kw)
    init = opts.groups[0].initiation
    # polynomial features of z = 2x - 1: [1, z, z^2]; logit of option 0 = 4 z (x >= 0.5),
    # of option 1 = -4 z (x <= 0.5)
    init.weight[0, 0] = torch.tensor([0.0, 4.0, 0.0])
    init.weight[0, 1] = torch.tensor([0.0, -4.0, 0.0])
    init.fitted.fill_(True)
    return opts


def test_termination_is_the_parents_initiation_set_and_the_goal_for_a_root():
    opts = two_options()
    x = torch.linspace(0.0, 1.0, 101).unsqueeze(-1)
    run = torch.zeros(101, dtype=torch.long)
    goal = torch.zeros(101, dtype=torch.bool)
    goal[::10] = True
    steps = torch.ones(101, dtype=torch.long)
    ended1, succ1 = opts.terminates(Observed(x, run), torch.ones(101, dtype=torch.long), steps, goal)
    assert torch.equal(succ1, x[:, 0] >= 0.5) and torch.equal(ended1, succ1)  # goal flags do not matter
    ended0, succ0 = opts.terminates(Observed(x, run), torch.zeros(101, dtype=torch.long), steps, goal)
    assert torch.equal(succ0, goal) and torch.equal(ended0, goal)  # the root: the goal only
    # the step cap ends an execution without success
    ended, succ = opts.terminates(Observed(x, run), torch.ones(101, dtype=torch.long), torch.full((101,), 7), goal)
    assert ended.all() and torch.equal(succ, x[:, 0] >= 0.5)
    # no option running: nothing ends
    ended, _ = opts.terminates(Observed(x, run), torch.full((101,), -1), steps, goal)
    assert not ended.any()


def test_available_needs_own_set_and_not_the_target():
    opts = two_options()
    x = torch.tensor([[0.2], [0.7]])
    av = opts.available(Observed(x, torch.zeros(2, dtype=torch.long)))
    # x = 0.2: option 1 (its set, target not yet reached); x = 0.7: option 0 only
    assert av.tolist() == [[False, True], [True, False]]


def test_update_inside_only_learns_from_the_options_own_initiation_set():
    x = torch.tensor([[0.2], [0.7], [0.2], [0.7]])
    run, option = torch.zeros(4, dtype=torch.long), torch.tensor([0, 0, 1, 1])
    assert two_options(update_inside_only=False).learns_at(Observed(x, run), option).all()  # every executing step
    # option 0's set is x >= 0.5, option 1's x <= 0.5
    assert two_options(update_inside_only=True).learns_at(Observed(x, run), option).tolist() == [False, True, True, False]


def chain_demo():
    """A deterministic 1-D demonstration: x moves right by 0.05 a step with action 1 of 3."""
    obs = torch.linspace(0.05, 0.95, 19, dtype=torch.float64).unsqueeze(-1)
    actions = torch.ones(19, dtype=torch.long)
    rewards = -torch.ones(19, dtype=torch.float64)
    rewards[-1] = 100.0  # the goal
    return obs, actions, rewards


def test_experience_replay_makes_the_demonstrated_action_greedy():
    obs, actions, rewards = chain_demo()
    for bonus in (0.0, 100.0):
        kw = {"termination_reward": bonus}
        opts = option_set(1, [0, 0], [-1, 0], [50, 50], **kw)
        # option 1 = steps 0-9 (target: option 0), option 0 = steps 10-18 (target: the goal)
        opts.options = [Option(0, -1, 0, 0, 50, ((0, 10, 18),)), Option(1, 0, 0, 1, 50, ((0, 0, 9),))]
        before = opts.q_values(Observed(obs, torch.zeros(19, dtype=torch.long)), torch.zeros(19, dtype=torch.long)).clone()
        Replay(passes=10).apply(opts, demos(obs, actions, rewards))
        lab = torch.cat([torch.ones(10), torch.zeros(9)]).long()
        q = opts.q_values(Observed(obs, torch.zeros(19, dtype=torch.long)), lab)
        assert torch.equal(before, torch.zeros_like(before))
        root = lab == 0
        # the root's segment ends at the goal (+100): its demonstrated action is greedy everywhere
        assert (q[root].argmax(1) == 1).all(), q[root]
        if bonus:  # with a termination reward the non-root option's demonstrated action is greedy too
            assert (q[~root].argmax(1) == 1).all(), q[~root]
        else:  # without one, replay only pushes its demonstrated action's values down (all -1 rewards)
            assert (q[~root, 1] < 0).all()


def test_least_squares_init_sets_every_action_to_the_value_fit():
    obs, actions, rewards = chain_demo()
    basis = FourierBasis(1, 3)
    stats = SufficientStats.from_rewards(basis(X(obs)), rewards, 1.0)
    w = stats.weights(EvidencePrior(1e4, 1.0, 1.0))
    opts = option_set(2, [0], [-1], [50])
    LeastSquares().apply(opts, demos(obs, merge_order=3, prior=EvidencePrior(1e4, 1.0, 1.0),
                                     nodes=[SimpleNamespace(id=0)], value_stats=lambda node: stats))
    q = opts.q_values(Observed(obs, torch.ones(19, dtype=torch.long)), torch.zeros(19, dtype=torch.long)).double()
    v = basis(X(obs)) @ w
    assert torch.allclose(q, v.unsqueeze(-1).expand(-1, 3), atol=1e-2 * float(v.abs().max()))


def test_refine_moves_the_initiation_set_toward_successes_and_failures():
    opts = option_set(1, [0], [-1], [50])
    g = torch.Generator().manual_seed(0)
    opts.fit_initiation([torch.linspace(0.3, 0.7, 40).unsqueeze(-1)], generator=g)
    run0, opt0 = torch.zeros(1, dtype=torch.long), torch.zeros(1, dtype=torch.long)
    far = torch.tensor([[0.95]])
    assert not opts.contains(far, run0)[0, 0]
    p0 = opts.groups[0].initiation.prob(far, run0, opt0)
    opts.refine(far.repeat(5, 1), torch.ones(5, dtype=torch.bool), run0.repeat(5), opt0.repeat(5))
    assert opts.groups[0].initiation.prob(far, run0, opt0) > p0
    mid = torch.tensor([[0.5]])
    p1 = opts.groups[0].initiation.prob(mid, run0, opt0)
    opts.refine(mid.repeat(5, 1), torch.zeros(5, dtype=torch.bool), run0.repeat(5), opt0.repeat(5))
    assert opts.groups[0].initiation.prob(mid, run0, opt0) < p1


def test_imitation_makes_the_demonstrated_actions_greedy_and_keeps_the_shared_part():
    # a demonstration that switches action at x = 0.5: action 2 left of it, action 0 right of it
    obs = torch.linspace(0.02, 0.98, 40, dtype=torch.float64).unsqueeze(-1)
    actions = torch.where(obs[:, 0] < 0.5, 2, 0)
    run, opt = torch.full((40,), 2), torch.zeros(40, dtype=torch.long)
    added = []
    for seed in (0, None):  # a value fit's shape (the same for every action), then zeros
        opts = option_set(3, [0], [-1], [50], dtype=torch.float64)
        opts.options = [Option(0, -1, 0, 0, 50, ((0, 0, 39),))]
        if seed is not None:
            g = torch.Generator().manual_seed(seed)
            opts.groups[0].q.weight[:, 0] = torch.randn(opts.groups[0].q.num_features, dtype=torch.float64, generator=g)
        before = opts.q_values(Observed(obs, run), opt).clone()
        Imitation(margin=50.0, ridge=1e-6, scope="own").apply(opts, demos(obs, actions))
        q = opts.q_values(Observed(obs, run), opt)
        assert torch.equal(q.argmax(1), actions)
        added.append(q - before)
    # the step adds margin * (the classifier's logits), whatever the option's values were
    torch.testing.assert_close(added[0], added[1])
    spread = added[1].max(1).values - added[1].min(1).values
    torch.testing.assert_close(spread.mean(), torch.tensor(50.0, dtype=torch.float64))  # logits scaled to a spread of margin


def test_imitation_scope_extends_the_fit_to_the_children():
    # a chain 2 -> 1 -> 0 (-> goal) along one demonstration: action 2, then 1, then 0
    obs = torch.linspace(0.02, 0.98, 39, dtype=torch.float64).unsqueeze(-1)
    actions = torch.cat([torch.full((13,), 2), torch.full((13,), 1), torch.full((13,), 0)])
    segs = [((0, 26, 38),), ((0, 13, 25),), ((0, 0, 12),)]
    run, zero = torch.zeros(39, dtype=torch.long), torch.zeros(39, dtype=torch.long)
    greedy = {}
    for scope in ("own", "children"):
        opts = option_set(1, [0, 0, 0], [-1, 0, 1], [50] * 3, order=9, dtype=torch.float64)
        opts.options = [Option(k, k - 1, 0, k, 50, segs[k]) for k in range(3)]
        Imitation(margin=50.0, ridge=1e-6, scope=scope).apply(opts, demos(obs, actions))
        greedy[scope] = opts.q_values(Observed(obs, run), zero).argmax(1)  # the root's greedy actions
    # the root imitates the demonstration on its own states, and on its child's with "children"
    assert torch.equal(greedy["own"][26:], actions[26:])
    assert not torch.equal(greedy["own"][13:], actions[13:])
    assert torch.equal(greedy["children"][13:], actions[13:])
    with pytest.raises(ValueError, match="scope"):
        Imitation(scope="subtree")


def test_init_steps_are_objects_and_a_bad_one_is_named():
    assert [type(s) for s in OptionConfig().init] == [LeastSquares, Imitation]  # the measured default
    cfg = OptionConfig(init=[{"_target_": "cst_torchrl.skills.option_init.Replay", "passes": 3}])
    assert cfg.init == [Replay(passes=3)]
    with pytest.raises(ValueError, match="init step 1: 'cloning' is not an init step"):
        OptionConfig(init=["cloning"])
    with pytest.raises(ValueError, match="init step 2: Error locating target"):
        OptionConfig(init=[Replay(), {"_target_": "cst_torchrl.skills.option_init.Cloning"}])
    with pytest.raises(ValueError, match="needs the demonstrations' actions"):
        Imitation().apply(None, demos(torch.zeros(3, 1)))


def test_logistic_imitation_puts_the_switch_between_the_demonstrated_actions():
    # action 2 left of x = 0.5, action 0 right of it; 60 states on the left, 6 on the right
    obs = torch.cat([torch.linspace(0.0, 0.48, 60), torch.linspace(0.52, 1.0, 6)]).double().unsqueeze(-1)
    actions = torch.where(obs[:, 0] < 0.5, 2, 0)
    grid = torch.cat([torch.linspace(0.0, 0.47, 30), torch.linspace(0.53, 1.0, 30)]).double().unsqueeze(-1)
    want = torch.where(grid[:, 0] < 0.5, 2, 0)
    run, opt = torch.zeros(60, dtype=torch.long), torch.zeros(60, dtype=torch.long)
    opts = option_set(1, [0], [-1], [50], order=3, dtype=torch.float64)
    opts.options = [Option(0, -1, 0, 0, 50, ((0, 0, 65),))]
    Imitation(margin=50.0, ridge=1e-4, scope="own").apply(opts, demos(obs, actions))
    assert torch.equal(opts.q_values(Observed(grid, run), opt).argmax(1), want)
    # the one-hot ridge regression it replaced (same basis and penalty) lets the switch drift into the sparse side
    grp = opts.groups[0]
    phi = abstract_features(grp.abstraction, grp.basis, obs)
    w = ridge(phi, torch.nn.functional.one_hot(actions, 3).double(), 1e-4 * float((phi * phi).sum(-1).mean()))
    assert not torch.equal((abstract_features(grp.abstraction, grp.basis, grid) @ w).argmax(1), want)


def test_margin_update_moves_only_the_executing_options_toward_their_own_demonstrations():
    opts = two_options(large_margin=1.0, alpha=0.05)
    x = torch.linspace(0.0, 1.0, 5).unsqueeze(-1).double()
    opts.set_demonstrations([x[:3], x[3:]], [torch.tensor([2, 2, 2]), torch.tensor([0, 0])])
    q = opts.groups[0].q
    q.weight.zero_()
    g = torch.Generator().manual_seed(0)
    for _ in range(300):
        opts.margin_update(torch.zeros(4, dtype=torch.long), torch.zeros(4, dtype=torch.long), g)
    assert q.weight[0, 1].abs().max() == 0  # option 1 did not execute
    qv = opts.q_values(Observed(x[:3], torch.zeros(3, dtype=torch.long)), torch.zeros(3, dtype=torch.long))
    assert (qv[:, 2] - qv[:, :2].max(1).values > 0.9).all()  # option 0's own pairs, action 2


def test_demonstrated_pairs_are_the_own_and_the_childrens_segments_and_need_actions():
    obs = torch.arange(10.0).unsqueeze(-1)
    opts = [Option(0, -1, 0, 0, 5, ((0, 6, 9),)), Option(1, 0, 0, 1, 5, ((0, 0, 5),))]
    states, actions = demonstrated_pairs(demos(obs, torch.arange(10) % 3), opts)
    assert states[0][:, 0].tolist() == [6, 7, 8, 9, 0, 1, 2, 3, 4, 5] and states[1][:, 0].tolist() == [0, 1, 2, 3, 4, 5]
    assert actions[1].tolist() == [0, 1, 2, 0, 1, 2]
    own, _ = demonstrated_pairs(demos(obs, torch.arange(10) % 3), opts, scope="own")
    assert own[0][:, 0].tolist() == [6, 7, 8, 9]
    with pytest.raises(ValueError, match="actions"):
        demonstrated_pairs(demos(obs), opts)


def test_a_time_out_bootstraps():
    """Option 1 (step cap 7) from x = 0.2 to 0.3, twice: after 7 steps (its time-out) and after 1.
    The TD target is ``r + max_a Q(s', a)`` at both, the time-out included; ``W[a]`` moves by
    ``alpha c delta phi`` per row."""
    opts = two_options(alpha=0.5, order=2, update_inside_only=False)
    q = opts.groups[0].q
    q.weight.copy_(torch.randn(q.weight.shape, generator=torch.Generator().manual_seed(3)))
    s, nxt = Observed(torch.tensor([[0.2], [0.2]]), torch.zeros(2, dtype=torch.long)), \
        Observed(torch.tensor([[0.3], [0.3]]), torch.zeros(2, dtype=torch.long))
    phi, next_phi = opts.features(s).double(), opts.features(nxt).double()
    w = q.weight[0, 1].double().clone()  # [A, m]
    reward, action = torch.tensor([-1.0, -1.0], dtype=torch.float64), torch.tensor([2, 2])
    boot = (next_phi @ w.T).max(-1).values
    target = reward + boot
    delta = target - phi @ w[2]
    no = torch.zeros(2, dtype=torch.bool)
    opts.step(Transition(s, nxt, action, reward, no, torch.ones(2, dtype=torch.long), torch.tensor([7, 1]),
                         torch.ones(2, dtype=torch.bool)))
    expect = w[2] + 0.5 * (delta.sum() * phi[0]) * q.step_scales.double()  # both deltas from the weights before
    torch.testing.assert_close(q.weight[0, 1, 2].double(), expect, rtol=1e-5, atol=1e-5)

