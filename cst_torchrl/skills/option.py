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
  ``termination_reward`` on reaching the target for a non-root option (CST's default: the
  demonstrations' reward scale, :func:`~cst_torchrl.skills.demonstrations.reward_scale`, PinBall's
  goal reward of 10,000; the paper, section 7, "each option reward can be obtained from [the domain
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
* **The demonstrations stay in the objective** (``large_margin``, a deviation, default the reward scale):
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
from typing import Any, List, NamedTuple, Optional, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from cst_torchrl._kernels import KernelModule, check_backend, flat, uses_kernels, view
from cst_torchrl._kernels import options as kernels
from cst_torchrl.basis import Abstraction, FourierBasis, abstract_features
from cst_torchrl.learners import InitiationClassifier, InitiationConfig, LinearQ, Observed, TDConfig, epsilon_greedy
from cst_torchrl.learners.observed import key
from cst_torchrl.skills.demonstrations import demonstrated_pairs, reward_scale

__all__ = ["Option", "OptionSet", "OptionConfig", "OptionLearning", "InitiationConfig", "Transition",
           "demonstrated_pairs", "observed"]


class Transition(NamedTuple):
    """One loop step of every env row ``[B]``, as the options see it: the states ``s`` and ``next``
    (:class:`~cst_torchrl.learners.Observed`), the primitive ``action`` (long), ``reward``
    (float64), ``goal`` (bool: the episode terminated, a terminal state for learning), the
    executing ``option`` (-1: none) after ``steps`` steps (long), the ``active`` rows (bool: the
    row's run is short of its episodes) and ``reached`` (bool: the step reached the task's goal,
    the root options' target; ``None``: where it terminated, ``goal``)."""

    s: Observed
    next: Observed
    action: Tensor
    reward: Tensor
    goal: Tensor
    option: Tensor
    steps: Tensor
    active: Tensor
    reached: Optional[Tensor] = None

    @property
    def success(self) -> Tensor:
        """``reached``, or ``goal`` where the task's goal is its terminal states."""
        return self.goal if self.reached is None else self.reached


def observed(s, run: Optional[Tensor] = None) -> Observed:
    """``s`` itself if an :class:`~cst_torchrl.learners.Observed`, else observations ``[B, D]`` of runs ``run [B]``."""
    if isinstance(s, Observed):
        return s
    if run is None:
        raise ValueError("observations need their runs (run [B])")
    return Observed(s, run.long().contiguous())


def _default_init() -> list:
    from cst_torchrl.skills.option_init import Imitation, LeastSquares

    return [LeastSquares(), Imitation()]


@dataclass
class OptionLearning(TDConfig):
    """The options' learners, as CST's options and skill chaining's share them: Q-learning over
    an order-``order`` Fourier basis (paper: 3) with ``alpha`` (0.0005, scaled per feature),
    ``epsilon`` (0.01), ``gamma`` (1); ``termination_reward`` on reaching the target, for non-root
    options (0: reaching it ends the execution, nothing more; a domain sets its own, e.g. PinBall's
    goal reward, 10,000, in ``configs/pinball.yaml``); ``update_inside_only``: learn only from steps inside the
    option's own initiation set (a deviation); ``large_margin``: the large-margin step on
    demonstrated pairs after every TD update (0: none); the initiation classifiers' ``initiation``
    settings."""

    order: int = 3
    termination_reward: Optional[float] = 0.0
    update_inside_only: bool = True
    large_margin: float = 0.0
    initiation: InitiationConfig = field(default_factory=InitiationConfig)


@dataclass
class OptionConfig(OptionLearning):
    """Settings of the options built from a tree (module docstring); the defaults are the
    measured winners on PinBall (``benchmarks/RESULTS.md``, "PinBall learning"; deviations from
    the paper in docs/deviations.md).

    Args:
        init: initialisation steps applied in order (:mod:`cst_torchrl.skills.option_init`;
            default least squares, then imitation over own and children's segments at the
            reward scale's margin; the paper: ``[Replay()]``). A mapping with a Hydra ``_target_`` is
            instantiated.
        order: Fourier order of the option policies (paper: 3).
        alpha: the options' Q-learning step size, scaled per feature (**0: the policies keep their
            initialisation**, a deviation, docs/deviations.md, 36: on eight PinBall trees
            Q-learning at the paper's 0.0005 made the agents worse over 50 episodes, and the best
            learning rules measured since (item 42, measured and not adopted) are below frozen options on all five held-out
            Figure-4 pairs; the initiation sets and the manager still learn).
        epsilon: the options' exploration rate (**0: greedy**, a deviation, docs/deviations.md, 37;
            the paper: 0.01; set it with ``alpha > 0``).
        gamma: Q-learning's discount (paper: 1).
        termination_reward: added on reaching the target, non-root options (``None``: the
            demonstrations' reward scale, :func:`~cst_torchrl.skills.demonstrations.reward_scale`;
            PinBall's 10,000, its goal reward).
        update_inside_only: learn only from steps inside the option's own initiation set (a deviation).
        large_margin: ``l`` of the large-margin step on demonstrated pairs after every TD update
            (:meth:`OptionSet.margin_update`; a deviation; ``None``: the reward scale, as the
            imitation margin; 0: none, the paper); it acts only where ``alpha > 0``.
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
    termination_reward: Optional[float] = None
    large_margin: Optional[float] = None
    step_cap_factor: float = 2.0
    min_step_cap: int = 50
    max_step_cap: int = 500
    initiation: InitiationConfig = field(default_factory=lambda: InitiationConfig(negative_ratio=0.25))

    def for_tree(self, tree) -> "OptionConfig":
        """These settings with ``termination_reward`` and ``large_margin`` that are ``None`` set to
        the demonstrations' reward scale (:func:`~cst_torchrl.skills.demonstrations.reward_scale`)."""
        unset = [k for k in ("termination_reward", "large_margin") if getattr(self, k) is None]
        if not unset:
            return self
        scale = reward_scale(tree)
        return dataclasses.replace(self, **{k: scale for k in unset})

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


class _Group(KernelModule):
    """The options of one abstraction: one Q-learner and one initiation classifier."""

    def __init__(self, abstraction: Abstraction, num_runs: int, num_options: int, num_actions: int,
                 config: OptionLearning, dtype: torch.dtype, backend: str):
        super().__init__()
        self.abstraction = abstraction
        self.basis = FourierBasis(abstraction.dim, config.order)
        self.q = LinearQ.from_basis(self.basis, num_runs, num_actions, num_options, config, dtype=dtype,
                                    backend=backend)
        self.initiation = InitiationClassifier(num_runs, num_options, abstraction, config.initiation, dtype=dtype,
                                               backend=backend)

    def features(self, obs: Tensor) -> Tensor:
        return abstract_features(self.abstraction, self.basis, obs, self.q.weight.dtype)


class OptionSet(KernelModule):
    """``O`` options (of ``R`` runs) as one batched structure.

    Args:
        num_runs: ``R``.
        abstractions: one per group.
        groups: ``[O]`` group of each option.
        parents: ``[O]`` target of each option (-1: the goal).
        step_caps: ``[O]`` step cap of one execution.
        config: the learners' settings (:class:`OptionLearning`, e.g. :class:`OptionConfig`):
            Fourier ``order``, Q-learning's ``alpha``, ``gamma``, ``epsilon``, the
            ``termination_reward``, ``update_inside_only`` (:meth:`learns_at`), ``large_margin``
            and the initiation classifiers' ``initiation``.
        num_actions: primitive actions ``A``.
        options: optional :class:`Option` descriptions (kept for reference).
        dtype: of the learners; backend: ``"auto"``, ``"torch"`` or ``"numba"`` (:mod:`cst_torchrl._kernels`).

    Buffers: ``parent [O]``, ``step_cap [O]``, ``group [O]``, ``local [O]`` (long); each group's
    ``q.weight [R, O_g, A, m_g]`` and classifier buffers (all in ``state_dict``).
    """

    parent: Tensor
    step_cap: Tensor
    group: Tensor
    local: Tensor

    def __init__(self, num_runs: int, abstractions: Sequence[Abstraction], groups: Sequence[int],
                 parents: Sequence[int], step_caps: Sequence[int], config: OptionLearning, *, num_actions: int,
                 options: Optional[Sequence[Option]] = None, dtype: torch.dtype = torch.float32,
                 backend: str = "auto"):
        super().__init__()
        O = len(groups)
        if not (len(parents) == len(step_caps) == O) or O == 0:
            raise ValueError("OptionSet: groups, parents and step_caps need one entry per option (at least one)")
        if any(p >= O or p < -1 for p in parents):
            raise ValueError("OptionSet: a parent must be -1 or an option index")
        if config.termination_reward is None or config.large_margin is None:
            raise ValueError("OptionSet: termination_reward and large_margin must be numbers "
                             "(OptionConfig.for_tree resolves them from the demonstrations)")
        if config.large_margin < 0:
            raise ValueError(f"OptionSet: large_margin must be >= 0, got {config.large_margin}")
        self.config, self.backend = config, check_backend(backend)
        self.num_runs, self.num_options, self.num_actions = int(num_runs), O, int(num_actions)
        self.order, self.gamma, self.termination_reward = int(config.order), float(config.gamma), \
            float(config.termination_reward)
        self.update_inside_only, self.large_margin = bool(config.update_inside_only), float(config.large_margin)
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
        if any(int((g == k).sum()) == 0 for k in range(len(abstractions))):
            raise ValueError("OptionSet: every abstraction group needs an option")
        self.groups = nn.ModuleList(_Group(ab, num_runs, int((g == k).sum()), num_actions, config, dtype, backend)
                                    for k, ab in enumerate(abstractions))
        self._members = [(g == k).nonzero().squeeze(-1) for k in range(len(abstractions))]
        # the hot path's lookups, made once: the first group (not a second registration of it),
        # whether it is the only one, and the keys of what a state keeps for this set
        object.__setattr__(self, "_first", self.groups[0])
        self._one = len(self.groups) == 1
        self._keys = {"inside": (id(self), "inside"), "targets": (id(self), "targets"),
                      "features": [key("features", grp.abstraction, grp.basis, grp.q.weight.dtype) for grp in self.groups]}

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
        c = (OptionConfig() if config is None else config).for_tree(tree)
        used = sorted({n.model for n in tree.nodes})
        group_of_model = {m: k for k, m in enumerate(used)}
        opts = []
        for n in tree.nodes:
            segs = tuple((k, tree.chains[k][j].start, tree.chains[k][j].end) for k, j in n.members)
            longest = max(e - s + 1 for _, s, e in segs)
            cap = int(min(c.max_step_cap, max(c.min_step_cap, round(c.step_cap_factor * longest))))
            opts.append(Option(n.id, -1 if n.parent is None else int(n.parent), group_of_model[n.model], 0, cap, segs))
        self = cls(num_runs, [tree.models[m].abstraction for m in used], [o.group for o in opts],
                   [o.parent for o in opts], [o.step_cap for o in opts], c, num_actions=num_actions, options=opts,
                   dtype=dtype)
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
            grp.drop_views()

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

    def _kernels(self, t: Tensor) -> bool:
        """Whether the per-step rules run as kernels: one abstraction group, CPU tensors, the backend's say."""
        return self._one and uses_kernels(self.backend, t)

    def contains(self, s, run: Optional[Tensor] = None) -> Tensor:
        """Initiation sets ``[B, O]`` bool at ``s`` (an :class:`Observed`, which keeps them, or
        observations ``[B, D]`` of runs ``run [B]``)."""
        if not isinstance(s, Observed):
            s = observed(s, run)
        k = self._keys["inside"]
        v = s.kept.get(k)
        if v is None:
            v = s.kept[k] = self._contains(s)
        return v

    def _contains(self, s: Observed, slots: Optional[Tensor] = None) -> Tensor:
        """The sets at ``s``, and ``slots [R, O]`` (one group) where given."""
        if self._one:
            return self._first.initiation.inside_at(s, slots)
        out = torch.zeros(s.obs.shape[0], self.num_options, dtype=torch.bool, device=s.obs.device)
        for k, grp in enumerate(self.groups):
            out[:, self._members[k]] = grp.initiation.inside_at(s)
        return out

    def forget(self, s: Observed) -> None:
        """Drop the initiation sets and targets ``s`` keeps (they changed: a refinement, a new option)."""
        for name in ("inside", "targets"):
            s.forget(self._keys[name])

    def targets_at(self, s: Observed) -> Tensor:
        """:meth:`targets` of the rows of ``s`` (which keeps them), contiguous."""
        k = self._keys["targets"]
        v = s.kept.get(k)
        if v is None:
            v = s.kept[k] = self.targets(s.run).contiguous()
        return v

    def targets(self, run: Tensor) -> Tensor:
        """Each row's options' targets ``[B, O]`` (long; -1: the goal) for runs ``run [B]``: ``parent``
        (the same in every run; a subclass may give each run its own)."""
        return self.parent.expand(run.shape[0], -1)

    def target_holds(self, s, run: Optional[Tensor] = None, goal: Optional[Tensor] = None) -> Tensor:
        """``beta_o`` at ``s`` for every option: the target's initiation set holds (a root's target:
        ``goal [B]``, default False): ``[B, O]`` bool."""
        s = observed(s, run)
        inside = self.contains(s)
        par = self.targets_at(s)
        hold = inside.gather(1, par.clamp(min=0))
        g = torch.zeros(inside.shape[0], 1, dtype=torch.bool, device=inside.device) if goal is None \
            else goal.reshape(-1, 1).bool()
        return torch.where(par < 0, g.expand_as(hold), hold)

    def available(self, s: Observed) -> Tensor:
        """Options that may start at ``s``: own initiation set holds and the target does not
        (an option whose target already holds would end at once): ``[B, O]`` bool."""
        return self.contains(s) & ~self.target_holds(s)

    def terminates(self, s: Observed, option: Tensor, steps: Tensor,
                   goal: Optional[Tensor] = None) -> tuple[Tensor, Tensor]:
        """For rows executing ``option [B]`` (>= 0) after ``steps [B]`` steps, now at ``s``:
        ``(ended, success)`` with ``success`` = target reached, ``ended`` = success or time-out."""
        inside = self.contains(s)
        B = option.shape[0]
        g = torch.zeros(B, dtype=torch.bool, device=option.device) if goal is None else flat(goal, torch.bool)
        if uses_kernels(self.backend, inside):
            ended, success = torch.empty(B, dtype=torch.bool), torch.empty(B, dtype=torch.bool)
            kernels.option_termination(s.np(inside), s.np(self.targets_at(s)), view(g), view(option),
                                       view(steps), self.np("step_cap"), view(ended), view(success))
            return ended, success
        opt = option.clamp(min=0)
        hold = self.target_holds(s, goal=g).gather(1, opt.unsqueeze(1)).squeeze(1)
        success = hold & (option >= 0)
        return success | ((option >= 0) & (steps >= self.step_cap[opt])), success

    def learns_at(self, s: Observed, option: Tensor) -> Tensor:
        """Rows ``[B]`` whose step from ``s`` updates the executing ``option [B]`` (>= 0): all of
        them, or with ``update_inside_only`` those inside the option's own initiation set."""
        if not self.update_inside_only:
            return torch.ones_like(option, dtype=torch.bool)
        return self.contains(s).gather(1, option.clamp(min=0).unsqueeze(1)).squeeze(1)

    def features(self, s: Observed, group: int = 0) -> Tensor:
        """Group ``group``'s policy features at ``s``: ``[B, m_g]``."""
        v = s.kept.get(self._keys["features"][group])
        if v is None:
            grp = self.groups[group]
            v = s.features(grp.abstraction, grp.basis, grp.q.weight.dtype, self.backend)
        return v

    def q_values(self, s: Observed, option: Tensor) -> Tensor:
        """``Q_o(s, .)`` of each row's option: ``[B, A]``."""
        opt = option.clamp(min=0)
        if len(self.groups) == 1:
            return self.groups[0].q.q_values(self.features(s), s.run, self.local[opt])
        out = torch.zeros(s.obs.shape[0], self.num_actions, dtype=self.groups[0].q.weight.dtype, device=s.obs.device)
        for grp, rows, loc in self._split(opt):
            out[rows] = grp.q.q_values(grp.features(s.obs[rows]), s.run[rows], loc)
        return out

    def act(self, s: Observed, option: Tensor, choice: Tensor, generator: Optional[torch.Generator] = None,
            greedy: bool = False) -> Tensor:
        """The rows' primitive actions ``[B]`` long: the executing ``option``'s epsilon-greedy
        action (``greedy``: epsilon 0) where ``option >= 0``, else the primitive ``choice``."""
        eps = 0.0 if greedy else self._first.q.epsilon
        if self._kernels(option):
            grp = self._first
            W = grp.q.weight
            u = torch.rand(option.shape[0] * (2 * self.num_actions + 1), generator=generator)
            action = torch.empty(option.shape[0], dtype=torch.long)
            kernels.option_act(s.np(self.features(s)), grp.q.np("weight", (-1, *W.shape[2:])), W.shape[1],
                               s.run_np, self.np("local"), view(option), view(choice), view(u), float(eps),
                               np.empty((option.shape[0], self.num_actions), dtype=view(W[:0, 0, 0]).dtype),
                               view(action))
            return action
        a = epsilon_greedy(self.q_values(s, option), eps, generator, backend=self.backend)
        return torch.where(option >= 0, a, choice)

    # ------------------------------------------------------------------ learning
    @torch.no_grad()
    def q_update(self, obs: Tensor, action: Tensor, reward: Tensor, next_obs: Tensor, success: Tensor,
                 run: Tensor, option: Tensor, *, add_termination_reward: bool = True) -> None:
        """Intra-option Q-learning of the executing options on ``(s, a, r, s')`` (``[n]`` rows):
        ``success`` marks steps that reached the option's target (terminal, plus the termination
        reward for non-roots when ``add_termination_reward``)."""
        self._q_update(Observed(obs, run), Observed(next_obs, run), None, action, reward, success.bool(), option,
                       add_termination_reward)

    def _bonus(self, run: Tensor, option: Tensor) -> Tensor:
        """Whether ``option`` in ``run`` has an option as its target (a termination reward): ``[n]`` bool."""
        return self.parent[option] >= 0

    def _q_update(self, s: Observed, nxt: Observed, rows: Optional[Tensor], action, reward, success, option,
                  add_termination_reward: bool = True) -> None:
        """:meth:`q_update` of the rows ``rows [n]`` (long; ``None``: all) of ``s -> nxt`` (``action``,
        ``reward [B]``), updating ``option [n]``, terminal where ``success [n]``."""
        pick = (lambda v: v) if rows is None else (lambda v: v[rows])
        run, action = pick(s.run), pick(action)
        if run.shape[0] == 0:
            return
        reward = pick(reward).to(torch.float64)
        if add_termination_reward and self.termination_reward:
            reward = reward + (success & self._bonus(run, option)).double() * self.termination_reward
        if len(self.groups) == 1:
            grp = self.groups[0]
            phi, next_phi = pick(self.features(s)), pick(self.features(nxt))
            grp.q.q_learning_update(phi, action, reward, next_phi, success, run, self.local[option])
            return
        obs, next_obs = pick(s.obs), pick(nxt.obs)
        for grp, g, loc in self._split(option):
            grp.q.q_learning_update(grp.features(obs[g]), action[g], reward[g], grp.features(next_obs[g]),
                                    success[g], run[g], loc)

    @property
    def learning(self) -> bool:
        """Whether the option policies learn (some group's ``alpha > 0``); with none, :meth:`step`
        only terminates (no draws either)."""
        return self._first.q.alpha > 0 if self._one else any(grp.q.alpha > 0 for grp in self.groups)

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
    def step(self, t: Transition, generator: Optional[torch.Generator] = None) -> tuple[Tensor, Tensor]:
        """The options' termination at ``s'`` and their learning from the step (:class:`Transition`):
        returns :meth:`terminates` at ``t.next``, ``(ended, success) [B]`` (on the kernels' path buffers
        that the next step overwrites); the rows whose option
        ran (in an active row) and that :meth:`learns_at` get :meth:`q_update` (terminal where
        the target holds or the episode terminated), then :meth:`margin_update`. On one group's CPU
        tensors in one kernel (:func:`~cst_torchrl._kernels.options.option_step`, then
        :func:`~cst_torchrl._kernels.options.option_margin`), with the same draws."""
        if self._kernels(t.reward):
            return self._step_kernels(t, generator)
        ended, success = self.terminates(t.next, t.option, t.steps, t.success)
        if self.learning:
            executing, target = (t.option >= 0) & t.active, success | t.goal
            u = (executing & self.learns_at(t.s, t.option)).nonzero().squeeze(-1)
            self._q_update(t.s, t.next, u, t.action, t.reward, target[u], t.option[u])
            self.margin_update(t.s.run[u], t.option[u], generator)
        return ended, success

    def _step_work(self, B: int) -> tuple:
        """:meth:`step`'s outputs ``ended, success [B]`` (reused: each step overwrites the last
        step's), their numpy views, and work arrays ``executing, target, block [B]``."""
        work = self.__dict__.get("_work")
        if work is None or work[0].shape[0] != B:
            out = torch.empty(B, dtype=torch.bool), torch.empty(B, dtype=torch.bool)
            work = self.__dict__["_work"] = (*out, *(view(t) for t in out), np.empty(B, dtype=np.bool_),
                                             np.empty(B, dtype=np.bool_), np.empty(B, dtype=np.int64))
        return work

    def _step_kernels(self, t: Transition, generator: Optional[torch.Generator]) -> tuple[Tensor, Tensor]:
        """:meth:`step` on the CPU, one abstraction group."""
        grp = self._first
        q = grp.q
        R, O, A, m = q.weight.shape
        W = q.np("weight", (R * O, A, m))
        ended, success, ended_np, success_np, executing, target, block = self._step_work(t.option.shape[0])
        learning = self.learning
        inside = self.contains(t.s) if learning and self.update_inside_only else torch.zeros(0, 0, dtype=torch.bool)
        phi, next_phi = (s.np(self.features(s)) if learning else np.empty((0, 0), dtype=W.dtype) for s in (t.s, t.next))
        n = kernels.option_step(
            t.next.np(self.contains(t.next)), t.next.np(self.targets_at(t.next)), view(t.success), view(t.goal),
            view(t.option),
            view(t.steps), self.np("step_cap"), ended_np, success_np, view(t.active), learning, W,
            q.np("step_scales"), phi, next_phi, O, t.s.run_np, self.np("local"), self.np("parent"), view(inside),
            self.update_inside_only, view(t.action), view(t.reward), self.termination_reward, q.gamma, q.alpha,
            executing, target, block)
        if self.large_margin and n:
            u = torch.rand(n, generator=generator, dtype=torch.float64)
            kernels.option_margin(W, q.np("step_scales"), grp.np("demo_phi"), grp.np("demo_action"),
                                  grp.np("demo_first"), grp.np("demo_count"), block[:n], O, view(u),
                                  self.large_margin, q.alpha)
        return ended, success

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
