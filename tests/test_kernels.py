"""The learners' compiled CPU kernels (``backend="numba"``) against their torch path (``backend="torch"``)."""

import pytest
import torch

from cst_torchrl._kernels import set_backend, uses_kernels
from cst_torchrl.basis import Abstraction
from cst_torchrl.learners import LinearQ, Observed, TDConfig, epsilon_greedy
from cst_torchrl.manager import ChoiceReturns, OptionManager, OptionState, SarsaConfig
from cst_torchrl.skills.growing import GrowingOptionSet
from cst_torchrl.skills.option import OptionLearning, OptionSet, Transition

FULL = Abstraction("full", (0, 1), (0.0, -1.0), (1.0, 1.0))


def _both(fn):
    """``fn(backend)`` through the kernels, then through the torch path (each on fresh inputs)."""
    return fn("numba"), fn("torch")


def _obs(g, B):
    return torch.rand(B, 2, generator=g) * torch.tensor([1.0, 2.0]) - torch.tensor([0.0, 1.0])


def test_a_backend_is_checked_and_set_on_every_learner():
    opts = _options(2, "auto")
    man = OptionManager(opts, FULL, 2, SarsaConfig(order=2), actions=3)
    set_backend(man, "torch")
    assert {m.backend for m in man.modules() if hasattr(m, "backend")} == {"torch"}
    assert not uses_kernels("torch", torch.zeros(1)) and uses_kernels("auto", torch.zeros(1))
    with pytest.raises(ValueError, match="backend must be one of"):
        set_backend(man, "fast")


def test_linear_q_values_and_td_updates_equal_the_torch_rules():
    g = torch.Generator().manual_seed(0)
    R, O, A, m, B = 3, 4, 5, 16, 40  # R * O = 12 <= dense_limit; a second learner takes the gather path
    phi, nphi = torch.rand(B, m, generator=g), torch.rand(B, m, generator=g)
    run, opt = torch.randint(0, R, (B,), generator=g), torch.randint(0, O, (B,), generator=g)
    act, nact = torch.randint(0, A, (B,), generator=g), torch.randint(0, A, (B,), generator=g)
    rew, term = torch.randn(B, generator=g, dtype=torch.float64), torch.rand(B, generator=g) < 0.3
    dur = torch.randint(1, 4, (B,), generator=g)
    w0 = torch.randn(R, O, A, m, generator=g)

    for dense_limit in (48, 1):
        def run_rules(backend, dense_limit=dense_limit):
            q = LinearQ(R, A, m, O, TDConfig(alpha=0.1, gamma=0.9), step_scales=torch.linspace(0.5, 1, m),
                        dense_limit=dense_limit, backend=backend)
            q.weight.copy_(w0)
            vals = q.q_values(phi, run, opt)
            d1 = q.sarsa_update(phi, act, rew, nphi, nact, term, run, opt, duration=dur)
            d2 = q.q_learning_update(phi, act, rew, nphi, term, run, opt)
            return vals, d1, d2, q.weight.clone()

        for a, b in zip(*_both(run_rules)):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


def test_epsilon_greedy_picks_the_same_actions_from_the_same_draws():
    g = torch.Generator().manual_seed(1)
    q = torch.randint(0, 3, (500, 6), generator=g).float()  # many ties
    mask = torch.rand(500, 6, generator=g) < 0.6
    mask[:, 2] = True

    def pick(backend):
        gen = torch.Generator().manual_seed(7)
        return epsilon_greedy(q, 0.3, gen, mask, backend), epsilon_greedy(q, 0.0, gen, backend=backend)

    for a, b in zip(*_both(pick)):
        assert torch.equal(a, b)


def _options(runs, backend, **kw):
    opts = OptionSet(runs, [FULL], [0, 0, 0], [-1, 0, 0], [4, 6, 3], OptionLearning(order=2, **kw), num_actions=3,
                     backend=backend)
    g = torch.Generator().manual_seed(2)
    grp = opts.groups[0]
    grp.initiation.weight.copy_(torch.randn(grp.initiation.weight.shape, generator=g))
    grp.q.weight.copy_(torch.randn(grp.q.weight.shape, generator=g))
    return opts


def test_initiation_sets_and_termination_equal_the_torch_rules():
    g = torch.Generator().manual_seed(3)
    x = _obs(g, 300)
    run = torch.randint(0, 2, (300,), generator=g)
    option = torch.randint(-1, 3, (300,), generator=g)
    steps = torch.randint(0, 8, (300,), generator=g)
    goal = torch.rand(300, generator=g) < 0.5

    def rules(backend):
        opts = _options(2, backend)
        s = Observed(x, run)
        return (opts.contains(s), *opts.terminates(s, option, steps, goal))

    out, ref = _both(rules)
    assert 0.1 < out[0].float().mean() < 0.9  # the sets cut the sample
    for a, b in zip(out, ref):
        assert torch.equal(a, b)


def test_the_managers_decision_and_completed_choices_equal_the_torch_path():
    """Decisions, options and primitive actions of a CST manager and a flat one, from the same state
    and generator seed, with options ending and starting; and the SMDP update of the choices the
    decisions complete (rows with no choice yet, inactive rows and no decision complete nothing)."""
    g = torch.Generator().manual_seed(4)
    B = 200
    obs = _obs(g, B)
    state0 = (torch.randint(-1, 3, (B,), generator=g), torch.randint(0, 5, (B,), generator=g),
              torch.randint(-1, 6, (B,), generator=g), torch.rand(B, 2, generator=g))
    ended = torch.rand(B, generator=g) < 0.4
    ret, k = torch.randn(B, generator=g, dtype=torch.float64) * 10, torch.randint(1, 9, (B,), generator=g)
    active = torch.rand(B, generator=g) < 0.9
    w0 = torch.randn(2, 1, 6, 9, generator=g)

    for with_options in (True, False):
        def decide(backend, with_options=with_options):
            opts = _options(2, backend) if with_options else None
            man = OptionManager(opts, FULL, 2, SarsaConfig(order=2, epsilon=0.2), actions=3, envs_per_run=B // 2,
                                backend=backend)
            man.q.weight.copy_(w0[..., :man.num_actions + man.num_options, :])
            man.generator.manual_seed(5)
            state = OptionState(*(t.clone() for t in state0))
            state.choice.clamp_(max=man.num_actions + man.num_options - 1)
            s = Observed(obs, man.run_index(B))
            start = man.features(Observed(state.start, s.run)).clone()
            action, decision = man.decide(s, state, ended, returns=ChoiceReturns(start, ret, k, active, True))
            return action, decision, *state, start, man.q.weight.clone()

        out, ref = _both(decide)
        assert out[1].any() and not out[1].all() and not torch.equal(out[-1], w0[..., :out[-1].shape[2], :])
        for a, b in zip(out[:6], ref[:6]):
            assert torch.equal(a, b)
        for a, b in zip(out[6:], ref[6:]):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


def test_large_margin_update_equals_the_torch_rule():
    g = torch.Generator().manual_seed(1)
    R, O, A, m, B = 2, 3, 5, 16, 30
    phi = torch.rand(B, m, generator=g)
    run, opt = torch.randint(0, R, (B,), generator=g), torch.randint(0, O, (B,), generator=g)
    expert = torch.randint(0, A, (B,), generator=g)
    w0 = torch.randn(R, O, A, m, generator=g)

    def rule(backend):
        q = LinearQ(R, A, m, O, TDConfig(alpha=0.05), step_scales=torch.linspace(0.5, 1, m), backend=backend)
        q.weight.copy_(w0)
        v = q.large_margin_update(phi, expert, 1.5, run, opt)
        return v, q.weight.clone()

    (v, w), (v_ref, w_ref) = _both(rule)
    assert (v_ref > 0).any()  # some pairs move
    torch.testing.assert_close(v, v_ref, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(w, w_ref, rtol=1e-5, atol=1e-5)


def _transition(g, B, run, option, action, reward, steps, goal, active, reached=None):
    return Transition(Observed(_obs(g, B), run), Observed(_obs(g, B), run), action, reward, goal, option, steps, active,
                      reached)


def _fresh(t):
    """``t`` with states that keep nothing yet."""
    return Transition(Observed(t.s.obs, t.s.run), Observed(t.next.obs, t.next.run), *t[2:])


def test_the_options_step_equals_the_torch_path():
    """The options' termination at ``s'`` and one step of intra-option Q-learning and the
    large-margin step on full-batch rows (executing or not, active or not, inside their option's
    initiation set or not, reaching their target, the goal or their step cap or not), draws
    included: the kernels and the torch path agree; frozen options (alpha 0) neither learn nor draw.
    With a goal of its own (``reached``, e.g. a landing where crashes terminate too), a root
    option succeeds exactly where it is reached."""
    g = torch.Generator().manual_seed(6)
    B = 60
    run, option = torch.randint(0, 2, (B,), generator=g), torch.randint(-1, 3, (B,), generator=g)
    action = torch.randint(0, 3, (B,), generator=g)
    reward = torch.randn(B, generator=g, dtype=torch.float64)
    goal, active = torch.rand(B, generator=g) < 0.2, torch.rand(B, generator=g) < 0.8
    reached = torch.rand(B, generator=g) < 0.3
    demos = [torch.rand(n, 2, generator=g) for n in (4, 1, 7)], [torch.randint(0, 3, (n,), generator=g) for n in (4, 1, 7)]
    steps = torch.randint(0, 8, (B,), generator=g)
    for inside_only, alpha, own_goal in ((True, 0.0005, False), (False, 0.0005, False), (True, 0.0, False),
                                         (True, 0.0005, True)):
        t = _transition(torch.Generator().manual_seed(8), B, run, option, action, reward, steps, goal, active,
                        reached if own_goal else None)
        def learn(backend, inside_only=inside_only, alpha=alpha):
            opts = _options(2, backend, update_inside_only=inside_only, large_margin=3.0, alpha=alpha)
            opts.set_demonstrations(*demos)
            gen = torch.Generator().manual_seed(7)
            ended, success = opts.step(_fresh(t), gen)
            return opts.groups[0].q.weight.clone(), gen.get_state(), ended, success

        (w, gen, *ends), (w_ref, gen_ref, *ends_ref) = _both(learn)
        assert all(torch.equal(a, b) for a, b in zip(ends, ends_ref)) and ends[1].any() and (ends[0] & ~ends[1]).any()
        root = (option >= 0) & (_options(2, "torch").parent[option.clamp(min=0)] < 0)
        assert root.any() and torch.equal(ends[1][root], t.success[root])  # a root succeeds where its goal is reached
        fresh = _options(2, "torch").groups[0].q.weight
        assert torch.equal(w, fresh) == (alpha == 0)  # some options learnt, or none (frozen)
        torch.testing.assert_close(w, w_ref, rtol=1e-5, atol=1e-4)
        assert torch.equal(gen, gen_ref)  # the same draws
        assert torch.equal(gen, torch.Generator().manual_seed(7).get_state()) == (alpha == 0)


def test_the_loops_row_bookkeeping_equals_the_torch_path():
    from cst_torchrl.agents.episodes import EpisodeLog
    from cst_torchrl.agents.rows import Rows as _Rows

    g = torch.Generator().manual_seed(9)
    B = 80
    decision, goal, env_done, active, ended, success = (torch.rand(B, generator=g) < p
                                                        for p in (0.4, 0.1, 0.05, 0.9, 0.3, 0.2))
    option, choice = torch.randint(-1, 3, (B,), generator=g), torch.randint(-1, 6, (B,), generator=g)
    reward = torch.randn(B, generator=g, dtype=torch.float64)
    G0, k0 = torch.randn(B, generator=g, dtype=torch.float64), torch.randint(0, 20, (B,), generator=g)
    steps0 = torch.randint(0, 12, (B,), generator=g)

    def advance(backend):
        rows, log = _Rows(B, "cpu", backend), EpisodeLog(4, 3, 3, B, B // 4)
        rows.G, rows.k, rows.ep_ret, rows.ep_steps = G0.clone(), k0.clone(), -G0, steps0.clone()
        rows.ended, rows.success = ended, success
        state = OptionState(option.clone(), torch.zeros(B, dtype=torch.long), choice.clone(), torch.zeros(B, 2))
        st = rows.advance(decision, reward, goal, env_done, state, active, 10, log, 3)
        counts = (log.row_choices.clone(), log.row_primitives.clone(), log.row_starts.clone())
        return (rows.G, rows.k, rows.ep_ret, rows.ep_steps, *(t.clone() for t in st[:3]), *counts), st[3:]

    (out, flags), (ref, ref_flags) = _both(advance)
    assert flags == ref_flags and all(flags)
    for a, b in zip(out, ref):
        assert torch.equal(a, b)
    assert torch.equal(out[4], goal | (steps0 + 1 >= 10) | env_done)  # done: the goal, the env's end, the cap
    assert int(out[-3].sum()) == int((decision & active).sum())  # every new choice of an active row counted


def _growing(backend, R=2, O=3, **kw):
    cfg = OptionLearning(order=2, **{k: kw.pop(k) for k in ("alpha", "termination_reward") if k in kw})
    return GrowingOptionSet(R, FULL, 2, cfg, num_actions=3, capacity=O, step_cap=kw.pop("step_cap", 250),
                            gestation=10, max_children=2, backend=backend, **kw)


def test_skill_chainings_own_targets_per_run_in_the_kernels():
    """A growing option set's targets differ per run (``run_parent``): the kernels' termination and
    the manager's available options follow them as the torch path does (an option ends, and may
    not start, where its own run's target holds)."""
    g = torch.Generator().manual_seed(10)
    B = 120
    obs = _obs(g, B)
    option = torch.randint(-1, 3, (B,), generator=g)
    steps, goal = torch.randint(0, 300, (B,), generator=g), torch.rand(B, generator=g) < 0.2
    w_init, w_q = torch.randn(2, 3, 6, generator=g), torch.randn(2, 1, 6, 9, generator=g)

    def rules(backend):
        opts = _growing(backend)
        opts.active[:] = True
        opts.run_parent.copy_(torch.tensor([[-1, 0, 1], [-1, 0, 0]]))
        opts.groups[0].initiation.weight.copy_(w_init)
        man = OptionManager(opts, FULL, 2, SarsaConfig(order=2, epsilon=0.0), actions=3, envs_per_run=B // 2,
                            backend=backend)
        man.q.weight.copy_(w_q)
        s = Observed(obs, man.run_index(B))
        state = OptionState(torch.full((B,), -1), torch.zeros(B, dtype=torch.long), torch.full((B,), -1), obs.clone())
        man.generator.manual_seed(11)
        ended, success = opts.terminates(s, option, steps, goal)
        man.decide(s, state, torch.zeros(B, dtype=torch.bool))
        return ended, success, state.choice

    out, ref = _both(rules)
    assert out[1][(option > 0)].any()  # some non-root options reach their run's target
    for a, b in zip(out, ref):
        assert torch.equal(a, b)


def test_skill_chainings_off_policy_learning_step_equals_the_torch_path():
    """Every (row, option) whose set holds at ``s`` learns, terminal where its own run's target holds
    at ``s'`` or the episode ends, with the termination reward for non-roots (``GrowingOptionSet.step``)."""
    g = torch.Generator().manual_seed(12)
    B, R, O = 60, 2, 4
    run = torch.randint(0, R, (B,), generator=g)
    goal, active = torch.rand(B, generator=g) < 0.2, torch.rand(B, generator=g) < 0.8
    action, reward = torch.randint(0, 3, (B,), generator=g), -torch.rand(B, generator=g, dtype=torch.float64)
    none = torch.full((B,), -1)
    t = _transition(g, B, run, none, action, reward, torch.zeros(B, dtype=torch.long), goal, active)
    w_init, w0 = torch.randn(R, O, 6, generator=g), torch.randn(R, O, 3, 9, generator=g)

    def rules(backend):
        opts = _growing(backend, R, O, alpha=0.1, termination_reward=50.0)
        opts.active[:] = True
        opts.run_parent.copy_(torch.tensor([[-1, 0, 1, 0], [-1, -1, 0, 2]]))
        grp = opts.groups[0]
        grp.q.weight.copy_(w0)
        grp.initiation.weight.copy_(w_init)
        ended, _ = opts.step(_fresh(t))
        assert not ended.any()  # no option executing
        return grp.q.weight.clone()

    out, ref = _both(rules)
    assert not torch.equal(out, w0)
    torch.testing.assert_close(out, ref)


def test_skill_chainings_growth_equals_the_torch_path():
    """Rows record their states (restarting where ``s`` is not their previous ``s'``, a reset, and
    wrapping at the cap) and create options on entering the goal or a mature option's set from
    outside every set: the same record, options and targets on both paths."""
    g = torch.Generator().manual_seed(13)
    x = torch.rand(40, 6, 2, generator=g, dtype=torch.float64)  # [steps, rows, D]
    goal = torch.rand(40, 6, generator=g) < 0.15

    def rules(backend):
        opts = _growing(backend, R=3, O=3, step_cap=4, rows=6, generator=torch.Generator().manual_seed(1))
        made = []
        for t in range(39):
            nxt = x[t + 1].clone()
            nxt[1] += float(t % 5 == 0)  # row 1's next state is not its next s every fifth step: a reset
            run = torch.arange(6) // 2
            made.append(opts.grow(Observed(x[t], run), Observed(nxt, run), goal[t + 1]))
            opts.gestating &= torch.rand(3, 3, generator=g) < 0.7  # some options mature: targets of new ones
        return opts.recent.clone(), opts.recent_count.clone(), opts.last.clone(), opts.active.clone(), \
            opts.run_parent.clone(), torch.tensor(made)

    g_state = g.get_state()
    out = rules("numba")
    g.set_state(g_state)
    ref = rules("torch")
    assert out[1].tolist() != [39] * 6 and out[3].any()  # row 1 restarted; options were made
    for a, b in zip(out, ref):
        assert torch.equal(a, b)
