"""Initialisation of the options' policies from the demonstrations, as composable steps.

An agent's ``init`` is a list of steps applied in order to a freshly built
:class:`~cst_torchrl.skills.option.OptionSet` (empty list: zeros). Each step is a small dataclass
with ``apply(options, tree)``; the tree carries what they read (``tree.observations``,
``tree.actions``, ``tree.rewards`` per demonstration, the nodes' merge statistics).

* :class:`LeastSquares` (the paper's alternative): ``Q_o(s, a) = V_o(s)`` for every action, ``V_o``
  the least-squares value fit of the node's merge statistics (``SufficientStats.weights`` under
  the tree's prior; needs ``tree.merge_order`` equal to the option order).
* :class:`Imitation` (a deviation, not in the paper; docs/deviations.md): adds ``margin *
  P_o(a | s)`` to ``Q_o(s, a)``, ``P_o`` a multinomial logistic regression (summed cross-entropy
  plus ``ridge`` times the mean squared feature norm times ``||w||^2``) of the demonstrated actions
  on the option's features at its segments' states (``scope="own"``) or at those and its
  children's (``"children"``, the default: it covers the states where a child hands over), its
  logits scaled to a mean spread of 1 over the fitted states. The demonstrated action becomes the
  greedy one where the classifier separates them; the shared part of ``Q`` is untouched. A
  classifier puts the switch between two demonstrated actions between their states, where a
  regression of one-hot targets (the earlier default) blurs it: measured better on PinBall's five
  trees and on MountainCar (docs/deviations.md, item 34).
* :class:`Replay` (the paper's choice): ``passes`` passes of experience replay of the option's
  demonstrated segments, each a forward sweep over their ``(s, a, r, s')`` transitions with
  Q-learning updates, the segment's last transition terminal (with the termination reward for a
  non-root); all options' transitions at the same offset go in one batched update; computed for
  run 0 and copied to every run (replay is deterministic).

The library default is ``[LeastSquares(), Imitation()]`` (:class:`~cst_torchrl.agents.CSTConfig`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch

from cst_torchrl.basis import abstract_features
from cst_torchrl.skills.demonstrations import demonstrated_pairs, reward_scale

__all__ = ["InitStep", "LeastSquares", "Imitation", "Replay", "INIT_STEPS"]


def _demonstrations(tree, step: str, rewards: bool = False):
    if not tree.actions or (rewards and not tree.rewards):
        need = "actions and rewards" if rewards else "actions"
        raise ValueError(f"init step {step} needs the demonstrations' {need} in the tree "
                         f"(SkillTree.from_chains(..., actions=, rewards=) or CSTTransform)")
    return tree.actions, tree.rewards


class InitStep:
    """One initialisation step: ``apply(options, tree)`` changes the options' Q weights in place."""

    def apply(self, options, tree) -> None:  # pragma: no cover - interface
        raise NotImplementedError


@dataclass
class LeastSquares(InitStep):
    """``Q_o(s, a) = V_o(s)``, the least-squares value fit of node ``o``'s segments to their
    returns (``SkillTree.value_stats``)."""

    @torch.no_grad()
    def apply(self, options, tree) -> None:
        if tree.merge_order != options.order:
            raise ValueError(f"init step LeastSquares needs the tree's merge order ({tree.merge_order}) = option "
                             f"order ({options.order})")
        R = options.num_runs
        for n in tree.nodes:
            grp = options.groups[int(options.group[n.id])]
            w = tree.value_stats(n.id).weights(tree.prior).to(grp.q.weight)  # [m]
            grp.q.weight[:, int(options.local[n.id])] = w.reshape(1, 1, -1).expand(R, options.num_actions, -1)


@dataclass
class Imitation(InitStep):
    """``Q_o += margin * P_o(a | s)``, a logistic fit of the demonstrated actions (module docstring).

    Args:
        margin: scale of the added values (``None``: the demonstrations' reward scale,
            :func:`~cst_torchrl.skills.demonstrations.reward_scale`; PinBall: 10,000).
        ridge: penalty, relative to the mean squared feature norm.
        scope: ``"own"`` (the option's segments) or ``"children"`` (and its children's).
    """

    margin: Optional[float] = None
    ridge: float = 1e-4
    scope: str = "children"

    def __post_init__(self):
        if self.scope not in ("own", "children"):
            raise ValueError(f"Imitation scope must be 'own' or 'children', got {self.scope!r}")

    @torch.no_grad()
    def apply(self, options, tree) -> None:
        _demonstrations(tree, "Imitation")
        margin = reward_scale(tree) if self.margin is None else float(self.margin)
        for o, x, a in zip(options.options, *demonstrated_pairs(tree, options.options, self.scope)):
            grp = options.groups[o.group]
            phi = abstract_features(grp.abstraction, grp.basis, x)
            lam = float(self.ridge) * float((phi * phi).sum(-1).mean())
            w = _softmax_fit(phi, a, options.num_actions, lam)  # [m, A]
            grp.q.weight[:, o.local] += margin * w.T.to(grp.q.weight)


def _softmax_fit(phi, a, num_actions: int, lam: float):
    """Weights ``[m, A]`` of a multinomial logistic regression of actions ``a [n]`` on features
    ``phi [n, m]`` (float64): summed cross-entropy plus ``lam ||w||^2``, minimised by L-BFGS from
    zero (deterministic), the logits then scaled so that their spread ``max - min`` over the
    actions averages 1 over the ``n`` states."""
    w = torch.zeros(phi.shape[1], num_actions, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([w], max_iter=500, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = torch.nn.functional.cross_entropy(phi @ w, a, reduction="sum") + lam * (w * w).sum()
        loss.backward()
        return loss

    with torch.enable_grad():
        opt.step(closure)
    w = w.detach()
    z = phi @ w
    return w / max(float((z.max(-1).values - z.min(-1).values).mean()), 1e-12)


@dataclass
class Replay(InitStep):
    """``passes`` passes of experience replay of every option's demonstrated segments."""

    passes: int = 10

    @torch.no_grad()
    def apply(self, options, tree) -> None:
        actions, rewards = _demonstrations(tree, "Replay", rewards=True)
        s, a, r, s2, term, opt, off = [], [], [], [], [], [], []
        for o in options.options:
            for k, st, en in o.segments:
                obs = tree.observations[k].double()
                t = torch.arange(st, en + 1)
                s.append(obs[t])
                s2.append(obs[(t + 1).clamp(max=obs.shape[0] - 1)])
                a.append(torch.as_tensor(actions[k]).reshape(-1)[t].long())
                rr = torch.as_tensor(rewards[k], dtype=torch.float64).reshape(-1)[t].clone()
                last = t == en
                if o.parent >= 0:
                    rr = rr + last.double() * options.termination_reward
                r.append(rr)
                term.append(last)
                opt.append(torch.full_like(t, o.id))
                off.append(t - st)
        s, s2, a, r = torch.cat(s), torch.cat(s2), torch.cat(a), torch.cat(r)
        term, opt, off = torch.cat(term), torch.cat(opt), torch.cat(off)
        order = torch.argsort(off, stable=True)
        s, s2, a, r, term, opt, off = (v[order] for v in (s, s2, a, r, term, opt, off))
        counts = torch.bincount(off).tolist()
        bounds = [0] + torch.cumsum(torch.tensor(counts), 0).tolist()
        run0 = torch.zeros_like(opt)
        for _ in range(int(self.passes)):
            for i in range(len(counts)):
                sl = slice(bounds[i], bounds[i + 1])
                options.q_update(s[sl], a[sl], r[sl], s2[sl], term[sl], run0[sl], opt[sl],
                                 add_termination_reward=False)
        for grp in options.groups:
            grp.q.weight.copy_(grp.q.weight[:1].expand_as(grp.q.weight))


INIT_STEPS = (LeastSquares, Imitation, Replay)
