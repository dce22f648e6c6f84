"""Compiled CPU kernels (numba) of the learners' small sequential work, one function per job.

The learners call these on CPU tensors through zero-copy numpy views (:func:`view`); on another
device, or inside :func:`torch_reference`, they keep their torch path, the plain reference the
tests and the benchmark compare against.
Each kernel implements one rule of its learner (named in its docstring) and nothing else, so a
change to a rule is a change in one place per device. Compiled on first use (``cache=True``).
"""

from __future__ import annotations

import contextlib
import math

import numpy as np
from numba import njit
from torch import Tensor

__all__ = ["view", "compiled", "torch_reference", "logistic_descent", "linear_q_values", "linear_td_update",
           "large_margin_update", "epsilon_greedy", "polynomial_logits", "abstract", "initiation_logits",
           "manager_decide", "option_act", "option_termination", "option_q_learning", "option_off_policy_q_learning",
           "record_transitions", "option_margin", "smdp_completed", "loop_rows", "skill_chaining_after_step",
           "growth_events", "count_choices", "decision_bookkeeping"]

_ENABLED = True


def compiled(t: Tensor) -> bool:
    """Whether work on ``t`` goes through the kernels: a CPU tensor, outside :func:`torch_reference`."""
    return _ENABLED and t.device.type == "cpu"


@contextlib.contextmanager
def torch_reference():
    """Within it the learners take their torch path on the CPU too (the plain reference of the
    tests and of ``benchmarks/bench_agents.py --reference``)."""
    global _ENABLED
    was, _ENABLED = _ENABLED, False
    try:
        yield
    finally:
        _ENABLED = was


def view(t: Tensor) -> np.ndarray:
    """A zero-copy numpy view of a CPU tensor that needs no gradient (writes go through to ``t``)."""
    return t.numpy()


@njit(cache=True)
def logistic_descent(w, feats, labels, size, step, sweeps, l2):
    """Full-batch gradient descent on batched logistic models, in place on ``w [P, F]``:
    ``sweeps[p]`` steps of ``w -= step[p] * grad``, ``grad`` the gradient of ``sum_{c < size[p]}
    (softplus(z) - y z) + l2/2 ||w||^2`` with ``z = feats[p, c] . w[p]`` (the rule of
    :func:`~cst_torchrl.learners.initiation.logistic_grad`); ``feats [P, C, F]``, ``labels [P, C]``
    bool, ``size, sweeps [P]`` int64, ``step [P]``. Sums in float64."""
    P, _, F = feats.shape
    wp = np.empty(F)
    g = np.empty(F)
    for p in range(P):
        for f in range(F):
            wp[f] = w[p, f]
        for _ in range(sweeps[p]):
            for f in range(F):
                g[f] = l2 * wp[f]
            for c in range(size[p]):
                z = 0.0
                for f in range(F):
                    z += feats[p, c, f] * wp[f]
                r = 1.0 / (1.0 + math.exp(-z)) - (1.0 if labels[p, c] else 0.0)
                for f in range(F):
                    g[f] += r * feats[p, c, f]
            for f in range(F):
                wp[f] -= step[p] * g[f]
        for f in range(F):
            w[p, f] = wp[f]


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


@njit(cache=True, fastmath=True)
def polynomial_logits(u, exponents, W, run, out):
    """``out[b, o] = W[run[b], o] . phi(u[b])`` for every option ``o``, ``phi`` the monomials
    ``prod_j (2 u_j - 1)^exponents[f, j]`` (the initiation classifiers' features): ``u [B, d]`` in
    ``[0, 1]``, ``exponents [F, d]`` int64, ``W [R, O, F]``, ``run [B]`` int64, ``out [B, O]``."""
    B, d = u.shape
    F = exponents.shape[0]
    phi = np.empty(F)
    for b in range(B):
        for f in range(F):
            v = 1.0
            for j in range(d):
                x = 2.0 * u[b, j] - 1.0
                for _ in range(exponents[f, j]):
                    v *= x
            phi[f] = v
        for o in range(W.shape[1]):
            s = 0.0
            for f in range(F):
                s += W[run[b], o, f] * phi[f]
            out[b, o] = s


@njit(cache=True)
def abstract(x, columns, low, span, u):
    """An abstraction (:class:`~cst_torchrl.basis.Abstraction`) of observations ``x [B, D]`` as
    the torch path computes it, cast first to the dtype of ``low, span [d]`` and ``u [B, d]``:
    ``u[b, j] = clamp((x[b, columns[j]] - low[j]) / span[j], 0, 1)``."""
    for b in range(x.shape[0]):
        for j in range(columns.shape[0]):
            u[b, j] = x[b, columns[j]]  # the cast to u's dtype
            v = (u[b, j] - low[j]) / span[j]
            u[b, j] = min(max(v, 0.0), 1.0)


@njit(cache=True)
def initiation_logits(x, columns, low, span, exponents, W, run, u, out):
    """:func:`polynomial_logits` of raw observations ``x [B, D]``: their abstraction first
    (:func:`abstract` into the work array ``u [B, d]``)."""
    abstract(x, columns, low, span, u)
    polynomial_logits(u, exponents, W, run, out)


@njit(cache=True)
def _uniforms(u, B, n):
    """``u [B (2 n + 1)]`` as the three draws of :func:`epsilon_greedy`: ``u_tie, u_explore [B, n]``, ``u_flag [B]``."""
    return u[:B * n].reshape(B, n), u[B * n:2 * B * n].reshape(B, n), u[2 * B * n:]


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
        executing = executing or option[b] >= 0
    return executing


@njit(cache=True)
def option_act(phi, W, num_options, run, local, option, choice, u, epsilon, q, action):
    """Primitive actions ``action [B]``: the executing option's epsilon-greedy action over its
    ``Q = W[run * num_options + local[option]] . phi`` (``W [R * O, A, m]``, ``phi [B, m]``,
    ``local [O]`` the options' indices in ``W``; the uniforms ``u`` laid out as :func:`_uniforms`
    says) where ``option [B] >= 0``, else the primitive ``choice``. ``q [B, A]`` is a work array."""
    B, A = q.shape
    block = np.empty(B, dtype=np.int64)
    for b in range(B):
        block[b] = run[b] * num_options + local[max(option[b], 0)]
    linear_q_values(W, phi, block, q)
    allowed = np.ones((B, A), dtype=np.bool_)
    u_tie, u_explore, u_flag = _uniforms(u, B, A)
    epsilon_greedy(q, allowed, u_tie, u_explore, u_flag, epsilon, action)
    for b in range(B):
        if option[b] < 0:
            action[b] = choice[b]


@njit(cache=True)
def option_termination(inside, parent, goal, option, steps, step_cap, ended, success):
    """The options' termination (:meth:`OptionSet.terminates <cst_torchrl.skills.option.OptionSet.terminates>`)
    for rows executing ``option [B]`` (>= 0; -1: none) after ``steps [B]`` steps: ``success[b]``
    where the target holds (the parent's initiation set, ``inside [B, O]``, ``parent [B, O]`` each
    row's options' targets, or the goal ``goal [B]`` for a root), ``ended[b]`` where it does or
    ``steps >= step_cap[option]``."""
    for b in range(option.shape[0]):
        o = option[b]
        if o < 0:
            ended[b] = success[b] = False
            continue
        p = parent[b, o]
        success[b] = goal[b] if p < 0 else inside[b, p]
        ended[b] = success[b] or steps[b] >= step_cap[o]


@njit(cache=True)
def _option_updates(W, scales, phi, next_phi, learn, block, terminal, bonus, action, reward, termination_reward, gamma,
                    alpha):
    """Q-learning (:func:`linear_td_update`) of ``n`` option updates from full-batch rows: update
    ``j`` is row ``learn[j]``'s step under weight block ``block[j]``, terminal where
    ``terminal[j]``, with the row's ``reward`` (float64) plus ``termination_reward`` where
    ``bonus[j]``, cast to ``W``'s dtype (the shared rule of the two option kernels below)."""
    n, m = learn.shape[0], phi.shape[1]
    phi_n, next_n = np.empty((n, m), dtype=phi.dtype), np.empty((n, m), dtype=phi.dtype)
    act, rew = np.empty(n, dtype=np.int64), np.empty(n, dtype=W.dtype)
    for j in range(n):
        b = learn[j]
        phi_n[j], next_n[j] = phi[b], next_phi[b]
        act[j] = action[b]
        r = reward[b]
        if termination_reward != 0.0:
            r = r + (1.0 if bonus[j] else 0.0) * termination_reward
        rew[j] = r
    linear_td_update(W, scales, phi_n, block, act, rew, next_n, np.full(n, -1, dtype=np.int64),
                     np.empty(0, dtype=np.int64), terminal, gamma, alpha, np.empty(n, dtype=W.dtype))


@njit(cache=True)
def option_q_learning(W, scales, phi, next_phi, num_options, run, local, parent, option, rows, inside, inside_only,
                      action, reward, success, termination_reward, gamma, alpha, block):
    """The executing options' intra-option Q-learning of one step (:meth:`OptionSet.learn
    <cst_torchrl.skills.option.OptionSet.learn>`: :meth:`~cst_torchrl.skills.option.OptionSet.learns_at`,
    then :meth:`~cst_torchrl.skills.option.OptionSet.q_update`) on full-batch rows ``[B]``: the
    rows ``b`` with ``rows[b]`` whose step from ``s`` learns (every one, or with ``inside_only``
    those where ``inside [B, O]`` holds for ``option[b]``), in row order, get
    :func:`linear_td_update` (Q-learning) under block ``run * num_options + local[option]`` of
    ``W [K, A, m]``, with ``reward`` (float64) plus ``termination_reward`` where ``success`` holds
    for a non-root option, cast to ``W``'s dtype; ``success`` is terminal. ``phi, next_phi
    [B, m]``. Writes the learning rows' blocks to ``block[:n]`` and returns ``n``."""
    B = phi.shape[0]
    learn, term, bonus = np.empty(B, dtype=np.int64), np.empty(B, dtype=np.bool_), np.empty(B, dtype=np.bool_)
    n = 0
    for b in range(B):
        o = option[b]
        if rows[b] and o >= 0 and (not inside_only or inside[b, o]):
            learn[n], block[n] = b, run[b] * num_options + local[o]
            term[n], bonus[n] = success[b], success[b] and parent[o] >= 0
            n += 1
    _option_updates(W, scales, phi, next_phi, learn[:n], block[:n], term[:n], bonus[:n], action, reward,
                    termination_reward, gamma, alpha)
    return n


@njit(cache=True)
def option_off_policy_q_learning(W, scales, phi, next_phi, num_options, run, local, run_parent, inside, next_inside,
                                 active, goal, action, reward, termination_reward, gamma, alpha):
    """Skill chaining's off-policy Q-learning of one step (:meth:`GrowingOptionSet.learn
    <cst_torchrl.skills.growing.GrowingOptionSet.learn>`) on full-batch rows ``[B]``: every pair
    ``(b, o)`` with ``active[b]`` and ``inside[b, o]`` (the sets at ``s``), in row-major order, gets
    :func:`linear_td_update` (Q-learning) under block ``run * num_options + local[o]`` of
    ``W [K, A, m]``, terminal where ``goal[b]`` (the episode terminated: a root's target) or the
    option's target holds at ``s'`` (``next_inside[b, p]``, ``p = run_parent[run[b], o] >= 0``),
    with ``reward`` (float64) plus ``termination_reward`` for a non-root option's terminal step,
    cast to ``W``'s dtype. ``phi, next_phi [B, m]``. Returns the number of updates."""
    B, O = inside.shape
    learn, block = np.empty(B * O, dtype=np.int64), np.empty(B * O, dtype=np.int64)
    term, bonus = np.empty(B * O, dtype=np.bool_), np.empty(B * O, dtype=np.bool_)
    n = 0
    for b in range(B):
        if not active[b]:
            continue
        for o in range(O):
            if inside[b, o]:
                p = run_parent[run[b], o]
                hold = goal[b] or (p >= 0 and next_inside[b, p])
                learn[n], block[n], term[n], bonus[n] = b, run[b] * num_options + local[o], hold, hold and p >= 0
                n += 1
    _option_updates(W, scales, phi, next_phi, learn[:n], block[:n], term[:n], bonus[:n], action, reward,
                    termination_reward, gamma, alpha)
    return n


@njit(cache=True)
def record_transitions(obs, next_obs, recent, recent_count, last):
    """Skill chaining's trajectories (:meth:`GrowingOptionSet.record
    <cst_torchrl.skills.growing.GrowingOptionSet.record>`), in place: row ``b`` of ``obs [B, D]``
    restarts its trajectory (``recent_count[b] = 0``) where it differs from ``last[b]`` (the row's
    previous ``next_obs``), is written to ``recent[b, recent_count[b] % cap]`` (``recent [B, cap, D]``),
    counted, and ``last[b] = next_obs[b]``."""
    B, D = obs.shape
    cap = recent.shape[1]
    for b in range(B):
        for d in range(D):
            if obs[b, d] != last[b, d]:
                recent_count[b] = 0
                break
        i = recent_count[b] % cap
        for d in range(D):
            recent[b, i, d] = obs[b, d]
            last[b, d] = next_obs[b, d]
        recent_count[b] += 1


@njit(cache=True)
def option_margin(W, scales, demo_phi, demo_action, demo_first, demo_count, block, num_options, u, margin, alpha):
    """The large-margin step of :meth:`OptionSet.margin_update
    <cst_torchrl.skills.option.OptionSet.margin_update>` for ``n`` TD updates of weight blocks
    ``block [n]`` (``run * num_options + option``): per update, the demonstrated pair
    ``demo_first[o] + min(floor(u * demo_count[o]), demo_count[o] - 1)`` of its option (``u [n]``
    float64 uniforms), then :func:`large_margin_update` on them."""
    n, m = u.shape[0], demo_phi.shape[1]
    phi, expert = np.empty((n, m), dtype=demo_phi.dtype), np.empty(n, dtype=np.int64)
    for j in range(n):
        o = block[j] % num_options
        i = demo_first[o] + min(np.int64(u[j] * demo_count[o]), demo_count[o] - 1)
        phi[j], expert[j] = demo_phi[i], demo_action[i]
    large_margin_update(W, scales, phi, block, expert, margin, alpha, np.empty(n, dtype=W.dtype))


@njit(cache=True)
def smdp_completed(W, scales, phi_start, phi, choice, next_choice, reward, duration, decision, active, block, gamma,
                   alpha):
    """The manager's SMDP Sarsa (:meth:`OptionManager.complete <cst_torchrl.manager.OptionManager.complete>`)
    of the choices completed at the current state, on full-batch rows ``[B]``: the ``active`` rows
    ``b`` with a new ``decision`` after a ``choice[b] >= 0``, in row order, get
    :func:`linear_td_update` of ``choice`` at ``phi_start [B, m]`` toward ``next_choice`` at
    ``phi [B, m]`` (not terminal) with the return ``reward`` cast to ``W``'s dtype over
    ``duration`` steps, under weight block ``block [B]`` of ``W [K, A, m]``."""
    B, m = phi.shape
    rows = np.empty(B, dtype=np.int64)
    n = 0
    for b in range(B):
        if decision[b] and choice[b] >= 0 and active[b]:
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
    linear_td_update(W, scales, phi_n, blk, act, rew, next_n, nact, dur, np.zeros(n, dtype=np.bool_), gamma, alpha,
                     np.empty(n, dtype=W.dtype))


@njit(cache=True)
def loop_rows(decision, reward, goal, env_done, option, active, ended, success, max_steps, G, k, ep_ret, ep_steps, done,
              executing, target, labelled, finished):
    """The training loop's per-row bookkeeping of one step (:meth:`Trainer.step
    <cst_torchrl.agents.loop.Trainer.step>`, steps 2-4) on rows ``[B]``, in place on the running
    choice's return ``G`` (float64) and length ``k`` (restarted where ``decision``) and the
    episode's return ``ep_ret`` and steps ``ep_steps``, which add the step's ``reward``; writes
    ``done`` (``goal``, the env's ``env_done`` or ``max_steps`` reached), ``executing`` (an option
    runs in an ``active`` row), ``target`` (``success`` or ``goal``: the option's step is terminal),
    ``labelled`` (an execution ended, not by the episode's goal short of its target) and
    ``finished`` (``done`` in an ``active`` row); ``ended, success`` are the options' termination
    at the new state. Returns whether any row is executing, labelled, finished, done."""
    any_e, any_l, any_f, any_d = False, False, False, False
    for b in range(G.shape[0]):
        r = np.float64(reward[b])
        G[b] = (0.0 if decision[b] else G[b]) + r
        k[b] = (0 if decision[b] else k[b]) + 1
        ep_ret[b] += r
        ep_steps[b] += 1
        done[b] = goal[b] or ep_steps[b] >= max_steps or env_done[b]
        executing[b] = option[b] >= 0 and active[b]
        target[b] = success[b] or goal[b]
        labelled[b] = executing[b] and ended[b] and not (goal[b] and not success[b])
        finished[b] = done[b] and active[b]
        any_e, any_l = any_e or executing[b], any_l or labelled[b]
        any_f, any_d = any_f or finished[b], any_d or done[b]
    return any_e, any_l, any_f, any_d


@njit(cache=True)
def skill_chaining_after_step(inside, next_inside, run, run_parent, parent, step_cap, gestating, option, steps,
                              decision, active, reward, goal, env_done, max_steps, ended, success, G, k, ep_ret,
                              ep_steps, done, executing, target, labelled, finished, learning, W, scales, phi, next_phi,
                              local, action, termination_reward, gamma, alpha, obs, next_obs, cast_obs, cast_next,
                              recent, recent_count, last, row_successes):
    """Skill chaining's part of one loop step after the env's (:meth:`Trainer.step
    <cst_torchrl.agents.loop.Trainer.step>` steps 2-3 through :class:`~cst_torchrl.skills.growing.GrowingOptionSet`),
    the kernels of the torch-facing calls in their order: the options' termination at ``s'``
    (:func:`option_termination` with each row's targets ``parent [B, O]``, its run's
    ``run_parent [R, O]``, into ``ended, success [B]``), the rows' bookkeeping (:func:`loop_rows`),
    where ``learning`` the options' off-policy Q-learning (:func:`option_off_policy_q_learning`), the ended executions'
    successes per row and option (``row_successes [B, O]``,
    :meth:`EpisodeLog.count_outcomes <cst_torchrl.agents.episodes.EpisodeLog.count_outcomes>`) and
    the trajectories' record (:func:`record_transitions` of ``obs, next_obs [B, D]`` cast to the
    record's dtype in the work arrays ``cast_obs, cast_next``). ``inside, next_inside [B, O]``: the
    initiation sets at ``s`` and ``s'``. Returns whether any row is executing, labelled with its
    option still gestating (``gestating [R, O]``: its initiation set learns), finished, done."""
    B, O = inside.shape
    option_termination(next_inside, parent, goal, option, steps, step_cap, ended, success)
    any_e, any_l, any_f, any_d = loop_rows(decision, reward, goal, env_done, option, active, ended, success, max_steps,
                                           G, k, ep_ret, ep_steps, done, executing, target, labelled, finished)
    if learning:
        option_off_policy_q_learning(W, scales, phi, next_phi, O, run, local, run_parent, inside, next_inside, active,
                                     goal, action, reward, termination_reward, gamma, alpha)
    refines = False
    if any_l:
        for b in range(B):
            if labelled[b]:
                row_successes[b, option[b]] += 1 if success[b] else 0
                refines = refines or gestating[run[b], option[b]]
    for b in range(B):
        for d in range(obs.shape[1]):
            cast_obs[b, d], cast_next[b, d] = obs[b, d], next_obs[b, d]
    record_transitions(cast_obs, cast_next, recent, recent_count, last)
    return any_e, refines, any_f, any_d


@njit(cache=True)
def growth_events(goal, next_inside, inside, rows, run, slot_active, gestating, run_parent, max_children, events):
    """The target events that create options (:meth:`GrowingOptionSet.grow
    <cst_torchrl.skills.growing.GrowingOptionSet.grow>`) in ``events [B, 1 + O]`` (column 0 the
    goal, ``1 + p`` the mature option ``p``'s initiation set): row ``b`` (``rows[b]``) entered the
    event at ``s'`` (``goal [B]``, ``next_inside [B, O]``) from ``s`` outside every initiation set
    of its run (``inside [B, O]``), and the event has room (fewer than ``max_children`` options of
    the run target it, and the run has a free slot; ``slot_active, gestating, run_parent [R, O]``).
    Returns whether any row has an event."""
    B, O = inside.shape
    R = slot_active.shape[0]
    children = np.zeros((R, O + 1), dtype=np.int64)
    used = np.zeros(R, dtype=np.int64)
    counted = False
    hit = False
    for b in range(B):
        outside = True
        for o in range(O):
            outside = outside and not inside[b, o]
        r = run[b]
        events[b, 0] = goal[b] and rows[b] and outside
        for o in range(O):
            events[b, 1 + o] = (rows[b] and outside and slot_active[r, o] and not gestating[r, o]
                                and next_inside[b, o])
        seen = False
        for e in range(O + 1):
            seen = seen or events[b, e]
        if not seen:
            continue
        if not counted:  # the runs' children per event, once
            for rr in range(R):
                for o in range(O):
                    if slot_active[rr, o]:
                        children[rr, run_parent[rr, o] + 1] += 1
                        used[rr] += 1
            counted = True
        for e in range(O + 1):
            events[b, e] = events[b, e] and children[r, e] < max_children and used[r] < O
            hit = hit or events[b, e]
    return hit


@njit(cache=True)
def count_choices(decision, active, choice, num_actions, row_choices, row_primitives, row_starts):
    """:meth:`EpisodeLog.count_choices <cst_torchrl.agents.episodes.EpisodeLog.count_choices>` of
    the new decisions (``decision & active [B]``) of ``choice [B]``: per row its choices,
    primitive choices and option starts ``row_starts [B, O]``."""
    for b in range(decision.shape[0]):
        if decision[b] and active[b]:
            row_choices[b] += 1
            if choice[b] < num_actions:
                row_primitives[b] += 1
            else:
                row_starts[b, choice[b] - num_actions] += 1


@njit(cache=True)
def decision_bookkeeping(completes, W, scales, phi_start, phi, prev_choice, choice, G, k, decision, active, block,
                         gamma, alpha, num_actions, row_choices, row_primitives, row_starts, steps):
    """The loop's work after the manager's decisions (:meth:`Trainer.step
    <cst_torchrl.agents.loop.Trainer.step>`, step 1): where ``completes``, the SMDP update of the
    choices ``prev_choice [B]`` completed here (:func:`smdp_completed`, toward the new ``choice``);
    then the deciding rows' start features (``phi_start[b] = phi[b]``), their counts
    (:func:`count_choices`) and every row's choice one step longer (``steps += 1``)."""
    if completes:
        smdp_completed(W, scales, phi_start, phi, prev_choice, choice, G, k, decision, active, block, gamma, alpha)
    for b in range(phi.shape[0]):
        if decision[b]:
            phi_start[b] = phi[b]
        steps[b] += 1
    count_choices(decision, active, choice, num_actions, row_choices, row_primitives, row_starts)
