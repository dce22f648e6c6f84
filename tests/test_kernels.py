"""The compiled CPU kernels against the learners' torch path (``kernels.torch_reference``)."""

import torch

from cst_torchrl.basis import Abstraction
from cst_torchrl.learners import LinearQ, epsilon_greedy
from cst_torchrl.learners.kernels import torch_reference
from cst_torchrl.manager import OptionManager, OptionState
from cst_torchrl.skills.option import OptionSet

FULL = Abstraction("full", (0, 1), (0.0, -1.0), (1.0, 1.0))


def _both(fn):
    """``fn()`` through the kernels, then through the torch path (each on fresh inputs)."""
    out = fn()
    with torch_reference():
        ref = fn()
    return out, ref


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
        def run_rules(dense_limit=dense_limit):
            q = LinearQ(R, A, m, O, alpha=0.1, gamma=0.9, step_scales=torch.linspace(0.5, 1, m), dense_limit=dense_limit)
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

    def pick():
        gen = torch.Generator().manual_seed(7)
        return epsilon_greedy(q, 0.3, gen, mask), epsilon_greedy(q, 0.0, gen)

    for a, b in zip(*_both(pick)):
        assert torch.equal(a, b)


def _options(runs):
    opts = OptionSet(runs, [FULL], groups=[0, 0, 0], parents=[-1, 0, 0], step_caps=[4, 6, 3], num_actions=3,
                     order=2)
    g = torch.Generator().manual_seed(2)
    grp = opts.groups[0]
    grp.initiation.weight.copy_(torch.randn(grp.initiation.weight.shape, generator=g))
    grp.q.weight.copy_(torch.randn(grp.q.weight.shape, generator=g))
    return opts


def test_initiation_sets_and_termination_equal_the_torch_rules():
    opts = _options(2)
    g = torch.Generator().manual_seed(3)
    x = torch.rand(300, 2, generator=g) * torch.tensor([1.0, 2.0]) - torch.tensor([0.0, 1.0])
    run = torch.randint(0, 2, (300,), generator=g)
    option = torch.randint(-1, 3, (300,), generator=g)
    steps = torch.randint(0, 8, (300,), generator=g)
    goal = torch.rand(300, generator=g) < 0.5

    def rules():
        inside = opts.contains(x, run)
        return (inside, *opts.terminates(x, run, option, steps, goal))

    out, ref = _both(rules)
    assert 0.1 < out[0].float().mean() < 0.9  # the sets cut the sample
    for a, b in zip(out, ref):
        assert torch.equal(a, b)


def test_the_manager_step_equals_the_torch_path():
    """Decisions, options and primitive actions of a CST manager and a flat one, from the same state
    and generator seed, with options ending and starting."""
    g = torch.Generator().manual_seed(4)
    B = 200
    obs = torch.rand(B, 2, generator=g) * torch.tensor([1.0, 2.0]) - torch.tensor([0.0, 1.0])
    state = OptionState(torch.randint(-1, 3, (B,), generator=g), torch.randint(0, 5, (B,), generator=g),
                        torch.randint(0, 6, (B,), generator=g), torch.rand(B, 2, generator=g))
    ended = torch.rand(B, generator=g) < 0.4

    for opts in (_options(2), None):
        man = OptionManager(opts, FULL, 2, actions=3, order=2, epsilon=0.2, envs_per_run=B // 2)
        man.q.weight.copy_(torch.randn(man.q.weight.shape, generator=g))

        def step(man=man):
            man.generator.manual_seed(5)
            out = man.step(obs, state, termination=(ended, ended & (torch.arange(B) % 2 == 0)))
            return out.action, *out.state, out.decision

        for a, b in zip(*_both(step)):
            assert torch.equal(a, b)


def test_large_margin_update_equals_the_torch_rule():
    g = torch.Generator().manual_seed(1)
    R, O, A, m, B = 2, 3, 5, 16, 30
    phi = torch.rand(B, m, generator=g)
    run, opt = torch.randint(0, R, (B,), generator=g), torch.randint(0, O, (B,), generator=g)
    expert = torch.randint(0, A, (B,), generator=g)
    w0 = torch.randn(R, O, A, m, generator=g)

    def rule():
        q = LinearQ(R, A, m, O, alpha=0.05, step_scales=torch.linspace(0.5, 1, m))
        q.weight.copy_(w0)
        v = q.large_margin_update(phi, expert, 1.5, run, opt)
        return v, q.weight.clone()

    (v, w), (v_ref, w_ref) = _both(rule)
    assert (v_ref > 0).any()  # some pairs move
    torch.testing.assert_close(v, v_ref, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(w, w_ref, rtol=1e-5, atol=1e-5)


def test_the_options_learning_step_equals_the_torch_path():
    """One step of intra-option Q-learning and the large-margin step on full-batch rows (executing
    or not, inside their option's initiation set or not, reaching their target or not), with the
    initiation sets given or evaluated, draws included: the kernels and the torch path agree."""
    g = torch.Generator().manual_seed(6)
    B = 60
    obs, next_obs = (torch.rand(B, 2, generator=g) * torch.tensor([1.0, 2.0]) - torch.tensor([0.0, 1.0])
                     for _ in range(2))
    run, option = torch.randint(0, 2, (B,), generator=g), torch.randint(-1, 3, (B,), generator=g)
    action = torch.randint(0, 3, (B,), generator=g)
    reward = torch.randn(B, generator=g, dtype=torch.float64)
    target, rows = torch.rand(B, generator=g) < 0.3, torch.rand(B, generator=g) < 0.8
    rows &= option >= 0
    demos = [torch.rand(n, 2, generator=g) for n in (4, 1, 7)], [torch.randint(0, 3, (n,), generator=g) for n in (4, 1, 7)]
    for inside_only, given in ((True, True), (True, False), (False, False)):
        def learn(inside_only=inside_only, given=given):
            opts = _options(2)
            opts.update_inside_only, opts.large_margin = inside_only, 3.0
            opts.set_demonstrations(*demos)
            grp = opts.groups[0]
            gen = torch.Generator().manual_seed(7)
            opts.learn(obs, action, reward, next_obs, target, run, option, rows,
                       opts.contains(obs, run) if given else None, (grp.features(obs), grp.features(next_obs)), gen)
            return grp.q.weight.clone(), gen.get_state()

        (w, gen), (w_ref, gen_ref) = _both(learn)
        assert not torch.equal(w, _options(2).groups[0].q.weight)  # some options learnt
        torch.testing.assert_close(w, w_ref, rtol=1e-5, atol=1e-4)
        assert torch.equal(gen, gen_ref)  # the same draws

    def frozen():  # CST's default, alpha 0: no update and no draw, on either path
        opts = _options(2)
        opts.large_margin = 3.0
        opts.set_demonstrations(*demos)
        grp = opts.groups[0]
        grp.q.alpha = 0.0
        gen = torch.Generator().manual_seed(7)
        before = gen.get_state()
        opts.learn(obs, action, reward, next_obs, target, run, option, rows, None,
                   (grp.features(obs), grp.features(next_obs)), gen)
        return torch.equal(grp.q.weight, _options(2).groups[0].q.weight), torch.equal(gen.get_state(), before)

    assert _both(frozen) == ((True, True), (True, True))


def test_the_managers_update_of_completed_choices_equals_the_torch_path():
    g = torch.Generator().manual_seed(8)
    B = 50
    man = OptionManager(_options(2), FULL, 2, actions=3, order=2, envs_per_run=B // 2)
    w0 = torch.randn(man.q.weight.shape, generator=g)
    phi0, phi = (man.features(torch.rand(B, 2, generator=g)) for _ in range(2))
    choice, nxt = torch.randint(0, 6, (B,), generator=g), torch.randint(0, 6, (B,), generator=g)
    ret, k = torch.randn(B, generator=g, dtype=torch.float64) * 10, torch.randint(1, 9, (B,), generator=g)
    decision, active = torch.rand(B, generator=g) < 0.6, torch.rand(B, generator=g) < 0.9
    choice[:5] = -1  # no choice yet: nothing completes

    def complete():
        man.q.weight.copy_(w0)
        man.complete(phi0, choice, ret, k, phi, nxt, man.run_index(B), decision, active)
        return man.q.weight.clone()

    w, w_ref = _both(complete)
    assert not torch.equal(w, w0)
    torch.testing.assert_close(w, w_ref, rtol=1e-5, atol=1e-5)


def test_the_loops_row_bookkeeping_equals_the_torch_path():
    from cst_torchrl.agents.loop import _Rows

    g = torch.Generator().manual_seed(9)
    B = 80
    decision, goal, env_done, active, ended, success = (torch.rand(B, generator=g) < p
                                                        for p in (0.4, 0.1, 0.05, 0.9, 0.3, 0.2))
    option = torch.randint(-1, 3, (B,), generator=g)
    reward = torch.randn(B, generator=g, dtype=torch.float64)
    G0, k0 = torch.randn(B, generator=g, dtype=torch.float64), torch.randint(0, 20, (B,), generator=g)
    steps0 = torch.randint(0, 12, (B,), generator=g)

    def advance():
        rows = _Rows(B, "cpu")
        rows.G, rows.k, rows.ep_ret, rows.ep_steps = G0.clone(), k0.clone(), -G0, steps0.clone()
        rows.ended, rows.success = ended, success
        st = rows.advance(decision, reward, goal, env_done, option, active, 10)
        return (rows.G, rows.k, rows.ep_ret, rows.ep_steps, *st[:5]), st[5:]

    (out, flags), (ref, ref_flags) = _both(advance)
    assert flags == ref_flags and all(flags)
    for a, b in zip(out, ref):
        assert torch.equal(a, b)
    assert torch.equal(out[4], goal | (steps0 + 1 >= 10) | env_done)  # done: the goal, the env's end, the cap


def test_skill_chainings_own_targets_per_run_in_the_kernels():
    """A growing option set's targets differ per run (``run_parent``): the kernels' termination and
    the manager's available options follow them as the torch path does (an option ends, and may
    not start, where its own run's target holds)."""
    from cst_torchrl.skills.growing import GrowingOptionSet

    g = torch.Generator().manual_seed(10)
    B = 120
    opts = GrowingOptionSet(2, FULL, 3, 2, num_actions=3, order=2)
    opts.active[:] = True
    opts.run_parent.copy_(torch.tensor([[-1, 0, 1], [-1, 0, 0]]))
    grp = opts.groups[0]
    grp.initiation.weight.copy_(torch.randn(grp.initiation.weight.shape, generator=g))
    obs = torch.rand(B, 2, generator=g) * torch.tensor([1.0, 2.0]) - torch.tensor([0.0, 1.0])
    run, option = torch.randint(0, 2, (B,), generator=g), torch.randint(-1, 3, (B,), generator=g)
    steps, goal = torch.randint(0, 300, (B,), generator=g), torch.rand(B, generator=g) < 0.2
    man = OptionManager(opts, FULL, 2, actions=3, order=2, epsilon=0.0, envs_per_run=B // 2)
    man.q.weight.copy_(torch.randn(man.q.weight.shape, generator=g))
    state = OptionState(torch.full((B,), -1), torch.zeros(B, dtype=torch.long), torch.full((B,), -1), obs)

    def rules():
        man.generator.manual_seed(11)
        return (*opts.terminates(obs, run, option, steps, goal), man.step(obs, state).state.choice)

    out, ref = _both(rules)
    assert out[1][(option > 0)].any()  # some non-root options reach their run's target
    for a, b in zip(out, ref):
        assert torch.equal(a, b)


def test_skill_chainings_off_policy_learning_step_equals_the_torch_path():
    """Every (row, option) whose set holds at ``s`` learns, terminal where its own run's target holds
    at ``s'`` or the episode ends, with the termination reward for non-roots (``GrowingOptionSet.learn``)."""
    from cst_torchrl.skills.growing import GrowingOptionSet

    g = torch.Generator().manual_seed(12)
    B, R, O, A = 60, 2, 4, 3
    obs, nxt = torch.rand(B, 2, generator=g, dtype=torch.float64), torch.rand(B, 2, generator=g, dtype=torch.float64)
    run = torch.randint(0, R, (B,), generator=g)
    inside, next_inside = torch.rand(B, O, generator=g) < 0.5, torch.rand(B, O, generator=g) < 0.5
    goal, active = torch.rand(B, generator=g) < 0.2, torch.rand(B, generator=g) < 0.8
    action, reward = torch.randint(0, A, (B,), generator=g), -torch.rand(B, generator=g, dtype=torch.float64)
    w0 = torch.randn(R, O, A, 9, generator=g, dtype=torch.float64)

    def rules():
        opts = GrowingOptionSet(R, FULL, O, 2, num_actions=A, order=2, alpha=0.1, termination_reward=50.0)
        opts.active[:] = True
        opts.run_parent.copy_(torch.tensor([[-1, 0, 1, 0], [-1, -1, 0, 2]]))
        grp = opts.groups[0]
        grp.q.weight.copy_(w0.to(grp.q.weight.dtype))
        feats = (grp.features(obs), grp.features(nxt))
        opts.learn(obs, action, reward, nxt, goal, run, torch.full((B,), -1), goal, inside, feats, goal=goal,
                   next_inside=next_inside, active=active)
        return grp.q.weight.clone()

    out, ref = _both(rules)
    assert not torch.equal(out, w0.to(out.dtype))
    torch.testing.assert_close(out, ref)


def test_skill_chainings_trajectory_record_equals_the_torch_path():
    """Rows append their states, restart where ``s`` is not their previous ``s'`` (a reset) and wrap at the cap."""
    from cst_torchrl.skills.growing import GrowingOptionSet

    g = torch.Generator().manual_seed(13)
    x = torch.rand(12, 3, 2, generator=g, dtype=torch.float64)  # [steps, rows, D]

    def rules():
        opts = GrowingOptionSet(3, FULL, 2, 2, num_actions=3, order=2, step_cap=4)
        for t in range(11):
            nxt = x[t + 1].clone()
            nxt[1] += float(t % 5 == 0)  # row 1's next state is not its next s every fifth step: a reset
            opts.record(x[t], nxt)
        return opts.recent.clone(), opts.recent_count.clone(), opts.last.clone()

    out, ref = _both(rules)
    assert out[1].tolist() != [11, 11, 11]  # row 1 restarted
    for a, b in zip(out, ref):
        assert torch.equal(a, b)
