"""The online MAP recursion compiled (numba, float64): every particle of every trajectory, step by step.

The torch path (:mod:`cst_torchrl.changepoint.blocks`) is the reference and the CUDA path; this
kernel makes the same recursion, draw for draw, on the CPU (the driver is
:class:`cst_torchrl.changepoint.compiled.CompiledRecursion`).

A particle holds ``P = A + I / s2`` as a unit lower factor and pivots, ``P = L D L^T``, and the
traces of Figure 9 as ``vz = L^-1 z`` and ``vb = L^-1 b``. A row ``phi`` is a rank-one update
(Gill, Golub, Murray, Saunders 1974, method C1): it gives ``L' = L Lt`` with ``Lt[r, k] = p_r beta_k``
(``p = L^-1 phi``), so ``z <- gamma z + phi`` and ``b <- b + r z`` map to ``vz``, ``vb`` by one
``O(m)`` solve with ``Lt``; ``b^T P^-1 b = sum vb^2 / D`` and ``log|P|`` grows by ``-log(alpha)``.
A step costs ``O(m^2)`` a particle. The slots of a trajectory are the innermost axis of every
array (``[..., K]``), so the loops over particles run over contiguous memory.

Slots are compact: the live particles of a trajectory are its first ``count``, in creation
(changepoint-time) order, as the torch path keeps them; a resampling keeps the survivors' order.
Columns of the float state ``fs [5, K]``: ``logMAP_j``, ``log|P|``, ``S``, ``c``, ``e``.
Compiled on first use (``cache=True``) with numpy's error model, as ``_oracle_kernel``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_PREV, _LOGDET, _S, _C, _E = range(5)


@njit(cache=True, error_model="numpy")
def _update(L, D, vz, vb, w, scratch, gamma, r, count):
    """One row for the slots ``0..count-1``: ``P <- P + w w^T`` (method C1) on ``L [m, m, K]``
    (column ``c``, row ``r > c``) and the pivots ``D [m, K]``, the traces ``vz``, ``vb [m, K]``
    with it (``Lt y = x`` is ``y_c = x_c - p_c sum_{s < c} beta_s y_s``, done column by column).
    The row ``w [m, K]`` is overwritten; ``scratch [6, K]`` ends with ``alpha`` in row 0 and
    ``b^T P^-1 b`` in row 1."""
    m = D.shape[0]
    a, quad, s1, s2, pk, bk = scratch[0], scratch[1], scratch[2], scratch[3], scratch[4], scratch[5]
    for k in range(count):
        a[k], quad[k], s1[k], s2[k] = 1.0, 0.0, 0.0, 0.0
    for c in range(m):
        for k in range(count):
            p = w[c, k]
            dc = D[c, k]
            al = a[k]
            dn = dc + al * p * p
            inv = 1.0 / dn
            beta = p * al * inv
            a[k] = dc * al * inv
            D[c, k] = dn
            y1 = gamma * vz[c, k] + p - p * s1[k]
            y2 = vb[c, k] - p * s2[k]
            s1[k] += beta * y1
            s2[k] += beta * y2
            vz[c, k] = y1
            vb[c, k] = y2 + r * y1
            quad[k] += vb[c, k] * vb[c, k] * inv
            pk[k], bk[k] = p, beta
        for row in range(c + 1, m):
            for k in range(count):
                wr = w[row, k] - pk[k] * L[c, row, k]
                w[row, k] = wr
                L[c, row, k] += bk[k] * wr


@njit(cache=True, error_model="numpy")
def _scores(fs, jq, scratch, r, t, count, tables, fp, score):
    """Figure 9's scalar traces, then ``l_t`` of every live slot into ``score [K]`` (``scratch``
    as :func:`_update` leaves it). ``tables``: ``(n_table [T + 1], logpi [Q])``, the terms of ``n``
    only and the model priors; ``fp``: ``[gamma, log p, const, u, v, weight_var]``."""
    n_table, logpi = tables
    gamma, const, u, v = fp[0], fp[2], fp[3], fp[4]
    for k in range(count):
        c = gamma * gamma * fs[_C, k] + 1.0
        fs[_S, k] += r * (2.0 * gamma * fs[_E, k] + r * c)
        fs[_E, k] = gamma * fs[_E, k] + r * c
        fs[_C, k] = c
        fs[_LOGDET, k] -= math.log(scratch[0, k])
        n = t - jq[0, k]
        base = (n_table[n] - 0.5 * fs[_LOGDET, k]
                - 0.5 * (n + v) * math.log(max(fs[_S, k] - scratch[1, k], 0.0) + u))
        score[k] = base + (const + logpi[jq[1, k]]) + fs[_PREV, k]


@njit(cache=True, error_model="numpy")
def _log_add_exp(x, y):
    """torch's ``_log_add_exp_helper`` (the step of ``logcumsumexp``)."""
    lo, hi = min(x, y), max(x, y)
    if lo != hi or math.isfinite(lo):
        return math.log1p(math.exp(lo - hi)) + hi
    return x


@njit(cache=True, error_model="numpy")
def sor_threshold(lw, M):
    """``log(alpha)`` of SOR over the log-weights ``lw [n]`` (more than ``M``), the operations of
    :func:`cst_torchrl.changepoint.sor.sor_threshold` in its order."""
    s = np.sort(lw)[::-1]
    n = s.shape[0]
    tail = np.empty(n)
    acc = -np.inf
    for k in range(n - 1, -1, -1):
        acc = _log_add_exp(s[k], acc)
        tail[k] = acc
    for k in range(M):
        la = tail[k] - math.log(M - k)
        prev = math.inf if k == 0 else s[k - 1]
        if prev >= la and la >= s[k]:
            return la
    return tail[0] - math.log(M)  # no k satisfies it: torch's argmax of all-false is 0


@njit(cache=True, error_model="numpy")
def sor_keep(lw, M, u, keep):
    """Stratified optimal resampling of ``lw [n]`` down to ``M`` with the offset ``u`` in (0, 1]:
    the survivors into ``keep [n]`` (bool), as :func:`~cst_torchrl.changepoint.sor.stratified_optimal_resample`."""
    n = lw.shape[0]
    la = sor_threshold(lw, M)
    sure, csum = 0, 0.0
    c = np.empty(n)
    for k in range(n):
        keep[k] = lw[k] >= la
        if keep[k]:
            sure += 1
        else:
            csum += math.exp(lw[k] - la)
        c[k] = csum
    total = float(M - sure)
    c_end = max(csum, 1e-300)
    prev = 0.0
    for k in range(n):
        ck = total if k == n - 1 else min(c[k] / c_end * total, total)
        n_le = max(np.floor(ck - u + 1.0), 0.0)
        if n_le - prev > 0:
            keep[k] = True
        prev = n_le


@njit(cache=True, error_model="numpy")
def _move(state, b, src, dst):
    """Copy slot ``src`` of trajectory ``b`` into slot ``dst``."""
    L, D, vz, vb, fs, jq = state
    m = D.shape[1]
    for c in range(m):
        for r in range(c + 1, m):
            L[b, c, r, dst] = L[b, c, r, src]
        D[b, c, dst] = D[b, c, src]
        vz[b, c, dst], vb[b, c, dst] = vz[b, c, src], vb[b, c, src]
    for x in range(fs.shape[1]):
        fs[b, x, dst] = fs[b, x, src]
    jq[b, 0, dst], jq[b, 1, dst] = jq[b, 0, src], jq[b, 1, src]


@njit(cache=True, error_model="numpy")
def add_particles(state, b, count, t, map_t, allowed_t, fp):
    """New particles (start ``t``, ``logMAP_t = map_t``, empty statistics) at slots ``count..``, one
    per model allowed at ``t`` (``allowed_t [Q]``); returns the new count."""
    L, D, vz, vb, fs, jq = state
    m, s2 = D.shape[1], fp[5]
    for q in range(allowed_t.shape[0]):
        if not allowed_t[q]:
            continue
        for c in range(m):
            for r in range(c + 1, m):
                L[b, c, r, count] = 0.0
            D[b, c, count] = 1.0 / s2
            vz[b, c, count] = 0.0
            vb[b, c, count] = 0.0
        fs[b, _PREV, count] = map_t
        fs[b, _LOGDET, count] = -m * math.log(s2)
        fs[b, _S, count] = fs[b, _C, count] = fs[b, _E, count] = 0.0
        jq[b, 0, count], jq[b, 1, count] = t, q
        count += 1
    return count


@njit(cache=True, error_model="numpy")
def _resample(state, b, count, score, M, u):
    """SOR of the ``count`` live slots of trajectory ``b`` on ``score``; survivors compacted in order.
    Returns the new count (``M``)."""
    keep = np.empty(count, dtype=np.bool_)
    sor_keep(score[:count], M, u, keep)
    kept = 0
    for k in range(count):
        if keep[k]:
            if kept != k:
                _move(state, b, k, kept)
            kept += 1
    return kept


@njit(cache=True, error_model="numpy")
def _step(state, w, scratch, score, b, count, phi_i, r, t, tables, fp):
    """Step ``t`` (data ``t - 1``: features ``phi_i [Q, m]``, reward ``r``) for the live slots of
    trajectory ``b``: the scores into ``score [K]``; returns the MAP's slot (the first maximum)."""
    L, D, vz, vb, fs, jq = state
    m = w.shape[0]
    for c in range(m):
        for k in range(count):
            w[c, k] = phi_i[jq[b, 1, k], c]
    _update(L[b], D[b], vz[b], vb[b], w, scratch, fp[0], r, count)
    _scores(fs[b], jq[b], scratch, r, t, count, tables, fp, score)
    top = 0
    for k in range(1, count):
        if score[k] > score[top]:
            top = k
    return top


@njit(cache=True, error_model="numpy")
def advance(state, counts, draws, data, masks, tables, fp, ip, lo, hi, bp, final):
    """Steps ``lo + 1 .. hi`` (data ``lo .. hi - 1``) of every trajectory still running.

    Args:
        state: ``(L [B, m, m, K], D, vz, vb [B, m, K], fs [B, 5, K], jq [B, 2, K] int64)``.
        counts, draws: ``[B]`` int64, live slots and resamplings so far (updated).
        data: ``(phi [B, hi - lo, Q, m], y [B, T], lengths [B] int64, uniforms [B, R], log_bias [B, T])``.
        masks: ``(allowed [B, T, Q], switch [B, T + 1])`` bool. tables, fp: as :func:`_scores`.
        ip: ``[M, N]``. bp: ``[B, T + 1, 2]`` int32 back-pointers; final: ``[B]`` log-probabilities.
    """
    phi, y, lengths, uniforms, log_bias = data
    allowed, switch = masks
    jq = state[5]
    K, m = jq.shape[2], phi.shape[3]
    w, scratch, score = np.empty((m, K)), np.empty((6, K)), np.empty(K)
    for b in range(counts.shape[0]):
        for i in range(lo, min(hi, lengths[b])):
            t, count = i + 1, counts[b]
            top = _step(state, w, scratch, score, b, count, phi[b, i - lo], y[b, i], t, tables, fp)
            best = score[top]
            bp[b, t, 0], bp[b, t, 1] = jq[b, 0, top], jq[b, 1, top]
            if t == lengths[b]:
                final[b] = best
                break
            if switch[b, t]:
                count = 0
            elif count >= ip[1]:
                count = _resample(state, b, count, score, ip[0], uniforms[b, draws[b]])
                draws[b] += 1
            counts[b] = add_particles(state, b, count, t, best + fp[1] + log_bias[b, i], allowed[b, t], fp)
