"""LinearQ against hand computations, sequential loops, separate learners and a known Q*."""

import math

import pytest
import torch

from cst_torchrl.basis import FourierBasis
from cst_torchrl.learners import LinearQ, TDConfig, discounted_sum, epsilon_greedy


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def test_sarsa_update_equals_hand_computation():
    q = LinearQ(1, 2, 3, step_scales=torch.tensor([1.0, 0.5, 0.25]), dtype=torch.float64, config=TDConfig(alpha=0.5, gamma=0.9))
    q.weight[0, 0] = torch.tensor([[1.0, 2.0, 3.0], [-1.0, 0.0, 1.0]], dtype=torch.float64)
    phi = torch.tensor([[1.0, 0.5, -1.0]], dtype=torch.float64)
    nphi = torch.tensor([[0.0, 1.0, 2.0]], dtype=torch.float64)
    # Q(s, a=0) = 1 + 1 - 3 = -1 ; Q(s', a'=1) = 0 + 0 + 2 = 2
    # target = 0.5 + 0.9 * 2 = 2.3 ; delta = 3.3
    delta = q.sarsa_update(phi, torch.tensor([0]), torch.tensor([0.5], dtype=torch.float64), nphi,
                           torch.tensor([1]), None, torch.tensor([0]))
    assert delta.item() == pytest.approx(3.3)
    expect0 = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64) + 0.5 * 3.3 * torch.tensor([1.0, 0.25, -0.25],
                                                                                             dtype=torch.float64)
    torch.testing.assert_close(q.weight[0, 0, 0], expect0)
    torch.testing.assert_close(q.weight[0, 0, 1], torch.tensor([-1.0, 0.0, 1.0], dtype=torch.float64))


def test_q_learning_update_uses_max_and_terminal_drops_bootstrap():
    q = LinearQ(1, 3, 2, dtype=torch.float64, config=TDConfig(alpha=1.0, gamma=1.0))
    q.weight[0, 0] = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 4.0]], dtype=torch.float64)
    phi = torch.tensor([[1.0, 0.0], [1.0, 0.0]], dtype=torch.float64)
    nphi = torch.tensor([[1.0, 1.0], [1.0, 1.0]], dtype=torch.float64)
    # max_a' Q(s') = max(0, 1, 4) = 4 ; row 1 terminal -> target = reward
    d = q.q_learning_update(phi, torch.tensor([0, 1]), torch.tensor([1.0, -2.0], dtype=torch.float64), nphi,
                            torch.tensor([False, True]), torch.tensor([0, 0]))
    torch.testing.assert_close(d, torch.tensor([5.0, -3.0], dtype=torch.float64))


def test_smdp_update_discounts_by_gamma_to_the_k():
    gamma, k = 0.9, 3
    q = LinearQ(1, 2, 2, dtype=torch.float64, config=TDConfig(alpha=0.1, gamma=gamma))
    q.weight[0, 0] = torch.tensor([[0.5, -0.5], [2.0, 1.0]], dtype=torch.float64)
    rewards = torch.tensor([[1.0, -1.0, 2.0]], dtype=torch.float64)
    G = discounted_sum(rewards, gamma)
    assert G.item() == pytest.approx(1.0 - 0.9 + 2.0 * 0.81)
    phi = torch.tensor([[1.0, 1.0]], dtype=torch.float64)
    nphi = torch.tensor([[1.0, 2.0]], dtype=torch.float64)
    q_sa = 0.0  # 0.5 - 0.5
    boot = 2.0 + 2.0  # action 1 at s'
    d = q.sarsa_update(phi, torch.tensor([0]), G, nphi, torch.tensor([1]), None, torch.tensor([0]),
                       duration=torch.tensor([k]))
    assert d.item() == pytest.approx(G.item() + gamma**k * boot - q_sa)
    # lengths: only the first 2 rewards count
    assert discounted_sum(rewards, gamma, torch.tensor([2])).item() == pytest.approx(1.0 - 0.9)


def test_repeated_indices_accumulate_like_a_sequential_loop():
    """One (run, option), different actions, bootstraps reading an action nobody updates."""
    torch.manual_seed(0)
    R, O, A, m, B = 2, 3, 4, 5, 6
    base = LinearQ(R, A, m, O, step_scales=torch.rand(m) + 0.5, dtype=torch.float64, config=TDConfig(alpha=0.3, gamma=0.95))
    base.weight.normal_()
    seq = LinearQ(R, A, m, O, step_scales=base.step_scales, dtype=torch.float64, config=TDConfig(alpha=0.3, gamma=0.95))
    seq.weight.copy_(base.weight)
    phi = torch.randn(B, m, dtype=torch.float64)
    nphi = torch.randn(B, m, dtype=torch.float64)
    run = torch.tensor([1, 1, 1, 0, 0, 1])
    opt = torch.tensor([2, 2, 2, 2, 0, 0])
    act = torch.tensor([0, 1, 2, 0, 1, 0])  # rows (run, opt, act) all distinct
    nact = torch.full((B,), 3)  # action 3: never written
    rew = torch.randn(B, dtype=torch.float64)
    base.sarsa_update(phi, act, rew, nphi, nact, None, run, opt)
    for i in range(B):
        seq.sarsa_update(phi[i:i + 1], act[i:i + 1], rew[i:i + 1], nphi[i:i + 1], nact[i:i + 1], None,
                         run[i:i + 1], opt[i:i + 1])
    torch.testing.assert_close(base.weight, seq.weight)


def test_same_row_in_one_batch_sums_the_increments():
    """Documented semantics: deltas from the pre-batch weights, increments summed (minibatch)."""
    q = LinearQ(1, 2, 2, dtype=torch.float64, config=TDConfig(alpha=0.5))
    phi = torch.tensor([[1.0, 0.0], [1.0, 0.0]], dtype=torch.float64)
    tgt = torch.tensor([1.0, 3.0], dtype=torch.float64)
    d = q.td_update(phi, torch.tensor([0, 0]), tgt, torch.tensor([0, 0]))
    torch.testing.assert_close(d, tgt)  # both from w = 0
    assert q.weight[0, 0, 0, 0].item() == pytest.approx(0.5 * 1.0 + 0.5 * 3.0)
    # a sequential loop would give 0.5 + 0.5 * (3 - 0.5) = 1.75: the batch differs by design
    assert q.weight[0, 0, 0, 0].item() != pytest.approx(1.75)


def test_batched_runs_equal_separate_learners():
    torch.manual_seed(1)
    R, O, A, m, B = 3, 2, 3, 4, 40
    big = LinearQ(R, A, m, O, dtype=torch.float64, config=TDConfig(alpha=0.1, gamma=0.9))
    small = [LinearQ(1, A, m, O, dtype=torch.float64, config=TDConfig(alpha=0.1, gamma=0.9)) for _ in range(R)]
    init = torch.randn(R, O, A, m, dtype=torch.float64)
    big.weight.copy_(init)
    for r in range(R):
        small[r].weight.copy_(init[r:r + 1])
    for step in range(5):
        phi, nphi = torch.randn(B, m, dtype=torch.float64), torch.randn(B, m, dtype=torch.float64)
        run, opt = torch.randint(R, (B,)), torch.randint(O, (B,))
        act, rew = torch.randint(A, (B,)), torch.randn(B, dtype=torch.float64)
        term = torch.rand(B) < 0.2
        dur = torch.randint(1, 4, (B,))
        big.q_learning_update(phi, act, rew, nphi, term, run, opt, duration=dur)
        for r in range(R):
            s = run == r
            small[r].q_learning_update(phi[s], act[s], rew[s], nphi[s], term[s], torch.zeros(int(s.sum()), dtype=torch.long),
                                       opt[s], duration=dur[s])
    for r in range(R):
        torch.testing.assert_close(big.weight[r], small[r].weight[0])


def test_dense_and_gathered_evaluation_equal_the_per_row_product():
    torch.manual_seed(2)
    R, O, A, m, B = 4, 3, 5, 7, 24
    q = LinearQ(R, A, m, O, dtype=torch.float64)
    q.weight.normal_()
    phi = torch.randn(B, m, dtype=torch.float64)
    run, opt = torch.randint(R, (B,)), torch.randint(O, (B,))
    ref = torch.einsum("bam,bm->ba", q.weight[run, opt], phi)
    for limit in (0, 10**6):
        q.dense_limit = limit
        torch.testing.assert_close(q.q_values(phi, run, opt), ref)
    # one option, row r = run r: the weights as they lie, equal bit for bit to the gathered product
    q1 = LinearQ(B, A, m, 1, dtype=torch.float32, dense_limit=0)
    q1.weight.normal_()
    x = torch.randn(B, m)
    fast = q1.q_values(x, torch.arange(B))
    gathered = q1.q_values(x.flip(0), torch.arange(B).flip(0)).flip(0)  # same pairs, another order: the gather path
    assert torch.equal(fast, gathered)


def _chain_step(s, a, n=5):
    """Chain 0..n-1, goal n-1 (terminal); a=1 right, a=0 left (clamped); reward -1 per step."""
    s2 = torch.where(a == 1, s + 1, (s - 1).clamp_min(0))
    return s2, torch.full(s.shape, -1.0), s2 == n - 1


def test_q_learning_converges_to_q_star_on_a_chain():
    n, R = 5, 3
    q = LinearQ(R, 2, n, dtype=torch.float64, config=TDConfig(alpha=0.5, gamma=1.0))
    eye = torch.eye(n, dtype=torch.float64)
    g = _gen(3)
    for it in range(300):
        # random (state, action) pairs in every run (exploring starts), plus one greedy rollout step
        s = torch.randint(0, n - 1, (R, 8), generator=g)
        a = torch.randint(0, 2, (R, 8), generator=g)
        s2, r, term = _chain_step(s, a, n)
        run = torch.arange(R).repeat_interleave(8)
        q.q_learning_update(eye[s].reshape(-1, n), a.reshape(-1), r.double().reshape(-1), eye[s2].reshape(-1, n),
                            term.reshape(-1), run)
    v = -(n - 1 - torch.arange(n - 1, dtype=torch.float64))  # V*(s) = -(steps to goal)
    q_right = v
    q_left = -1.0 + torch.cat([v[:1], v[:-1]])  # left of 0 stays at 0
    qs = q.q_values(eye[:n - 1].repeat(R, 1), torch.arange(R).repeat_interleave(n - 1)).view(R, n - 1, 2)
    torch.testing.assert_close(qs[..., 1], q_right.expand(R, -1), atol=1e-6, rtol=0)
    torch.testing.assert_close(qs[..., 0], q_left.expand(R, -1), atol=1e-6, rtol=0)
    # and the greedy policy (epsilon 0) walks right
    assert bool((epsilon_greedy(qs.reshape(-1, 2), 0.0, g) == 1).all())


def test_epsilon_greedy_frequencies():
    N, A, eps = 200_000, 4, 0.2
    q = torch.tensor([[0.0, 1.0, 0.5, -1.0]]).expand(N, A)
    a = epsilon_greedy(q, eps, _gen(4))
    freq = torch.bincount(a, minlength=A).double() / N
    expect = torch.tensor([eps / A, 1 - eps + eps / A, eps / A, eps / A], dtype=torch.float64)
    sd = (expect * (1 - expect) / N).sqrt()
    assert bool(((freq - expect).abs() < 5 * sd).all()), freq
    # ties broken at random, evenly
    tied = epsilon_greedy(torch.tensor([[2.0, 0.0, 2.0]]).expand(N, 3), 0.0, _gen(5))
    f = torch.bincount(tied, minlength=3).double() / N
    assert f[1] == 0 and abs(f[0].item() - 0.5) < 5 * math.sqrt(0.25 / N)
    # a mask keeps exploration and greed on the allowed actions only
    mask = torch.tensor([[True, False, True, True]]).expand(N, A)
    m = epsilon_greedy(q, 0.5, _gen(6), mask)
    fm = torch.bincount(m, minlength=A).double() / N
    assert fm[1] == 0
    expect_m = torch.tensor([0.5 / 3, 0.0, 0.5 / 3 + 0.5, 0.5 / 3], dtype=torch.float64)  # greedy = action 2
    assert bool(((fm - expect_m).abs() < 0.01).all()), fm
    # reproducible from the generator
    assert torch.equal(epsilon_greedy(q[:100], eps, _gen(7)), epsilon_greedy(q[:100], eps, _gen(7)))


def test_fourier_step_scales():
    b = FourierBasis(2, 1)
    q = LinearQ.from_basis(b, num_runs=2, num_actions=3, num_options=2, config=TDConfig(alpha=1.0))
    torch.testing.assert_close(q.step_scales, b.step_scales().float())
    assert q.weight.dtype == torch.float32 and q.weight.shape == (2, 2, 3, b.num_features)


def test_large_margin_update_equals_hand_computation():
    q = LinearQ(1, 3, 2, step_scales=torch.tensor([1.0, 0.5]), dtype=torch.float64, config=TDConfig(alpha=0.5))
    q.weight[0, 0] = torch.tensor([[1.0, 0.0], [2.0, 1.0], [0.0, 3.0]], dtype=torch.float64)
    phi = torch.tensor([[1.0, 1.0], [1.0, 0.0]], dtype=torch.float64)
    # row 0: Q = (1, 3, 3), a_E = 1, lifted by l = 2 -> (3, 3, 5): a* = 2, v = 5 - 3 = 2
    # row 1: Q = (1, 2, 0), a_E = 1 -> (3, 2, 2): a* = 0, v = 3 - 2 = 1
    v = q.large_margin_update(phi, torch.tensor([1, 1]), 2.0, torch.tensor([0, 0]))
    torch.testing.assert_close(v, torch.tensor([2.0, 1.0], dtype=torch.float64))
    w = torch.tensor([[1.0, 0.0], [2.0, 1.0], [0.0, 3.0]], dtype=torch.float64)
    inc0 = 0.5 * 2.0 * torch.tensor([1.0, 0.5], dtype=torch.float64)
    inc1 = 0.5 * 1.0 * torch.tensor([1.0, 0.0], dtype=torch.float64)
    w[1] += inc0 + inc1
    w[2] -= inc0
    w[0] -= inc1
    torch.testing.assert_close(q.weight[0, 0], w)
    # a pair whose expert action already leads by the margin is left alone
    q.weight[0, 0] = torch.tensor([[0.0, 0.0], [5.0, 0.0], [0.0, 0.0]], dtype=torch.float64)
    before = q.weight.clone()
    v = q.large_margin_update(phi[1:], torch.tensor([1]), 2.0, torch.tensor([0]))
    assert v.item() == 0.0 and torch.equal(q.weight, before)


def test_large_margin_steps_make_the_expert_actions_lead_by_the_margin():
    # tabular features (one-hot states): the hinge is separable, so its steps reach v = 0 everywhere
    g = _gen(3)
    q = LinearQ(2, 4, 6, num_options=2, dtype=torch.float64, config=TDConfig(alpha=0.3))
    q.weight.normal_(generator=g)
    phi = torch.eye(6, dtype=torch.float64)
    expert = torch.randint(0, 4, (6,), generator=g)
    for _ in range(200):
        q.large_margin_update(phi, expert, 1.5, torch.tensor([1] * 6), torch.tensor([0] * 6))
    lead = q.q_values(phi, torch.tensor([1] * 6), torch.tensor([0] * 6))
    best_other = lead.scatter(1, expert.unsqueeze(1), float("-inf")).max(1).values
    assert (lead.gather(1, expert.unsqueeze(1)).squeeze(1) - best_other >= 1.5 - 1e-6).all()
