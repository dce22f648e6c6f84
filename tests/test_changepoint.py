"""The online MAP detector against the exact DP oracle, SOR's guarantees, and paper-style data."""

import math
import warnings

import pytest
import torch
from hypothesis import given, settings, strategies as st

from cst_torchrl.basis import Abstraction, Model, PolynomialBasis
from cst_torchrl.changepoint import (
    AlignmentBias, ChangepointDetector, exact_map_segmentation, sor_threshold, stratified_optimal_resample,
)
from cst_torchrl.regression import EvidencePrior
from reference_detector import reference_segment


pytestmark = pytest.mark.usefixtures("float64")  # these checks are about float64 arithmetic

TIME = Abstraction("t", (0,), (0.0,), (1.0,))
LINEAR = Model(TIME, PolynomialBasis(1, 1), label="linear")
QUADRATIC = Model(TIME, PolynomialBasis(1, 2), label="quadratic")
COL = [Abstraction(f"x{i}", (i,), (0.0,), (1.0,)) for i in range(2)]
PER_COLUMN = [Model(a, PolynomialBasis(1, 1)) for a in COL]


def figure2(seed, n=(40, 40, 40), noise=0.1):
    """The paper's Figure 2: linear, quadratic, linear in x, plus Gaussian noise."""
    g = torch.Generator().manual_seed(seed)
    T = sum(n)
    x = torch.linspace(0, 1, T)
    i = torch.arange(T)
    y = torch.where(i < n[0], 0.5 + 3 * x, torch.where(i < n[0] + n[1], 3.5 - 40 * (x - 0.5) ** 2, 4.0 - 3 * x))
    return x[:, None], y + noise * torch.randn(T, generator=g)


def per_column(seed, n=(30, 30, 30), noise=0.05):
    """Each segment linear in a different column of a 2-D observation (the other column is noise)."""
    g = torch.Generator().manual_seed(seed)
    T = sum(n)
    x = torch.rand(T, 2, generator=g)
    col = torch.repeat_interleave(torch.tensor([0, 1, 0]), torch.tensor(n))
    slope = torch.repeat_interleave(torch.tensor([2.0, -3.0, 1.5]), torch.tensor(n))
    y = slope * x[torch.arange(T), col] + noise * torch.randn(T, generator=g)
    return x, y, col


def starts_models(chain):
    return [(s.start, s.model) for s in chain]


def test_figure2_three_segments_with_the_right_models():
    for seed in range(3):
        x, y = figure2(seed)
        det = ChangepointDetector([LINEAR, QUADRATIC], expected_length=40, num_kept=30, max_particles=50, prior=EvidencePrior())
        chain = det.segment(x, target=y, generator=torch.Generator().manual_seed(seed))
        assert chain.model_names == ["linear", "quadratic", "linear"]
        assert all(abs(c - e) <= 2 for c, e in zip(chain.changepoints, [39, 79]))


def test_per_column_data_gets_the_right_abstraction_per_segment():
    for seed in range(3):
        x, y, col = per_column(seed)
        det = ChangepointDetector(PER_COLUMN, expected_length=30, num_kept=30, max_particles=50, prior=EvidencePrior())
        chain = det.segment(x, target=y, generator=torch.Generator().manual_seed(seed))
        assert chain.model_names == ["x0", "x1", "x0"]
        assert (chain.model_ids() == col).double().mean() > 0.95


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), lengths=st.lists(st.integers(6, 20), min_size=1, max_size=3),
       gamma=st.sampled_from([0.0, 1.0, 0.9]), backend=st.sampled_from(["torch", "numba"]))
def test_online_without_resampling_is_the_exact_map(seed, lengths, gamma, backend):
    """Property: N above the particle count makes the online detector the exact MAP (the DP), on
    either backend (the DP on the other one)."""
    g = torch.Generator().manual_seed(seed)
    T = sum(lengths)
    x = torch.rand(T, 2, generator=g)
    col = torch.repeat_interleave(torch.randint(0, 2, (len(lengths),), generator=g), torch.tensor(lengths))
    w = torch.repeat_interleave(torch.randn(len(lengths), generator=g) * 3, torch.tensor(lengths))
    y = w * x[torch.arange(T), col] + 0.1 * torch.randn(T, generator=g)
    prior = EvidencePrior(1e2, 0.1, 1.0)
    other = {"torch": "numba", "numba": "torch"}[backend]
    path, log_prob = exact_map_segmentation(PER_COLUMN, x, y, gamma=gamma, expected_length=10, prior=prior, backend=other)
    det = ChangepointDetector(PER_COLUMN, expected_length=10, num_kept=2 * T + 1, max_particles=2 * T + 3,
                              gamma=gamma, prior=prior, backend=backend)
    chain = det.segment(x, y, generator=g) if gamma else det.segment(x, target=y, generator=g)
    assert starts_models(chain) == path
    assert chain.log_prob == pytest.approx(log_prob, abs=1e-6)


def _brute_force_map(models, x, y, gamma, k, prior, motor=None, log_bias=None):
    """The best segmentation over every partition of ``0..T-1`` and every model per segment."""
    import itertools

    from cst_torchrl.regression import SufficientStats

    T, p, logpi = x.shape[0], 1.0 / k, math.log(1.0 / len(models))
    best = (-math.inf, None)
    for cuts in itertools.product([False, True], repeat=T - 1):
        starts = [0] + [i + 1 for i, c in enumerate(cuts) if c]
        bounds = list(zip(starts, starts[1:] + [T]))
        if motor is not None and any(len(set(motor[a:b].tolist())) > 1 for a, b in bounds):
            continue
        for qs in itertools.product(range(len(models)), repeat=len(bounds)):
            if motor is not None and any(models[q].abstraction.motor not in (None, int(motor[a])) for q, (a, _) in zip(qs, bounds)):
                continue
            total = 0.0
            for n_seg, (q, (a, b)) in enumerate(zip(qs, bounds)):
                phi = models[q].features(x[a:b])
                stats = SufficientStats.from_rewards(phi, y[a:b], gamma)
                last = n_seg == len(bounds) - 1
                total += float(stats.log_evidence(prior)) + logpi + (b - a - 1) * math.log1p(-p) + (0 if last else math.log(p))
                if a > 0 and log_bias is not None:
                    total += float(log_bias[a - 1])
            if total > best[0]:
                best = (total, list(zip(starts, qs)))
    return best


@pytest.mark.parametrize("gamma", [0.0, 1.0, 0.9])
@pytest.mark.parametrize("constrained", [False, True])
def test_exact_map_equals_brute_force(gamma, constrained):
    """The DP (prefix-sum statistics, motor constraint, alignment bias) against every segmentation."""
    g = torch.Generator().manual_seed(int(gamma * 10) + constrained)
    T = 8
    x, y = torch.rand(T, 2, generator=g), torch.randn(T, generator=g) * 2
    motor = torch.tensor([0, 0, 0, 1, 1, 0, 0, 0]) if constrained else None
    models = [Model(Abstraction(f"x{i}", (i,), (0.0,), (1.0,), motor=i if constrained else None), PolynomialBasis(1, 1))
              for i in range(2)] + ([Model(Abstraction("both", (0, 1), (0.0, 0.0), (1.0, 1.0)), PolynomialBasis(2, 1))]
                                    if constrained else [])
    log_bias = torch.randn(T, generator=g) if constrained else None
    prior = EvidencePrior(1e2, 0.5, 1.0)
    path, log_prob = exact_map_segmentation(models, x, y, gamma=gamma, expected_length=4, prior=prior,
                                            motor=motor, log_bias=log_bias)
    brute, brute_path = _brute_force_map(models, x, y, gamma, 4, prior, motor, log_bias)
    assert log_prob == pytest.approx(brute, abs=1e-9) and path == brute_path


@pytest.mark.parametrize("weight_var, u, tol", [(1e4, 100.0, 1e-7), (1e12, 1.0, 0.05)])
def test_exact_map_scores_are_the_direct_ones_on_a_ubot_demonstration(weight_var, u, tol):
    """The DP's prefix-sum statistics against each MAP segment scored from its own data. At the
    preset's prior they agree to rounding; at s2 = 1e12 hundreds of segments (the robot at rest)
    lose positive-definiteness to the prefix sums' rounding and are summed directly instead, and
    the score keeps to the problem's conditioning (a few hundredths of a nat)."""
    from cst_torchrl.presets import load_preset
    from cst_torchrl.regression import SufficientStats
    from envs.ubot import generate_demonstrations

    models, d = list(load_preset("ubot").models), generate_demonstrations(1, seed=3)[0]
    x, y, motor = d["observation"].double(), d["next", "reward"].reshape(-1).double(), d["motor"]
    prior = EvidencePrior(weight_var, u, 1.0)
    path, log_prob = exact_map_segmentation(models, x, y, gamma=1.0, expected_length=50, prior=prior, motor=motor)
    ends, p = [j for j, _ in path[1:]] + [x.shape[0]], 1 / 50
    direct = sum(float(SufficientStats.from_rewards(models[q].features(x[a:b]), y[a:b], 1.0).log_evidence(prior))
                 + math.log(1 / len(models)) + (b - a - 1) * math.log1p(-p) for (a, q), b in zip(path, ends))
    assert abs(log_prob - direct - (len(path) - 1) * math.log(p)) < tol


@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_online_with_motor_and_alignment_without_resampling_is_the_exact_map(backend):
    x, y, col = per_column(4, n=(12, 10, 14))
    models = [Model(Abstraction(f"x{i}", (i,), (0.0,), (1.0,), motor=i), PolynomialBasis(1, 1)) for i in range(2)]
    models.append(Model(Abstraction("both", (0, 1), (0.0, 0.0), (1.0, 1.0)), PolynomialBasis(2, 1)))
    bias = AlignmentBias(torch.tensor([[0.3, 0.6], [0.8, 0.2]]), 0.05, Abstraction("xy", (0, 1), (0.0, 0.0), (1.0, 1.0)))
    T = x.shape[0]
    det = ChangepointDetector(models, expected_length=12, num_kept=3 * T + 1, max_particles=3 * T + 3, gamma=0.9,
                              prior=EvidencePrior(1e2, 0.1, 1.0), backend=backend)
    chain = det.segment(x, y, motor=col, alignment=bias, generator=torch.Generator().manual_seed(0))
    path, log_prob = exact_map_segmentation(models, x, y, gamma=0.9, expected_length=12, prior=det.prior, motor=col,
                                            log_bias=bias.log_pdf(x), backend=backend)
    assert starts_models(chain) == path and chain.log_prob == pytest.approx(log_prob, abs=1e-6)


def test_exact_below_gives_short_rows_the_dp_and_leaves_long_rows_alone():
    (x1, y1), (x2, y2) = figure2(0, n=(15, 15, 15), noise=0.3), figure2(1, n=(60, 60, 60), noise=0.3)
    X = torch.stack([torch.nn.functional.pad(x1, (0, 0, 0, 135), value=0.5), x2])
    Y = torch.stack([torch.nn.functional.pad(y1, (0, 135)), y2])
    kw = dict(expected_length=30, num_kept=2, max_particles=4, prior=EvidencePrior())
    mixed = ChangepointDetector([LINEAR, QUADRATIC], exact_below=100, **kw).segment(
        X, target=Y, lengths=torch.tensor([45, 180]), generator=torch.Generator().manual_seed(2))
    online = ChangepointDetector([LINEAR, QUADRATIC], **kw).segment(
        X, target=Y, lengths=torch.tensor([45, 180]), generator=torch.Generator().manual_seed(2))
    path, log_prob = exact_map_segmentation([LINEAR, QUADRATIC], x1, y1, gamma=0.0, expected_length=30)
    assert starts_models(mixed[0]) == path and mixed[0].log_prob == pytest.approx(log_prob, abs=1e-9)
    assert starts_models(mixed[1]) == starts_models(online[1]) and mixed[1].log_prob == online[1].log_prob
    assert [s.log_evidence for s in mixed[0]] == pytest.approx([s.log_evidence for s in
                                                                 ChangepointDetector([LINEAR, QUADRATIC], exact_below=100, **kw)
                                                                 .segment(x1, target=y1, generator=torch.Generator())])


def test_segment_scores_add_up_to_the_chain_log_prob():
    x, y = figure2(0)
    det = ChangepointDetector([LINEAR, QUADRATIC], expected_length=40, prior=EvidencePrior())
    chain = det.segment(x, target=y, generator=torch.Generator().manual_seed(0))
    p = 1 / 40
    total = sum(s.log_evidence + math.log(0.5) + (s.length - 1) * math.log1p(-p) for s in chain)
    total += (len(chain) - 1) * math.log(p)
    assert chain.log_prob == pytest.approx(total, abs=1e-6)


def test_batched_equals_one_at_a_time_with_different_lengths():
    """With resampling: the first trajectory of a batch gets the seed a single call gets, and a
    trajectory's chain depends neither on its neighbours nor on how the batch is chunked."""
    xs, ys = zip(*(figure2(s, n=(20 + 5 * s, 30, 25)) for s in range(3)))
    T = max(x.shape[0] for x in xs)
    X = torch.stack([torch.nn.functional.pad(x, (0, 0, 0, T - x.shape[0]), value=0.5) for x in xs])
    Y = torch.stack([torch.nn.functional.pad(y, (0, T - y.shape[0])) for y in ys])
    lengths = torch.tensor([x.shape[0] for x in xs])
    kw = dict(expected_length=30, num_kept=4, max_particles=8, prior=EvidencePrior())
    batched = ChangepointDetector([LINEAR, QUADRATIC], **kw).segment(
        X, target=Y, lengths=lengths, generator=torch.Generator().manual_seed(1))
    chunked = ChangepointDetector([LINEAR, QUADRATIC], batch_chunk=1, **kw).segment(
        X, target=Y, lengths=lengths, generator=torch.Generator().manual_seed(1))
    single = ChangepointDetector([LINEAR, QUADRATIC], **kw).segment(
        xs[0], target=ys[0], generator=torch.Generator().manual_seed(1))
    assert starts_models(batched[0]) == starts_models(single) and batched[0].log_prob == pytest.approx(single.log_prob)
    for b in range(3):
        assert starts_models(batched[b]) == starts_models(chunked[b])
        assert batched[b].log_prob == pytest.approx(chunked[b].log_prob)
        assert batched[b].length == lengths[b]


def test_same_seed_same_result_and_resampling_happens():
    x, y = figure2(3, n=(60, 60, 60), noise=0.3)
    det = ChangepointDetector([LINEAR, QUADRATIC], expected_length=50, num_kept=4, max_particles=6, prior=EvidencePrior())
    a = det.segment(x, target=y, generator=torch.Generator().manual_seed(5))
    b = det.segment(x, target=y, generator=torch.Generator().manual_seed(5))
    assert starts_models(a) == starts_models(b) and a.log_prob == b.log_prob
    exact_path, exact_lp = exact_map_segmentation([LINEAR, QUADRATIC], x, y, gamma=0.0, expected_length=50)
    assert a.log_prob <= exact_lp + 1e-9  # a particle filter never beats the exact MAP


def test_sor_keeps_exactly_m_and_every_heavy_particle():
    g = torch.Generator().manual_seed(0)
    log_w = torch.log(torch.rand(8, 50, generator=g) ** 6)
    log_w[0, 40:] = -math.inf  # fewer live particles in one row
    w = torch.softmax(log_w, -1)
    log_alpha, L = sor_threshold(log_w, 30)
    alpha = torch.exp(log_alpha - torch.logsumexp(log_w, -1))  # on the normalised weights
    torch.testing.assert_close(torch.minimum(torch.ones(()), w / alpha[:, None]).sum(-1), torch.full((8,), 30.0))
    torch.testing.assert_close(L, (w >= alpha[:, None]).sum(-1))
    for _ in range(200):
        keep = stratified_optimal_resample(log_w, 30, 1 - torch.rand(log_w.shape[0], generator=g))
        assert (keep.sum(-1) == 30).all()
        assert keep[w >= alpha[:, None]].all()
        assert not keep[0, 40:].any()


def test_sor_keeps_exactly_m_when_weights_span_thousands_of_nats():
    """MAP values differ by far more than exp() can hold: plain weights would underflow to 0."""
    g = torch.Generator().manual_seed(3)
    log_w = -torch.linspace(0, 5000, 50)[torch.randperm(50, generator=g)][None]
    for _ in range(50):
        keep = stratified_optimal_resample(log_w, 30, 1 - torch.rand(log_w.shape[0], generator=g))
        assert keep.sum() == 30
        assert keep[log_w >= log_w.topk(29).values.min()].all()  # the 29 best are certain


def test_sor_inclusion_probability_is_w_over_alpha():
    g = torch.Generator().manual_seed(1)
    log_w = torch.log(torch.rand(1, 40, generator=g) ** 3)
    w = torch.softmax(log_w, -1)
    log_alpha, _ = sor_threshold(log_w, 20)
    p = torch.minimum(torch.ones(()), w / torch.exp(log_alpha - torch.logsumexp(log_w, -1))[:, None])[0]
    R = 4000
    counts = sum(stratified_optimal_resample(log_w, 20, 1 - torch.rand(1, generator=g))[0].double() for _ in range(R))
    sd = (p * (1 - p) / R).sqrt()
    assert ((counts / R - p).abs() <= 5 * sd + 2 / R).all()


def test_sor_leaves_rows_under_m_or_not_asked_alone():
    log_w = torch.log(torch.rand(2, 10, generator=torch.Generator().manual_seed(2)))
    keep = stratified_optimal_resample(log_w, 5, torch.rand(2), rows=torch.tensor([False, True]))
    assert keep[0].all() and keep[1].sum() == 5
    assert stratified_optimal_resample(log_w, 12, torch.rand(2)).all()


def test_alignment_bias_moves_a_changepoint_toward_the_biased_state():
    """Ambiguous data (one slope change blurred by noise): the bias pulls the changepoint to it."""
    g = torch.Generator().manual_seed(4)
    T = 80
    x = torch.linspace(0, 1, T)[:, None]
    y = torch.where(x[:, 0] < 0.5, 2 * x[:, 0], 1 + 0.5 * (x[:, 0] - 0.5)) + 0.02 * torch.randn(T, generator=g)
    det = ChangepointDetector([LINEAR], expected_length=40, num_kept=200, max_particles=300,
                              prior=EvidencePrior(1e4, 1e-3, 1.0))
    plain = det.segment(x, target=y).changepoints
    assert len(plain) == 1
    target_cp = plain[0] + 8
    bias = AlignmentBias.from_changepoints(x, [target_cp], TIME, variance=0.05**2)
    biased = det.segment(x, target=y, alignment=bias).changepoints
    assert len(biased) == 1 and abs(biased[0] - target_cp) < abs(plain[0] - target_cp)


def test_motor_switch_forces_a_changepoint_and_restricts_models():
    x, y, col = per_column(7, n=(30, 30, 30))
    motor = col.clone()  # model x0 belongs to motor 0, x1 to motor 1
    models = [Model(Abstraction(f"x{i}", (i,), (0.0,), (1.0,), motor=i), PolynomialBasis(1, 1)) for i in range(2)]
    det = ChangepointDetector(models, expected_length=1000, num_kept=30, max_particles=50, prior=EvidencePrior())
    chain = det.segment(x, target=y, motor=motor, generator=torch.Generator().manual_seed(0))
    assert chain.changepoints == [29, 59]  # forced, even with a prior that dislikes changepoints
    assert torch.equal(chain.model_ids(), col)


def test_segment_statistics_are_kept_per_segment():
    x, y = figure2(0)
    det = ChangepointDetector([LINEAR], expected_length=40, prior=EvidencePrior())
    chain = det.segment(x, target=y)
    for s in chain:
        assert int(s.stats.n) == s.length


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(observation=torch.zeros(0, 1), target=torch.zeros(0)), "empty trajectory"),
        (dict(observation=torch.full((5, 1), math.nan), target=torch.zeros(5)), "observation has a NaN"),
        (dict(observation=torch.zeros(5, 1), target=torch.tensor([0, 0, math.inf, 0, 0.0])), "reward has a NaN"),
        (dict(observation=torch.zeros(5, 1), target=torch.zeros(4)), "must be \\[B, T\\]"),
        (dict(observation=torch.zeros(5, 1)), "exactly one of"),
    ],
)
def test_bad_input_is_refused_clearly(kwargs, match):
    det = ChangepointDetector([LINEAR], prior=EvidencePrior())
    with pytest.raises(ValueError, match=match):
        det.segment(**kwargs)


def test_torchrl_reward_shape_and_padding_without_lengths():
    """``reward [T, 1]`` / ``[B, T, 1]`` is TorchRL's; a batch whose rows end as padding does
    (repeated observation, zero reward) and comes without ``lengths`` draws a warning."""
    x, y = figure2(0, n=(20, 20, 20))
    det = ChangepointDetector([LINEAR, QUADRATIC], expected_length=20, prior=EvidencePrior())

    def g():
        return torch.Generator().manual_seed(0)

    plain = starts_models(det.segment(x, target=y, generator=g()))
    assert starts_models(det.segment(x, target=y[:, None], generator=g())) == plain
    batched = det.segment(torch.stack([x, x]), target=torch.stack([y, y])[..., None], generator=g())
    assert starts_models(batched[0]) == plain
    X = torch.stack([x, torch.nn.functional.pad(x[:40], (0, 0, 0, 20))])
    Y = torch.stack([y, torch.nn.functional.pad(y[:40], (0, 20))])
    with pytest.warns(UserWarning, match=r"row\(s\) \[1\].*lengths"):
        det.segment(X, target=Y)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        det.segment(X, target=Y, lengths=torch.tensor([60, 40]))
        det.segment(torch.stack([x, x]), target=torch.stack([y, y]))


def test_parameter_validation():
    with pytest.raises(ValueError, match="M < N"):
        ChangepointDetector([LINEAR], num_kept=50, max_particles=30)
    with pytest.raises(ValueError, match="at least one model"):
        ChangepointDetector([])
    with pytest.raises(ValueError, match="backend must be one of"):
        ChangepointDetector([LINEAR], backend="cuda")


@pytest.mark.parametrize("backend", ["torch", "numba"])
@pytest.mark.parametrize("gamma, motor", [(1.0, False), (0.95, False), (0.0, True)])
def test_resampling_detector_equals_the_plain_per_particle_reference(gamma, motor, backend):
    """With frequent resampling (M=6, N=12) the block recursion and the compiled kernel make the
    reference's every draw."""
    g = torch.Generator().manual_seed(0)
    T = 240
    x = torch.rand(T, 2, generator=g)
    col = (torch.arange(T) // 40) % 2
    y = torch.where(col == 0, 3 * x[:, 0], -2 * x[:, 1]) + 0.05 * torch.randn(T, generator=g)
    models = [Model(Abstraction(f"x{i}", (i,), (0.0,), (1.0,), motor=i if motor else None), PolynomialBasis(1, 1))
              for i in range(2)]
    mot = col if motor else None
    path, lp = reference_segment(models, x, y, gamma=gamma, expected_length=40, num_kept=6, max_particles=12,
                                 motor=mot, generator=torch.Generator().manual_seed(3))
    det = ChangepointDetector(models, expected_length=40, num_kept=6, max_particles=12, gamma=gamma, prior=EvidencePrior(),
                              backend=backend)
    chain = det.segment(x, y, motor=mot, generator=torch.Generator().manual_seed(3))
    assert starts_models(chain) == path
    assert chain.log_prob == pytest.approx(lp, abs=1e-6)


def test_a_non_integer_motor_index_is_refused_in_the_python_api_too():
    """``segment(motor=...)`` takes motor-abstraction indices: 0.5 is refused in one line (it was
    rounded down to 0 silently); integer-valued floats pass."""
    from cst_torchrl.basis import FourierBasis
    from cst_torchrl.changepoint import ChangepointDetector

    det = ChangepointDetector([Model(Abstraction("x", (0,), (0.0,), (1.0,), motor=0), FourierBasis(1, 1))],
                              expected_length=10.0, num_kept=5, max_particles=10, prior=EvidencePrior())
    x, y = torch.rand(6, 1, dtype=torch.float64), torch.rand(6, dtype=torch.float64)
    with pytest.raises(ValueError, match="motor must hold integer"):
        det.segment(x, y, motor=[0, 0, 0.5, 0, 0, 0], generator=torch.Generator().manual_seed(0))
    det.segment(x, y, motor=torch.tensor([0.0, 0, 0, 0, 0, 0]), generator=torch.Generator().manual_seed(0))
