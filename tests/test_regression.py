"""Segment evidence and its sufficient statistics against independent truth."""

import math

import pytest
import torch

from cst_torchrl.regression import EvidencePrior, SufficientStats, discounted_returns


pytestmark = pytest.mark.usefixtures("float64")  # these checks are about float64 arithmetic


def _numerical_evidence(phi, y, prior):
    """log P(y) by direct 2-D quadrature over the weight w (m = 1) and log sigma^2."""
    w = torch.linspace(-15, 15, 3001)
    ls = torch.linspace(-12, 8, 3001)  # log sigma^2
    s2n = torch.exp(ls)[:, None]
    resid = ((y[None, None, :] - w[None, :, None] * phi[None, None, :]) ** 2).sum(-1)  # [1, W]
    n = y.shape[0]
    loglik = -0.5 * n * torch.log(2 * math.pi * s2n) - 0.5 * resid / s2n
    logw = -0.5 * torch.log(2 * math.pi * s2n * prior.weight_var) - 0.5 * w[None] ** 2 / (s2n * prior.weight_var)
    a, bb = 0.5 * prior.v, 0.5 * prior.u  # InvGamma(a, scale bb) density in sigma^2, times the Jacobian
    logs = a * math.log(bb) - math.lgamma(a) - (a + 1) * torch.log(s2n) - bb / s2n + torch.log(s2n)
    f = torch.exp(loglik + logw + logs)
    inner = torch.trapezoid(f, w, dim=1)
    return math.log(float(torch.trapezoid(inner, ls)))


@pytest.mark.parametrize("prior", [EvidencePrior(4.0, 1.0, 2.0), EvidencePrior(1.0, 0.5, 3.0)])
def test_closed_form_equals_numerical_integration(prior):
    phi = torch.tensor([0.3, -1.2, 0.8, 0.5])
    y = torch.tensor([0.4, -1.0, 1.1, 0.2])
    stats = SufficientStats.from_targets(phi[:, None], y)
    assert float(stats.log_evidence(prior)) == pytest.approx(_numerical_evidence(phi, y, prior), abs=2e-3)


def test_block_diagonal_evidence_is_the_sum_of_separate_evidences_but_for_the_noise_prior():
    """With one shared noise variance the block model is not a product; check it against the data form."""
    g = torch.Generator().manual_seed(1)
    p1, p2 = torch.randn(7, 3, generator=g), torch.randn(5, 3, generator=g)
    y1, y2 = torch.randn(7, generator=g), torch.randn(5, generator=g)
    s1, s2 = SufficientStats.from_targets(p1, y1), SufficientStats.from_targets(p2, y2)
    joint = torch.block_diag(p1, p2)  # [12, 6]: each group zero on the other's data
    direct = SufficientStats.from_targets(joint, torch.cat([y1, y2]))
    prior = EvidencePrior()
    torch.testing.assert_close(s1.block_diag(s2).log_evidence(prior), direct.log_evidence(prior))
    merged = SufficientStats.from_targets(torch.cat([p1, p2]), torch.cat([y1, y2]))
    torch.testing.assert_close((s1 + s2).log_evidence(prior), merged.log_evidence(prior))


@pytest.mark.parametrize("gamma", [1.0, 0.9, 0.0])
def test_incremental_return_statistics_equal_explicit_returns(gamma):
    """Figure 9's trace updates against statistics built from explicitly computed returns."""
    g = torch.Generator().manual_seed(0)
    T, m = 40, 4
    phi, r = torch.randn(T, m, generator=g), torch.randn(T, generator=g)
    A = torch.zeros(m, m); z = torch.zeros(m); b = torch.zeros(m)
    S = c = e = 0.0
    for t in range(T):
        A += torch.outer(phi[t], phi[t])
        z = gamma * z + phi[t]
        b += r[t] * z
        c = gamma**2 * c + 1.0
        S += r[t] * (2 * gamma * e + r[t] * c)
        e = gamma * e + r[t] * c
        R = torch.tensor([sum(gamma ** (k - i) * float(r[k]) for k in range(i, t + 1)) for i in range(t + 1)])
        torch.testing.assert_close(b, phi[: t + 1].T @ R)
        assert S == pytest.approx(float((R * R).sum()), rel=1e-10)
    ref = SufficientStats.from_rewards(phi, r, gamma)
    torch.testing.assert_close(ref.b, b)
    torch.testing.assert_close(ref.A, A)


def test_discounted_returns_blocks_match_a_plain_loop():
    r = torch.randn(3, 700, generator=torch.Generator().manual_seed(2))
    for gamma in (0.0, 0.5, 0.99, 1.0):
        ref = torch.zeros_like(r); acc = torch.zeros(3)
        for i in range(699, -1, -1):
            acc = r[:, i] + gamma * acc
            ref[:, i] = acc
        torch.testing.assert_close(discounted_returns(r, gamma, block=64), ref)


def test_prior_validation():
    with pytest.raises(ValueError):
        EvidencePrior(weight_var=0.0)


def test_block_diagonal_terms_are_the_sums_of_the_groups_terms():
    """What the merge test uses instead of factorising the 2m x 2m block model."""
    g = torch.Generator().manual_seed(2)
    p1, p2 = torch.rand(9, 4, generator=g), torch.rand(6, 4, generator=g)
    s1 = SufficientStats.from_targets(p1, torch.randn(9, generator=g))
    s2 = SufficientStats.from_targets(p2, torch.randn(6, generator=g))
    prior = EvidencePrior(1e3, 0.3, 1.0)
    (l1, r1), (l2, r2) = s1.terms(prior), s2.terms(prior)
    block = s1.block_diag(s2)
    torch.testing.assert_close(block.terms(prior), (l1 + l2, r1 + r2))
    torch.testing.assert_close(prior.log_evidence(l1 + l2, r1 + r2, s1.n + s2.n, 8), block.log_evidence(prior))
