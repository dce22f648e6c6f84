"""``CSTTransform``: skill-tree labels for whole trajectories, as a TorchRL transform.

CST segments a trajectory only once it is complete, and merges it into the skill tree from its
final segment backwards, so the transform works where whole trajectories arrive, like TorchRL's
``Reward2GoTransform``:

* ``ReplayBuffer(..., transform=CSTTransform(detector)).extend(data)`` runs :meth:`_inv_call`
  (the buffer's write path): the write is split into trajectories, they are segmented in one
  batched detector call, their chains are merged into :attr:`CSTTransform.tree`, and per-step
  keys are written before the data is stored:

  ``skill_id``    (long)  the tree node of the step's segment (``-1`` on padding),
  ``model_id``    (long)  the index of the segment's model in ``detector.models`` (``-1`` on padding),
  ``changepoint`` (bool)  the last step of every segment but the trajectory's final one.

  The keys have the shape of the batch (no trailing feature dimension). The tree also keeps each
  trajectory's demonstrated actions (``action_key``, default ``"action"``: indices, or one-hot
  vectors read by their argmax) and rewards, so ``CSTAgent(transform.tree)`` is an agent at once.
* :meth:`CSTTransform.segment_batch` does the same on a batch in hand: a ``Collector``'s
  ``trajs_per_batch=N, traj_format="cat"`` (or ``"padded"``) output, a ``[B, T]``
  ``env.rollout(...)``, or a demonstration ``[T]``.
* ``forward`` (run on every ``ReplayBuffer.sample``) is idempotent: data that carries the out keys
  passes through unchanged and is never segmented again; data without them raises ``KeyError``
  (a sample of steps cannot be segmented: they are not whole trajectories).
* The transform refuses to sit in an environment (``set_container`` and ``_call`` raise).

Splitting a write into trajectories. The batch's last dimension is time and every leading index
is a row (a flat ``[N]`` batch is one row). A new trajectory starts at the beginning of each row,
after a step whose ``done_key`` (default ``("next", "done")``) is true, where
``("collector", "traj_ids")`` changes, and after a masked-out step (``("collector", "mask")``, the
padding of ``traj_format="padded"``). Masked-out steps belong to no trajectory and get ``-1`` /
``False``. A trajectory id that appears in two separate runs (interleaved or shuffled steps) is an
error.

Incomplete trajectories. A trajectory whose last step is not done has not reached the end the tree
merges from, so by default (``incomplete="raise"``) a write holding one raises ``ValueError`` and
nothing is merged; collect with ``trajs_per_batch`` (complete trajectories only). With
``incomplete="segment"`` each such run is segmented as if it were a whole trajectory (its chain
then merges into the tree from its last segment, which may not be the goal); with
``incomplete="skip"`` its steps get ``-1`` / ``False`` and it stays out of the tree. To merge only
trajectories that reached the goal, set ``done_key=("next", "terminated")``.

Where a write is segmented (``engine``). By default in this process: a replay buffer's writes are
usually small, and a worker's start (importing torch and loading the compiled kernels, 3-7 s here)
costs more than a write of a few thousand steps. With ``engine=EngineConfig(...)``
(:mod:`cst_torchrl.engine`: local processes, or Ray) a write of at least ``engine_min_steps`` steps
(default 50,000) is segmented there, its trajectories split over the workers, which stay up for the
next write (``cst_torchrl.engine.shutdown()`` releases them); the chains are the same as in this
process, so is the tree. The merge into the tree stays here (it is sequential).

Alignment (``alignment_variance``). Each trajectory of a write is segmented with the paper's
alignment bias toward the changepoint states of every trajectory already in the tree (earlier
writes, or the tree passed in), in the space of ``alignment_abstraction`` (default: the first
model's). Trajectories of the same write do not bias each other, so a write stays one batched
detector call and a chain does not depend on its batch neighbours; writing trajectories one at a
time reproduces :func:`cst_torchrl.changepoint.segment_aligned`.
"""

from __future__ import annotations

import dataclasses

from pathlib import Path
from typing import Literal, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.envs import EnvBase
from torchrl.envs.transforms import Transform

from cst_torchrl.basis import Abstraction
from cst_torchrl.changepoint import AlignmentBias, ChangepointDetector
from cst_torchrl.engine import EngineConfig, check_engine
from cst_torchrl.presets import load_preset
from cst_torchrl.skills.chain import SkillChain
from cst_torchrl.skills.tree import SkillTree

__all__ = ["CSTTransform"]

_ENV_ERR = (
    "CSTTransform segments whole trajectories, so it cannot sit in an environment: put it in a "
    "replay buffer (ReplayBuffer(storage=..., transform=CSTTransform(...))) or call "
    "transform.segment_batch(td) on complete trajectories (e.g. a Collector's trajs_per_batch output)."
)


class CSTTransform(Transform):
    """Segment whole trajectories with a changepoint detector, merge them into a skill tree, and
    label every step with its skill (see the module docstring for the write path and its rules).

    Args:
        detector: the :class:`ChangepointDetector`, or a preset (a shipped name such as
            ``"pinball"`` or a YAML path, :mod:`cst_torchrl.presets`) to build it from. One
            without a prior gets the data-set prior of the first write's rewards
            (``EvidencePrior.fit``), kept for every later write and the tree's merges.
        observation_key: the observation per step (``[..., T, D]``).
        reward_key: the reward per step (``[..., T]`` or ``[..., T, 1]``); the regression target is
            the detector's discounted return.
        motor_key: optional integer motor abstraction per step (see ``ChangepointDetector.segment``).
        action_key: the demonstrated action per step, kept in the tree with the rewards (``None``,
            or absent from the data: the tree keeps neither).
        done_key: marks the last step of a trajectory.
        traj_key: trajectory ids, when present (TorchRL collectors write them).
        mask_key: valid steps of a padded batch, when present.
        skill_key, model_key, changepoint_key: the out keys.
        tree: a :class:`SkillTree` to extend; by default one is built from the first write.
        merge_order: the learner's basis order the tree merges with (needed without ``tree``).
        overlap, overlap_share: the tree's overlap test (:class:`SkillTree`; ignored when ``tree``
            is given).
        generator: the source of the detector's resampling draws.
        alignment_variance: if set, bias segmentation toward earlier changepoints (module docstring).
        alignment_abstraction: the space of that bias (default: the first model's abstraction).
        incomplete: ``"raise"``, ``"segment"`` or ``"skip"`` a trajectory without a final done.
        engine: where writes of at least ``engine_min_steps`` steps are segmented (an
            :class:`~cst_torchrl.engine.EngineConfig`; ``None``, the default: in this process).
    """

    def __init__(
        self,
        detector: ChangepointDetector | str | Path,
        *,
        observation_key: NestedKey = "observation",
        reward_key: NestedKey = ("next", "reward"),
        motor_key: NestedKey | None = None,
        action_key: NestedKey | None = "action",
        done_key: NestedKey = ("next", "done"),
        traj_key: NestedKey = ("collector", "traj_ids"),
        mask_key: NestedKey = ("collector", "mask"),
        skill_key: NestedKey = "skill_id",
        model_key: NestedKey = "model_id",
        changepoint_key: NestedKey = "changepoint",
        tree: SkillTree | None = None,
        merge_order: int | None = None,
        overlap: float = 0.05,
        overlap_share: float = 0.1,
        generator: torch.Generator | None = None,
        alignment_variance: float | None = None,
        alignment_abstraction: Abstraction | None = None,
        incomplete: Literal["raise", "segment", "skip"] = "raise",
        engine: EngineConfig | None = None,
        engine_min_steps: int = 50_000,
    ) -> None:
        if isinstance(detector, (str, Path)):
            detector = load_preset(detector).detector()
        if not isinstance(detector, ChangepointDetector):
            raise TypeError(f"CSTTransform needs a ChangepointDetector or a preset, got {type(detector).__name__}")
        if tree is None and merge_order is None:
            raise ValueError("CSTTransform merges chains into a tree: give merge_order= (the learner's basis "
                             "order) or a tree")
        if tree is not None:
            if [m.name for m in tree.models] != [m.name for m in detector.models]:
                raise ValueError(f"the tree's models {[m.name for m in tree.models]} are not the detector's "
                                 f"{[m.name for m in detector.models]}")
        if incomplete not in ("raise", "segment", "skip"):
            raise ValueError(f"incomplete must be 'raise', 'segment' or 'skip', got {incomplete!r}")
        if alignment_variance is not None and not alignment_variance > 0:
            raise ValueError("alignment_variance must be positive")
        if engine is not None:
            check_engine(engine)
        in_keys = [observation_key, reward_key] + ([motor_key] if motor_key is not None else [])
        out_keys = [skill_key, model_key, changepoint_key]
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.detector = detector
        self.observation_key, self.reward_key, self.motor_key = observation_key, reward_key, motor_key
        self.action_key = action_key
        self.done_key, self.traj_key, self.mask_key = done_key, traj_key, mask_key
        self.skill_key, self.model_key, self.changepoint_key = skill_key, model_key, changepoint_key
        self.tree = tree
        self.merge_order = merge_order
        self.overlap, self.overlap_share = overlap, overlap_share
        self.generator = generator
        self.alignment_variance = alignment_variance
        self.alignment_abstraction = alignment_abstraction or detector.models[0].abstraction
        self.incomplete = incomplete
        self.engine, self.engine_min_steps = engine, engine_min_steps
        #: chains this transform segmented, in write order (``tree.chains`` also holds a given tree's)
        self.chains: list[SkillChain] = []
        #: the tree index of each chain in :attr:`chains`
        self.tree_indices: list[int] = []

    # ------------------------------------------------------------------ TorchRL hooks
    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The replay buffer's write path: segment the write, unless it is labelled already."""
        if self._labelled(tensordict):
            return tensordict
        return self.segment_batch(tensordict)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Idempotent: labelled data passes unchanged; unlabelled data raises ``KeyError``."""
        if self._labelled(tensordict):
            return tensordict
        missing = [k for k in self.out_keys if k not in tensordict.keys(include_nested=True)]
        raise KeyError(
            f"CSTTransform.forward got data without {missing}: a sample of steps cannot be segmented. "
            "Label whole trajectories on the write path (ReplayBuffer.extend, or transform.inv(td)) or "
            "with transform.segment_batch(td)."
        )

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        raise ValueError(_ENV_ERR)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        raise ValueError(_ENV_ERR)

    def set_container(self, container) -> None:
        if isinstance(container, EnvBase) or _parent_or_none(container) is not None:
            raise ValueError(_ENV_ERR)
        super().set_container(container)

    # ------------------------------------------------------------------ the work
    def segment_batch(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Segment every trajectory of ``tensordict`` (``[T]``, flat ``[N]`` or ``[B, T]``) in one
        detector call, merge the chains into :attr:`tree`, write the out keys and return it."""
        if tensordict.batch_dims < 1:
            raise ValueError("CSTTransform needs a batch with a time dimension, got batch_size=[]")
        for key in self.in_keys:
            if key not in tensordict.keys(include_nested=True):
                raise KeyError(f"CSTTransform: key {key!r} not found in the data")
        shape = tensordict.batch_size
        device = tensordict.device or tensordict.get(self.observation_key).device
        n = shape.numel()
        obs = self._per_step(tensordict, self.observation_key, n, feature=True)
        reward = self._per_step(tensordict, self.reward_key, n)
        motor = self._per_step(tensordict, self.motor_key, n) if self.motor_key is not None else None
        action = self._action_index(tensordict, n)
        starts, lengths, complete = self._split(tensordict, n)

        skill = torch.full((n,), -1, dtype=torch.long)
        model = torch.full((n,), -1, dtype=torch.long)
        changepoint = torch.zeros(n, dtype=torch.bool)
        keep = complete if self.incomplete == "skip" else torch.ones_like(complete)
        if self.incomplete == "raise" and not complete.all():
            k = int(torch.nonzero(~complete)[0])
            raise ValueError(
                f"CSTTransform: {int((~complete).sum())} of {len(complete)} trajectories in this write do not end "
                f"with {self.done_key!r} true (the first starts at flat step {int(starts[k])}, {int(lengths[k])} steps); "
                "write complete trajectories (Collector(..., trajs_per_batch=N)), or construct the transform with "
                "incomplete='segment' or 'skip'"
            )
        starts, lengths = starts[keep], lengths[keep]
        if len(starts):
            # pad the trajectories into [K, T_max] by gathering their flat steps
            steps = torch.arange(int(lengths.max()))
            index = (starts[:, None] + steps).clamp(max=n - 1)
            valid = steps < lengths[:, None]
            index = torch.where(valid, index, starts[:, None])
            cut = [slice(s, s + l) for s, l in zip(starts.tolist(), lengths.tolist())]
            if self.detector.prior is None:  # the first write's data-set prior, kept for the tree's life
                self.detector = dataclasses.replace(self.detector, prior=self.detector.prior_for(
                    [obs[c] for c in cut], [reward[c] for c in cut]))
            chains = self.detector.segment(
                obs[index], reward[index], lengths=lengths, motor=None if motor is None else motor[index],
                alignment=self._alignment(), generator=self.generator,
                engine=self.engine if int(lengths.sum()) >= self.engine_min_steps else None,
            )
            ids = self._merge(chains, [obs[c] for c in cut], [reward[c] for c in cut],
                              None if action is None else [action[c] for c in cut])
            at = index[valid]  # flat steps in trajectory order, matching the concatenated labels
            skill[at] = torch.cat([torch.repeat_interleave(torch.tensor(i), torch.tensor([s.length for s in c]))
                                   for i, c in zip(ids, chains)])
            model[at] = torch.cat([c.model_ids() for c in chains])
            changepoint[at] = torch.cat([_changepoint_flags(c) for c in chains])
        tensordict.set(self.skill_key, skill.reshape(shape).to(device))
        tensordict.set(self.model_key, model.reshape(shape).to(device))
        tensordict.set(self.changepoint_key, changepoint.reshape(shape).to(device))
        return tensordict

    # ------------------------------------------------------------------ internals
    def _labelled(self, tensordict: TensorDictBase) -> bool:
        keys = tensordict.keys(include_nested=True)
        return all(k in keys for k in self.out_keys)

    def _per_step(self, td: TensorDictBase, key: NestedKey, n: int, feature: bool = False) -> Tensor:
        """The entry as ``[N, D]`` (``feature``) or ``[N]``, on the CPU."""
        x = td.get(key).detach().cpu()
        x = x.reshape(n, *x.shape[td.batch_dims :])
        if feature:
            return x.reshape(n, -1)
        if x.ndim == 2 and x.shape[1] == 1:
            x = x[:, 0]
        if x.ndim != 1:
            raise ValueError(f"CSTTransform: {key!r} must hold one value per step, got per-step shape "
                             f"{tuple(td.get(key).shape[td.batch_dims:])}")
        return x

    def _action_index(self, td: TensorDictBase, n: int) -> Tensor | None:
        """The demonstrated actions as indices ``[N]`` (long; a one-hot action is read by its
        argmax), or ``None`` when the data has no ``action_key``."""
        if self.action_key is None or self.action_key not in td.keys(include_nested=True):
            return None
        x = td.get(self.action_key).detach().cpu()
        x = x.reshape(n, *x.shape[td.batch_dims :])
        if x.ndim == 2 and x.shape[1] > 1:
            return x.argmax(-1)
        return x.reshape(n).long()

    def _split(self, td: TensorDictBase, n: int) -> tuple[Tensor, Tensor, Tensor]:
        """``starts [K]`` (flat), ``lengths [K]`` and ``complete [K]`` of the trajectories in ``td``."""
        keys = td.keys(include_nested=True)
        T = td.batch_size[-1]
        i = torch.arange(n)
        valid = self._per_step(td, self.mask_key, n).bool() if self.mask_key in keys else torch.ones(n, dtype=torch.bool)
        done = self._per_step(td, self.done_key, n).bool() if self.done_key in keys else torch.zeros(n, dtype=torch.bool)
        begin = i % T == 0
        begin[1:] |= done[:-1] | ~valid[:-1]
        tid = None
        if self.traj_key in keys:
            tid = self._per_step(td, self.traj_key, n)
            begin[1:] |= tid[1:] != tid[:-1]
        begin &= valid
        if not begin.any():
            raise ValueError("CSTTransform: the data holds no valid step")
        starts = torch.nonzero(begin).squeeze(-1)
        # a trajectory runs from its start through the valid steps before the next start or invalid step
        stop = torch.nonzero(begin | ~valid).squeeze(-1)
        stop = torch.cat([stop, torch.tensor([n])])
        ends = stop[torch.searchsorted(stop, starts, right=True)]
        # a row boundary also ends a trajectory (begin marks it at the next row's start, or n)
        lengths = ends - starts
        if tid is not None and tid[starts].unique().numel() != len(starts):
            raise ValueError(f"CSTTransform: a trajectory id of {self.traj_key!r} appears in two separate runs of "
                             "steps; write each trajectory's steps contiguously, in order")
        complete = done[ends - 1]
        return starts, lengths, complete

    def _alignment(self) -> AlignmentBias | None:
        if self.alignment_variance is None or self.tree is None or not self.tree.chains:
            return None
        ab = self.alignment_abstraction
        centers = torch.cat([ab(o[c.changepoints]) for o, c in zip(self.tree.observations, self.tree.chains)])
        return AlignmentBias(centers, self.alignment_variance, ab)

    def _merge(self, chains: Sequence[SkillChain], observations: Sequence[Tensor], rewards: Sequence[Tensor],
               actions: Sequence[Tensor] | None) -> list[list[int]]:
        if self.tree is None:
            d = self.detector
            self.tree = SkillTree(list(d.models), self.merge_order, d.prior, self.overlap, d.gamma, self.overlap_share)
        ids = []
        for k, (chain, obs) in enumerate(zip(chains, observations)):
            self.tree_indices.append(len(self.tree.chains))
            ids.append(self.tree.add_chain(chain, obs, rewards=rewards[k],
                                           actions=None if actions is None else actions[k]))
            self.chains.append(chain)
        return ids

    def __repr__(self) -> str:
        nodes = 0 if self.tree is None else len(self.tree)
        return (f"{type(self).__name__}(in_keys={self.in_keys}, out_keys={self.out_keys}, "
                f"models={[m.name for m in self.detector.models]}, chains={len(self.chains)}, nodes={nodes})")


def _changepoint_flags(chain: SkillChain) -> Tensor:
    flags = torch.zeros(chain.length, dtype=torch.bool)
    flags[chain.changepoints] = True
    return flags


def _parent_or_none(container):
    """``container.parent`` where it is defined (a Compose not yet in an env has none)."""
    try:
        return container.parent
    except AttributeError:
        return None
