"""The training loop's per-row bookkeeping (:class:`~cst_torchrl.agents.loop.Trainer`)."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def loop_rows(decision, reward, goal, env_done, option, active, ended, success, max_steps, G, k, ep_ret, ep_steps, done,
              labelled, finished, choice, num_actions, row_choices, row_primitives, row_starts):
    """The training loop's per-row bookkeeping of one step (:meth:`Trainer.step
    <cst_torchrl.agents.loop.Trainer.step>`, steps 2-4) on rows ``[B]``, in place on the running
    choice's return ``G`` (float64) and length ``k`` (restarted where ``decision``) and the
    episode's return ``ep_ret`` and steps ``ep_steps``, which add the step's ``reward``; writes
    ``done`` (``goal``, the env's ``env_done`` or ``max_steps`` reached), ``labelled`` (an option
    ran in an ``active`` row and its execution ended, not by the episode's goal short of its target) and
    ``finished`` (``done`` in an ``active`` row); ``ended, success`` are the options' termination
    at the new state; the new choices ``choice [B]`` of ``active`` rows are counted per row
    (:meth:`EpisodeLog.count_choices <cst_torchrl.agents.episodes.EpisodeLog.count_choices>`: choices,
    primitive choices below ``num_actions``, option starts ``row_starts [B, O]``). Returns whether
    any row is labelled, finished, done."""
    any_l, any_f, any_d = False, False, False
    for b in range(G.shape[0]):
        r = np.float64(reward[b])
        G[b] = (0.0 if decision[b] else G[b]) + r
        k[b] = (0 if decision[b] else k[b]) + 1
        ep_ret[b] += r
        ep_steps[b] += 1
        done[b] = goal[b] or ep_steps[b] >= max_steps or env_done[b]
        labelled[b] = option[b] >= 0 and active[b] and ended[b] and not (goal[b] and not success[b])
        finished[b] = done[b] and active[b]
        if decision[b] and active[b]:  # the episode log's counts of the new choices
            row_choices[b] += 1
            if choice[b] < num_actions:
                row_primitives[b] += 1
            else:
                row_starts[b, choice[b] - num_actions] += 1
        any_l, any_f, any_d = any_l or labelled[b], any_f or finished[b], any_d or done[b]
    return any_l, any_f, any_d
