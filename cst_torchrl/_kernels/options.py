"""The options' rules (:class:`~cst_torchrl.skills.option.OptionSet`, :class:`~cst_torchrl.skills.growing.GrowingOptionSet`)."""

from __future__ import annotations

import numpy as np
from numba import njit

from cst_torchrl._kernels.linear_q import _uniforms, epsilon_greedy, large_margin_update, linear_q_values, linear_td_update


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
def growth_step(obs, next_obs, cast_obs, cast_next, recent, recent_count, last, goal, next_inside, inside, rows, run,
                slot_active, gestating, run_parent, max_children, events):
    """Skill chaining's growth from one transition (:meth:`GrowingOptionSet.grow
    <cst_torchrl.skills.growing.GrowingOptionSet.grow>`): :func:`record_transitions` of ``obs,
    next_obs [B, D]`` cast to the record's dtype (in the work arrays ``cast_obs, cast_next``), then
    :func:`growth_events`. Returns whether any row has an event."""
    for b in range(obs.shape[0]):
        for d in range(obs.shape[1]):
            cast_obs[b, d], cast_next[b, d] = obs[b, d], next_obs[b, d]
    record_transitions(cast_obs, cast_next, recent, recent_count, last)
    return growth_events(goal, next_inside, inside, rows, run, slot_active, gestating, run_parent, max_children,
                         events)


@njit(cache=True)
def _executing(option, active, success, goal, executing, target):
    """The rows where an option ran in an ``active`` row, and whose step is terminal for it
    (``success`` or the episode's ``goal``)."""
    for b in range(option.shape[0]):
        executing[b] = option[b] >= 0 and active[b]
        target[b] = success[b] or goal[b]


@njit(cache=True)
def option_step(next_inside, parent, reached, goal, option, steps, step_cap, ended, success, active, learning, W,
                scales, phi, next_phi, num_options, run, local, option_parent, inside, inside_only, action, reward,
                termination_reward, gamma, alpha, executing, target, block):
    """The options' part of one step (:meth:`OptionSet.step <cst_torchrl.skills.option.OptionSet.step>`):
    :func:`option_termination` at ``s'`` into ``ended, success [B]`` (a root's target: ``reached
    [B]``, the task's goal), then where ``learning`` :func:`option_q_learning` of the executing rows
    (terminal where they succeed or the episode terminated, ``goal [B]``; ``executing``, ``target
    [B]``: work arrays). Returns
    the number of updates (their blocks in ``block[:n]``)."""
    option_termination(next_inside, parent, reached, option, steps, step_cap, ended, success)
    if not learning:
        return 0
    _executing(option, active, success, goal, executing, target)
    return option_q_learning(W, scales, phi, next_phi, num_options, run, local, option_parent, option, executing,
                             inside, inside_only, action, reward, target, termination_reward, gamma, alpha, block)


@njit(cache=True)
def growing_step(next_inside, parent, reached, goal, option, steps, step_cap, ended, success, active, learning, W,
                 scales, phi, next_phi, num_options, run, local, run_parent, inside, action, reward,
                 termination_reward, gamma, alpha):
    """Skill chaining's options' part of one step (:meth:`GrowingOptionSet.step
    <cst_torchrl.skills.growing.GrowingOptionSet.step>`): :func:`option_termination` at ``s'`` (a
    root's target: ``reached [B]``), then where ``learning`` :func:`option_off_policy_q_learning`
    (terminal where the episode terminated, ``goal [B]``)."""
    option_termination(next_inside, parent, reached, option, steps, step_cap, ended, success)
    if learning:
        option_off_policy_q_learning(W, scales, phi, next_phi, num_options, run, local, run_parent, inside,
                                     next_inside, active, goal, action, reward, termination_reward, gamma, alpha)
