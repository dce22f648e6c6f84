"""The exact MAP DP compiled (numba, float64): the segment evidence table and the Viterbi pass.

The torch path of :mod:`cst_torchrl.changepoint.oracle` is the reference (and the CUDA path);
these kernels compute the same table and the same maximisation on the CPU.

Evidence table. The return target of segment ``[j, t)`` at row ``i`` is
``R_t(i) = S_i - gamma^(t - i) S_t`` (``S`` the discounted return to the trajectory's end): for a
fixed end ``t`` a row's target does not depend on the start, so extending a segment backwards
(``j = t - 1, t - 2, ...``) appends one row ``(phi_i, R_t(i))`` with a fixed target. Each end keeps
an ``LDL^T`` factor of the augmented matrix ``[[P, b], [b^T, sum R^2]]`` (``P = A + I / s2``)
under rank-one updates (Gill, Golub, Murray, Saunders 1974, method C1): the last pivot is the
residual ``sum R^2 - b^T P^-1 b`` and ``log|P|`` grows by ``-log(alpha)`` of the first ``m``
pivots, so a segment costs ``O(m^2)`` and the table ``O(T^2 m^2)``. A block of ``LANES``
consecutive ends advances together, row by row (the same ``phi_i`` for every lane), so the inner
loops run over lanes.

Compiled on first use (``cache=True``, as ``envs/pinball/kernel.py``), with numpy's error model:
a division is the IEEE one without Python's zero check (the pivots are positive), which lets the
loops over lanes run as vector instructions; the results are the same.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

LANES = 32  # ends advanced together (the factors of a block stay in the L1/L2 cache)


@njit(cache=True, error_model="numpy")
def _extend(L, D, w, sc, m):
    """Rank-one update of every lane: ``L [m, m+1, LANES]`` (column ``k``, row ``r > k`` of the unit
    lower factor), ``D [m+1, LANES]`` (pivots), by the row ``w [m+1, LANES]`` (features, then the
    target; overwritten). ``sc[0]`` ends as each lane's ``alpha`` after the first ``m`` pivots
    (``log|P|`` grows by ``-log(alpha)``): ``sc [3, LANES]`` holds ``alpha``, then scratch. A zero row leaves ``L``
    and ``D`` exactly as they are (its ``alpha`` is 1 up to rounding)."""
    for l in range(LANES):
        sc[0, l] = 1.0
    for k in range(m):
        for l in range(LANES):
            p = w[k, l]
            dk = D[k, l]
            a = sc[0, l]
            dn = dk + a * p * p
            inv = 1.0 / dn
            sc[2, l] = p * a * inv
            sc[0, l] = dk * a * inv
            D[k, l] = dn
            sc[1, l] = p
        for r in range(k + 1, m + 1):
            for l in range(LANES):
                wr = w[r, l] - sc[1, l] * L[k, r, l]
                w[r, l] = wr
                L[k, r, l] += sc[2, l] * wr
    for l in range(LANES):
        D[m, l] += sc[0, l] * w[m, l] * w[m, l]


@njit(cache=True, error_model="numpy")
def evidence_table(phi, S, gpow, n_table, const, u, v, weight_var, out):
    """Fill ``out [T+1 (t), T+1 (j)]`` with ``log P(j, t)`` for every segment ``[j, t)``, ``j < t``
    (other entries are left as they are).

    Args:
        phi: ``[T, m]`` one model's features; S: ``[T + 1]`` discounted returns, ``S[T] = 0``.
        gpow: ``[T + 1]``, ``gamma^n``; n_table: ``[T + 1]``, ``lgamma((n + v) / 2) - (n / 2) log pi``.
        const: ``-(m / 2) log s2 + (v / 2) log u - lgamma(v / 2)``; u, v, weight_var: the prior.
    """
    T, m = phi.shape
    L = np.zeros((m, m + 1, LANES))
    D = np.empty((m + 1, LANES))
    w = np.empty((m + 1, LANES))
    logdet = np.empty(LANES)
    sc = np.empty((3, LANES))
    for t0 in range(1, T + 1, LANES):
        nl = min(LANES, T + 1 - t0)  # lanes: ends t0 .. t0 + nl - 1
        L[:] = 0.0
        D[:m] = 1.0 / weight_var
        D[m] = 0.0
        logdet[:] = -m * math.log(weight_var)
        for i in range(t0 + nl - 2, -1, -1):  # the row appended in front of every lane with t > i
            lo = max(0, i - t0 + 1)  # lanes before lo (t <= i) and from nl on get a zero row
            w[:] = 0.0
            for l in range(lo, nl):
                for r in range(m):
                    w[r, l] = phi[i, r]
                w[m, l] = S[i] - gpow[t0 + l - i] * S[t0 + l]
            _extend(L, D, w, sc, m)
            for l in range(lo, nl):
                logdet[l] -= math.log(sc[0, l])
                n = t0 + l - i
                out[t0 + l, i] = (n_table[n] + const - 0.5 * logdet[l]
                                  - 0.5 * (n + v) * math.log(max(D[m, l], 0.0) + u))


@njit(cache=True, error_model="numpy")
def viterbi(Et, logpi, log_g, log_surv, bias, arg):
    """The MAP DP over ``Et [Q, T+1 (t), T+1 (j)]``: returns ``MAP_T``; ``arg [T+1, 2]`` receives
    ``(j*, q*)`` per end. Scores as the torch path adds them, ``(((MAP_j + bias_j) + prior(t - j))
    + log pi_q) + E``, and the first maximum in ``(j, q)`` order wins, as ``torch.argmax``.

    Args:
        logpi: ``[Q]``; log_g, log_surv: ``[T + 1]`` ``log g(l)``, ``log(1 - G(l - 1))`` (the last
            segment's); bias: ``[T + 1]``, ``bias[0] = 0``.
    """
    Q, T = Et.shape[0], Et.shape[1] - 1
    best = np.empty(T + 1)
    best[0] = 0.0
    for t in range(1, T + 1):
        prior_len = log_surv if t == T else log_g
        top, bj, bq = -np.inf, 0, 0
        for j in range(t):
            base = best[j] + bias[j] + prior_len[t - j]
            for q in range(Q):
                s = base + logpi[q] + Et[q, t, j]
                if s > top:
                    top, bj, bq = s, j, q
        best[t] = top
        arg[t, 0] = bj
        arg[t, 1] = bq
    return best[T]
