"""The compiled changepoint kernels (``backend="numba"``) against the torch path (``backend="torch"``)."""

import math

import numpy as np
import pytest
import torch

from cst_torchrl.basis import Abstraction, Model, PolynomialBasis
from cst_torchrl.changepoint import (
    AlignmentBias, ChangepointDetector, exact_map_segmentation, sor_threshold, stratified_optimal_resample,
)
from cst_torchrl.changepoint import _filter_kernel
from cst_torchrl.changepoint._backend import choose_backend
from cst_torchrl.changepoint.oracle import map_path, segment_log_evidence_table
from cst_torchrl.regression import EvidencePrior

pytestmark = pytest.mark.usefixtures("float64")

COLS = [Abstraction(f"x{i}", (i,), (0.0,), (1.0,)) for i in range(2)]
BOTH = Abstraction("xy", (0, 1), (0.0, 0.0), (1.0, 1.0))


def _models(kind: str, motor: bool) -> list[Model]:
    """Model sets of one to three models, 2 to 16 features (a Fourier basis over 4-D as the benchmark's)."""
    if kind == "fourier":
        return [Model.fourier(Abstraction("s", (0, 1, 2, 3), (0.0,) * 4, (1.0,) * 4), 1)]
    cols = [Abstraction(a.name, a.columns, a.low, a.high, motor=i if motor else None) for i, a in enumerate(COLS)]
    if kind == "columns":
        return [Model(a, PolynomialBasis(1, 1)) for a in cols] + [Model(BOTH, PolynomialBasis(2, 2))]
    return [Model(cols[0], PolynomialBasis(1, 1)), Model(cols[0], PolynomialBasis(1, 3), prior=2.0)]


def _data(seed: int, T: int, D: int):
    """Piecewise-linear returns of random columns, rewards and a motor abstraction per step."""
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(T, D, generator=g)
    seg = torch.repeat_interleave(torch.arange(6), T // 6 + 1)[:T]
    slope = torch.randn(6, generator=g)[seg] * 3
    y = slope * x[:, 0] + 0.3 * torch.randn(T, generator=g)
    return x, y, seg % 2


@pytest.mark.parametrize("kind, gamma, prior, constrained", [
    ("columns", 1.0, EvidencePrior(1e2, 0.5, 1.0), False),
    ("columns", 0.9, EvidencePrior(1e4, 1.0, 2.0), True),
    ("columns", 0.0, EvidencePrior(1e6, 0.1, 1.0), True),
    ("poly", 0.95, EvidencePrior(1e4, 1.0, 1.0), False),
    ("fourier", 0.9, EvidencePrior(1e4, 0.1, 1.0), False),
    ("fourier", 0.0, EvidencePrior(1e6, 0.1, 2.0), False),
])
def test_compiled_exact_map_equals_the_torch_dp(kind, gamma, prior, constrained):
    """The same segmentation and log-probability (1e-9 relative), the same table (the same segments
    left out by the motor constraint), with an alignment bias."""
    x, y, motor = _data(len(kind) + int(100 * gamma), 150, 4 if kind == "fourier" else 2)
    models = _models(kind, constrained)
    mot = motor if constrained else None
    bias = torch.randn(150, generator=torch.Generator().manual_seed(1))
    out = {b: exact_map_segmentation(models, x, y, gamma=gamma, expected_length=20, prior=prior, motor=mot,
                                     log_bias=bias, backend=b) for b in ("torch", "numba")}
    assert out["numba"][0] == out["torch"][0] and len(out["torch"][0]) > 2
    assert out["numba"][1] == pytest.approx(out["torch"][1], rel=1e-9)
    tables = [segment_log_evidence_table(models, x, y, gamma, prior, mot, backend=b) for b in ("torch", "numba")]
    assert torch.equal(torch.isfinite(tables[0]), torch.isfinite(tables[1]))
    torch.testing.assert_close(tables[1], tables[0], rtol=1e-9, atol=1e-7)


def test_compiled_exact_map_of_a_thousand_steps_equals_the_torch_dp():
    """The issue's case: 1,000 PinBall-like steps, one 16-feature model, the benchmark's prior."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from bench_segmentation import PRIOR, detector, synthetic

    obs, rew = synthetic(1, 1000)
    models = detector().models
    (p0, lp0), (p1, lp1) = (exact_map_segmentation(models, obs[0], rew[0], prior=PRIOR, backend=b)
                            for b in ("torch", "numba"))
    assert p1 == p0 and lp1 == pytest.approx(lp0, rel=1e-9)


def test_compiled_viterbi_is_the_torch_dp_bit_for_bit_ties_included():
    """On one table the two DPs add the same numbers in the same order: equal floats, and the first
    maximum in (start, model) order wins a tie (two identical models: always the first)."""
    x, y, _ = _data(5, 120, 2)
    lin = Model(COLS[0], PolynomialBasis(1, 1))
    models = [lin, Model(COLS[0], PolynomialBasis(1, 1)), Model(COLS[1], PolynomialBasis(1, 2))]
    E = segment_log_evidence_table(models, x, y, 0.9, EvidencePrior(), backend="torch")
    bias = torch.randn(120, generator=torch.Generator().manual_seed(2))
    torch_path, torch_lp = map_path(E, models, 15.0, bias, backend="torch")
    numba_path, numba_lp = map_path(E, models, 15.0, bias, backend="numba")
    assert numba_path == torch_path and numba_lp == torch_lp
    assert all(q != 1 for _, q in numba_path) and any(q == 0 for _, q in numba_path)
    flat = torch.zeros(11, 11, 1).masked_fill(~torch.ones(11, 11, dtype=torch.bool).triu(1)[..., None], -math.inf)
    assert map_path(flat, [lin], 5.0, backend="numba") == map_path(flat, [lin], 5.0, backend="torch")


def test_backend_choice_is_explicit():
    assert choose_backend("auto", "cpu") == "numba" and choose_backend("torch", "cpu") == "torch"
    assert choose_backend("auto", "cpu", torch.float32) == "torch"
    with pytest.raises(ValueError, match="float64 on the CPU"):
        choose_backend("numba", "cpu", torch.float32)
    with pytest.raises(ValueError, match="float64 on the CPU"):
        choose_backend("numba", "cuda")
    with pytest.raises(ValueError, match="backend must be one of"):
        choose_backend("fast", "cpu")


def _chains(det_kw: dict, models, *args, **kw) -> dict:
    """The detector's chains through each backend (the same seed)."""
    out = {}
    for backend in ("torch", "numba"):
        det = ChangepointDetector(models, backend=backend, **det_kw)
        chains = det.segment(*args, generator=torch.Generator().manual_seed(11), **kw)
        out[backend] = chains if isinstance(chains, list) else [chains]
    return out


def _assert_same_chains(out: dict) -> None:
    for a, b in zip(out["numba"], out["torch"], strict=True):
        assert [(s.start, s.end, s.model) for s in a] == [(s.start, s.end, s.model) for s in b]
        assert a.log_prob == pytest.approx(b.log_prob, rel=1e-9, abs=1e-9)
        assert [s.log_evidence for s in a] == [s.log_evidence for s in b]  # from the same segments' data


@pytest.mark.parametrize("gamma, M, N", [(1.0, 4, 8), (0.9, 6, 12), (0.0, 30, 50)])
def test_compiled_detector_equals_the_torch_recursion_with_resampling(gamma, M, N):
    """Batched rows of different lengths, two models of different feature counts, frequent
    resampling: the same chains as the block recursion, draw for draw."""
    from test_changepoint import QUADRATIC, LINEAR, figure2

    xs, ys = zip(*(figure2(s, n=(20 + 9 * s, 45, 30 + 4 * s), noise=0.3) for s in range(5)))
    T = max(x.shape[0] for x in xs)
    X = torch.stack([torch.nn.functional.pad(x, (0, 0, 0, T - x.shape[0]), value=0.5) for x in xs])
    Y = torch.stack([torch.nn.functional.pad(y, (0, T - y.shape[0])) for y in ys])
    lengths = torch.tensor([x.shape[0] for x in xs])
    out = _chains(dict(expected_length=30, num_kept=M, max_particles=N, gamma=gamma, prior=EvidencePrior()),
                  [LINEAR, QUADRATIC], X, Y, lengths=lengths)
    _assert_same_chains(out)
    assert sum(len(c) for c in out["numba"]) > 2 * len(xs)


def test_compiled_detector_equals_the_torch_recursion_with_motor_and_alignment():
    """Motor switches (forced changepoints, models restricted), an alignment bias, resampling."""
    from test_changepoint import per_column

    x, y, col = per_column(4, n=(40, 35, 50))
    models = [Model(Abstraction(f"x{i}", (i,), (0.0,), (1.0,), motor=i), PolynomialBasis(1, 1)) for i in range(2)]
    models.append(Model(BOTH, PolynomialBasis(2, 1)))
    bias = AlignmentBias(torch.tensor([[0.3, 0.6], [0.8, 0.2]]), 0.05, BOTH)
    out = _chains(dict(expected_length=12, num_kept=5, max_particles=9, gamma=0.9, prior=EvidencePrior(1e2, 0.1, 1.0)),
                  models, x, y, motor=col, alignment=bias)
    _assert_same_chains(out)


def test_compiled_detector_equals_the_torch_recursion_on_the_benchmark_data():
    """PinBall-like data, one 16-feature model, the paper's M = 30, N = 50, 8 x 600 steps batched."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from bench_segmentation import PRIOR, detector, synthetic

    obs, rew = synthetic(8, 600, seed=3)
    out = _chains(dict(expected_length=100, num_kept=30, max_particles=50, prior=PRIOR), detector().models, obs, rew)
    _assert_same_chains(out)


def test_compiled_sor_keeps_the_same_particles_as_the_torch_one():
    g = torch.Generator().manual_seed(0)
    for scale in (1.0, 6.0, 3000.0):
        log_w = scale * torch.log(torch.rand(40, 50, generator=g))
        u = 1 - torch.rand(40, generator=g, dtype=torch.float64)
        keep = stratified_optimal_resample(log_w, 30, u)
        for row in range(40):
            mine = np.empty(50, dtype=bool)
            _filter_kernel.sor_keep(log_w[row].numpy(), 30, float(u[row]), mine)
            assert mine.tolist() == keep[row].tolist()
            threshold = float(sor_threshold(log_w[row:row + 1], 30)[0])
            assert _filter_kernel.sor_threshold(log_w[row].numpy(), 30) == threshold


def test_compiled_detector_equals_the_plain_reference_on_pinball_demonstrations():
    """The PinBall preset (s2 = 1e8, the goal's reward 1e4) at the paper's M = 30, N = 50 on planner
    demonstrations: the reference's chains, draw for draw. (The block recursion's Woodbury blocks
    lose about 0.1 nat to rounding at this prior on the third: it keeps a chain that scores below
    the exact MAP while reporting one above it.)"""
    from envs.pinball import demonstrate
    from reference_detector import reference_segment

    from cst_torchrl.presets import load_preset

    preset = load_preset("pinball")
    det = preset.detector(num_kept=30, max_particles=50, exact_below=0, backend="numba")
    demos = [td for seed in (1, 2) for td in demonstrate("pinball_hard_multi", n_per_start=1, seed=seed,
                                                         dtype=torch.float64).trajectories]  # as bench_map.py's
    for k, td in enumerate(demos):
        x, r = td["observation"], td["next", "reward"].reshape(-1)
        chain = det.segment(x, r, generator=torch.Generator().manual_seed(k))
        path, lp = reference_segment(list(preset.models), x, r, expected_length=100, num_kept=30, max_particles=50,
                                     prior=preset.prior, generator=torch.Generator().manual_seed(k))
        assert [(s.start, s.model) for s in chain] == path and chain.log_prob == pytest.approx(lp, abs=1e-6)
