"""Batched linear action-value functions: Sarsa, Q-learning and their SMDP forms.

One :class:`LinearQ` holds the weights of ``R`` independent learning runs (seeds) times ``O``
options (``O = 1`` for a single flat learner) times ``A`` actions over ``m`` features, in ONE
tensor ``weight [R, O, A, m]``::

    Q_{r,o}(s, a) = weight[r, o, a] . phi(s)

Evaluation never gathers a per-transition ``[B, A, m]`` weight matrix in the common layouts: it
multiplies the features by all options' weights at once and gathers the wanted option's ``A``
values afterwards (docs/torchrl.md, "Per-option weights": about 12 times faster at B = 1024, m = 256).

TD updates (all batched over ``B`` transitions, each with its own run and option)::

    target = G + gamma^k * (1 - terminal) * bootstrap
    delta  = target - Q_{r,o}(s, a)
    weight[r, o, a] += alpha * step_scales * delta * phi(s)

with ``k`` the duration of the (possibly temporally extended) action, ``G`` its accumulated
discounted reward ``sum_{i<k} gamma^i r_i`` (see :func:`discounted_sum`), and ``bootstrap`` either
``Q(s', a')`` (Sarsa, on-policy) or ``max_{a'} Q(s', a')`` (Q-learning), both under the same run
and, by default, the same option. ``k = 1`` gives the one-step rules.

Semantics of a batch (documented choice, tested): every ``delta`` of a batch is computed from the
weights *before* the batch (targets and predictions alike), and the increments are summed with
``index_add_`` -- a minibatch step with the sum of the per-transition semi-gradients at step size
``alpha`` each. Transitions whose update rows ``(r, o, a)`` differ and whose bootstraps read no row
that the batch writes therefore give exactly what a sequential loop of single updates gives; two
transitions on the same row add both of their increments (each computed from the old weights).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from torch import Tensor

from cst_torchrl._kernels import KernelModule, check_backend, uses_kernels, view
from cst_torchrl._kernels import linear_q as kernels

__all__ = ["LinearQ", "TDConfig", "epsilon_greedy", "discounted_sum"]


@dataclass
class TDConfig:
    """A linear TD learner's settings: step size ``alpha`` (scaled per feature by the basis's
    step scales; the paper: 0.0005), discount ``gamma`` (1) and the exploration rate ``epsilon``
    (0.01) of the policies acting on its values."""

    alpha: float = 0.0005
    gamma: float = 1.0
    epsilon: float = 0.01


def _argmax_random_ties(q: Tensor, generator: Optional[torch.Generator], mask: Optional[Tensor] = None) -> Tensor:
    """Greedy action of ``q [B, A]`` with ties broken uniformly at random: ``[B]`` long.

    ``mask [B, A]`` (bool) restricts the choice to the allowed actions (each row needs one)."""
    if mask is not None:
        q = q.masked_fill(~mask, float("-inf"))
    best = q.max(dim=-1, keepdim=True).values
    is_best = q == best
    u = torch.rand(q.shape, generator=generator, dtype=torch.float32, device=q.device)
    return torch.where(is_best, u, torch.full_like(u, -1.0)).argmax(dim=-1)


def epsilon_greedy(
    q: Tensor,
    epsilon: float,
    generator: Optional[torch.Generator] = None,
    mask: Optional[Tensor] = None,
    backend: str = "auto",
) -> Tensor:
    """Epsilon-greedy choice from action values ``q [B, A]``: ``[B]`` long.

    With probability ``epsilon`` an action uniform over the allowed ones, otherwise a greedy one
    (ties uniform at random). ``mask [B, A]`` bool marks the allowed actions (e.g. the options whose
    initiation set holds); every row must allow at least one. All draws use ``generator`` (which
    must live on ``q``'s device); ``backend``: the kernels' choice (:mod:`cst_torchrl._kernels`).
    """
    B, A = q.shape
    if uses_kernels(backend, q):  # the same draws, in the same order, as the torch path below
        u_tie, u_exp = (torch.rand((B, A), generator=generator, dtype=torch.float32) for _ in range(2))
        u_flag = torch.rand((B,), generator=generator, dtype=torch.float32)
        out = torch.empty(B, dtype=torch.long)
        m = torch.ones(B, A, dtype=torch.bool) if mask is None else mask.contiguous()
        kernels.epsilon_greedy(view(q.contiguous()), view(m), view(u_tie), view(u_exp), view(u_flag), float(epsilon),
                               view(out))
        return out
    greedy = _argmax_random_ties(q, generator, mask)
    u = torch.rand((B, A), generator=generator, dtype=torch.float32, device=q.device)
    if mask is not None:
        u = torch.where(mask, u, torch.full_like(u, -1.0))
    explore_action = u.argmax(dim=-1)  # uniform over allowed actions
    explore = torch.rand((B,), generator=generator, dtype=torch.float32, device=q.device) < epsilon
    return torch.where(explore, explore_action, greedy)


def discounted_sum(rewards: Tensor, gamma: float, lengths: Optional[Tensor] = None) -> Tensor:
    """SMDP reward ``sum_{i<k} gamma^i r_i`` of ``rewards [..., K]`` (the first ``lengths [...]``
    entries of each row; all ``K`` when ``None``): ``[...]``."""
    K = rewards.shape[-1]
    disc = gamma ** torch.arange(K, dtype=rewards.dtype, device=rewards.device)
    if lengths is not None:
        keep = torch.arange(K, device=rewards.device) < lengths.unsqueeze(-1)
        rewards = torch.where(keep, rewards, torch.zeros_like(rewards))
    return (rewards * disc).sum(-1)


def _check_fits(name: str, shape: tuple, dtype: torch.dtype) -> None:
    """Refuse, in one line naming it and its basis's size (the last of ``shape``), a learner whose
    weights would take more than half of this machine's memory (before they are allocated)."""
    import os

    size = torch.empty(0, dtype=dtype).element_size()
    for n in shape:
        size *= int(n)
    try:
        memory = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # no sysconf: no check
        return
    if size > memory // 2:
        raise ValueError(f"{name} weights {list(shape)} ({dtype}, a basis of {int(shape[-1]):,} features) take "
                         f"{size / 2**30:.1f} GiB, more than half of this machine's {memory / 2**30:.1f} GiB: lower the "
                         f"basis's order or the feature budget (basis.FEATURE_BUDGET), the options or the runs")


class LinearQ(KernelModule):
    """``R`` runs x ``O`` options of linear Q-functions over ``m`` features and ``A`` actions.

    Args:
        num_runs: ``R``, independent learning runs (seeds) sharing nothing but this tensor.
        num_options: ``O``; per-option learners of all options of all runs live in one tensor.
        num_actions: ``A``.
        num_features: ``m``.
        config: ``alpha``, ``gamma``, ``epsilon`` (:class:`TDConfig`).
        step_scales: ``[m]`` per-feature scale of ``alpha`` (Fourier: ``1/||c||``, 1 for ``c = 0``;
            see ``FourierBasis.step_scales``); ``None``: all ones.
        dense_limit: flat evaluation (arbitrary ``(run, option)`` per row) multiplies by all
            ``R * O`` weight blocks and gathers when ``R * O <= dense_limit``; above it, it
            gathers the ``[B, A, m]`` weights instead (measured on one CPU core at B = 1024, m = 256:
            dense 0.19 ms vs gather 1.8 ms at R*O = 4, equal near R*O = 64).
        dtype, device: of the weights (float32 default).
        backend: ``"auto"``, ``"torch"`` or ``"numba"`` (:mod:`cst_torchrl._kernels`).

    Buffers: ``weight [R, O, A, m]``, ``step_scales [m]`` (move with ``.to(device)``, saved in
    ``state_dict``).
    """

    weight: Tensor
    step_scales: Tensor

    def __init__(
        self,
        num_runs: int,
        num_actions: int,
        num_features: int,
        num_options: int = 1,
        config: Optional[TDConfig] = None,
        *,
        step_scales: Optional[Tensor] = None,
        dense_limit: int = 48,
        dtype: torch.dtype = torch.float32,
        device: Optional[torch.device | str] = None,
        backend: str = "auto",
    ):
        super().__init__()
        if min(num_runs, num_actions, num_features, num_options) < 1:
            raise ValueError("LinearQ: num_runs, num_actions, num_features, num_options must be >= 1")
        self.num_runs, self.num_options = int(num_runs), int(num_options)
        self.num_actions, self.num_features = int(num_actions), int(num_features)
        self.config = TDConfig() if config is None else config
        self.alpha, self.gamma, self.epsilon = (float(v) for v in (self.config.alpha, self.config.gamma,
                                                                    self.config.epsilon))
        self.backend = check_backend(backend)
        self.dense_limit = int(dense_limit)
        _check_fits("LinearQ", (num_runs, num_options, num_actions, num_features), dtype)
        self.register_buffer(
            "weight", torch.zeros(num_runs, num_options, num_actions, num_features, dtype=dtype, device=device)
        )
        if step_scales is None:
            scales = torch.ones(num_features, dtype=dtype, device=device)
        else:
            scales = torch.as_tensor(step_scales).to(dtype=dtype, device=device)
            if scales.shape != (num_features,):
                raise ValueError(f"step_scales must have shape [{num_features}], got {tuple(scales.shape)}")
        self.register_buffer("step_scales", scales)

    @classmethod
    def from_basis(cls, basis, num_runs: int, num_actions: int, num_options: int = 1,
                   config: Optional[TDConfig] = None, **kw) -> "LinearQ":
        """A learner over ``basis`` features with its per-feature step scales."""
        return cls(num_runs, num_actions, basis.num_features, num_options, config, step_scales=basis.step_scales(), **kw)

    # ------------------------------------------------------------------ evaluation
    def _index(self, run_idx: Tensor, option_idx: Optional[Tensor]) -> tuple[Tensor, Tensor]:
        if option_idx is None:
            if self.num_options != 1:
                raise ValueError("option_idx is required when num_options > 1")
            option_idx = torch.zeros_like(run_idx)
        return run_idx.long(), option_idx.long()

    def q_values(self, phi: Tensor, run_idx: Tensor, option_idx: Optional[Tensor] = None) -> Tensor:
        """Action values ``[B, A]`` of rows ``phi [B, m]`` under runs ``run_idx [B]`` and options
        ``option_idx [B]`` (``None`` when ``O = 1``)."""
        W = self.weight
        R, O, A, m = W.shape
        phi = phi.to(W.dtype)
        run_idx, option_idx = self._index(run_idx, option_idx)
        block = run_idx * O + option_idx  # [B]
        if uses_kernels(self.backend, W):
            out = torch.empty(phi.shape[0], A, dtype=W.dtype)
            kernels.linear_q_values(self.np("weight", (R * O, A, m)), view(phi.contiguous()), view(block), view(out))
            return out
        if R * O <= self.dense_limit:
            allq = (phi @ W.reshape(R * O * A, m).T).view(-1, R * O, A)
            return allq.gather(1, block.view(-1, 1, 1).expand(-1, 1, A)).squeeze(1)
        if O == 1 and run_idx.shape[0] == R and torch.equal(run_idx, torch.arange(R, device=run_idx.device)):
            # row r is run r (a flat learner or a manager over one env per run): the weights as
            # they lie, no [B, A, m] copy; the same product as below, bit for bit
            return torch.bmm(W[:, 0], phi.unsqueeze(-1)).squeeze(-1)
        Wg = W.reshape(R * O, A, m)[block]  # [B, A, m]
        return torch.einsum("bam,bm->ba", Wg, phi)

    # ------------------------------------------------------------------ learning
    @torch.no_grad()
    def td_update(
        self,
        phi: Tensor,
        action: Tensor,
        target: Tensor,
        run_idx: Tensor,
        option_idx: Optional[Tensor] = None,
    ) -> Tensor:
        """Move ``Q(s, a)`` toward ``target`` for a batch: ``weight[r, o, a] += alpha * scales *
        (target - Q) * phi``. Increments of one batch are summed (see module docstring).

        Shapes: ``phi [B, m]``, ``action, target, run_idx, option_idx [B]``. Returns ``delta [B]``,
        computed from the weights before the update.
        """
        q = self.q_values(phi, run_idx, option_idx)
        q_sa = q.gather(1, action.reshape(-1, 1).long()).squeeze(1)
        delta = target.reshape(-1).to(q_sa.dtype) - q_sa
        run_f, opt_f = self._index(run_idx, option_idx)
        R, O, A, m = self.weight.shape
        rows = (run_f * O + opt_f) * A + action.reshape(-1).long()
        step = self.alpha * delta
        inc = step.unsqueeze(1) * phi.to(self.weight.dtype) * self.step_scales
        self.weight.view(R * O * A, m).index_add_(0, rows, inc)
        return delta

    def _discount(self, like: Tensor, duration: Optional[Tensor], terminal: Optional[Tensor]) -> Tensor:
        if duration is None:
            disc = torch.full_like(like, self.gamma)
        else:
            disc = self.gamma ** duration.to(like.dtype)
        if terminal is not None:
            disc = torch.where(terminal.reshape(like.shape).bool(), torch.zeros_like(disc), disc)
        return disc

    @torch.no_grad()
    def sarsa_update(
        self,
        phi: Tensor,
        action: Tensor,
        reward: Tensor,
        next_phi: Tensor,
        next_action: Tensor,
        terminal: Optional[Tensor],
        run_idx: Tensor,
        option_idx: Optional[Tensor] = None,
        *,
        duration: Optional[Tensor] = None,
    ) -> Tensor:
        """(SMDP) Sarsa: ``target = reward + gamma^k (1 - terminal) Q(s', a')``, same run and option.

        ``reward`` is the accumulated discounted reward of the ``duration`` (``k``, default 1)
        steps; ``terminal`` (bool, ``None``: all False) drops the bootstrap. Shapes as in
        :meth:`td_update`; returns ``delta``.
        """
        if uses_kernels(self.backend, self.weight):
            return self._compiled_td(phi, action, reward, next_phi, next_action, terminal, run_idx, option_idx,
                                     duration)
        reward = reward.to(self.weight.dtype)
        q_next = self.q_values(next_phi, run_idx, option_idx)
        boot = q_next.gather(-1, next_action.long().unsqueeze(-1)).squeeze(-1)
        target = reward + self._discount(reward, duration, terminal) * boot
        return self.td_update(phi, action, target, run_idx, option_idx)

    @torch.no_grad()
    def q_learning_update(
        self,
        phi: Tensor,
        action: Tensor,
        reward: Tensor,
        next_phi: Tensor,
        terminal: Optional[Tensor],
        run_idx: Tensor,
        option_idx: Optional[Tensor] = None,
        *,
        duration: Optional[Tensor] = None,
    ) -> Tensor:
        """(SMDP) Q-learning: ``target = reward + gamma^k (1 - terminal) max_a' Q(s', a')``, same
        run and option. Arguments as in :meth:`sarsa_update`; returns ``delta``."""
        if uses_kernels(self.backend, self.weight):
            return self._compiled_td(phi, action, reward, next_phi, None, terminal, run_idx, option_idx, duration)
        reward = reward.to(self.weight.dtype)
        boot = self.q_values(next_phi, run_idx, option_idx).max(dim=-1).values
        target = reward + self._discount(reward, duration, terminal) * boot
        return self.td_update(phi, action, target, run_idx, option_idx)

    def _compiled_td(self, phi, action, reward, next_phi, next_action, terminal, run_idx, option_idx,
                     duration) -> Tensor:
        """:meth:`sarsa_update` (``next_action`` given) or :meth:`q_learning_update` (``None``) on the
        CPU: one call of :func:`~cst_torchrl._kernels.linear_q.linear_td_update`."""
        R, O, A, m = self.weight.shape
        dt = self.weight.dtype
        run_f, opt_f = self._index(run_idx, option_idx)
        B = run_f.shape[0]
        nxt = torch.full((B,), -1, dtype=torch.long) if next_action is None else next_action.reshape(-1).long()
        term = torch.zeros(B, dtype=torch.bool) if terminal is None else terminal.reshape(-1).bool()
        dur = torch.zeros(0, dtype=torch.long) if duration is None else duration.reshape(-1).long()
        delta = torch.empty(B, dtype=dt)
        kernels.linear_td_update(
            self.np("weight", (R * O, A, m)), self.np("step_scales"), view(phi.to(dt).contiguous()),
            view(run_f * O + opt_f), view(action.reshape(-1).long()), view(reward.reshape(-1).to(dt)),
            view(next_phi.to(dt).contiguous()), view(nxt), view(dur), view(term), float(self.gamma),
            self.alpha, view(delta))
        return delta

    @torch.no_grad()
    def large_margin_update(
        self,
        phi: Tensor,
        expert_action: Tensor,
        margin: float,
        run_idx: Tensor,
        option_idx: Optional[Tensor] = None,
    ) -> Tensor:
        """DQfD's large-margin term (Hester et al. 2018) on demonstrated pairs, as a squared hinge:
        ``v = max_a [Q(s, a) + l(a_E, a)] - Q(s, a_E)`` (``l = margin`` for ``a != a_E``, 0 for
        ``a_E``), and one semi-gradient step on ``v^2 / 2``: ``weight[r, o, a_E] += alpha * scales *
        v * phi`` and ``weight[r, o, a*] -= alpha * scales * v * phi`` (``a*`` the maximiser; no
        change where ``v = 0``, i.e. ``a_E`` already leads by ``margin``).

        Shapes: ``phi [B, m]``, ``expert_action, run_idx, option_idx [B]``. Returns ``v [B]``,
        computed from the weights before the update (increments of a batch summed, as in
        :meth:`td_update`)."""
        if uses_kernels(self.backend, self.weight):
            R, O, A, m = self.weight.shape
            run_f, opt_f = self._index(run_idx, option_idx)
            v = torch.empty(run_f.shape[0], dtype=self.weight.dtype)
            kernels.large_margin_update(
                self.np("weight", (R * O, A, m)), self.np("step_scales"), view(phi.to(self.weight.dtype).contiguous()),
                view(run_f * O + opt_f), view(expert_action.reshape(-1).long()), float(margin),
                self.alpha, view(v))
            return v
        q = self.q_values(phi, run_idx, option_idx)
        a_e = expert_action.reshape(-1, 1).long()
        lifted = (q + float(margin)).scatter(1, a_e, q.gather(1, a_e))
        best = lifted.argmax(1)
        v = lifted.gather(1, best.unsqueeze(1)).squeeze(1) - q.gather(1, a_e).squeeze(1)
        run_f, opt_f = self._index(run_idx, option_idx)
        R, O, A, m = self.weight.shape
        block = (run_f * O + opt_f) * A
        inc = (self.alpha * v).unsqueeze(1) * phi.to(self.weight.dtype) * self.step_scales
        W = self.weight.view(R * O * A, m)
        W.index_add_(0, block + a_e.squeeze(1), inc)
        W.index_add_(0, block + best, -inc)
        return v

    def extra_repr(self) -> str:
        R, O, A, m = self.weight.shape
        return f"R={R}, O={O}, A={A}, m={m}, alpha={self.alpha}, gamma={self.gamma}, epsilon={self.epsilon}"
