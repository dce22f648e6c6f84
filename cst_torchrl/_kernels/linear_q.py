"""Linear action values (:class:`~cst_torchrl.learners.LinearQ`) and epsilon-greedy choice."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, fastmath=True)
def _q(W, k, a, phi, b):
    """``W[k, a] . phi[b]`` summed in float64 (in any order: ``fastmath`` vectorises the sum)."""
    s = 0.0
    for j in range(phi.shape[1]):
        s += W[k, a, j] * phi[b, j]
    return s


@njit(cache=True, fastmath=True)
def linear_q_values(W, phi, block, out):
    """``out[b, a] = W[block[b], a] . phi[b]``: the action values of rows ``phi [B, m]`` under
    weight blocks ``W [K, A, m]`` (``K`` = runs x options), ``block [B]`` int64, ``out [B, A]``."""
    for b in range(phi.shape[0]):
        for a in range(W.shape[1]):
            out[b, a] = _q(W, block[b], a, phi, b)


@njit(cache=True, fastmath=True)
def linear_td_update(W, scales, phi, block, action, reward, next_phi, next_action, duration, terminal, gamma, alpha,
                     delta):
    """The linear TD rule of :class:`~cst_torchrl.learners.LinearQ`, in place on ``W [K, A, m]``:
    ``target = reward + gamma^k (1 - terminal) boot`` (``k = duration[b]``, 1 where ``duration``
    is empty; ``terminal [B]`` bool) with ``boot = Q(s', next_action)`` (Sarsa) or, where
    ``next_action < 0``, ``max_a' Q(s', a')`` (Q-learning), both under the row's own block;
    ``delta = target - Q(s, action)`` (every delta from the weights before the batch, written to
    ``delta [B]``), then ``W[block, action] += alpha * scales * delta * phi``. Rows ``[B]``,
    ``phi, next_phi [B, m]``."""
    B, m = phi.shape
    A = W.shape[1]
    for b in range(B):
        k = block[b]
        if next_action[b] >= 0:
            boot = _q(W, k, next_action[b], next_phi, b)
        else:
            boot = -np.inf
            for a in range(A):
                boot = max(boot, _q(W, k, a, next_phi, b))
        disc = 0.0 if terminal[b] else (gamma ** duration[b] if duration.shape[0] else gamma)
        target = reward[b] + disc * boot
        delta[b] = target - _q(W, k, action[b], phi, b)
    for b in range(B):
        k, a = block[b], action[b]
        step = alpha * delta[b]
        for j in range(m):
            W[k, a, j] += step * scales[j] * phi[b, j]


@njit(cache=True, fastmath=True)
def large_margin_update(W, scales, phi, block, expert, margin, alpha, v):
    """The large-margin rule of :meth:`~cst_torchrl.learners.LinearQ.large_margin_update`, in place
    on ``W [K, A, m]``: per row, ``v = max_a [Q(s, a) + margin (a != a_E)] - Q(s, a_E)`` (the first
    maximiser ``a*``), every ``v`` from the weights before the batch (written to ``v [B]``), then
    ``W[block, a_E] += alpha * scales * v * phi`` and ``W[block, a*] -= ...``. Rows ``[B]``,
    ``phi [B, m]``, ``expert [B]`` int64."""
    B, m = phi.shape
    A = W.shape[1]
    best = np.empty(B, dtype=np.int64)
    for b in range(B):
        k, e = block[b], expert[b]
        qe = _q(W, k, e, phi, b)
        top, arg = -np.inf, 0
        for a in range(A):
            lifted = qe if a == e else _q(W, k, a, phi, b) + margin
            if lifted > top:
                top, arg = lifted, a
        v[b], best[b] = top - qe, arg
    for b in range(B):
        k = block[b]
        step = alpha * v[b]
        for j in range(m):
            inc = step * scales[j] * phi[b, j]
            W[k, expert[b], j] += inc
            W[k, best[b], j] -= inc


@njit(cache=True)
def _pick(q, mask, u_tie, u_explore, u_flag, epsilon, b):
    """Row ``b`` of :func:`epsilon_greedy`."""
    A = q.shape[1]
    best = -np.inf
    for a in range(A):
        if mask[b, a] and q[b, a] > best:
            best = q[b, a]
    pick, top = 0, -2.0
    explore = u_flag[b] < epsilon
    for a in range(A):
        if not mask[b, a]:
            continue
        u = u_explore[b, a] if explore else (u_tie[b, a] if q[b, a] == best else -1.0)
        if u > top:
            pick, top = a, u
    return pick


@njit(cache=True)
def epsilon_greedy(q, mask, u_tie, u_explore, u_flag, epsilon, out):
    """The epsilon-greedy rule of :func:`~cst_torchrl.learners.epsilon_greedy` on drawn uniforms:
    ``out[b]`` = the allowed action of largest ``u_explore[b]`` where ``u_flag[b] < epsilon``, else
    the best allowed action of ``q [B, A]`` (ties: the largest ``u_tie[b]``). ``mask [B, A]`` bool."""
    for b in range(q.shape[0]):
        out[b] = _pick(q, mask, u_tie, u_explore, u_flag, epsilon, b)


@njit(cache=True)
def _uniforms(u, B, n):
    """``u [B (2 n + 1)]`` as the three draws of :func:`epsilon_greedy`: ``u_tie, u_explore [B, n]``, ``u_flag [B]``."""
    return u[:B * n].reshape(B, n), u[B * n:2 * B * n].reshape(B, n), u[2 * B * n:]
