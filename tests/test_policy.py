"""Policy regression (ridge over an order-5 Fourier basis, lambda by CV) and the chain quality flag."""

import math

import pytest
import torch

from cst_torchrl.basis import Abstraction, FourierBasis
from cst_torchrl.learners.ridge import ridge
from cst_torchrl.skills.chain import Segment, SkillChain
from cst_torchrl.skills.policy import RegressedPolicy, fit_policy
from cst_torchrl.skills.quality import assess_chains, flag_untrustworthy

ABS = Abstraction("ab", (1, 3), (-1.0, 0.0), (1.0, 2.0), motor=0)


def _data(n=400, noise=0.0, seed=0, order=5):
    g = torch.Generator().manual_seed(seed)
    obs = torch.rand(n, 4, generator=g, dtype=torch.float64) * 2 - 1
    obs[:, 3] = obs[:, 3] + 1  # column 3 in [0, 2]
    basis = FourierBasis(2, order)
    W = torch.zeros(basis.num_features, 2, dtype=torch.float64)
    W[:6] = torch.randn(6, 2, generator=g, dtype=torch.float64)  # a few low frequencies
    Y = basis(ABS(obs)) @ W + noise * torch.randn(n, 2, generator=g, dtype=torch.float64)
    return obs, Y, W


def test_recovers_a_map_linear_in_the_fourier_features():
    obs, Y, W = _data()
    pol = fit_policy(obs, Y, ABS, order=5, generator=torch.Generator().manual_seed(1))
    assert isinstance(pol, RegressedPolicy) and pol.weight.shape == (36, 2)
    test, Yt, _ = _data(n=200, seed=5)
    Yt = FourierBasis(2, 5)(ABS(test)) @ W
    torch.testing.assert_close(pol(test), Yt, atol=1e-3, rtol=0)
    # noiseless data: CV picks the bottom of the grid (a tiny ridge)
    assert pol.fit.lam <= float(pol.fit.lambdas[3])


def test_weights_are_the_closed_form_at_the_chosen_lambda():
    obs, Y, _ = _data(n=150, noise=0.2, seed=2)
    pol = fit_policy(obs, Y, ABS, order=5, generator=torch.Generator().manual_seed(0))
    X = FourierBasis(2, 5)(ABS(obs))
    ref = torch.linalg.solve(X.T @ X + pol.fit.lam * torch.eye(36, dtype=torch.float64), X.T @ Y)
    torch.testing.assert_close(pol.weight, ref)
    torch.testing.assert_close(pol.weight, ridge(X, Y, pol.fit.lam))


def test_noise_makes_cv_choose_a_larger_lambda():
    obs, Y, W = _data(n=120, noise=0.0, seed=3)
    _, Yn, _ = _data(n=120, noise=1.0, seed=3)
    g = lambda: torch.Generator().manual_seed(4)  # noqa: E731
    clean, noisy = fit_policy(obs, Y, ABS, generator=g()), fit_policy(obs, Yn, ABS, generator=g())
    assert noisy.fit.lam > 100 * clean.fit.lam
    # ... and generalises better than a nearly unregularised fit to the same noisy data
    test, _, _ = _data(n=300, seed=9)
    Yt = FourierBasis(2, 5)(ABS(test)) @ W
    X = FourierBasis(2, 5)(ABS(obs))
    loose = ridge(X, Yn, 1e-6 * float((X * X).sum() / 36))
    err = (noisy(test) - Yt).pow(2).mean()
    err_loose = (FourierBasis(2, 5)(ABS(test)) @ loose - Yt).pow(2).mean()
    assert err < 0.5 * err_loose


def test_few_points_and_clipping_and_1d_action():
    obs, Y, _ = _data(n=7, seed=6)
    pol = fit_policy(obs, Y[:, 0], ABS, folds=10, low=torch.tensor([-0.1]), high=torch.tensor([0.1]),
                     generator=torch.Generator().manual_seed(0))
    assert pol.fit.folds.max() <= 6  # folds reduced to n
    out = pol(obs)
    assert out.shape == (7, 1) and out.abs().max() <= 0.1 + 1e-12
    assert pol(obs[0]).shape == (1,)
    with pytest.raises(ValueError):
        fit_policy(obs[:1], Y[:1], ABS)
    with pytest.raises(ValueError):
        fit_policy(obs, Y[:5], ABS)


def _chain(lengths, log_prob_per_step):
    segs, t = [], 0
    for L in lengths:
        segs.append(Segment(t, t + L - 1, 0, "m", -1.0))
        t += L
    return SkillChain(segs, t, log_prob_per_step * t)


def test_quality_robust_z_score_and_optional_tests():
    chains = [_chain([50, 50], s) for s in (-2.2, -2.25, -2.3, -2.21)] + [_chain([30, 3, 67], -3.0)]
    q = assess_chains(chains)
    assert [c.trustworthy for c in q] == [True, True, True, True, False]
    assert q[-1].reasons == ["low_log_prob"] and q[-1].z < -3.5
    assert q[-1].num_segments == 3 and q[-1].min_segment_length == 3
    flags = flag_untrustworthy(chains, expected_segments=2, min_segment_length=5)
    assert flags.tolist() == [False, False, False, False, True]
    assert assess_chains(chains, expected_segments=2)[-1].reasons == ["low_log_prob", "segment_count"]
    # two chains: nothing to compare against, nothing flagged; min_scale protects identical chains
    assert not flag_untrustworthy(chains[:2]).any()
    same = [_chain([100], -2.0) for _ in range(4)] + [_chain([100], -2.1)]
    assert not flag_untrustworthy(same).any()
    assert math.isfinite(assess_chains(same)[0].z)
