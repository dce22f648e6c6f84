"""Initiation classifiers: separable data, gradient, refinement, store bound, first-fit background."""

import pytest
import torch

from cst_torchrl.basis import Abstraction
from cst_torchrl.learners import InitiationClassifier, InitiationConfig, logistic_grad


def _disc_data(n, seed, centre=(0.5, 0.5), r2=0.1, margin=0.03):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 2, generator=g, dtype=torch.float64)
    d = (x - torch.tensor(centre, dtype=torch.float64)).pow(2).sum(-1)
    keep = (d - r2).abs() > margin
    x = x[keep]
    return x, (x - torch.tensor(centre, dtype=torch.float64)).pow(2).sum(-1) < r2


def test_separable_2d_data_learned_exactly_and_batched_equals_separate():
    sets = [_disc_data(300, 0), _disc_data(300, 1, centre=(0.3, 0.6), r2=0.05)]
    big = InitiationClassifier(2, 2, dim=2, dtype=torch.float64)
    # run 0 option 1 and run 1 option 0 get the two data sets, in one call
    xs = torch.cat([sets[0][0], sets[1][0]])
    ys = torch.cat([sets[0][1], sets[1][1]])
    run = torch.cat([torch.zeros(len(sets[0][0])), torch.ones(len(sets[1][0]))]).long()
    opt = 1 - run
    touched = big.fit(xs, run, opt, ys, background="none")
    assert touched.tolist() == [[False, True], [True, False]]
    for (x, y), (r, o) in zip(sets, [(0, 1), (1, 0)]):
        pred = big.contains(x, torch.full((len(x),), r), torch.full((len(x),), o))
        assert (pred == y).double().mean().item() == 1.0
        single = InitiationClassifier(1, 1, dim=2, dtype=torch.float64)
        single.fit(x, 0, 0, y, background="none")
        torch.testing.assert_close(big.weight[r, o], single.weight[0, 0])
    assert big.fitted.tolist() == [[False, True], [True, False]]
    assert big.weight[0, 0].abs().sum() == 0  # untouched pairs stay unfitted


def test_gradient_matches_finite_differences():
    g = torch.Generator().manual_seed(2)
    P, C, F = 3, 7, 6
    w = torch.randn(P, F, generator=g, dtype=torch.float64)
    feats = torch.randn(P, C, F, generator=g, dtype=torch.float64)
    y = torch.rand(P, C, generator=g) < 0.5
    valid = torch.rand(P, C, generator=g) < 0.8
    def loss(w):  # the plain summed cross-entropy, with the ridge
        p = torch.sigmoid(torch.einsum("pcf,pf->pc", feats, w))
        return (-(y * p.log() + (~y) * (1 - p).log()) * valid).sum(-1) + 0.15 * (w * w).sum(-1)

    grad = logistic_grad(w, feats, y, valid, l2=0.3)
    eps = 1e-6
    fd = torch.zeros_like(w)
    for j in range(F):
        e = torch.zeros_like(w)
        e[:, j] = eps
        fd[:, j] = (loss(w + e) - loss(w - e)) / (2 * eps)
    torch.testing.assert_close(grad, fd, atol=1e-7, rtol=1e-6)


def test_one_point_one_sweep_uses_the_paper_learning_rate():
    clf = InitiationClassifier(1, 1, dim=2, dtype=torch.float64, config=InitiationConfig(lr=0.1))
    x = torch.tensor([[0.75, 0.25]], dtype=torch.float64)
    clf.fit(x, 0, 0, torch.tensor([True]), background="none", sweeps=1)
    f = clf.features(x)[0]
    # L = ||f||^2 / 4 = (1 + .25 + .25 + .0625*3) / 4 < 10, so the step is lr: w = 0.1 * (1 - 1/2) f
    torch.testing.assert_close(clf.weight[0, 0], 0.1 * 0.5 * f)


def test_refinement_moves_the_boundary():
    x, y = _disc_data(300, 3)
    clf = InitiationClassifier(1, 1, dim=2, dtype=torch.float64)
    clf.fit(x, 0, 0, y, background="none")
    probe_in = torch.tensor([[0.5, 0.5]], dtype=torch.float64)
    probe_out = torch.tensor([[0.9, 0.9]], dtype=torch.float64)
    zero = torch.zeros(1, dtype=torch.long)
    p_in0, p_out0 = clf.prob(probe_in, zero, zero).item(), clf.prob(probe_out, zero, zero).item()
    assert p_in0 > 0.5 > p_out0
    # failures at the centre pull it out, successes at the corner push that in
    clf.add(probe_in.expand(40, 2), torch.zeros(40, dtype=torch.bool), 0, 0)
    clf.add(probe_out.expand(40, 2), torch.ones(40, dtype=torch.bool), 0, 0)
    assert clf.prob(probe_in, zero, zero).item() < p_in0 - 0.2
    assert clf.prob(probe_out, zero, zero).item() > p_out0 + 0.2


def test_store_is_a_bounded_ring_buffer():
    clf = InitiationClassifier(2, 1, dim=1, dtype=torch.float64, config=InitiationConfig(capacity=5, sweeps_per_point=0))
    pts = torch.linspace(0, 1, 8, dtype=torch.float64).unsqueeze(-1)
    clf.add(pts[:3], torch.ones(3, dtype=torch.bool), 1, 0)
    clf.add(pts[3:], torch.tensor([True, False, True, False, True]), 1, 0)
    xs, ys = clf.data(1, 0)
    torch.testing.assert_close(xs, pts[3:])
    assert ys.tolist() == [True, False, True, False, True]
    assert clf.size.tolist() == [[0], [5]]
    # more than capacity in one call: the last 5 survive, in order
    clf.add(pts, torch.ones(8, dtype=torch.bool), 0, 0)
    torch.testing.assert_close(clf.data(0, 0)[0], pts[3:])


def test_first_fit_on_positives_with_uniform_background():
    ab = Abstraction("xy", columns=(1, 0), low=(0.0, -2.0), high=(4.0, 2.0))
    g = torch.Generator().manual_seed(4)
    # a blob of segment states around (x=1, y=0.5) in observation units (obs columns: y, x)
    seg_xy = torch.tensor([1.0, 0.5]) + 0.15 * torch.randn(200, 2, generator=g)
    obs = torch.stack([seg_xy[:, 1], seg_xy[:, 0]], -1)
    clf = InitiationClassifier(1, 2, ab)
    clf.fit(obs, 0, 1, generator=torch.Generator().manual_seed(5))
    assert int(clf.size[0, 1]) == 400  # 200 positives + 200 pseudo-negatives
    run, opt = torch.zeros(200, dtype=torch.long), torch.ones(200, dtype=torch.long)
    assert clf.contains(obs, run, opt).float().mean().item() > 0.95
    far = torch.tensor([[-1.5, 3.5], [1.5, 0.2], [-1.8, 0.2]])
    assert not clf.contains(far, run[:3], opt[:3]).any()
    # reproducible from the generator
    clf2 = InitiationClassifier(1, 2, ab)
    clf2.fit(obs, 0, 1, generator=torch.Generator().manual_seed(5))
    assert torch.equal(clf.weight, clf2.weight)
    # the unfitted option holds everywhere (p = 1/2), as skill chaining's fresh options do
    assert bool(clf.contains(far, run[:3], torch.zeros(3, dtype=torch.long)).all())
    # layouts: [R, E, D] -> [R, E, O] equals the flat one
    allp = clf.prob(obs.unsqueeze(0))
    torch.testing.assert_close(allp[0, :, 1], clf.prob(obs, run, opt))
    torch.testing.assert_close(clf.prob(obs, run), allp[0])


def test_fit_resets_previous_data():
    clf = InitiationClassifier(1, 1, dim=2, dtype=torch.float64, config=InitiationConfig(max_sweeps=5))
    x, y = _disc_data(100, 6)
    clf.fit(x, 0, 0, y, background="none")
    clf.fit(x[:10], 0, 0, y[:10], background="none")
    assert int(clf.size[0, 0]) == 10
    ref = InitiationClassifier(1, 1, dim=2, dtype=torch.float64, config=InitiationConfig(max_sweeps=5))
    ref.fit(x[:10], 0, 0, y[:10], background="none")
    torch.testing.assert_close(clf.weight, ref.weight)
    with pytest.raises(ValueError):
        clf.fit(x, 0, 0, y, background="gaussian")


def test_per_pair_sweep_counts_follow_new_points():
    """One call adding 1 point to one pair and 3 to another = two separate calls (100 vs 300 sweeps)."""
    x = torch.tensor([[0.2, 0.3], [0.8, 0.1], [0.4, 0.9], [0.6, 0.6]], dtype=torch.float64)
    lab = torch.tensor([True, False, True, False])
    both = InitiationClassifier(1, 2, dim=2, dtype=torch.float64)
    both.add(x, lab, 0, torch.tensor([0, 1, 1, 1]))
    a = InitiationClassifier(1, 1, dim=2, dtype=torch.float64)
    a.add(x[:1], lab[:1], 0, 0)
    b = InitiationClassifier(1, 1, dim=2, dtype=torch.float64)
    b.add(x[1:], lab[1:], 0, 0)
    torch.testing.assert_close(both.weight[0, 0], a.weight[0, 0])
    torch.testing.assert_close(both.weight[0, 1], b.weight[0, 0])
    c = InitiationClassifier(1, 1, dim=2, dtype=torch.float64)
    c.add(x[1:], lab[1:], 0, 0, sweeps=100)
    assert not torch.allclose(c.weight, b.weight)  # 300 sweeps differ from 100


def test_compiled_sweeps_equal_the_torch_reference():
    x, y = _disc_data(200, 3)
    g = torch.Generator().manual_seed(4)
    s = torch.rand(40, 2, generator=g, dtype=torch.float64)
    clfs = []
    for backend in ("numba", "torch"):
        clf = InitiationClassifier(2, 3, dim=2, dtype=torch.float64, backend=backend, config=InitiationConfig(max_sweeps=300))
        clf.fit(x, torch.arange(len(x)) % 2, torch.arange(len(x)) % 3, y, background="none")
        clf.add(s, s[:, 0] > 0.5, torch.arange(40) % 2, 1)  # 20 points a pair: 300 sweeps (the cap)
        clfs.append(clf)
    assert clfs[0].fitted.all()
    torch.testing.assert_close(clfs[0].weight, clfs[1].weight, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("ratio", [1.0, 0.25])
def test_first_fit_holds_where_the_density_exceeds_ratio_times_uniform(ratio):
    # logistic regression of samples against `ratio` uniform pseudo-negatives per sample fits the
    # log density ratio: a quadratic logit is exact for a Gaussian, so the set is the interval where
    # N(x; mu, s) >= ratio (the box [0, 1] has uniform density 1): |x - mu| <= s sqrt(2 ln(1 / (ratio s sqrt(2 pi))))
    mu, s, n = 0.5, 0.1, 8000
    x = mu + s * torch.randn(n, 1, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    clf = InitiationClassifier(1, 1, Abstraction("x", columns=(0,), low=(0.0,), high=(1.0,)),
                               InitiationConfig(negative_ratio=ratio, capacity=2 * n), l2=0.0)
    clf.fit(x, 0, 0, generator=torch.Generator().manual_seed(1), sweeps=20000)
    half = s * (2 * torch.log(torch.tensor(1 / (ratio * s * (2 * torch.pi) ** 0.5)))).sqrt().item()
    grid = torch.linspace(0, 1, 2001, dtype=torch.float64).unsqueeze(1)
    inside = grid[clf.contains(grid, torch.zeros(2001, dtype=torch.long), torch.zeros(2001, dtype=torch.long))]
    assert inside.min().item() == pytest.approx(mu - half, abs=0.01)
    assert inside.max().item() == pytest.approx(mu + half, abs=0.01)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_compiled_sets_decide_sigmoid_at_one_half_as_torch_does(dtype):
    """At logits within a few units in the last place of 0, where ``torch.sigmoid`` rounds to 0.5,
    the kernel's sets (:meth:`InitiationClassifier.inside_at`) equal ``sigmoid(logits) >= 0.5``
    computed by torch, and an unused slot holds nowhere."""
    from cst_torchrl.learners import Observed
    from cst_torchrl.learners.initiation import half_logit

    ab = Abstraction("x", (0,), (0.0,), (1.0,))
    ints = {torch.float32: torch.int32, torch.float64: torch.int64}[dtype]
    h = int(torch.tensor(half_logit(dtype)).view(ints))
    z = torch.cat([torch.arange(h - 40, h + 40, dtype=ints).view(dtype), torch.tensor([0.0, -0.0, 1e-30, -1e-30],
                                                                                      dtype=dtype)])
    O = z.numel()
    clf = InitiationClassifier(1, O, ab, dtype=dtype, backend="numba")
    clf.weight.zero_()
    clf.weight[0, :, 0] = z  # the constant monomial: every state's logit is exactly z
    s = Observed(torch.rand(5, 1, dtype=torch.float64), torch.zeros(5, dtype=torch.long))
    want = torch.sigmoid(z.expand(5, O)) >= 0.5
    assert want.any() and not want.all()  # the tie zone is inside the sample
    assert torch.equal(clf.inside_at(s), want)
    slots = torch.rand(1, O) < 0.5
    assert torch.equal(clf.inside_at(Observed(s.obs, s.run), slots), want & slots)
    clf.backend = "torch"
    assert torch.equal(clf.inside_at(Observed(s.obs, s.run), slots), want & slots)
