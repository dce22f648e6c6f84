"""Ridge regression with the penalty chosen by K-fold cross-validation (uBot policy regression).

Appendix B of the paper: "ridge regression over a 5th order Fourier basis to directly map to
continuous actions. We set the regularization parameter lambda by 10-fold cross-validation, using
a test set sampled from the same trajectories as those used to perform the fit."

For features ``X [n, m]`` and targets ``Y [n, a]`` (``a`` action dimensions; ``[n]`` for one)::

    W(lambda) = (X^T X + lambda I)^{-1} X^T Y                              [m, a]

Every feature is penalised alike (a Fourier basis carries its constant as feature ``c = 0``, so
there is no separate intercept). Cross-validation: a seeded random assignment of the ``n`` points
to ``K`` folds (:func:`kfold_assignment`); for each fold ONE eigendecomposition
``X_tr^T X_tr = V diag(s) V^T`` gives the fit for every ``lambda`` of the grid at once,
``W = V diag(1 / (s + lambda)) V^T X_tr^T Y_tr``, all folds batched. The chosen ``lambda`` has the
least summed squared validation error (ties: the smallest); the returned weights are refit on all
points. Computation in float64; weights come back in ``X``'s dtype.

The default grid is relative to the data's scale, ``lambda = (trace(X^T X) / m) * 10^[-8 .. 2]``
(31 points, log-spaced), so it does not depend on the units of the features.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from torch import Tensor

__all__ = ["ridge", "ridge_cv", "kfold_assignment", "default_lambdas", "RidgeFit"]


def ridge(X: Tensor, Y: Tensor, lam: float) -> Tensor:
    """Closed-form ridge weights ``(X^T X + lam I)^{-1} X^T Y``: ``X [n, m]``, ``Y [n, a]`` or
    ``[n]`` -> ``[m, a]`` or ``[m]`` (Cholesky solve, float64 inside)."""
    Xd, Yd = X.double(), Y.double()
    m = X.shape[-1]
    G = Xd.T @ Xd + float(lam) * torch.eye(m, dtype=torch.float64, device=X.device)
    rhs = Xd.T @ (Yd if Yd.dim() == 2 else Yd.unsqueeze(-1))
    L = torch.linalg.cholesky(G)
    W = torch.cholesky_solve(rhs, L)
    return (W if Y.dim() == 2 else W.squeeze(-1)).to(X.dtype)


def kfold_assignment(n: int, folds: int = 10, generator: Optional[torch.Generator] = None,
                     device: Optional[torch.device | str] = None) -> Tensor:
    """Fold of each of ``n`` points, ``[n]`` long in ``0 .. folds-1``: a random permutation (from
    ``generator``) dealt round-robin, so fold sizes differ by at most one."""
    if not 2 <= folds <= n:
        raise ValueError(f"need 2 <= folds <= n, got folds={folds}, n={n}")
    perm = torch.randperm(n, generator=generator, device=device if generator is None else generator.device)
    fold = torch.empty(n, dtype=torch.long, device=perm.device)
    fold[perm] = torch.arange(n, device=perm.device) % folds
    return fold.to(device) if device is not None else fold


def default_lambdas(X: Tensor, num: int = 31, low: float = -8.0, high: float = 2.0) -> Tensor:
    """``(trace(X^T X) / m) * logspace(low, high, num)``, float64 ``[num]``."""
    Xd = X.double()
    scale = (Xd * Xd).sum() / X.shape[-1]
    scale = scale.clamp_min(torch.finfo(torch.float64).tiny)
    return scale * torch.logspace(low, high, num, dtype=torch.float64, device=X.device)


@dataclass
class RidgeFit:
    """Result of :func:`ridge_cv`.

    Attributes:
        weight: ``[m, a]`` (or ``[m]`` for 1-D targets), refit on all points at ``lam``.
        lam: the chosen penalty.
        lambdas: the grid ``[L]`` (float64).
        cv_error: mean squared validation error per grid point ``[L]`` (per output, averaged over
            the ``a`` outputs and ``n`` points).
        folds: the fold of each point ``[n]``.
    """

    weight: Tensor
    lam: float
    lambdas: Tensor
    cv_error: Tensor
    folds: Tensor

    def predict(self, X: Tensor) -> Tensor:
        """``X [..., m]`` -> ``[..., a]`` (or ``[...]``)."""
        return X.to(self.weight.dtype) @ self.weight


def ridge_cv(X: Tensor, Y: Tensor, lambdas: Optional[Tensor] = None, folds: int = 10,
             generator: Optional[torch.Generator] = None, fold_idx: Optional[Tensor] = None) -> RidgeFit:
    """Ridge regression with ``lambda`` chosen by K-fold cross-validation.

    Args:
        X: features ``[n, m]``; Y: targets ``[n, a]`` or ``[n]``.
        lambdas: grid ``[L]`` (default :func:`default_lambdas`).
        folds: ``K`` (paper: 10).
        generator: seeds the fold assignment.
        fold_idx: an explicit fold of each point ``[n]`` (overrides ``folds``/``generator``).

    Returns:
        :class:`RidgeFit`.
    """
    n, m = X.shape
    Xd = X.double()
    Yd = Y.double() if Y.dim() == 2 else Y.double().unsqueeze(-1)  # [n, a]
    lam = default_lambdas(X) if lambdas is None else torch.as_tensor(lambdas, dtype=torch.float64,
                                                                        device=X.device).reshape(-1)
    fold = kfold_assignment(n, folds, generator, X.device) if fold_idx is None else fold_idx.long().to(X.device)
    K = int(fold.max()) + 1
    val = (fold.unsqueeze(0) == torch.arange(K, device=X.device).unsqueeze(1)).double()  # [K, n]
    G, c = Xd.T @ Xd, Xd.T @ Yd
    G_tr = G - torch.einsum("kn,ni,nj->kij", val, Xd, Xd)  # [K, m, m]
    c_tr = c - torch.einsum("kn,ni,na->kia", val, Xd, Yd)  # [K, m, a]
    s, V = torch.linalg.eigh(G_tr)  # [K, m], [K, m, m]
    s = s.clamp_min(0.0)
    Z = V.transpose(1, 2) @ c_tr  # [K, m, a]
    coef = Z.unsqueeze(1) / (s[:, None, :, None] + lam[None, :, None, None])  # [K, L, m, a]
    P = Xd.unsqueeze(0) @ V  # [K, n, m]: every point in each fold's eigenbasis
    pred = torch.einsum("knm,klma->klna", P, coef)  # [K, L, n, a]
    sq = (pred - Yd).pow(2).sum(-1)  # [K, L, n]
    err = torch.einsum("kln,kn->l", sq, val) / (n * Yd.shape[1])  # [L]
    best = int(torch.argmin(err))
    lam_best = float(lam[best])
    W = ridge(Xd, Yd if Y.dim() == 2 else Yd.squeeze(-1), lam_best).to(X.dtype)
    return RidgeFit(W, lam_best, lam, err, fold)
