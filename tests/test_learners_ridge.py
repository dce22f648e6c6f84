"""Ridge regression: closed form, cross-validation against a brute-force loop, lambda choice, folds."""

import pytest
import torch

from cst_torchrl.basis import FourierBasis
from cst_torchrl.learners import default_lambdas, kfold_assignment, ridge, ridge_cv


def _data(n=120, m=8, a=2, noise=0.0, seed=0, signal=True):
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(n, m, generator=g, dtype=torch.float64)
    W = torch.randn(m, a, generator=g, dtype=torch.float64)
    Y = (X @ W if signal else 0.0) + noise * torch.randn(n, a, generator=g, dtype=torch.float64)
    return X, Y, W


def test_ridge_equals_closed_form():
    X, Y, _ = _data(noise=0.3)
    for lam in (1e-3, 0.7, 50.0):
        ref = torch.linalg.inv(X.T @ X + lam * torch.eye(X.shape[1], dtype=torch.float64)) @ X.T @ Y
        torch.testing.assert_close(ridge(X, Y, lam), ref)
        torch.testing.assert_close(ridge(X, Y[:, 0], lam), ref[:, 0])


def test_cv_error_equals_a_brute_force_loop():
    X, Y, _ = _data(n=53, m=6, noise=0.5, seed=1)
    lams = torch.tensor([1e-4, 0.1, 3.0, 100.0], dtype=torch.float64)
    fit = ridge_cv(X, Y, lams, folds=5, generator=torch.Generator().manual_seed(2))
    brute = []
    for lam in lams.tolist():
        sse = 0.0
        for k in range(5):
            v = fit.folds == k
            W = torch.linalg.solve(X[~v].T @ X[~v] + lam * torch.eye(6, dtype=torch.float64), X[~v].T @ Y[~v])
            sse += (X[v] @ W - Y[v]).pow(2).sum().item()
        brute.append(sse / Y.numel())
    torch.testing.assert_close(fit.cv_error, torch.tensor(brute, dtype=torch.float64))
    assert fit.lam == lams[int(torch.tensor(brute).argmin())].item()
    torch.testing.assert_close(fit.weight, ridge(X, Y, fit.lam))
    torch.testing.assert_close(fit.predict(X), X @ fit.weight)


def test_cv_picks_small_lambda_for_noiseless_data_and_large_for_noise():
    # Fourier features of 2-D states, as for uBot policies (order 3: 16 features)
    g = torch.Generator().manual_seed(3)
    basis = FourierBasis(2, 3)
    X = basis(torch.rand(200, 2, generator=g, dtype=torch.float64))
    W = torch.randn(16, 2, generator=g, dtype=torch.float64)
    clean = ridge_cv(X, X @ W, generator=torch.Generator().manual_seed(4))
    scale = default_lambdas(X)[0] / 1e-8  # trace(X^T X) / m
    assert clean.lam <= 1e-6 * scale
    torch.testing.assert_close(clean.weight, W, atol=1e-4, rtol=0)
    noise = ridge_cv(X, torch.randn(200, 2, generator=g, dtype=torch.float64),
                     generator=torch.Generator().manual_seed(4))
    assert noise.lam >= 1e-1 * scale
    assert noise.lam > 1e4 * clean.lam


def test_fold_assignment_is_reproducible_and_balanced():
    a = kfold_assignment(103, 10, torch.Generator().manual_seed(7))
    b = kfold_assignment(103, 10, torch.Generator().manual_seed(7))
    c = kfold_assignment(103, 10, torch.Generator().manual_seed(8))
    assert torch.equal(a, b) and not torch.equal(a, c)
    counts = torch.bincount(a, minlength=10)
    assert counts.sum() == 103 and counts.max() - counts.min() <= 1
    assert not torch.equal(a, torch.arange(103) % 10)  # shuffled
    X, Y, _ = _data(n=103, noise=0.2)
    f1 = ridge_cv(X, Y, generator=torch.Generator().manual_seed(7))
    f2 = ridge_cv(X, Y, fold_idx=a)
    assert torch.equal(f1.folds, a) and f1.lam == f2.lam
    torch.testing.assert_close(f1.cv_error, f2.cv_error)
    with pytest.raises(ValueError):
        kfold_assignment(5, 10)


def test_float32_inputs_and_underdetermined_data():
    X, Y, _ = _data(n=30, m=50, noise=0.1, seed=9)  # n < m: only lambda > 0 makes it solvable
    fit = ridge_cv(X.float(), Y.float(), generator=torch.Generator().manual_seed(0))
    assert fit.weight.dtype == torch.float32 and fit.weight.shape == (50, 2)
    assert torch.isfinite(fit.cv_error).all()
