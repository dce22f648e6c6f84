"""Options built from a skill tree (paper sections 3 and 4.1; docs/algorithm.md, "Options and learning").

Every tree node becomes an option ``o``:

* **Initiation set** ``I_o``: an :class:`~cst_torchrl.learners.InitiationClassifier` (logistic
  regression on 2nd-order polynomial features of the node's abstraction, learning rate 0.1, 100
  sweeps per new point), first fit on the states of the node's demonstrated segments (against
  uniform pseudo-negatives, see the classifier's docstring) and refined from later executions:
  the start state of an execution that reached its target is a positive, of one that ran out of
  steps a negative (:meth:`OptionSet.refine`).
* **Termination** ``beta_o``: the option's target holds -- its parent's initiation set
  (``parent[o] >= 0``), or the task goal (the env's termination) for a root (``parent[o] = -1``).
  An execution also ends after ``step_cap[o]`` steps (a failure; ``step_cap_factor`` = 2 times the
  option's longest demonstrated segment, at least ``min_step_cap`` = 50 and at most ``max_step_cap`` = 500) and when
  the episode ends. It does *not* end on leaving the option's own initiation set (skill chaining
  runs an option until its target or its time-out; the initiation set only gates the start).
* **Policy**: Q-learning (the paper: alpha 0.0005 scaled per feature by ``1/||c||``, gamma 1,
  epsilon 0.01) over an order-3 Fourier basis of the node's abstraction. CST's default is
  ``OptionConfig.alpha = 0``: the policies keep their initialisation (below), and only the
  initiation sets and the manager learn (a deviation, docs/deviations.md, 36, measured: Q-learning
  made the PinBall agents worse on all eight trees measured; skill chaining's options, which
  start from nothing, learn at 0.0005), and act greedily, ``OptionConfig.epsilon = 0`` (37: a
  policy that does not learn gains nothing from exploring, and a random PinBall action knocks the
  ball off the demonstrated path). Option reward = the domain reward, plus
  ``termination_reward`` on reaching the target for a non-root option (default 10,000, the
  PinBall goal reward: the paper, section 7, "each option reward can be obtained from [the domain
  reward] by adding in a termination reward"; without it a non-root option's demonstrated actions
  would be the only ones pushed *below* the untried actions' zero initial values by replay). A
  root's target is the goal, whose reward the domain already pays, so it gets nothing extra.
  Steps that reach the target are terminal (no bootstrap); a time-out bootstraps.
  With ``update_inside_only`` (a deviation, the default) an execution learns only from
  the steps that start inside the option's own initiation set: an option that drifts off its
  region keeps running toward its target, but its transitions there, with bootstraps from the
  Fourier fit's arbitrary extrapolation, no longer move the (global) fit inside the region
  (measured, ``benchmarks/RESULTS.md``, PinBall learning).
* **Initialisation**: :class:`OptionConfig` ``init``, a list of steps applied in order
  (:mod:`cst_torchrl.skills.option_init`: least squares, imitation, replay).
* **The demonstrations stay in the objective** (``large_margin``, a deviation, default 10,000):
  after every TD update of an option, one of its demonstrated ``(s, a_E)`` pairs (own and
  children's segments, :func:`demonstrated_pairs`), drawn uniformly, gets DQfD's large-margin
  step (Hester et al. 2018; :meth:`OptionSet.margin_update`,
  :meth:`~cst_torchrl.learners.LinearQ.large_margin_update`). Without it Q-learning erodes the
  imitation's one-time offset: the TD targets' ``max`` already holds the offset, so every
  non-demonstrated action is pushed up toward it and, through the global basis, at the
  demonstrated states too (measured: ``benchmarks/RESULTS.md``, "Why CST options unlearn").

All options of a tree are ONE batched structure, :class:`OptionSet`: options are grouped by
abstraction (PinBall: one group); each group holds one :class:`~cst_torchrl.learners.LinearQ`
``[R, O_g, A, m_g]`` and one initiation classifier ``[R, O_g, F_g]`` for all ``R`` runs and its
``O_g`` options. Per-step work loops over the groups only (never over options or envs).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, List, Optional, Sequence

import torch
from torch import Tensor, nn

from cst_torchrl.basis import Abstraction, FourierBasis, abstract_features
from cst_torchrl.learners import InitiationClassifier, LinearQ, kernels
from cst_torchrl.learners.kernels import view

__all__ = ["Option", "OptionSet", "OptionConfig", "OptionLearning", "InitiationConfig", "demonstrated_pairs"]


@dataclass
class InitiationConfig:
    """Settings of the options' initiation classifiers (:class:`~cst_torchrl.learners.InitiationClassifier`):
    polynomial ``order`` (paper: 2), learning rate ``lr`` (paper: 0.1), ``sweeps_per_point``
    (paper: 100) capped at ``max_sweeps`` a call, ``negative_ratio`` uniform pseudo-negatives per
    positive in the first fit (1; CST's options: 0.25, :class:`OptionConfig`), ``capacity`` stored
    points per (run, option)."""

    order: int = 2
    lr: float = 0.1
    sweeps_per_point: int = 100
    max_sweeps: int = 1000
    negative_ratio: float = 1.0
    capacity: int = 2000


def _default_init() -> list:
    from cst_torchrl.skills.option_init import Imitation, LeastSquares

    return [LeastSquares(), Imitation()]


@dataclass
class OptionLearning:
    """The options' learners, as CST's options and skill chaining's share them: Q-learning over
    an order-``order`` Fourier basis (paper: 3) with ``alpha`` (0.0005, scaled per feature),
    ``epsilon`` (0.01), ``gamma`` (1); ``termination_reward`` on reaching the target, for non-root
    options (10,000: PinBall's goal reward); ``update_inside_only``: learn only from steps inside the
    option's own initiation set (a deviation)."""

    order: int = 3
    alpha: float = 0.0005
    epsilon: float = 0.01
    gamma: float = 1.0
    termination_reward: float = 10000.0
    update_inside_only: bool = True


@dataclass
class OptionConfig(OptionLearning):
    """Settings of the options built from a tree (module docstring); the defaults are the
    measured winners on PinBall (``benchmarks/RESULTS.md``, "PinBall learning"; deviations from
    the paper in docs/deviations.md).

    Args:
        init: initialisation steps applied in order (:mod:`cst_torchrl.skills.option_init`;
            default least squares, then imitation over own and children's segments, margin
            10,000; the paper: ``[Replay()]``). A mapping with a Hydra ``_target_`` is
            instantiated.
        order: Fourier order of the option policies (paper: 3).
        alpha: the options' Q-learning step size, scaled per feature (**0: the policies keep their
            initialisation**, a deviation, docs/deviations.md, 36: on eight PinBall trees
            Q-learning at the paper's 0.0005 made the agents worse over 50 episodes; the
            initiation sets and the manager still learn).
        epsilon: the options' exploration rate (**0: greedy**, a deviation, docs/deviations.md, 37;
            the paper: 0.01; set it with ``alpha > 0``).
        gamma: Q-learning's discount (paper: 1).
        termination_reward: added on reaching the target, non-root options (10,000: PinBall's goal reward).
        update_inside_only: learn only from steps inside the option's own initiation set (a deviation).
        large_margin: ``l`` of the large-margin step on demonstrated pairs after every TD update
            (:meth:`OptionSet.margin_update`; a deviation; 10,000, the imitation margin; 0: none,
            the paper); it acts only where ``alpha > 0``.
        step_cap_factor: an execution's step cap, in lengths of the option's longest demonstrated
            segment (2: skill chaining's window, a guess the paper leaves open).
        min_step_cap, max_step_cap: bounds of the step cap.
        initiation: the initiation classifiers' settings (**0.25 pseudo-negatives per positive in
            the first fit**, a deviation, docs/deviations.md, 38: with 1 the set, a Gaussian
            envelope of the segment's states, leaves out the segment's far ends, the demonstrations'
            start states among them; skill chaining keeps 1).
    """

    init: List[Any] = field(default_factory=_default_init)
    alpha: float = 0.0
    epsilon: float = 0.0
    large_margin: float = 10000.0
    step_cap_factor: float = 2.0
    min_step_cap: int = 50
    max_step_cap: int = 500
    initiation: InitiationConfig = field(default_factory=lambda: InitiationConfig(negative_ratio=0.25))

    def __post_init__(self):
        from cst_torchrl.skills.option_init import INIT_STEPS, InitStep

        steps = []
        for k, st in enumerate(self.init):
            if isinstance(st, dict) or (hasattr(st, "keys") and "_target_" in st):
                from hydra.utils import instantiate

                try:
                    st = instantiate(st)
                except Exception as e:  # noqa: BLE001 - a bad step is the user's input
                    raise ValueError(f"init step {k + 1}: {str(e).splitlines()[0]}") from None
            if not isinstance(st, InitStep):
                names = ", ".join(f"{c.__module__}.{c.__name__}" for c in INIT_STEPS)
                raise ValueError(f"init step {k + 1}: {st!r} is not an init step ({names})")
            steps.append(st)
        self.init = steps
        if isinstance(self.initiation, dict):
            self.initiation = InitiationConfig(**self.initiation)


@dataclass(frozen=True)
class Option:
    """Description of one option (a tree node): its id, target (``parent``, -1 = the goal),
    abstraction group and index in it, step cap and demonstrated segments ``(traj, start, end)``."""

    id: int
    parent: int
    group: int
    local: int
    step_cap: int
    segments: tuple[tuple[int, int, int], ...] = ()


def demonstrated_pairs(tree, options: Sequence[Option], scope: str = "children") -> tuple[list, list]:
    """The demonstrated ``(state, action)`` pairs of every option: the states ``[n_o, D]`` (float64)
    and actions ``[n_o]`` (long) of its own segments (``scope="own"``) or of those and its
    children's (``"children"``: where a child hands over). Needs the tree's demonstrated actions."""
    if scope not in ("own", "children"):
        raise ValueError(f"scope must be 'own' or 'children', got {scope!r}")
    if not tree.actions:
        raise ValueError("the options' demonstrated pairs need the demonstrations' actions in the tree "
                         "(SkillTree.from_chains(..., actions=) or CSTTransform)")
    states, actions = [], []
    for o in options:
        segs = o.segments
        if scope == "children":
            segs = segs + sum((c.segments for c in options if c.parent == o.id), ())
        states.append(torch.cat([tree.observations[k][st:en + 1] for k, st, en in segs]).double())
        actions.append(torch.cat([torch.as_tensor(tree.actions[k]).reshape(-1)[st:en + 1] for k, st, en in segs]).long())
    return states, actions


class _Group(nn.Module):
    """The options of one abstraction: one Q-learner and one initiation classifier."""

    def __init__(self, abstraction: Abstraction, num_runs: int, num_options: int, num_actions: int, order: int,
                 q_kw: dict, init_kw: dict):
        super().__init__()
        self.abstraction = abstraction
        self.basis = FourierBasis(abstraction.dim, order)
        self.q = LinearQ.from_basis(self.basis, num_runs, num_actions, num_options, **q_kw)
        self.initiation = InitiationClassifier(num_runs, num_options, abstraction, **init_kw)

    def features(self, obs: Tensor) -> Tensor:
        return abstract_features(self.abstraction, self.basis, obs, self.q.weight.dtype)


class OptionSet(nn.Module):
    """``O`` options (of ``R`` runs) as one batched structure.

    Args:
        num_runs: ``R``.
        abstractions: one per group.
        groups: ``[O]`` group of each option.
        parents: ``[O]`` target of each option (-1: the goal).
        step_caps: ``[O]`` step cap of one execution.
        num_actions: primitive actions ``A`` (PinBall: 5).
        order: Fourier order of the option policies (paper: 3).
        alpha, gamma, epsilon: Q-learning parameters (paper: 0.0005, 1, 0.01).
        termination_reward: added on reaching the target for non-root options (module docstring).
        initiation_kw: extra arguments of :class:`InitiationClassifier` (defaults: order 2, lr 0.1,
            100 sweeps per point).
        update_inside_only: the training loop's intra-option Q-learning skips the steps that start
            outside the executing option's own initiation set (:meth:`learns_at`; module docstring).
        options: optional :class:`Option` descriptions (kept for reference).

    Buffers: ``parent [O]``, ``step_cap [O]``, ``group [O]``, ``local [O]`` (long); each group's
    ``q.weight [R, O_g, A, m_g]`` and classifier buffers (all in ``state_dict``).
    """

    parent: Tensor
    step_cap: Tensor
    group: Tensor
    local: Tensor

    def __init__(self, num_runs: int, abstractions: Sequence[Abstraction], groups: Sequence[int],
                 parents: Sequence[int], step_caps: Sequence[int], *, num_actions: int = 5, order: int = 3,
                 alpha: float = 0.0005, gamma: float = 1.0, epsilon: float = 0.01,
                 termination_reward: float = 10000.0, initiation_kw: Optional[dict] = None,
                 update_inside_only: bool = False, large_margin: float = 0.0,
                 options: Optional[Sequence[Option]] = None, dtype: torch.dtype = torch.float32):
        super().__init__()
        O = len(groups)
        if not (len(parents) == len(step_caps) == O) or O == 0:
            raise ValueError("OptionSet: groups, parents and step_caps need one entry per option (at least one)")
        if any(p >= O or p < -1 for p in parents):
            raise ValueError("OptionSet: a parent must be -1 or an option index")
        self.num_runs, self.num_options, self.num_actions = int(num_runs), O, int(num_actions)
        self.order, self.gamma, self.termination_reward = int(order), float(gamma), float(termination_reward)
        self.update_inside_only = bool(update_inside_only)
        if large_margin < 0:
            raise ValueError(f"OptionSet: large_margin must be >= 0, got {large_margin}")
        self.large_margin = float(large_margin)
        self.options = list(options) if options is not None else []
        g = torch.as_tensor(list(groups), dtype=torch.long)
        local = torch.zeros(O, dtype=torch.long)
        for k in range(len(abstractions)):
            sel = (g == k).nonzero().squeeze(-1)
            local[sel] = torch.arange(sel.numel())
        self.register_buffer("group", g)
        self.register_buffer("local", local)
        self.register_buffer("parent", torch.as_tensor(list(parents), dtype=torch.long))
        self.register_buffer("step_cap", torch.as_tensor(list(step_caps), dtype=torch.long))
        q_kw = dict(alpha=alpha, gamma=gamma, epsilon=epsilon, dtype=dtype)
        init_kw = dict(order=2, lr=0.1, sweeps_per_point=100, dtype=dtype) | dict(initiation_kw or {})
        self.groups = nn.ModuleList(
            _Group(ab, num_runs, int((g == k).sum()), num_actions, order, q_kw, init_kw)
            for k, ab in enumerate(abstractions)
        )
        if any(int((g == k).sum()) == 0 for k in range(len(abstractions))):
            raise ValueError("OptionSet: every abstraction group needs an option")
        self._members = [(g == k).nonzero().squeeze(-1) for k in range(len(abstractions))]

    # ------------------------------------------------------------------ building from a tree
    @classmethod
    def from_tree(cls, tree, num_runs: int, num_actions: int, config: Optional["OptionConfig"] = None,
                  generator: Optional[torch.Generator] = None, dtype: torch.dtype = torch.float32,
                  initialise: bool = True) -> "OptionSet":
        """Options of every node of ``tree`` (a ``SkillTree``; option ``k`` = node ``k``) for
        ``num_runs`` runs and ``num_actions`` primitive actions, set up as ``config`` says (default :class:`OptionConfig`): the
        initiation sets first fit on the nodes' member states (pseudo-negatives from
        ``generator``), then the ``config.init`` steps applied in order
        (:mod:`cst_torchrl.skills.option_init`); ``initialise=False``: neither (weights to be loaded)."""
        c = OptionConfig() if config is None else config
        used = sorted({n.model for n in tree.nodes})
        group_of_model = {m: k for k, m in enumerate(used)}
        opts = []
        for n in tree.nodes:
            segs = tuple((k, tree.chains[k][j].start, tree.chains[k][j].end) for k, j in n.members)
            longest = max(e - s + 1 for _, s, e in segs)
            cap = int(min(c.max_step_cap, max(c.min_step_cap, round(c.step_cap_factor * longest))))
            opts.append(Option(n.id, -1 if n.parent is None else int(n.parent), group_of_model[n.model], 0, cap, segs))
        self = cls(num_runs, [tree.models[m].abstraction for m in used], [o.group for o in opts],
                   [o.parent for o in opts], [o.step_cap for o in opts], num_actions=num_actions,
                   order=c.order, alpha=c.alpha, gamma=c.gamma, epsilon=c.epsilon,
                   termination_reward=c.termination_reward, initiation_kw=dataclasses.asdict(c.initiation),
                   update_inside_only=c.update_inside_only, large_margin=c.large_margin, options=opts, dtype=dtype)
        self.options = [Option(o.id, o.parent, o.group, int(self.local[o.id]), o.step_cap, o.segments) for o in opts]
        if c.large_margin:
            self.set_demonstrations(*demonstrated_pairs(tree, self.options))
        if initialise:
            self.fit_initiation([tree.member_states(n.id) for n in tree.nodes], generator=generator)
            for step in c.init:
                step.apply(self, tree)
        return self

    @torch.no_grad()
    def fit_initiation(self, states: Sequence[Tensor], generator: Optional[torch.Generator] = None) -> None:
        """First fit of every option's initiation set (all runs) on the positives ``states[o] [n_o, D]``
        (against the classifier's uniform pseudo-negatives, drawn from ``generator``)."""
        for k, grp in enumerate(self.groups):
            mem = self._members[k].tolist()
            xs = [states[o] for o in mem]
            x = torch.cat(xs).repeat(self.num_runs, 1)
            y = torch.ones(x.shape[0], dtype=torch.bool)
            n = torch.tensor([s.shape[0] for s in xs])
            opt = torch.repeat_interleave(torch.arange(len(mem)), n).repeat(self.num_runs)
            run = torch.arange(self.num_runs).repeat_interleave(int(n.sum()))
            grp.initiation.fit(x, run, opt, labels=y, generator=generator)

    def set_demonstrations(self, states: Sequence[Tensor], actions: Sequence[Tensor]) -> None:
        """Keep every option's demonstrated pairs (``states[o] [n_o, D]``, ``actions[o] [n_o]``) for
        :meth:`margin_update`, per group as features ``demo_phi [n, m_g]``, ``demo_action [n]`` and
        each option's slice ``demo_first, demo_count [O_g]`` (derived from the tree: not saved)."""
        for k, grp in enumerate(self.groups):
            mem = self._members[k].tolist()
            if any(states[o].shape[0] == 0 for o in mem):
                raise ValueError("OptionSet: every option needs a demonstrated pair")
            count = torch.tensor([states[o].shape[0] for o in mem])
            grp.register_buffer("demo_phi", torch.cat([grp.features(states[o]) for o in mem]), persistent=False)
            grp.register_buffer("demo_action", torch.cat([actions[o] for o in mem]), persistent=False)
            grp.register_buffer("demo_first", torch.cumsum(count, 0) - count, persistent=False)
            grp.register_buffer("demo_count", count, persistent=False)

    # ------------------------------------------------------------------ per-step queries
    def _split(self, option: Tensor):
        """Yield ``(group, rows, local index)`` of the rows whose option is in each group."""
        if len(self.groups) == 1:
            yield self.groups[0], None, self.local[option]
            return
        g = self.group[option]
        for k, grp in enumerate(self.groups):
            rows = (g == k).nonzero().squeeze(-1)
            if rows.numel():
                yield grp, rows, self.local[option[rows]]

    def contains(self, obs: Tensor, run: Tensor) -> Tensor:
        """Initiation sets at ``obs [B, D]`` for runs ``run [B]``: ``[B, O]`` bool."""
        if len(self.groups) == 1:
            return self.groups[0].initiation.contains(obs, run)
        out = torch.zeros(obs.shape[0], self.num_options, dtype=torch.bool, device=obs.device)
        for k, grp in enumerate(self.groups):
            out[:, self._members[k]] = grp.initiation.contains(obs, run)
        return out

    def targets(self, run: Tensor) -> Tensor:
        """Each row's options' targets ``[B, O]`` (long; -1: the goal) for runs ``run [B]``: ``parent``
        (the same in every run; a subclass may give each run its own)."""
        return self.parent.expand(run.shape[0], -1)

    def target_holds(self, obs: Tensor, run: Tensor, goal: Optional[Tensor] = None, inside: Optional[Tensor] = None) -> Tensor:
        """``beta_o(obs)`` for every option: the parent's initiation set holds (root: ``goal [B]``,
        default False): ``[B, O]`` bool. ``inside`` reuses a :meth:`contains` result."""
        inside = self.contains(obs, run) if inside is None else inside
        par = self.parent.clamp(min=0).expand(obs.shape[0], -1)
        hold = inside.gather(1, par)
        root = (self.parent < 0).expand_as(hold)
        g = torch.zeros(obs.shape[0], 1, dtype=torch.bool, device=obs.device) if goal is None else goal.reshape(-1, 1).bool()
        return torch.where(root, g.expand_as(hold), hold)

    def available(self, obs: Tensor, run: Tensor, inside: Optional[Tensor] = None) -> Tensor:
        """Options that may start at ``obs``: own initiation set holds and the target does not
        (an option whose target already holds would end at once): ``[B, O]`` bool. ``inside``
        reuses a :meth:`contains` result at ``obs``."""
        inside = self.contains(obs, run) if inside is None else inside
        return inside & ~self.target_holds(obs, run, inside=inside)

    def terminates(self, obs: Tensor, run: Tensor, option: Tensor, steps: Tensor,
                   goal: Optional[Tensor] = None, inside: Optional[Tensor] = None) -> tuple[Tensor, Tensor]:
        """For rows executing ``option [B]`` (>= 0) after ``steps [B]`` steps, now at ``obs``:
        ``(ended, success)`` with ``success`` = target reached, ``ended`` = success or time-out.
        ``inside`` reuses a :meth:`contains` result at ``obs``."""
        inside = self.contains(obs, run) if inside is None else inside
        if kernels.compiled(inside):
            B = option.shape[0]
            ended, success = torch.empty(B, dtype=torch.bool), torch.empty(B, dtype=torch.bool)
            g = torch.zeros(B, dtype=torch.bool) if goal is None else goal.reshape(-1).bool()
            kernels.option_termination(view(inside.contiguous()), view(self.targets(run)), view(g),
                                       view(option.long().contiguous()), view(steps.long().contiguous()),
                                       view(self.step_cap), view(ended), view(success))
            return ended, success
        opt = option.clamp(min=0)
        hold = self.target_holds(obs, run, goal, inside=inside).gather(1, opt.unsqueeze(1)).squeeze(1)
        success = hold & (option >= 0)
        ended = success | ((option >= 0) & (steps >= self.step_cap[opt]))
        return ended, success

    def learns_at(self, obs: Tensor, run: Tensor, option: Tensor, inside: Optional[Tensor] = None) -> Tensor:
        """Rows ``[B]`` whose step from ``obs`` updates the executing ``option [B]`` (>= 0): all of
        them, or with ``update_inside_only`` those inside the option's own initiation set
        (``inside`` reuses a :meth:`contains` result at ``obs``)."""
        if not self.update_inside_only:
            return torch.ones_like(option, dtype=torch.bool)
        inside = self.contains(obs, run) if inside is None else inside
        return inside.gather(1, option.clamp(min=0).unsqueeze(1)).squeeze(1)

    def q_values(self, obs: Tensor, run: Tensor, option: Tensor) -> Tensor:
        """``Q_o(obs, .)`` of each row's option: ``[B, A]``."""
        opt = option.clamp(min=0)
        out = torch.zeros(obs.shape[0], self.num_actions, dtype=self.groups[0].q.weight.dtype, device=obs.device)
        for grp, rows, loc in self._split(opt):
            if rows is None:
                return grp.q.q_values(grp.features(obs), run, loc)
            out[rows] = grp.q.q_values(grp.features(obs[rows]), run[rows], loc)
        return out

    def act(self, obs: Tensor, run: Tensor, option: Tensor, generator: Optional[torch.Generator] = None,
            epsilon: Optional[float] = None) -> Tensor:
        """Epsilon-greedy primitive actions of each row's option: ``[B]`` long."""
        from cst_torchrl.learners import epsilon_greedy

        eps = self.groups[0].q.epsilon if epsilon is None else epsilon
        return epsilon_greedy(self.q_values(obs, run, option), eps, generator)

    # ------------------------------------------------------------------ learning
    @torch.no_grad()
    def q_update(self, obs: Tensor, action: Tensor, reward: Tensor, next_obs: Tensor, success: Tensor,
                 run: Tensor, option: Tensor, *, add_termination_reward: bool = True,
                 features: Optional[tuple[Tensor, Tensor]] = None) -> None:
        """Intra-option Q-learning of the executing options on ``(s, a, r, s')`` (``[B]`` rows):
        ``success`` marks steps that reached the option's target (terminal, plus the termination
        reward for non-roots when ``add_termination_reward``). ``features = (phi, next_phi)``:
        the features of ``obs`` and ``next_obs`` when already computed (one abstraction group)."""
        if obs.shape[0] == 0:
            return
        reward = reward.to(torch.float64)
        if add_termination_reward and self.termination_reward:
            bonus = success.bool() & (self.parent[option] >= 0)
            reward = reward + bonus.double() * self.termination_reward
        for grp, rows, loc in self._split(option):
            if rows is None:
                phi, next_phi = (grp.features(obs), grp.features(next_obs)) if features is None else features
                grp.q.q_learning_update(phi, action, reward, next_phi, success.bool(), run, loc)
            else:
                grp.q.q_learning_update(grp.features(obs[rows]), action[rows], reward[rows], grp.features(next_obs[rows]),
                                        success[rows].bool(), run[rows], loc)

    @property
    def learning(self) -> bool:
        """Whether the option policies learn (some group's ``alpha > 0``); with none, :meth:`learn`
        does nothing (no draws either)."""
        return any(grp.q.alpha > 0 for grp in self.groups)

    @torch.no_grad()
    def margin_update(self, run: Tensor, option: Tensor, generator: Optional[torch.Generator] = None) -> None:
        """The large-margin step (a deviation; DQfD, Hester et al. 2018) that keeps the
        demonstrations in the options' objective: for every row ``[B]`` (a TD update of ``option``
        in ``run`` just made), one demonstrated pair of that option, drawn uniformly from
        ``generator``, gets :meth:`LinearQ.large_margin_update` with ``l = large_margin`` at the
        options' ``alpha``. Nothing when ``large_margin`` is 0."""
        if not self.large_margin or option.shape[0] == 0:
            return
        u = torch.rand(option.shape[0], generator=generator, dtype=torch.float64, device=option.device)
        for grp, rows, loc in self._split(option):
            r = run if rows is None else run[rows]
            u_g = u if rows is None else u[rows]
            i = grp.demo_first[loc] + (u_g * grp.demo_count[loc]).long().clamp(max=grp.demo_count[loc] - 1)
            grp.q.large_margin_update(grp.demo_phi[i], grp.demo_action[i], self.large_margin, r, loc)

    @torch.no_grad()
    def learn(self, obs: Tensor, action: Tensor, reward: Tensor, next_obs: Tensor, success: Tensor, run: Tensor,
              option: Tensor, rows: Tensor, inside: Optional[Tensor] = None,
              features: Optional[tuple[Tensor, Tensor]] = None, generator: Optional[torch.Generator] = None, *,
              goal: Optional[Tensor] = None, next_inside: Optional[Tensor] = None,
              active: Optional[Tensor] = None) -> None:
        """The executing options' learning from one step ``(s, a, r, s')`` of every env row ``[B]``:
        the rows ``rows [B]`` (bool, executing: ``option >= 0``) that :meth:`learns_at` get
        :meth:`q_update` (``success [B]``: the target reached or the episode terminated), then
        :meth:`margin_update`. ``inside [B, O]``: the initiation sets at ``obs``, if evaluated;
        ``features = (phi, next_phi)`` ``[B, m]``: the (one-group) features of ``obs`` and
        ``next_obs``, if computed. On the CPU with those features, and the rules of this class
        (not a subclass's own ``q_update``), in two kernels (:func:`kernels.option_q_learning
        <cst_torchrl.learners.kernels.option_q_learning>`, :func:`kernels.option_margin
        <cst_torchrl.learners.kernels.option_margin>`), with the same draws. ``goal``,
        ``next_inside`` and ``active`` are for off-policy learners
        (:meth:`GrowingOptionSet.learn <cst_torchrl.skills.growing.GrowingOptionSet.learn>`)."""
        if not self.learning or not bool(rows.any()):
            return
        if features is not None and kernels.compiled(reward) and type(self).q_update is OptionSet.q_update:
            self._compiled_learn(action, reward, success, run, option, rows, inside, features, generator, obs)
            return
        i = rows.nonzero().squeeze(-1)
        u = i[self.learns_at(obs[i], run[i], option[i], None if inside is None else inside[i])]
        self.q_update(obs[u], action[u], reward[u], next_obs[u], success[u], run[u], option[u],
                      features=None if features is None else (features[0][u], features[1][u]))
        self.margin_update(run[u], option[u], generator)

    def _compiled_learn(self, action, reward, success, run, option, rows, inside, features, generator, obs) -> None:
        """:meth:`learn` on the CPU, one abstraction group."""
        grp = self.groups[0]
        q = grp.q
        R, O, A, m = q.weight.shape
        W = view(q.weight.view(R * O, A, m))
        if self.update_inside_only and inside is None:
            inside = self.contains(obs, run)
        inside = torch.zeros(0, 0, dtype=torch.bool) if inside is None else inside.contiguous()
        block = torch.empty(rows.shape[0], dtype=torch.long)
        phi, next_phi = (f.to(q.weight.dtype).contiguous() for f in features)
        n = kernels.option_q_learning(
            W, view(q.step_scales), view(phi), view(next_phi), O, view(run.long().contiguous()), view(self.local),
            view(self.parent), view(option.long().contiguous()), view(rows.contiguous()), view(inside),
            self.update_inside_only, view(action.long().contiguous()), view(reward.to(torch.float64).contiguous()),
            view(success.contiguous()), self.termination_reward, float(q.gamma), float(q.alpha), view(block))
        if self.large_margin and n:
            u = torch.rand(n, generator=generator, dtype=torch.float64)
            kernels.option_margin(W, view(q.step_scales), view(grp.demo_phi), view(grp.demo_action), view(grp.demo_first),
                                  view(grp.demo_count), view(block[:n]), O, view(u), self.large_margin, float(q.alpha))

    @torch.no_grad()
    def refine(self, start_obs: Tensor, success: Tensor, run: Tensor, option: Tensor) -> None:
        """Add ``start_obs [n, D]`` of finished executions to their options' initiation data
        (``success`` True: positive, False: negative) and re-sweep the touched classifiers."""
        if start_obs.shape[0] == 0:
            return
        for grp, rows, loc in self._split(option):
            if rows is None:
                grp.initiation.add(start_obs, success, run, loc)
            else:
                grp.initiation.add(start_obs[rows], success[rows], run[rows], loc)

    def extra_repr(self) -> str:
        return (f"R={self.num_runs}, O={self.num_options}, A={self.num_actions}, groups={len(self.groups)}, "
                f"parents={self.parent.tolist()}, step_caps={self.step_cap.tolist()}")
