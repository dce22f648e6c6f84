"""Exact offline MAP segmentation by dynamic programming: the test oracle, and the detector's exact mode.

With a geometric length prior the MAP segmentation is an optimal partition (docs/algorithm.md, "Exact oracle"):
``MAP_t = max_{j < t, q} MAP_j + b_j + log g(t - j) + log pi(q) + log P(j, t, q)``, the last segment
scored with ``log(1 - G(l - 1))`` instead of ``log g(l)``, and ``b_j`` the alignment bias at the
changepoint state ``x_{j-1}`` (``b_0 = 0``). With a motor abstraction per step, a segment may not
span a switch and takes only the models of its motor abstraction, as the online detector does.

Every segment's statistics come from prefix sums, so the evidence of all ``T (T + 1) / 2``
segments is one batched Cholesky per model and chunk of ends. The return target of segment
``[j, t)`` at step ``i`` is ``R_t(i) = S_i - gamma^(t - i) S_t`` with ``S`` the discounted return to
the trajectory's end, so ``b = sum_i R_t(i) phi_i`` and ``sum_i R_t(i)^2`` are differences of
(discounted) prefix sums. Their rounding is far below any preset prior's ridge (scores agree with
per-segment sums to 1e-9 nats at ``s2 = 1e4``); a segment whose difference of prefix sums is not
positive-definite under a very broad prior is summed from its own data.

``backend="numba"`` (what ``"auto"`` takes for CPU tensors) computes the same table and DP with
the compiled kernels of :mod:`cst_torchrl.changepoint._oracle_kernel`: each segment's statistics by
rank-one updates of a factor instead of prefix sums (``O(T^2 m^2)``, no positive-definiteness to
lose), the DP with the same scores and tie-breaking. ``"torch"`` is the reference, and the CUDA path.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import torch
from torch import Tensor

from cst_torchrl.basis import Model
from cst_torchrl.changepoint import _oracle_kernel
from cst_torchrl.changepoint._backend import choose_backend
from cst_torchrl.regression import EvidencePrior, discounted_returns, guarded_cholesky

__all__ = ["exact_map_segmentation", "map_path", "segment_log_evidence_table", "segment_terms"]


def _prefix(x: Tensor) -> Tensor:
    """``[T, ...] -> [T + 1, ...]``: sums over ``i < t``."""
    return torch.cat([x.new_zeros((1, *x.shape[1:])), x.cumsum(0)])


def _discounted_prefix(x: Tensor, gamma: float) -> Tensor:
    """``D[t] = sum_{i < t} gamma^(t - i) x_i``, ``[T, ...] -> [T + 1, ...]`` (no powers formed)."""
    out = [x.new_zeros(x.shape[1:])]
    for i in range(x.shape[0]):
        out.append(gamma * (out[-1] + x[i]))
    return torch.stack(out)


def segment_terms(
    models: list[Model], observation: Tensor, y: Tensor, gamma: float, weight_var: float,
    motor: Tensor | None = None, chunk: int = 32768,
) -> list[tuple[Tensor, ...]]:
    """Per model, for every segment ``[j, t)`` it may take (``motor [T]``: no switch inside, the
    model's motor abstraction): ``(j, t, log|P|, resid, n)``, ``[K]`` each, with ``P = A + I / s2``
    and ``resid = sum R^2 - b^T P^-1 b``; the evidence under any noise prior ``(u, v)`` follows
    from these without another factorisation (:meth:`EvidencePrior.log_evidence`).

    ``y`` are rewards (return target with discount ``gamma``; ``gamma = 0`` is a direct target).
    ``chunk`` bounds the segments factorised at once.
    """
    T, dt, dev = observation.shape[0], observation.dtype, observation.device
    S = torch.cat([discounted_returns(y, gamma), y.new_zeros(1)])  # [T + 1], S_T = 0
    jj, tt = torch.triu_indices(T + 1, T + 1, offset=1, device=dev)  # every segment [j, t)
    n = tt - jj
    decay = torch.as_tensor(gamma, dtype=dt, device=dev) ** n  # gamma^(t - j)
    PS2 = _prefix(S[:T] ** 2)
    if gamma == 1.0:
        DS, D1 = _prefix(S[:T]), torch.arange(T + 1, dtype=dt, device=dev)
        c_cross, c_sq = DS[tt] - DS[jj], (D1[tt] - D1[jj])
    else:
        DS = _discounted_prefix(S[:T], gamma)
        D1 = _discounted_prefix(torch.ones(T, dtype=dt, device=dev), gamma * gamma)
        c_cross, c_sq = DS[tt] - decay * DS[jj], D1[tt] - decay * decay * D1[jj]
    c = PS2[tt] - PS2[jj] - 2 * S[tt] * c_cross + S[tt] ** 2 * c_sq
    run_start = _run_starts(motor, T)
    out = []
    for model in models:
        ok = torch.ones_like(jj, dtype=torch.bool)
        if motor is not None:
            ok = run_start[tt - 1] <= jj
            if model.abstraction.motor is not None:
                ok &= motor[jj] == model.abstraction.motor
        phi = model.features(observation)
        m = phi.shape[-1]
        PA = _prefix(phi.unsqueeze(-1) * phi.unsqueeze(-2))
        Pb = _prefix(S[:T, None] * phi)
        Dphi = _prefix(phi) if gamma == 1.0 else _discounted_prefix(phi, gamma)
        eye = torch.eye(m, dtype=dt, device=dev) / weight_var
        idx = torch.nonzero(ok).squeeze(-1)
        logdet, resid = torch.empty(idx.numel(), dtype=dt, device=dev), torch.empty(idx.numel(), dtype=dt, device=dev)
        for lo in range(0, idx.numel(), chunk):
            k = idx[lo : lo + chunk]
            j, t = jj[k], tt[k]
            d = decay[k, None] if gamma != 1.0 else 1.0
            b = Pb[t] - Pb[j] - S[t, None] * (Dphi[t] - d * Dphi[j])
            A = PA[t] - PA[j]
            chol, info = torch.linalg.cholesky_ex(A + eye)
            for r in torch.nonzero(info).flatten().tolist():  # rounding of the prefix sums, with a broad
                x = phi[j[r] : t[r]]                           # prior on a near-singular A: sum directly
                chol[r] = guarded_cholesky(x.T @ x + eye, 1.0 / weight_var)
            logdet[lo : lo + chunk] = 2.0 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)
            resid[lo : lo + chunk] = c[k] - (b * torch.cholesky_solve(b.unsqueeze(-1), chol).squeeze(-1)).sum(-1)
        out.append((jj[idx], tt[idx], logdet, resid, n[idx]))
    return out


def segment_log_evidence_table(
    models: list[Model], observation: Tensor, y: Tensor, gamma: float, prior: EvidencePrior,
    motor: Tensor | None = None, backend: str = "auto",
) -> Tensor:
    """``E[j, t, q] = log P(j, t, q)`` for data ``j..t-1``, ``[T+1, T+1, Q]`` (``-inf`` where ``t <= j``,
    or where ``motor [T]`` switches inside ``j..t-1`` or differs from model ``q``'s). ``backend``:
    ``"torch"``, ``"numba"`` (float64 on the CPU; a view of a ``[Q, T+1 (t), T+1 (j)]`` array) or
    ``"auto"`` (numba for float64 CPU tensors)."""
    if choose_backend(backend, observation.device, observation.dtype) == "numba":
        return _numba_table(models, observation, y, gamma, prior, motor)
    terms = segment_terms(models, observation, y, gamma, prior.weight_var, motor)
    return _table(terms, models, prior, observation.shape[0])


def _numba_table(models: list[Model], observation: Tensor, y: Tensor, gamma: float, prior: EvidencePrior,
                 motor: Tensor | None) -> Tensor:
    """:func:`segment_log_evidence_table` by :func:`_oracle_kernel.evidence_table`, model by model.
    With a motor abstraction, a segment lies inside one run of it and takes only that run's models,
    so the table is made run by run, for the models the run allows: the same entries (a segment's
    evidence is the same sequence of rank-one updates of its own rows whichever ends share its
    block of lanes), in ``sum_runs L^2`` instead of ``T^2`` per model (uBot's demonstrations: a
    fifth of the work)."""
    T = observation.shape[0]
    S = torch.cat([discounted_returns(y, gamma), y.new_zeros(1)]).numpy()
    gpow, n_table = _count_tables(T, float(gamma), float(prior.v))
    Et = np.full((len(models), T + 1, T + 1), -np.inf)
    runs = [(0, T, None)] if motor is None else _runs(motor, T)
    for q, model in enumerate(models):
        phi = np.ascontiguousarray(model.features(observation).numpy())
        m = phi.shape[1]
        const = -0.5 * m * math.log(prior.weight_var) + 0.5 * prior.v * math.log(prior.u) - math.lgamma(0.5 * prior.v)
        want = model.abstraction.motor
        for a, b, mu in runs:
            if mu is not None and want is not None and want != mu:
                continue
            if (a, b) == (0, T):
                _oracle_kernel.evidence_table(phi, S, gpow, n_table, const, prior.u, prior.v, prior.weight_var, Et[q])
                continue
            block = np.full((b - a + 1, b - a + 1), -np.inf)  # segments [j, t) with a <= j < t <= b
            _oracle_kernel.evidence_table(np.ascontiguousarray(phi[a:b]), np.ascontiguousarray(S[a : b + 1]), gpow,
                                          n_table, const, prior.u, prior.v, prior.weight_var, block)
            Et[q, a + 1 : b + 1, a : b + 1] = block[1:]
    return torch.from_numpy(Et).permute(2, 1, 0)


def _runs(motor: Tensor, T: int) -> list[tuple[int, int, int]]:
    """``[(start, end, motor), ...]``: the runs of equal motor abstraction of ``motor [T]``, ``end`` exclusive."""
    if motor.shape != (T,):
        raise ValueError(f"motor must be [T] = [{T}], got {tuple(motor.shape)}")
    cuts = (torch.nonzero(motor[1:] != motor[:-1]).flatten() + 1).tolist()
    bounds = [0, *cuts, motor.shape[0]]
    return [(a, b, int(motor[a])) for a, b in zip(bounds[:-1], bounds[1:])]


def _table(terms, models: list[Model], prior: EvidencePrior, T: int) -> Tensor:
    """The evidence table ``[T+1, T+1, Q]`` from :func:`segment_terms` under ``prior``'s ``(u, v)``."""
    logdet = terms[0][2]
    E = torch.full((T + 1, T + 1, len(models)), -math.inf, dtype=logdet.dtype, device=logdet.device)
    for q, (j, t, logdet, resid, n) in enumerate(terms):
        E[j, t, q] = prior.log_evidence(logdet, resid, n, models[q].num_features)
    return E


def _run_starts(motor: Tensor | None, T: int) -> Tensor | None:
    """``[T]``: the first index of the motor run each step belongs to."""
    if motor is None:
        return None
    if motor.shape != (T,):
        raise ValueError(f"motor must be [T] = [{T}], got {tuple(motor.shape)}")
    new = torch.ones(T, dtype=torch.bool, device=motor.device)
    new[1:] = motor[1:] != motor[:-1]
    return torch.cummax(torch.where(new, torch.arange(T, device=motor.device), 0), 0).values


def exact_map_segmentation(
    models: list[Model], observation: Tensor, y: Tensor, *, gamma: float = 1.0,
    expected_length: float = 100.0, prior: EvidencePrior = EvidencePrior(),
    motor: Tensor | None = None, log_bias: Tensor | None = None, backend: str = "auto",
) -> tuple[list[tuple[int, int]], float]:
    """The MAP segmentation of one trajectory: ``[(start, model), ...]`` and its log-probability.

    Args:
        observation: ``[T, D]``; y: ``[T]`` rewards (or a direct target with ``gamma = 0``).
        motor: ``[T]`` integer motor abstraction per step (see ``ChangepointDetector.segment``).
        log_bias: ``[T]`` alignment log-pdf at each data index (``AlignmentBias.log_pdf``): a
            segment starting at ``j > 0`` adds ``log_bias[j - 1]``, the pdf at the changepoint state.
        backend: ``"torch"``, ``"numba"`` (the compiled table and DP, CPU only) or ``"auto"``
            (numba for CPU tensors).
    """
    T, dev = observation.shape[0], observation.device
    obs, y = observation.double(), y.double()
    backend = choose_backend(backend, dev)
    motor = None if motor is None else torch.as_tensor(motor, device=dev).long()
    if motor is not None:
        fits = torch.zeros(T, dtype=torch.bool, device=dev)
        for m in models:
            fits |= motor == m.abstraction.motor if m.abstraction.motor is not None else True
        if not fits.all():
            t = int(torch.nonzero(~fits)[0])
            raise ValueError(f"no model fits motor abstraction {int(motor[t])} (step {t})")
    E = segment_log_evidence_table(models, obs, y, gamma, prior, motor, backend)
    return map_path(E, models, expected_length, log_bias, backend)


def map_path(E: Tensor, models: list[Model], expected_length: float,
             log_bias: Tensor | None = None, backend: str = "auto") -> tuple[list[tuple[int, int]], float]:
    """The DP over an evidence table ``E [T+1, T+1, Q]``: the MAP ``[(start, model), ...]`` and its
    log-probability (length prior, model priors, alignment bias; see the module docstring).
    ``backend``: ``"torch"``, ``"numba"`` (:func:`_oracle_kernel.viterbi`, the same scores and
    tie-breaking) or ``"auto"`` (numba for a float64 CPU table)."""
    T, dev = E.shape[0] - 1, E.device
    f64 = dict(dtype=torch.float64, device=dev)
    priors = tuple(float(m.prior) for m in models)
    logpi, log_g, log_surv = (_cpu_priors(priors, T, expected_length) if dev.type == "cpu"
                              else _priors(priors, T, expected_length, dev))
    bias = torch.zeros(T + 1, **f64)
    if log_bias is not None:
        bias[1:] = torch.as_tensor(log_bias, **f64)
    if choose_backend(backend, dev, E.dtype) == "numba":
        arg = np.zeros((T + 1, 2), dtype=np.int64)
        Et = np.ascontiguousarray(E.permute(2, 1, 0).numpy())  # no copy for the numba table's own view
        log_prob = _oracle_kernel.viterbi(Et, *(x.numpy() for x in (logpi, log_g, log_surv, bias)), arg)
        arg = arg.tolist()
    else:
        arg, log_prob = _viterbi_torch(E, logpi, log_g, log_surv, bias)
    path, t = [], T
    while t > 0:
        j, q = arg[t]
        path.append((j, q))
        t = j
    return path[::-1], float(log_prob)


def _priors(priors: tuple[float, ...], T: int, expected_length: float, device) -> tuple[Tensor, Tensor, Tensor]:
    """``log pi [Q]``, ``log g(l)`` and ``log(1 - G(l - 1))`` ``[T + 1]`` (float64, on ``device``)."""
    pri = torch.tensor(priors, dtype=torch.float64, device=device)
    logpi = torch.log(pri / pri.sum())
    p = 1.0 / expected_length
    l = torch.arange(T + 1, dtype=torch.float64, device=device)
    log_g = (l - 1) * math.log1p(-p) + math.log(p)  # log g(l)
    log_surv = (l - 1) * math.log1p(-p)  # log(1 - G(l - 1))
    return logpi, log_g, log_surv


@functools.lru_cache(maxsize=64)
def _cpu_priors(priors: tuple[float, ...], T: int, expected_length: float) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`_priors` on the CPU, made once per ``(priors, T, k)``: a demonstration set's
    trajectories share them (read only)."""
    return _priors(priors, T, expected_length, "cpu")


@functools.lru_cache(maxsize=64)
def _count_tables(T: int, gamma: float, v: float) -> tuple[np.ndarray, np.ndarray]:
    """``gamma^n`` and ``lgamma((n + v) / 2) - (n / 2) log pi`` for ``n = 0..T`` (made once per ``(T, gamma, v)``)."""
    n = torch.arange(T + 1, dtype=torch.float64)
    gpow = (torch.as_tensor(gamma, dtype=torch.float64) ** n).numpy()
    n_table = (torch.lgamma(0.5 * (n + v)) - 0.5 * n * math.log(math.pi)).numpy()
    return gpow, n_table  # read only by the kernel


def _viterbi_torch(E: Tensor, logpi: Tensor, log_g: Tensor, log_surv: Tensor,
                   bias: Tensor) -> tuple[list[tuple[int, int]], Tensor]:
    """The DP's forward pass in torch: ``(j*, q*)`` per end ``[T + 1]`` and ``MAP_T`` (the arguments
    as :func:`_oracle_kernel.viterbi`'s, ``E [T+1, T+1, Q]``)."""
    T, dev = E.shape[0] - 1, E.device
    best = torch.full((T + 1,), -math.inf, dtype=torch.float64, device=dev)
    best[0] = 0.0
    arg: list[tuple[int, int]] = [(0, 0)] * (T + 1)
    for t in range(1, T + 1):
        lengths = t - torch.arange(t, device=dev)
        prior_len = log_surv[lengths] if t == T else log_g[lengths]
        scores = (best[:t] + bias[:t] + prior_len)[:, None] + logpi[None] + E[:t, t]  # [t, Q]
        flat = int(torch.argmax(scores))
        best[t] = scores.flatten()[flat]
        arg[t] = divmod(flat, E.shape[2])
    return arg, best[T]
