"""The data-set prior (EvidencePrior.fit, issue 24): the empirical-Bayes maximum against a brute-force
grid, unit-free segmentation, and no factorisation failure on finite input."""

import math

import pytest
import torch

from cst_torchrl.basis import Abstraction, Model
from cst_torchrl.changepoint import ChangepointDetector
from cst_torchrl.regression import (EvidencePrior, SufficientStats, guarded_cholesky, posterior_solve,
                                    window_stats)

AB = [Abstraction(f"x{k}", (k,), (0.0,), (1.0,)) for k in range(2)]
MODELS = [Model.fourier(a, 1) for a in AB]


def piecewise(seed: int, T: int = 300):
    """A random walk in [0, 1]^2 and a target linear in x0, then x1, then x0 (slopes 3, -3, 3), noise 0.1;
    the true changepoints (last steps of the first two segments)."""
    g = torch.Generator().manual_seed(seed)
    x = (0.5 + torch.cumsum(0.03 * torch.randn(T, 2, generator=g, dtype=torch.float64), 0)).remainder(2.0)
    x = torch.where(x > 1, 2 - x, x)
    cps = [T // 3 - 1, 2 * T // 3 - 1]
    q = torch.zeros(T, dtype=torch.long)
    q[cps[0] + 1 : cps[1] + 1] = 1
    slope = torch.where(q == 1, -3.0, 3.0).double()
    y = slope * x.gather(1, q[:, None]).squeeze(1) + 0.1 * torch.randn(T, generator=g, dtype=torch.float64)
    return x, y, cps


def test_fit_is_the_maximum_of_the_marginal_likelihood_on_a_brute_force_grid():
    data = [piecewise(s) for s in range(3)]
    det = ChangepointDetector(MODELS, expected_length=50)
    stats = window_stats(det.features, [x for x, _, _ in data], [y for _, y, _ in data], 0.0, 50)
    logw = torch.full((2,), -math.log(2.0), dtype=torch.float64)
    fit = EvidencePrior.fit(stats, logw)

    def total(p):  # independent: the Cholesky path of eq. 3, window by window
        return float(torch.logsumexp(stats.log_evidence(p) + logw, -1).sum())

    best = total(fit)
    for s2 in 10.0 ** torch.linspace(-2, 10, 25):
        for u in fit.u * 10.0 ** torch.linspace(-3, 3, 13):
            assert total(EvidencePrior(float(s2), float(u), 1.0)) <= best + 1e-6
    # within the fine grid's step of the optimum along each axis
    for f in (10 ** 0.05, 10 ** -0.05):
        assert total(EvidencePrior(fit.weight_var * f, fit.u, 1.0)) <= best + 1e-6
        assert total(EvidencePrior(fit.weight_var, fit.u * f, 1.0)) <= best + 1e-6


@pytest.mark.parametrize("exact_below", [1000, 0])  # the exact MAP, the particle filter
def test_scaling_the_rewards_gives_the_same_segmentation(exact_below):
    data = [piecewise(s) for s in range(3)]
    det = ChangepointDetector(MODELS, expected_length=100, exact_below=exact_below)
    xs = [x for x, _, _ in data]
    ref = det.prior_for(xs, [y for _, y, _ in data], direct=True)
    chains = {}
    for c in (1e-6, 1e-3, 1.0, 1e3, 1e6):
        p = det.prior_for(xs, [c * y for _, y, _ in data], direct=True)
        assert p.weight_var == pytest.approx(ref.weight_var, rel=1e-12) and p.u == pytest.approx(ref.u * c * c, rel=1e-9)
        fixed = ChangepointDetector(MODELS, expected_length=100, exact_below=exact_below, prior=p)
        chains[c] = [[(s.start, s.model) for s in fixed.segment(x, target=c * y, generator=torch.Generator().manual_seed(0))]
                     for x, y, _ in data]
    assert all(ch == chains[1.0] for ch in chains.values())
    for (x, y, cps), chain in zip(data, chains[1.0]):  # and it finds every true changepoint within 5 steps
        found = [s - 1 for s, _ in chain[1:]]
        assert all(min(abs(f - t) for f in found) <= 5 for t in cps) and len(found) <= len(cps) + 1


def _rewards(kind: str, T: int, g: torch.Generator) -> torch.Tensor:
    noise = torch.randn(T, generator=g, dtype=torch.float64)
    if kind == "tiny":
        return 1e-9 * (noise - 1.0)
    if kind == "huge":
        return 1e9 * (noise - 1.0)
    if kind == "constant":
        return torch.full((T,), -1.0, dtype=torch.float64)
    r = 1e-8 * noise  # LunarLander-like: tiny shaped rewards, a rare +-100
    r[T // 2] = -100.0
    r[-1] = 100.0
    return r


@pytest.mark.parametrize("backend", ["torch", "numba"])
@pytest.mark.parametrize("kind", ["tiny", "huge", "constant", "shaped"])
def test_the_default_segmenter_never_fails_on_finite_rewards(kind, backend):
    g = torch.Generator().manual_seed(1)
    T = 240
    obs = torch.rand(2, T, 8, generator=g, dtype=torch.float64)  # an 8-D state, one model of 4 columns + one of 2
    models = [Model.fourier(Abstraction("a", (0, 1, 2, 3), (0.0,) * 4, (1.0,) * 4), 1),
              Model.fourier(Abstraction("b", (4, 5), (0.0,) * 2, (1.0,) * 2), 1)]
    rew = torch.stack([_rewards(kind, T, g) for _ in range(2)])
    for exact_below in (1000, 0):
        det = ChangepointDetector(models, expected_length=50, exact_below=exact_below, backend=backend)
        for chain in det.segment(obs, rew, generator=torch.Generator().manual_seed(0)):
            assert sum(s.length for s in chain) == T and 1 <= len(chain) <= T // 2
            assert math.isfinite(chain.log_prob) and all(math.isfinite(s.log_evidence) for s in chain)


def test_degenerate_rewards_are_refused_in_one_line():
    det = ChangepointDetector(MODELS)
    x = torch.rand(20, 2, dtype=torch.float64)
    with pytest.raises(ValueError, match="all zero"):
        det.segment(x, torch.zeros(20, dtype=torch.float64))
    with pytest.raises(ValueError, match="NaN or infinite"):
        det.prior_for([x], [torch.full((20,), math.inf, dtype=torch.float64)])
    with pytest.raises(ValueError, match="NaN or infinite"):
        det.segment(x, torch.full((20,), math.nan, dtype=torch.float64))


def test_posterior_solves_floor_a_singular_gram_under_a_broad_prior():
    # one row of 16 features under s2 = 1e21: A + I / s2 is singular to float64's precision
    g = torch.Generator().manual_seed(0)
    phi = torch.rand(1, 16, dtype=torch.float64, generator=g)
    stats = SufficientStats.from_targets(phi, torch.tensor([2.0], dtype=torch.float64))
    logdet, sol = posterior_solve(stats.A, stats.b, 1e21)
    # the posterior mean interpolates the one point: phi . P^-1 b = s2 a y / (1 + s2 a) = y (a = |phi|^2)
    assert math.isfinite(float(logdet)) and float(phi[0] @ sol) == pytest.approx(2.0, rel=1e-6)
    assert math.isfinite(float(stats.log_evidence(EvidencePrior(1e21, 1e-15, 1.0))))
    # a symmetric matrix with a negative eigenvalue from rounding: the Cholesky factor of its floored form
    q, _ = torch.linalg.qr(torch.randn(16, 16, dtype=torch.float64, generator=g))
    lam = torch.cat([torch.linspace(1.0, 2.0, 15, dtype=torch.float64), torch.tensor([-1e-13], dtype=torch.float64)])
    M = (q * lam) @ q.T
    with pytest.raises(torch.linalg.LinAlgError):
        torch.linalg.cholesky(M)
    chol = guarded_cholesky(M, 1e-10)
    floored = (q * lam.clamp_min(1e-10)) @ q.T
    torch.testing.assert_close(chol @ chol.T, floored, rtol=0, atol=1e-12)
