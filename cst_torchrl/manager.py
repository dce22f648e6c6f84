"""``OptionManager``: the CST agent's overall-task policy as a TorchRL module (docs/algorithm.md, "The overall task").

Per environment the manager chooses an *extended action* ("choice"): one of the ``A`` primitive
actions (``0..A-1``) or an option (``A + o``) whose initiation set holds at the current state (and
whose target does not already hold there), epsilon-greedily (epsilon 0.01) from linear action
values over an order-5 Fourier basis of the full state (alpha 0.0005 scaled per feature, gamma 1),
learnt by SMDP Sarsa (:meth:`OptionManager.smdp_update`). A chosen option runs its own policy until
its termination (:meth:`OptionSet.terminates`: target reached, or its step cap); a primitive choice
lasts one step.

Per-env state in the tensordict, namespaced under ``"cst"`` (:meth:`make_tensordict_primer` puts
it in the env's specs so that ``env.rollout(policy=manager)``, collectors and batched envs carry it
from step to step and reset it, per env, on (partial) resets):

* ``("cst", "option")`` long: the executing option, -1 = none (a primitive choice, or nothing yet);
* ``("cst", "option_steps")`` long: steps taken by the current choice;
* ``("cst", "choice")`` long: the current extended action (-1 = none yet);
* ``("cst", "choice_start")`` float ``[D]``: the observation where the current choice was made
  (the SMDP update's ``s`` and the initiation refinement's start state).

``forward`` also writes ``"action"`` (the primitive action in the env's encoding: an index for a
``Categorical`` action spec, a one-hot vector for ``OneHot``), ``("cst", "action")`` (its index),
``("cst", "decision")`` (bool: a new choice was made at this state) and ``("cst",
"option_ended")`` / ``("cst", "option_success")`` (bool: the option executing up to this state
terminated here / reached its target). The training loop (:mod:`cst_torchrl.agents.loop`) calls
the same rules at tensor level (:meth:`OptionManager.decide`, :meth:`OptionManager.complete`) on its
own per-row state and one :class:`~cst_torchrl.learners.Observed` per state. Under
``torchrl.envs.utils.set_exploration_type(ExplorationType.DETERMINISTIC)`` (or ``MODE``) both the
manager and the options act greedily (epsilon 0). Rewards are not seen by the policy; the SMDP
return of a choice is accumulated by the training loop.

Runs: ``R`` independent learners live in the leading dimension of the weights; env ``b`` of a
flattened batch of ``B = R * E`` belongs to run ``b // E`` (``envs_per_run = E``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Optional

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor

from cst_torchrl._kernels import KernelModule, check_backend, uses_kernels, view
from cst_torchrl._kernels import manager as kernels
from cst_torchrl.actions import DiscreteActions
from cst_torchrl.basis import Abstraction, FourierBasis, abstract_features
from cst_torchrl.learners import LinearQ, Observed, TDConfig, epsilon_greedy
from cst_torchrl.learners.observed import key

__all__ = ["ChoiceReturns", "OptionManager", "OptionState", "SarsaConfig", "greedy_now"]

STATE_KEYS = ("option", "option_steps", "choice", "choice_start")


@dataclass
class SarsaConfig(TDConfig):
    """The manager's SMDP Sarsa: Fourier ``order`` (paper: 5) over its abstraction, ``alpha``
    (0.0005, scaled per feature), ``gamma`` (1), ``epsilon`` (0.01), and ``initial_value``, every
    choice's value before learning (the paper: 0)."""

    order: int = 5
    initial_value: float = 0.0


_EXPLORATION: list = []  # torchrl's exploration_type and its greedy types, imported on first use


def greedy_now() -> bool:
    """Whether TorchRL's current exploration type asks for greedy actions (``DETERMINISTIC`` or ``MODE``)."""
    if not _EXPLORATION:
        from torchrl.envs.utils import ExplorationType, exploration_type

        _EXPLORATION.extend((exploration_type, (ExplorationType.DETERMINISTIC, ExplorationType.MODE)))
    return _EXPLORATION[0]() in _EXPLORATION[1]


class OptionState:
    """Per-env manager state, updated in place: ``option`` (-1: none), ``steps`` (of the current
    choice), ``choice`` (-1: none yet), flat ``[B]`` long, and ``start [B, D]`` (where the choice
    was made). Unpacks as ``option, steps, choice, start``; :attr:`np` are their numpy views."""

    _fields = ("option", "steps", "choice", "start")
    __slots__ = (*_fields, "_np")

    def __init__(self, option: Tensor, steps: Tensor, choice: Tensor, start: Tensor):
        self.option, self.steps, self.choice, self.start, self._np = option, steps, choice, start, None

    def __iter__(self):
        return iter((self.option, self.steps, self.choice, self.start))

    @property
    def np(self) -> tuple:
        """Numpy views of ``(option, steps, choice, start)`` (CPU tensors; for the kernels)."""
        if self._np is None:
            self._np = tuple(view(t) for t in self)
        return self._np

    def _asdict(self) -> dict:
        return dict(zip(self._fields, self))

    @classmethod
    def empty(cls, batch: int, obs_dim: int, dtype=torch.float32, device=None) -> "OptionState":
        z = torch.zeros(batch, dtype=torch.long, device=device)
        return cls(z - 1, z.clone(), z - 1, torch.zeros(batch, obs_dim, dtype=dtype, device=device))

    def reset(self, rows: Tensor) -> None:
        """No option and no choice in the rows ``rows [B]`` (bool; a new episode)."""
        self.option.masked_fill_(rows, -1)
        self.steps.masked_fill_(rows, 0)
        self.choice.masked_fill_(rows, -1)


class ChoiceReturns(NamedTuple):
    """What the running choices have earned, for :meth:`OptionManager.decide` to learn from those
    that complete (:meth:`OptionManager.complete`): the manager's features where each started
    ``start_features [B, m]`` (updated in place where a new choice starts), their return ``reward``
    (float64) and ``duration`` (long) ``[B]``, the ``active`` rows ``[B]`` (bool), and whether
    any choice runs yet (``completes``)."""

    start_features: Tensor
    reward: Tensor
    duration: Tensor
    active: Tensor
    completes: bool


def _as(v: Tensor, shape: tuple, dtype: torch.dtype) -> Tensor:
    """``v`` reshaped to ``shape`` and cast to ``dtype``, as a new tensor (the state is updated in place)."""
    return v.reshape(shape).to(dtype).clone()


class OptionManager(TensorDictModuleBase, KernelModule):
    """SMDP Sarsa over primitive actions and options (module docstring).

    Args:
        options: an :class:`~cst_torchrl.skills.option.OptionSet` (``None``: primitives only,
            i.e. a flat Sarsa agent).
        abstraction: the manager's view of the observation (PinBall: the full state).
        num_runs: ``R``.
        config: :class:`SarsaConfig` (``order``, ``alpha``, ``gamma``, ``epsilon``, ``initial_value``).
        actions: the primitive actions: a :class:`~cst_torchrl.actions.DiscreteActions` (from
            the env's action spec, :func:`~cst_torchrl.actions.discrete_actions`) or their
            number ``A`` (taken as indices).
        envs_per_run: ``E`` (env ``b`` belongs to run ``b // E``).
        observation_key: the observation's key.
        generator: the ``torch.Generator`` of all exploration draws (manager and options).
        dtype: of the values; backend: ``"auto"``, ``"torch"`` or ``"numba"`` (:mod:`cst_torchrl._kernels`).
    """

    def __init__(self, options, abstraction: Abstraction, num_runs: int, config: SarsaConfig, *,
                 actions: DiscreteActions | int, envs_per_run: int = 1, observation_key="observation",
                 generator: Optional[torch.Generator] = None, dtype: torch.dtype = torch.float32,
                 backend: str = "auto"):
        super().__init__()
        self.options, self.abstraction, self.config = options, abstraction, config
        self.backend = check_backend(backend)
        self.basis = FourierBasis(abstraction.dim, config.order)
        if isinstance(actions, int):
            actions = DiscreteActions(actions, False, torch.long)
        self.actions = actions
        self.num_runs, self.num_actions, self.envs_per_run = int(num_runs), int(actions.n), int(envs_per_run)
        self.num_options = 0 if options is None else options.num_options
        if options is not None and options.num_runs != self.num_runs:
            raise ValueError(f"OptionSet has {options.num_runs} runs, the manager {num_runs}")
        if config.initial_value is None:
            raise ValueError("the manager's initial_value is unset (None): CSTAgent.build resolves it from the tree "
                             "(ManagerConfig.for_tree), other agents need a number")
        self.q = LinearQ.from_basis(self.basis, num_runs, self.num_actions + self.num_options, 1, config, dtype=dtype,
                                    backend=backend)
        self.q.weight[..., 0] = config.initial_value  # the constant feature: Q = initial_value everywhere
        self._features_key = key("features", abstraction, self.basis, dtype)
        self.generator = generator if generator is not None else torch.Generator()
        self.observation_key = observation_key
        self._runs: dict = {}
        self.in_keys = [observation_key] + [("cst", k) for k in STATE_KEYS]
        self.out_keys = ["action"] + [("cst", k) for k in ("action", *STATE_KEYS, "decision", "option_ended",
                                                            "option_success")]

    # ------------------------------------------------------------------ tensor-level API
    def features(self, s) -> Tensor:
        """The manager's features ``[B, m]`` at ``s`` (an :class:`Observed`, which keeps them, or observations ``[B, D]``)."""
        if isinstance(s, Observed):
            v = s.kept.get(self._features_key)
            return s.features(self.abstraction, self.basis, self.q.weight.dtype, self.backend) if v is None else v
        return abstract_features(self.abstraction, self.basis, s, self.q.weight.dtype)

    def run_index(self, batch: int, device=None) -> Tensor:
        """The run of each of ``batch`` env rows, ``[batch]`` long (made once per size and device)."""
        key = (int(batch), torch.device(device if device is not None else "cpu"))
        if key not in self._runs:
            self._runs[key] = torch.arange(batch, device=device) // self.envs_per_run
        return self._runs[key]

    def mask(self, s: Observed) -> Tensor:
        """Allowed choices ``[B, A + O]``: every primitive, and the options available at ``s``."""
        prim = torch.ones(s.obs.shape[0], self.num_actions, dtype=torch.bool, device=s.obs.device)
        if self.options is None:
            return prim
        return torch.cat([prim, self.options.available(s)], 1)

    def choose(self, s: Observed, epsilon: Optional[float] = None) -> Tensor:
        """Epsilon-greedy choices among the allowed ones at ``s``: ``[B]`` long."""
        q = self.q.q_values(self.features(s), s.run, torch.zeros_like(s.run))
        eps = self.q.epsilon if epsilon is None else epsilon
        return epsilon_greedy(q, eps, self.generator, self.mask(s), backend=self.backend)

    @torch.no_grad()
    def decide(self, s: Observed, state: OptionState, ended: Tensor, greedy: bool = False,
               returns: Optional[ChoiceReturns] = None) -> tuple[Tensor, Tensor]:
        """One decision for every env row at ``s``, in place on ``state``: rows whose option
        ended here (``ended [B]``, :meth:`OptionSet.terminates`) or that run none choose anew
        (epsilon-greedily; ``greedy``: epsilon 0 at both levels), every row's choice counts the step.
        With ``returns`` (:class:`ChoiceReturns`), the choices completed here learn (:meth:`complete`).
        Returns the primitive ``action [B]`` (index) and the new ``decision [B]`` (bool; on the kernels'
        path a buffer that the next call overwrites)."""
        if (self.options is None or len(self.options.groups) == 1) and uses_kernels(self.backend, self.q.weight):
            return self._decide_kernels(s, state, ended, greedy, returns)
        option, steps, choice, start = state
        prev = choice.clone()
        need = (option < 0) | ended
        new = self.choose(s, epsilon=0.0 if greedy else None)
        choice.copy_(torch.where(need, new, choice))
        is_opt = choice >= self.num_actions
        option.copy_(torch.where(need, torch.where(is_opt, choice - self.num_actions, -1), option))
        steps.copy_(torch.where(need, torch.zeros_like(steps), steps) + 1)
        start.copy_(torch.where(need.unsqueeze(-1), s.obs.to(start.dtype), start))
        action = choice.clone()
        if self.options is not None and bool((option >= 0).any()):
            action = self.options.act(s, option, choice, self.generator, greedy)
        if returns is not None:
            self.complete(s, returns.start_features, prev, returns.reward, returns.duration, choice, need,
                          returns.active, returns.completes)
        return action, need

    def _decide_kernels(self, s: Observed, state: OptionState, ended: Tensor, greedy: bool,
                        returns: Optional[ChoiceReturns]) -> tuple[Tensor, Tensor]:
        """:meth:`decide` on the CPU with one abstraction group: the decision (and the completed
        choices' update) in one kernel (:func:`~cst_torchrl._kernels.manager.decide_and_complete`),
        drawing what :meth:`choose` draws (its three arrays of uniforms in one draw: the CPU
        generator fills in order, the same numbers), then the options' actions
        (:meth:`OptionSet.act <cst_torchrl.skills.option.OptionSet.act>`)."""
        B, A, O, opts = s.obs.shape[0], self.num_actions, self.num_options, self.options
        if opts is None:
            inside, parent = torch.zeros(B, 0, dtype=torch.bool), torch.zeros(B, 0, dtype=torch.long)
        else:
            inside, parent = opts.contains(s), opts.targets_at(s)
        q, mask, new, prev, u, need, u_np, need_np = self._work(B, A + O)
        torch.rand(u.shape, generator=self.generator, out=u)
        option, steps, choice, start = state.np
        phi, W = self.features(s), self.q.np("weight", (self.num_runs, A + O, -1))
        args = (s.np(phi), W, s.run_np, s.np(inside), s.np(parent), option, steps, choice, view(ended), u_np,
                0.0 if greedy else self.q.epsilon, A, q, mask, new, need_np, view(s.obs.to(state.start.dtype)),
                start)
        if returns is None:
            executing = kernels.manager_decide(*args, start)
        else:
            executing = kernels.decide_and_complete(
                *args, prev, bool(returns.completes), self.q.np("step_scales"), view(returns.start_features),
                view(returns.reward), view(returns.duration), view(returns.active), self.q.gamma, self.q.alpha)
        if opts is not None and executing:
            return opts.act(s, state.option, state.choice, self.generator, greedy), need
        return state.choice.clone(), need

    def _work(self, B: int, n: int) -> tuple:
        """The decision kernel's work arrays ``q, mask [B, n]``, ``new, prev [B]``, its uniforms
        ``u [B (2 n + 1)]`` and decisions ``need [B]`` (tensors: :meth:`decide` returns ``need``,
        valid until the next call) and their numpy views."""
        work = self.__dict__.setdefault("_work_arrays", {})
        if B not in work:
            dt = view(self.q.weight[:0]).dtype
            work[B] = (np.empty((B, n), dtype=dt), np.empty((B, n), dtype=np.bool_), np.empty(B, dtype=np.int64),
                       np.empty(B, dtype=np.int64))
            u, need = torch.empty(B * (2 * n + 1)), torch.empty(B, dtype=torch.bool)
            work[B] += (u, need, view(u), view(need))
        return work[B]

    @torch.no_grad()
    def complete(self, s: Observed, start_features: Tensor, choice: Tensor, reward: Tensor, duration: Tensor,
                 next_choice: Tensor, decision: Tensor, active: Tensor, completes: bool = True) -> None:
        """Where ``completes``, the SMDP Sarsa update (not terminal) of the choices that completed at
        ``s``: where a new ``decision [B]`` follows a ``choice [B] >= 0`` in an ``active`` row, with
        the choice's start features ``start_features [B, m]``, its return ``reward`` (float64) over
        ``duration`` steps and the choice ``next_choice`` made at ``s``; then the deciding rows'
        choices start at ``s`` (``start_features`` updated in place). On the CPU in one kernel
        (:func:`~cst_torchrl._kernels.manager.complete_choices`)."""
        phi, run, W = self.features(s), s.run, self.q.weight
        if uses_kernels(self.backend, W):
            R, O, A, m = W.shape
            kernels.complete_choices(bool(completes), self.q.np("weight", (R * O, A, m)), self.q.np("step_scales"),
                                     view(start_features), s.np(phi), view(choice), view(next_choice), view(reward),
                                     view(duration), view(decision), view(active), s.run_np, self.q.gamma,
                                     self.q.alpha)
            return
        i = (decision & (choice >= 0) & active).nonzero().squeeze(-1)
        if completes and i.numel():
            self.q.sarsa_update(start_features[i], choice[i], reward[i], phi[i], next_choice[i],
                                torch.zeros_like(i, dtype=torch.bool), run[i], torch.zeros_like(i), duration=duration[i])
        start_features.copy_(torch.where(decision.unsqueeze(-1), phi, start_features))

    @torch.no_grad()
    def finish(self, rows: Tensor, s: Observed, start_features: Tensor, choice: Tensor, reward: Tensor,
               duration: Tensor, terminal: Tensor) -> None:
        """The SMDP Sarsa update of the choices of the env rows ``rows [n]`` (long) whose episode
        ended at ``s``: terminal where ``terminal [B]`` (the goal), else bootstrapped from a choice
        drawn at ``s`` (a truncation); arguments ``[B]`` as :meth:`complete`'s."""
        run = s.run[rows]
        next_choice = self.choose(Observed(s.obs[rows], run))
        self.q.sarsa_update(start_features[rows], choice[rows], reward[rows], self.features(s)[rows], next_choice,
                            terminal[rows], run, torch.zeros_like(run), duration=duration[rows])

    @torch.no_grad()
    def smdp_update(self, start_obs: Tensor, choice: Tensor, reward: Tensor, duration: Tensor, next_obs: Tensor,
                    next_choice: Tensor, terminal: Tensor, run: Tensor) -> Tensor:
        """SMDP Sarsa for ``n`` completed choices: ``Q(s, c) += alpha (G + gamma^k (1 - terminal)
        Q(s', c') - Q(s, c))``; returns ``delta [n]``."""
        if start_obs.shape[0] == 0:
            return start_obs.new_zeros(0)
        zero = torch.zeros_like(run)
        return self.q.sarsa_update(self.features(start_obs), choice, reward, self.features(next_obs), next_choice,
                                   terminal, run, zero, duration=duration)

    @torch.no_grad()
    def replay(self, start_obs: Tensor, choice: Tensor, reward: Tensor, duration: Tensor, next_obs: Tensor,
               next_choice: Tensor, terminal: Tensor, passes: int = 10, runs: Optional[Tensor] = None) -> None:
        """Experience replay of ``n`` demonstrated choices for every run (or the runs ``runs``):
        ``passes`` sweeps of :meth:`smdp_update`, one transition at a time in the given order
        (arguments as there, ``[n]`` / ``[n, D]``). E.g. a demonstration as the chain of options of its
        segments (:meth:`CSTAgent.demonstrated_choices <cst_torchrl.agents.CSTAgent.demonstrated_choices>`)."""
        run = torch.arange(self.num_runs) if runs is None else runs
        for _ in range(int(passes)):
            for i in range(start_obs.shape[0]):
                sel = torch.full((run.shape[0],), i)  # transition i, once for every run
                self.smdp_update(start_obs[sel], choice[sel], reward[sel], duration[sel], next_obs[sel],
                                 next_choice[sel], terminal[sel], run)

    # ------------------------------------------------------------------ TensorDict face
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Act at the tensordict's observation (module docstring)."""
        bs = tensordict.batch_size
        obs = tensordict.get(self.observation_key)
        D = obs.shape[-1]
        flat = obs.reshape(-1, D)
        B = flat.shape[0]
        cst = tensordict.get("cst", None)
        stored = [None if cst is None else cst.get(k, None) for k in STATE_KEYS]
        if any(v is None for v in stored):
            stored = [d if v is None else v for v, d in zip(stored, OptionState.empty(B, D, obs.dtype, obs.device))]
        shapes, dtypes = ((B,), (B,), (B,), (B, D)), (torch.long, torch.long, torch.long, obs.dtype)
        state = OptionState(*(_as(v, sh, dt) for v, sh, dt in zip(stored, shapes, dtypes)))
        s = Observed(flat, self.run_index(B, flat.device))
        if self.options is not None:
            ended, success = self.options.terminates(s, state.option, state.steps)
        else:
            ended = success = torch.zeros(B, dtype=torch.bool, device=flat.device)
        action, decision = self.decide(s, state, ended, greedy_now())
        decision = decision.clone()  # decide reuses its output buffer
        act = self.actions.encode(action)
        batched = bs == (B,)
        tensordict.set("action", act if batched else act.reshape(bs + act.shape[1:]))
        for k, v in zip(("action", *STATE_KEYS, "decision", "option_ended", "option_success"),
                        (action, *state, decision, ended, success)):
            tensordict.set(("cst", k), v if batched else v.reshape(bs + v.shape[1:]))
        return tensordict

    def make_tensordict_primer(self, obs_dim: Optional[int] = None, dtype: torch.dtype = torch.float32):
        """A :class:`~torchrl.envs.TensorDictPrimer` of the per-env state (``("cst", "option")``
        and ``("cst", "choice")`` default -1, ``("cst", "option_steps")`` 0, ``("cst",
        "choice_start")`` zeros ``[obs_dim]``), with ``expand_specs=True`` so it fits batched envs."""
        from torchrl.data import Composite, Unbounded
        from torchrl.envs import TensorDictPrimer

        D = int(obs_dim if obs_dim is not None else max(self.abstraction.columns) + 1)
        spec = Composite(cst=Composite(
            option=Unbounded((), dtype=torch.long),
            option_steps=Unbounded((), dtype=torch.long),
            choice=Unbounded((), dtype=torch.long),
            choice_start=Unbounded((D,), dtype=dtype),
        ))
        defaults = {("cst", "option"): -1, ("cst", "option_steps"): 0, ("cst", "choice"): -1,
                    ("cst", "choice_start"): 0.0}
        return TensorDictPrimer(spec, default_value=defaults, expand_specs=True)
