"""Merging chains into a skill tree, and its file format."""

from types import SimpleNamespace

import pytest
import torch

from cst_torchrl.basis import Abstraction, FourierBasis, Model
from cst_torchrl.regression import EvidencePrior, SufficientStats
from cst_torchrl.skills import Segment, SkillChain
from cst_torchrl.skills.tree import SkillTree

XY = Abstraction("xy", (0, 1), (0.0, 0.0), (1.0, 1.0))
MODELS = [Model.fourier(XY, 1)]
ORDER = 2
PRIOR = EvidencePrior(1e4, 1e-2, 1.0)
# three generating pieces along a path from (0.1, 0.1) to (0.9, 0.9): value = a . (x, y) + c
PIECES = [((3.0, -1.0), 0.0), ((-2.0, 2.5), 1.0), ((0.5, 0.5), -0.5)]


def trajectory(seed, pieces=PIECES, offset=0.0, n=40):
    g = torch.Generator().manual_seed(seed)
    T = n * len(pieces)
    s = torch.linspace(0.1, 0.9, T, dtype=torch.float64)
    obs = torch.stack([s, s.flip(0) * 0 + s], -1) + 0.02 * torch.randn(T, 2, generator=g, dtype=torch.float64) + offset
    y = torch.empty(T, dtype=torch.float64)
    for k, (a, c) in enumerate(pieces):
        sl = slice(k * n, (k + 1) * n)
        y[sl] = obs[sl] @ torch.tensor(a, dtype=torch.float64) + c
    return obs, y + 0.01 * torch.randn(T, generator=g, dtype=torch.float64)


def chain_of(obs, y, n=40):
    """The true segmentation (direct target)."""
    segs = []
    for k in range(obs.shape[0] // n):
        sl = slice(k * n, (k + 1) * n)
        stats = SufficientStats.from_targets(MODELS[0].features(obs[sl]), y[sl])
        segs.append(Segment(k * n, (k + 1) * n - 1, 0, "xy", float(stats.log_evidence(PRIOR)), stats))
    return SkillChain(segs, obs.shape[0], 0.0)


def build(trajs):
    # gamma 0: the rewards are the regression targets themselves
    return SkillTree.from_chains([chain_of(o, y) for o, y in trajs], [o for o, _ in trajs], MODELS,
                                 rewards=[y for _, y in trajs], merge_order=ORDER, prior=PRIOR, overlap=0.05, gamma=0.0)


def test_chains_from_the_same_generating_segments_merge_into_one_chain():
    tree = build([trajectory(0), trajectory(1), trajectory(2)])
    assert len(tree) == 3 and tree.is_chain()
    assert tree.assignment == [[2, 1, 0]] * 3
    assert [tree.depth(i) for i in range(3)] == [0, 1, 2]
    assert int(tree.nodes[0].stats.n) == 120


def test_chains_whose_segments_differ_branch_at_the_right_node():
    other = [((-4.0, 1.0), 2.0)] + PIECES[1:]  # the first skill differs, the last two are shared
    tree = build([trajectory(0), trajectory(1, pieces=other)])
    assert tree.assignment[1][1:] == tree.assignment[0][1:]  # the two last segments merged
    branch = tree.nodes[tree.assignment[1][0]]
    assert tree.assignment[1][0] != tree.assignment[0][0] and branch.parent == tree.assignment[0][1]
    assert not tree.is_chain() and len(tree.roots) == 1


def test_a_failed_merge_ends_the_merge_even_if_earlier_segments_match():
    other = [PIECES[0], ((-4.0, 1.0), 2.0), PIECES[2]]  # the middle differs: the first cannot merge
    tree = build([trajectory(0), trajectory(1, pieces=other)])
    a0, a1 = tree.assignment
    assert a1[2] == a0[2] and a1[1] != a0[1] and a1[0] != a0[0]


def test_non_overlapping_segments_never_merge():
    far = trajectory(1, offset=0.5)  # the same functions, in another part of the space
    tree = build([trajectory(0), far])
    assert len(tree.roots) == 2 and len(tree) == 6


def one_piece(seed, lo, hi, n=60):
    """One segment along the diagonal from ``lo`` to ``hi``, value ``2 cos(pi x) - cos(pi y)``: a
    function of the merge basis, so one model fits any part of the diagonal."""
    g = torch.Generator().manual_seed(seed)
    s = torch.linspace(lo, hi, n, dtype=torch.float64)
    obs = torch.stack([s, s], -1) + 0.005 * torch.randn(n, 2, generator=g, dtype=torch.float64)
    y = 2 * torch.cos(torch.pi * obs[:, 0]) - torch.cos(torch.pi * obs[:, 1])
    y = y + 0.01 * torch.randn(n, generator=g, dtype=torch.float64)
    return obs, y


def test_segments_that_only_touch_do_not_merge_but_overlapping_ones_do():
    first, touching, overlapping = one_piece(0, 0.02, 0.5), one_piece(1, 0.5, 0.98), one_piece(2, 0.1, 0.6)

    def tree(trajs, share):
        return SkillTree.from_chains([chain_of(o, y, n=60) for o, y in trajs], [o for o, _ in trajs], MODELS,
                                     rewards=[y for _, y in trajs], merge_order=ORDER, prior=PRIOR, gamma=0.0,
                                     overlap_share=share)

    assert len(tree([first, touching], 0.0)) == 1       # the touching test merges them: one model fits both
    assert len(tree([first, touching], 0.1)) == 2       # the default refuses: the regions only meet at a point
    assert len(tree([first, overlapping], 0.1)) == 1


def test_overlap_test_equals_a_direct_count_over_member_segments():
    g = torch.Generator().manual_seed(0)
    for trial in range(30):
        k = [3, 40][trial % 2]  # 40: the test runs over blocks of members
        members = [torch.rand(int(torch.randint(5, 30, (1,), generator=g)), 2, generator=g, dtype=torch.float64) * 0.3
                   + torch.rand(2, generator=g, dtype=torch.float64) * 0.5 for _ in range(k)]
        seg = torch.rand(20, 2, generator=g, dtype=torch.float64) * 0.3 + torch.rand(2, generator=g, dtype=torch.float64) * 0.5
        share = [0.0, 0.1, 0.3][trial % 3]
        tree = SkillTree(MODELS, ORDER, PRIOR, overlap=0.05, gamma=0.0, overlap_share=share)
        for o in members:
            tree.chains.append(SkillChain([Segment(0, len(o) - 1, 0, "xy", 0.0)], len(o), 0.0))
            tree.observations.append(o)
        node = SimpleNamespace(id=0, model=0, members=[(j, 0) for j in range(k)], region=None)
        tree.nodes.append(node)
        expect = False
        for o in members:  # brute force: each pair of states by its own distance
            near = [[float(((a - b) ** 2).sum()) ** 0.5 <= 0.05 for b in o] for a in seg]
            seg_share = sum(any(r) for r in near) / len(seg)
            mem_share = sum(any(near[i][j] for i in range(len(seg))) for j in range(len(o))) / len(o)
            expect |= (seg_share >= share and mem_share >= share) if share > 0 else any(map(any, near))
        assert tree.overlaps(node, seg, 0) == expect


def test_save_load_round_trips_exactly(tmp_path):
    tree = build([trajectory(0), trajectory(1, pieces=[((-4.0, 1.0), 2.0)] + PIECES[1:])])
    back = SkillTree.load(tree.save(tmp_path / "tree.pt"))
    assert back.assignment == tree.assignment and back.describe() == tree.describe()
    assert back.merge_order == tree.merge_order and back.prior == tree.prior and back.overlap == tree.overlap
    for a, b in zip(tree.nodes, back.nodes):
        assert (a.id, a.parent, a.model, a.model_name, a.members) == (b.id, b.parent, b.model, b.model_name, b.members)
        for k in ("A", "b", "S", "n"):
            assert torch.equal(getattr(a.stats, k), getattr(b.stats, k))
    for a, b in zip(tree.observations, back.observations):
        assert torch.equal(a, b)
    assert back.models[0].abstraction == XY and back.models[0].basis == MODELS[0].basis
    # and the loaded tree keeps merging like the original
    t3 = trajectory(3)
    assert back.add_chain(chain_of(*t3), t3[0], rewards=t3[1]) == tree.add_chain(chain_of(*t3), t3[0], rewards=t3[1])


def test_corrupt_foreign_and_future_files_are_refused_clearly(tmp_path):
    (tmp_path / "junk.pt").write_bytes(b"not a tree at all")
    with pytest.raises(ValueError, match="not a readable cst-torchrl skill tree"):
        SkillTree.load(tmp_path / "junk.pt")
    torch.save({"weights": torch.zeros(3)}, tmp_path / "foreign.pt")
    with pytest.raises(ValueError, match="not a cst-torchrl skill tree"):
        SkillTree.load(tmp_path / "foreign.pt")
    path = build([trajectory(0)]).save(tmp_path / "t.pt")
    payload = torch.load(path, weights_only=True)
    torch.save(payload | {"version": 99}, tmp_path / "future.pt")
    with pytest.raises(ValueError, match="version 99"):
        SkillTree.load(tmp_path / "future.pt")
    torch.save(payload | {"meta": "{}"}, tmp_path / "broken.pt")
    with pytest.raises(ValueError, match="fails its checksum"):
        SkillTree.load(tmp_path / "broken.pt")


def test_a_flipped_byte_or_a_truncated_file_is_refused(tmp_path):
    tree = build([trajectory(0)])
    path = tree.save(tmp_path / "t.pt")
    data = bytearray(path.read_bytes())
    at = bytes(data).find(tree.observations[0][3].numpy().tobytes())  # a stored observation's bytes
    assert at > 0
    data[at + 3] ^= 0x01
    (tmp_path / "flipped.pt").write_bytes(bytes(data))
    with pytest.raises(ValueError, match="fails its checksum"):
        SkillTree.load(tmp_path / "flipped.pt")
    (tmp_path / "short.pt").write_bytes(path.read_bytes()[:-100])
    with pytest.raises(ValueError, match="truncated or corrupt"):
        SkillTree.load(tmp_path / "short.pt")


def test_the_tree_computes_each_nodes_merge_and_value_statistics_from_the_trajectory():
    # brute force: the learner's order-2 Fourier features of every member state; the merge test's
    # rows phi(s_t) - gamma phi(s_t+1) (zero past the segment's end) with target r_t, and the value
    # fit's rows phi(s_t) with the discounted return to the end of the state's own segment
    trajs = [trajectory(0), trajectory(1)]
    rewards = [torch.randn(120, generator=torch.Generator().manual_seed(k), dtype=torch.float64) for k in range(2)]
    chains = [chain_of(o, y) for o, y in trajs]
    gamma = 0.9
    tree = SkillTree.from_chains(chains, [o for o, _ in trajs], MODELS, rewards=rewards, merge_order=ORDER,
                                 prior=PRIOR, overlap=0.05, gamma=gamma, overlap_share=0.0)
    hi = FourierBasis(2, ORDER)
    for node in tree.nodes:
        merge = [torch.zeros(9, 9, dtype=torch.float64), torch.zeros(9, dtype=torch.float64), 0.0, 0]
        value = [torch.zeros(9, 9, dtype=torch.float64), torch.zeros(9, dtype=torch.float64), 0.0, 0]
        for k, j in node.members:
            seg = tree.chains[k][j]
            for t in range(seg.start, seg.end + 1):
                phi = hi(XY(trajs[k][0][t:t + 1]))[0]
                nxt = hi(XY(trajs[k][0][t + 1:t + 2]))[0] if t < seg.end else torch.zeros(9, dtype=torch.float64)
                for acc, x, y in ((merge, phi - gamma * nxt, float(rewards[k][t])),
                                  (value, phi, sum(gamma ** (u - t) * float(rewards[k][u]) for u in range(t, seg.end + 1)))):
                    acc[0], acc[1], acc[2], acc[3] = acc[0] + torch.outer(x, x), acc[1] + x * y, acc[2] + y * y, acc[3] + 1
        for stats, (A, b, S, n) in ((node.stats, merge), (tree.value_stats(node.id), value)):
            torch.testing.assert_close(stats.A, A)
            torch.testing.assert_close(stats.b, b)
            assert stats.S.item() == pytest.approx(S) and int(stats.n) == n


def walk(seed, start=0.2, goal=0.8):
    """A 1-D walk from ``start`` to ``goal``: 0.01 a step toward it, a step back with probability
    0.2; reward -1 a step. Its value is linear in x; two walks' returns at one x differ by the
    step-backs each took later, a difference that adds up along the walk."""
    g = torch.Generator().manual_seed(seed)
    x, way = [start], 1.0 if goal > start else -1.0
    while (x[-1] - goal) * way < 0 and len(x) < 400:
        x.append(x[-1] + way * (-0.01 if torch.rand(1, generator=g).item() < 0.2 else 0.01))
    obs = torch.tensor(x, dtype=torch.float64)[:, None].repeat(1, 2)
    return obs, -torch.ones(len(x), dtype=torch.float64)


def test_walks_of_one_skill_merge_and_a_different_skill_over_the_same_states_does_not():
    prior = EvidencePrior(1e4, 1.0, 1.0)

    def gains(a, b):
        tree = SkillTree(MODELS, 3, prior, gamma=1.0)
        sa, sb = tree.merge_stats(0, *a), tree.merge_stats(0, *b)
        m, ta, tb, merged = sa.num_features, sa.terms(prior), sb.terms(prior), sa + sb
        return float(prior.log_evidence(*merged.terms(prior), merged.n, m)
                     - prior.log_evidence(ta[0] + tb[0], ta[1] + tb[1], merged.n, 2 * m))

    same = [gains(walk(s), walk(s + 100)) for s in range(10)]
    other = [gains(walk(s), walk(s + 100, start=0.8, goal=0.2)) for s in range(10)]  # the same states, the other way
    assert all(g > 0 for g in same) and all(g < 0 for g in other)


def test_a_segment_joins_a_node_of_another_abstraction_only_with_its_motor_and_when_the_evidence_says_so():
    # two views of the same state (columns swapped): a segment labelled with either fits the other's
    YX = Abstraction("yx", (1, 0), (0.0, 0.0), (1.0, 1.0))
    a, b, far = one_piece(0, 0.1, 0.9), one_piece(1, 0.1, 0.9), one_piece(2, 0.1, 0.9)
    far = (far[0], far[1] + 5.0 * far[0][:, 0])  # the same states, another value function

    def tree(models, trajs, labels):
        chains = [SkillChain([Segment(0, len(o) - 1, q, models[q].name, 0.0)], len(o), 0.0)
                  for (o, _), q in zip(trajs, labels)]
        return SkillTree.from_chains(chains, [o for o, _ in trajs], models, rewards=[y for _, y in trajs],
                                     merge_order=ORDER, prior=PRIOR, gamma=0.0)

    views = [Model.fourier(XY, 1), Model.fourier(YX, 1)]
    t = tree(views, [a, b], [0, 1])
    assert len(t) == 1 and t.nodes[0].model == 0 and t.nodes[0].members == [(0, 0), (1, 0)]
    assert len(tree(views, [a, far], [0, 1])) == 2  # the evidence refuses another function
    motors = [Model.fourier(Abstraction("xy", (0, 1), (0.0, 0.0), (1.0, 1.0), motor=0), 1),
              Model.fourier(Abstraction("yx", (1, 0), (0.0, 0.0), (1.0, 1.0), motor=1), 1)]
    assert len(tree(motors, [a, b], [0, 1])) == 2  # never across motor abstractions


def test_merge_basis_is_the_learners_up_to_the_feature_cap_and_the_value_fit_keeps_the_learners():
    models = [Model.fourier(Abstraction(f"d{d}", tuple(range(d)), (0.0,) * d, (1.0,) * d), 1) for d in (1, 4, 5)]
    tree = SkillTree(models, 3, PRIOR)
    assert [tree.merge_basis_order(q) for q in range(3)] == [3, 3, 2]  # 4, 256 and 243 features (1,024 > 256)
    assert SkillTree(models, 3, PRIOR, max_merge_features=1).merge_basis_order(2) == 1
    obs = torch.rand(30, 5, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    assert tree.merge_stats(2, obs, torch.ones(30)).num_features == 3 ** 5
    chain = SkillChain([Segment(0, 29, 2, "d5", 0.0)], 30, 0.0)
    tree.add_chain(chain, obs, rewards=-torch.ones(30))
    assert tree.value_stats(0).num_features == 4 ** 5 and tree.nodes[0].stats.num_features == 3 ** 5
