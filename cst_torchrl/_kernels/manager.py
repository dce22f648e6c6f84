"""The manager's rules (:class:`~cst_torchrl.manager.OptionManager`)."""

from __future__ import annotations

import numpy as np
from numba import njit

from cst_torchrl._kernels.linear_q import _pick, _q, _uniforms, linear_td_update


@njit(cache=True)
def manager_decide(phi, W, block, inside, parent, option, steps, choice, ended, u, epsilon, num_actions, q, mask, new,
                   need, obs, start, new_start):
    """The manager's decision (:meth:`OptionManager.step <cst_torchrl.manager.OptionManager.step>`),
    in place on its state ``option, steps, choice [B]``: rows whose option ended (``ended [B]``)
    or that run none choose anew, epsilon-greedily (:func:`epsilon_greedy` on the drawn uniforms
    ``u``, laid out as :func:`_uniforms` says) over ``Q = W[block] . phi`` (``W [K, A + O, m]``,
    ``phi [B, m]``) among the primitives and the options available at the state (``inside [B, O]``
    holds and the target ``inside[parent]`` does not, ``parent [B, O]`` each row's options' targets;
    a root's target, the goal, never holds here).
    Every row's choice then counts this step (``steps += 1``).
    ``need [B]`` marks the new decisions, whose choices start at ``obs [B, D]`` (``new_start [B, D]``:
    ``obs`` there, ``start`` elsewhere); ``q, mask, new`` are work arrays ``[B, A + O]``,
    ``[B, A + O]``, ``[B]``, written only in the deciding rows (``q`` only where ``mask``).
    Returns whether an option executes in any row."""
    B = phi.shape[0]
    O = inside.shape[1]
    u_tie, u_explore, u_flag = _uniforms(u, B, num_actions + O)
    executing = False
    for b in range(B):  # only the rows that decide need values, of their allowed choices only
        need[b] = option[b] < 0 or ended[b]
        if need[b]:
            for a in range(num_actions):
                mask[b, a] = True
            for o in range(O):
                p = parent[b, o]
                mask[b, num_actions + o] = inside[b, o] and not (p >= 0 and inside[b, p])
            for a in range(num_actions + O):
                if mask[b, a]:
                    q[b, a] = _q(W, block[b], a, phi, b)
            new[b] = _pick(q, mask, u_tie, u_explore, u_flag, epsilon, b)
            choice[b] = new[b]
            option[b] = new[b] - num_actions if new[b] >= num_actions else -1
            steps[b] = 0
        new_start[b] = obs[b] if need[b] else start[b]
        steps[b] += 1
        executing = executing or option[b] >= 0
    return executing


@njit(cache=True)
def complete_choices(completes, W, scales, phi_start, phi, choice, next_choice, reward, duration, decision, active,
                     block, gamma, alpha):
    """The manager's SMDP Sarsa of the choices completed at the current state
    (:meth:`OptionManager.complete <cst_torchrl.manager.OptionManager.complete>`), on full-batch
    rows ``[B]``: where ``completes``, the ``active`` rows ``b`` with a new ``decision`` after a
    ``choice[b] >= 0``, in row order, get :func:`linear_td_update` of ``choice`` at
    ``phi_start [B, m]`` toward ``next_choice`` at ``phi [B, m]`` (not terminal) with the return
    ``reward`` cast to ``W``'s dtype over ``duration`` steps, under weight block ``block [B]`` of
    ``W [K, A, m]``; then the deciding rows' choices start here (``phi_start[b] = phi[b]``)."""
    B, m = phi.shape
    rows = np.empty(B, dtype=np.int64)
    n = 0
    for b in range(B):
        if completes and decision[b] and choice[b] >= 0 and active[b]:
            rows[n] = b
            n += 1
    phi_n, next_n = np.empty((n, m), dtype=phi.dtype), np.empty((n, m), dtype=phi.dtype)
    blk, act, nact, dur = np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64), \
        np.empty(n, dtype=np.int64)
    rew = np.empty(n, dtype=W.dtype)
    for j in range(n):
        b = rows[j]
        phi_n[j], next_n[j] = phi_start[b], phi[b]
        blk[j], act[j], nact[j], dur[j], rew[j] = block[b], choice[b], next_choice[b], duration[b], reward[b]
    if n:
        linear_td_update(W, scales, phi_n, blk, act, rew, next_n, nact, dur, np.zeros(n, dtype=np.bool_), gamma,
                         alpha, np.empty(n, dtype=W.dtype))
    for b in range(B):
        if decision[b]:
            phi_start[b] = phi[b]


@njit(cache=True)
def decide_and_complete(phi, W, block, inside, parent, option, steps, choice, ended, u, epsilon, num_actions, q, mask,
                        new, need, obs, start, prev, completes, scales, phi_start, G, k, active, gamma, alpha):
    """:func:`manager_decide` (in place on ``start [B, D]``), then :func:`complete_choices` of the
    choices it completed (``prev [B]``: the choices before, a work array) toward the new ones:
    :meth:`OptionManager.decide <cst_torchrl.manager.OptionManager.decide>` with its ``returns``."""
    prev[:] = choice
    executing = manager_decide(phi, W, block, inside, parent, option, steps, choice, ended, u, epsilon, num_actions,
                               q, mask, new, need, obs, start, start)
    complete_choices(completes, W, scales, phi_start, phi, prev, choice, G, k, need, active, block, gamma, alpha)
    return executing
