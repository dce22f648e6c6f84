"""Bayesian linear regression: sufficient statistics and the segment evidence (paper eq. 3, 4).

Model of one segment of ``n`` points with ``m`` features ``phi`` and target ``y`` (the return):
``y = w . phi + eps``, ``eps ~ N(0, sigma^2)``, ``w ~ N(0, sigma^2 s2 I)``,
``sigma^2 ~ InvGamma(v/2, u/2)``. With ``A = sum phi phi^T``, ``b = sum y phi``, ``S = sum y^2``,
``P = A + I / s2`` and ``Y = S - b^T P^{-1} b``::

    log P(data) = -(n/2) log pi - (m/2) log s2 - (1/2) log|P| + (v/2) log u
                  - ((n+v)/2) log(Y + u) + lnGamma((n+v)/2) - lnGamma(v/2)

The paper writes ``s2`` as ``delta`` with ``D = delta^-1 I``; its PinBall value ``delta = 1e-4`` is
read here as a ridge of ``1e-4`` on ``A``, i.e. ``weight_var = s2 = 1e4`` (docs/algorithm.md, "Segment evidence").

Return target (paper Figure 9): ``R_i`` is the discounted return from step ``i`` to the segment's
end, updated incrementally from rewards with the traces ``z``, ``c``, ``e``. A direct target
``y_t`` is the special case ``gamma = 0`` with ``r_t = y_t``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import torch
from torch import Tensor

__all__ = ["EvidencePrior", "SufficientStats", "discounted_returns", "guarded_cholesky", "posterior_solve", "window_stats"]


@dataclass(frozen=True)
class EvidencePrior:
    """Conjugate prior of the segment model.

    Args:
        weight_var: ``s2``, prior variance of each weight in units of the noise variance
            (the paper's ``delta``; default ``1e4`` = the paper's ``delta = 1e-4`` read as a ridge).
        u, v: inverse-gamma prior of the noise variance, ``InvGamma(v/2, u/2)``. ``u`` floors the
            residual: a segment's residual sum of squares well below ``u`` is not told apart from
            a perfect fit. Defaults ``u = 1``, ``v = 1`` suit targets of unit-ish noise; for PinBall
            returns (|R| up to 1e4, noise from bounces) the configs set their own.
    """

    weight_var: float = 1e4
    u: float = 1.0
    v: float = 1.0

    def __post_init__(self) -> None:
        if not (self.weight_var > 0 and self.u > 0 and self.v > 0):
            raise ValueError("EvidencePrior: weight_var, u and v must be positive")

    @classmethod
    def fit(cls, stats: "SufficientStats", log_weights: Tensor, v: float) -> "EvidencePrior":
        """The data-set prior by empirical Bayes: the ``weight_var`` and noise variance ``u / v``
        (``v`` given: the noise prior's strength, in points) that maximise the marginal likelihood
        ``sum_w log sum_q exp(log_weights_q + log P(window_w | q))`` of windows ``stats`` (batch
        ``[W, Q]``: each window under each model, features zero-padded to a common ``m``), on a log
        grid (:data:`FIT_GRID`) and a finer one around its best point. ``u / v`` is fitted in units of
        the targets' mean square, so scaling the targets by ``c`` scales ``u`` by ``c^2`` and leaves
        ``weight_var``: the same segmentation (docs/deviations.md, item 30)."""
        if not all(bool(torch.isfinite(x).all()) for x in (stats.A, stats.b, stats.S)):
            raise ValueError("EvidencePrior.fit: the data have a NaN or infinite value; give finite data")
        if not v > 0:
            raise ValueError(f"EvidencePrior.fit: v must be positive, got {v}")
        n = stats.n.to(stats.S.dtype)
        scale = float(stats.S[:, 0].sum() / n[:, 0].sum())  # the targets' mean square
        if not (scale > 0 and math.isfinite(scale)):
            raise ValueError(f"EvidencePrior.fit: the targets' mean square is {scale} (all zero or not finite); give a prior")
        lam, vec = torch.linalg.eigh(stats.A.double())
        lam = lam.clamp_min(0.0)
        proj = (vec.transpose(-1, -2) @ stats.b.double().unsqueeze(-1)).squeeze(-1) ** 2 / scale  # [W, Q, m]
        S = stats.S.double() / scale
        lw = torch.as_tensor(log_weights, dtype=torch.float64)

        def total(log_s2: Tensor, log_noise: Tensor) -> Tensor:  # [G1], [G2] -> [G1, G2]
            out = torch.empty(len(log_s2), len(log_noise), dtype=torch.float64)
            u = v * 10.0 ** log_noise[:, None, None]
            for i, ls in enumerate(log_s2.tolist()):
                d = lam + 10.0 ** -ls  # eigenvalues of P = A + I / s2
                logdet, resid = torch.log(d).sum(-1), S - (proj / d).sum(-1)
                ev = _log_evidence(logdet, resid, n, lam.shape[-1], 10.0 ** ls, u, v)  # [G2, W, Q]
                out[i] = torch.logsumexp(ev + lw, -1).sum(-1)
            return out

        (s_lo, s_hi), (u_lo, u_hi), step = FIT_GRID
        grid_s2, grid_u = _arange(s_lo, s_hi, step), _arange(u_lo, u_hi, step)
        for _ in range(2):  # the coarse grid, then a grid of a tenth of its step around its best point
            k = int(total(grid_s2, grid_u).argmax())
            ls, lu = float(grid_s2[k // len(grid_u)]), float(grid_u[k % len(grid_u)])
            grid_s2 = _arange(max(s_lo, ls - step), min(s_hi, ls + step), step / 10)
            grid_u = _arange(max(u_lo, lu - step), min(u_hi, lu + step), step / 10)
        return cls(10.0 ** ls, v * 10.0 ** lu * scale, v)

    def log_evidence(self, logdet_p: Tensor, resid: Tensor, n: Tensor, m: int | Tensor) -> Tensor:
        """Eq. 3 in log form from ``log|P|``, ``Y`` and ``n`` (all broadcastable)."""
        return _log_evidence(logdet_p, resid, n, m, self.weight_var, self.u, self.v)


#: The data-set prior's grid (:meth:`EvidencePrior.fit`): log10 ``weight_var`` in ``[-2, 10]``, log10 of
#: the noise variance ``u / v`` over the targets' mean square in ``[-10, 2]``, step 0.5 (then 0.05 around the best point).
#: The bounds keep the posterior solves well conditioned: ``weight_var <= 1e10`` bounds ``P^-1``, and
#: ``u / v`` at least ``1e-10`` of the mean square stays above the rounding of the residual of long
#: segments; a fit on a bound means noise-free targets (``u``) or a constant one (``weight_var``).
FIT_GRID = ((-2.0, 10.0), (-10.0, 2.0), 0.5)

#: The data-set prior's windows and strength (``ChangepointDetector.prior_for``): windows of
#: ``FIT_WINDOW k`` steps (``k``: the expected segment length) and ``v = FIT_STRENGTH`` times their
#: mean number of points, so a segment shorter than ``v`` cannot claim a noise much below the fitted
#: one (docs/deviations.md, item 30; measured in ``benchmarks/bench_prior.py``).
FIT_WINDOW, FIT_STRENGTH = 1.5, 0.25


def _arange(lo: float, hi: float, step: float) -> Tensor:
    return torch.linspace(lo, hi, max(1, int(round((hi - lo) / step)) + 1), dtype=torch.float64)


def _log_evidence(logdet_p: Tensor, resid: Tensor, n: Tensor, m, s2, u, v: float) -> Tensor:
    """Eq. 3 (module docstring); ``s2``, ``u``: floats or tensors that broadcast with the rest."""
    log_s2, log_u = (torch.log(x) if isinstance(x, Tensor) else math.log(x) for x in (s2, u))
    n = n.to(logdet_p.dtype)
    m = torch.as_tensor(m, dtype=logdet_p.dtype, device=logdet_p.device)
    half_nv = 0.5 * (n + v)
    return (
        -0.5 * n * math.log(math.pi)
        - 0.5 * m * log_s2
        - 0.5 * logdet_p
        + 0.5 * v * log_u
        - half_nv * torch.log(resid.clamp_min(0.0) + u)
        + torch.lgamma(half_nv)
        - math.lgamma(0.5 * v)
    )


def window_stats(features: Callable[[Tensor], Tensor], observations: Sequence[Tensor], targets: Sequence[Tensor],
                 gamma: float, length: int) -> "SufficientStats":
    """The statistics of fixed-length windows under every model, batch ``[W, Q]``: each trajectory
    (``observations[k] [T_k, D]``, ``targets[k] [T_k]``) cut into windows of ``length`` steps (its
    last one shorter), a window's target its return to the window's end (discount ``gamma``; 0: the
    targets themselves); ``features`` maps ``[T, D]`` to ``[T, Q, m]`` (the detector's)."""
    A, b, S, n = [], [], [], []
    for obs, r in zip(observations, targets):
        T = r.shape[0]
        L = max(1, min(int(length), T))
        K, pad = -(-T // L), -(-T // L) * L - T
        phi = features(obs)
        phi = torch.nn.functional.pad(phi, (0, 0, 0, 0, 0, pad)).reshape(K, L, *phi.shape[1:])  # [K, L, Q, m]
        y = discounted_returns(torch.nn.functional.pad(r.to(phi.dtype), (0, pad)).reshape(K, L), gamma)  # padding: 0
        A.append(torch.einsum("klqi,klqj->kqij", phi, phi))
        b.append(torch.einsum("klqi,kl->kqi", phi, y))
        S.append((y * y).sum(-1)[:, None].expand(K, phi.shape[2]))
        count = torch.full((K,), L, dtype=torch.long)
        count[-1] = T - (K - 1) * L
        n.append(count[:, None].expand(K, phi.shape[2]))
    if not A:
        raise ValueError("window_stats: no trajectory")
    return SufficientStats(torch.cat(A), torch.cat(b), torch.cat(S), torch.cat(n))


def discounted_returns(reward: Tensor, gamma: float, block: int = 256) -> Tensor:
    """``R_i = sum_{k >= i} gamma^(k-i) r_k`` over the last dimension (``[..., n] -> [..., n]``).

    Blocks of ``block`` steps are done as one triangular matrix product each, the carry between
    blocks by a short loop (``n / block`` iterations), so ``gamma^k`` never under- or overflows.
    """
    n = reward.shape[-1]
    if gamma == 1.0:
        return reward.flip(-1).cumsum(-1).flip(-1)
    idx = torch.arange(min(block, max(n, 1)), device=reward.device)
    lag = (idx.unsqueeze(0) - idx.unsqueeze(1)).to(reward.dtype)  # [i, k] = k - i
    tri = torch.where(lag >= 0, torch.as_tensor(gamma, dtype=reward.dtype) ** lag.clamp_min(0), 0.0)
    out = torch.empty_like(reward)
    carry = torch.zeros_like(reward[..., :1])  # return from the start of the next block
    for hi in range(n, 0, -block):
        lo = max(0, hi - block)
        w = hi - lo
        t = tri[:w, :w]
        out[..., lo:hi] = reward[..., lo:hi] @ t.T + carry * (gamma ** (w - idx[:w]).to(reward.dtype))
        carry = out[..., lo:lo + 1]
    return out


@dataclass
class SufficientStats:
    """Sufficient statistics of one (or a batch of) segment(s): ``A [..., m, m]``, ``b [..., m]``,
    ``S [...]`` (sum of squared targets), ``n [...]`` (number of points)."""

    A: Tensor
    b: Tensor
    S: Tensor
    n: Tensor

    @property
    def num_features(self) -> int:
        return self.b.shape[-1]

    @classmethod
    def from_targets(cls, phi: Tensor, y: Tensor) -> "SufficientStats":
        """Statistics of explicit data ``phi [n, m]``, ``y [n]``."""
        return cls(phi.T @ phi, phi.T @ y, (y * y).sum(), torch.tensor(phi.shape[0], dtype=torch.long))

    @classmethod
    def from_rewards(cls, phi: Tensor, reward: Tensor, gamma: float) -> "SufficientStats":
        """Statistics with the return target ``R_i`` (to the segment's end) built from rewards."""
        return cls.from_targets(phi, discounted_returns(reward, gamma))

    def __add__(self, other: "SufficientStats") -> "SufficientStats":
        """The statistics of the union of two segments under one model (merging)."""
        return SufficientStats(self.A + other.A, self.b + other.b, self.S + other.S, self.n + other.n)

    def block_diag(self, other: "SufficientStats") -> "SufficientStats":
        """Two segments as separate models: ``2m`` features, each group zero on the other's data."""
        return SufficientStats(
            torch.block_diag(self.A, other.A),
            torch.cat([self.b, other.b]),
            self.S + other.S,
            self.n + other.n,
        )

    def log_evidence(self, prior: EvidencePrior) -> Tensor:
        """Eq. 3 by a Cholesky factorisation of ``P = A + I / s2`` (batched over leading dims;
        :func:`posterior_solve`)."""
        return prior.log_evidence(*self.terms(prior), self.n, self.num_features)

    def terms(self, prior: EvidencePrior) -> tuple[Tensor, Tensor]:
        """``(log|P|, resid)`` with ``P = A + I / s2`` and ``resid = S - b^T P^-1 b``: what eq. 3
        needs of the data. Two groups of features that are zero on each other's data (the
        block-diagonal model of :meth:`block_diag`) have the sums of their groups' terms."""
        logdet, sol = posterior_solve(self.A, self.b, prior.weight_var)
        return logdet, self.S - (self.b * sol).sum(-1)

    def weights(self, prior: EvidencePrior) -> Tensor:
        """Posterior mean weights ``P^{-1} b`` (a least-squares value fit of the segment), ``[..., m]``:
        by LU (the options' least-squares start has always had these numbers), and where ``P`` is
        singular in floating point by :func:`posterior_solve`'s guarded solve."""
        m = self.b.shape[-1]
        P = self.A + torch.eye(m, dtype=self.A.dtype, device=self.A.device) / prior.weight_var
        sol, info = torch.linalg.solve_ex(P, self.b.unsqueeze(-1))
        sol = sol.squeeze(-1)
        bad = (info != 0) | ~torch.isfinite(sol).all(-1)
        if bool(bad.any()):
            sol = torch.where(bad.unsqueeze(-1), posterior_solve(self.A, self.b, prior.weight_var)[1], sol)
        return sol

    def to_dict(self) -> dict[str, Tensor]:
        return {"A": self.A, "b": self.b, "S": self.S, "n": self.n}


def posterior_solve(A: Tensor, b: Tensor, weight_var: float) -> tuple[Tensor, Tensor]:
    """``(log|P|, P^-1 b)`` with ``P = A + I / s2`` (``A [..., m, m]``, ``b [..., m]``) by a Cholesky
    factor; where ``P`` is not positive definite in floating point (a near-singular ``A`` under a
    broad prior), by the eigenvalues of ``A`` floored at 0, so ``P``'s at ``1 / s2``, their exact
    lower bound. Never a factorisation failure on finite input."""
    m = b.shape[-1]
    P = A + torch.eye(m, dtype=A.dtype, device=A.device) / weight_var
    chol, info = torch.linalg.cholesky_ex(P)
    logdet = 2.0 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)
    sol = torch.cholesky_solve(b.unsqueeze(-1), chol).squeeze(-1)
    bad = (info != 0).reshape(-1)
    if bad.any():
        logdet, sol = logdet.reshape(-1).clone(), sol.reshape(-1, m).clone()
        lam, vec = torch.linalg.eigh(A.reshape(-1, m, m)[bad])
        d = lam.clamp_min(0.0) + 1.0 / weight_var
        proj = (vec.transpose(-1, -2) @ b.reshape(-1, m)[bad].unsqueeze(-1)).squeeze(-1)
        logdet[bad] = torch.log(d).sum(-1)
        sol[bad] = (vec @ (proj / d).unsqueeze(-1)).squeeze(-1)
        logdet, sol = logdet.reshape(b.shape[:-1]), sol.reshape(b.shape)
    return logdet, sol


def guarded_cholesky(M: Tensor, floor: float) -> Tensor:
    """The Cholesky factor of symmetric ``M [..., m, m]`` whose eigenvalues are at least ``floor`` in
    exact arithmetic (``A + I / s2``: ``1 / s2``); where rounding makes it fail, of ``M`` with its
    eigenvalues floored at ``floor`` (and at ``m`` ulps of its largest), so it never fails on
    finite input."""
    chol, info = torch.linalg.cholesky_ex(M)
    bad = (info != 0).reshape(-1)
    if bad.any():
        m = M.shape[-1]
        chol = chol.reshape(-1, m, m).clone()
        lam, vec = torch.linalg.eigh(M.reshape(-1, m, m)[bad])
        low = torch.clamp(lam.abs().amax(-1, keepdim=True) * m * torch.finfo(M.dtype).eps, min=floor)
        fixed = (vec * torch.maximum(lam, low).unsqueeze(-2)) @ vec.transpose(-1, -2)
        chol[bad] = torch.linalg.cholesky(0.5 * (fixed + fixed.transpose(-1, -2)))
        chol = chol.reshape(M.shape)
    return chol
