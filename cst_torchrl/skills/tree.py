"""Merging skill chains into a skill tree (the paper's section 3), and saving it.

All demonstrations reach the same goal, so chains are merged from their final segments backwards.
A segment may join a node only when its successor joined that node's parent (same target). For a
pair: the fast overlap test in state space, then the evidence test with the learner's basis:
one model over the summed statistics against the block-diagonal model of two separate skills. The
first failure ends the merge; the rest of the chain branches off. Chains whose final segments do
not merge become further roots: the tree is a forest under the goal.

The overlap test asks that the state regions overlap, not merely touch: a share ``overlap_share``
of the segment's states lies within ``overlap`` of one of the node's segments, and as large a share
of that segment's states within ``overlap`` of the new one (docs/deviations.md, "overlap test"). Each node keeps the bounding box of its states in its
abstraction, so a segment is compared state by state only with the nodes whose padded boxes it meets.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import torch
from torch import Tensor

from cst_torchrl.basis import Abstraction, FourierBasis, Model, make_basis
from cst_torchrl.regression import EvidencePrior, SufficientStats
from cst_torchrl.sealed import read_sealed, write_sealed
from cst_torchrl.skills.chain import Segment, SkillChain

__all__ = ["SkillNode", "SkillTree", "TREE_FORMAT", "TREE_VERSION"]

_MEMBER_BLOCK = 16  # members of a node compared with a segment at once by the overlap test

TREE_FORMAT = "cst-torchrl/skill-tree"
# 2: checksummed (cst_torchrl.sealed), demonstrations' actions and rewards; 3: merge statistics in
# first differences, the overlap share
TREE_VERSION = 3


@dataclass
class SkillNode:
    """One skill: the demonstration segments assigned to it and their summed merge statistics
    (:meth:`SkillTree.merge_stats`).

    ``parent`` is the node whose initiation set this skill targets (``None``: the task goal).
    ``members`` are ``(trajectory, segment)`` index pairs into the tree's chains.
    """

    id: int
    parent: int | None
    model: int
    model_name: str
    stats: SufficientStats = field(repr=False)
    members: list[tuple[int, int]] = field(default_factory=list)
    #: ``stats.terms(prior)`` under the tree's prior, kept from the last merge test (not saved)
    terms: tuple[Tensor, Tensor] | None = field(default=None, repr=False, compare=False)
    #: :meth:`SkillTree.region`: the members' states in the abstraction, their box, their lengths (not saved)
    region: tuple[Tensor, Tensor, Tensor] | None = field(default=None, repr=False, compare=False)


@dataclass
class SkillTree:
    """A forest of skills whose roots reach the goal.

    Args:
        models: the segmentation models (their abstractions are the skills' abstractions).
        merge_order: order of the learner's Fourier basis: the least-squares value fit's
            (:meth:`value_stats`), and the evidence test's up to ``max_merge_features``.
        prior: evidence prior of the merge test.
        overlap: a state is inside a region when some state of the region is within this distance
            (Euclidean, in the abstraction's ``[0, 1]^d`` coordinates).
        overlap_share: a segment and a node overlap when, for one of the node's segments, at least
            this share of each one's states lies within ``overlap`` of the other's (0: some pair of
            states within ``overlap``, a test that segments which merely touch pass).
        gamma: discount of the merge statistics' return target (the segmentation's; 0: the
            rewards are the regression targets themselves).

    Per demonstration ``k`` the tree keeps ``observations[k] [T_k, D]``, ``rewards[k] [T_k]``
    (float64; the merge statistics are computed from them) and, when given, ``actions[k] [T_k]``
    (long): what an agent's option initialisation reads (:mod:`cst_torchrl.skills.option_init`).
    """

    models: list[Model]
    merge_order: int
    prior: EvidencePrior = EvidencePrior()
    overlap: float = 0.05
    gamma: float = 1.0
    overlap_share: float = 0.1
    max_merge_features: int = 256
    nodes: list[SkillNode] = field(default_factory=list)
    chains: list[SkillChain] = field(default_factory=list)
    observations: list[Tensor] = field(default_factory=list, repr=False)
    assignment: list[list[int]] = field(default_factory=list)
    actions: list[Tensor] = field(default_factory=list, repr=False)
    rewards: list[Tensor] = field(default_factory=list, repr=False)

    # ------------------------------------------------------------------ building
    @classmethod
    def from_chains(cls, chains: Sequence[SkillChain], observations: Sequence[Tensor], models: Sequence[Model],
                    *, rewards: Sequence[Tensor], merge_order: int, prior: EvidencePrior = EvidencePrior(),
                    overlap: float = 0.05, gamma: float = 1.0, overlap_share: float = 0.1,
                    max_merge_features: int = 256, actions: Sequence[Tensor] | None = None) -> "SkillTree":
        """Merge ``chains`` of ``observations [T_k, D]`` with their ``rewards [T_k]`` (and the
        demonstrations' ``actions [T_k]``, if given)."""
        n = len(chains)
        if any(x is not None and len(x) != n for x in (observations, actions, rewards)):
            raise ValueError(f"{n} chains, {len(observations)} observation tensors, {len(rewards)} rewards"
                             + ("" if actions is None else f", {len(actions)} actions"))
        tree = cls(list(models), merge_order, prior, overlap, gamma, overlap_share, max_merge_features)
        for k, (chain, obs) in enumerate(zip(chains, observations)):
            tree.add_chain(chain, obs, rewards=rewards[k], actions=None if actions is None else actions[k])
        return tree

    def merge_stats(self, model: int, observation: Tensor, rewards: Tensor) -> SufficientStats:
        """The merge test's statistics of one segment (its ``observation [n, D]`` and ``rewards
        [n]``) under the merge basis, a Fourier basis ``phi`` of order :meth:`merge_basis_order`
        over model ``model``'s abstraction, in first-difference form: row ``i`` has the features
        ``phi(s_i) - gamma phi(s_{i+1})`` (``phi(s_n) = 0`` past the segment's end) and the target
        ``r_i``, so a value ``V = w . phi`` with ``V(s_i) = r_i + gamma V(s_{i+1})`` fits it. Its
        residuals are the rewards' own noise, independent from step to step, where those of the
        return target (:meth:`value_stats`) add up along a trajectory; docs/deviations.md,
        "merge test in first differences". Float64."""
        phi = self._features(model, observation, self.merge_basis_order(model))
        d = phi.clone()
        d[:-1] -= self.gamma * phi[1:]
        return SufficientStats.from_targets(d, rewards.double())

    def value_stats(self, node_id: int) -> SufficientStats:
        """The node's statistics with the return target ``R_i`` (to the end of the state's own
        segment, discount ``gamma``) under the learner's basis: a least-squares value fit's
        (``.weights(prior)``, :class:`~cst_torchrl.skills.option_init.LeastSquares`)."""
        node = self.nodes[node_id]
        out = None
        for k, j in node.members:
            seg = self.chains[k][j]
            sl = slice(seg.start, seg.end + 1)
            s = SufficientStats.from_rewards(self._features(node.model, self.observations[k][sl], self.merge_order),
                                             self.rewards[k][sl].double(), self.gamma)
            out = s if out is None else out + s
        return out

    def merge_basis_order(self, model: int) -> int:
        """The evidence test's Fourier order over model ``model``'s abstraction: ``merge_order``, or
        the largest order below it whose ``(order + 1)^d`` features are at most
        ``max_merge_features`` (at least 1): the test's cost grows as the cube of its features, and a
        full basis in many dimensions has more of them than a segment has states
        (docs/deviations.md, "merge basis sized to the data")."""
        d, order = self.models[model].abstraction.dim, self.merge_order
        while order > 1 and (order + 1) ** d > self.max_merge_features:
            order -= 1
        return order

    def _features(self, model: int, observation: Tensor, order: int) -> Tensor:
        m = self.models[model]
        return m.with_basis(FourierBasis(m.abstraction.dim, order)).features(observation, torch.float64)

    def add_chain(self, chain: SkillChain, observation: Tensor, *, rewards: Tensor,
                  actions: Tensor | None = None) -> list[int]:
        """Merge one chain of ``observation [T, D]`` with its ``rewards [T]`` into the tree (the
        merge statistics of each segment are computed here, :meth:`merge_stats`); returns the
        node id of each of its segments. ``actions [T]`` are kept for every chain or for none."""
        rewards = torch.as_tensor(rewards).reshape(-1).double()
        for name, x in (("observation", observation), ("rewards", rewards), ("actions", actions)):
            if x is not None and x.shape[0] != chain.length:
                raise ValueError(f"chain of {chain.length} steps but {name} of {x.shape[0]}")
        if self.chains and (actions is None) != (not self.actions):
            raise ValueError("actions are kept for every chain of a tree or for none")
        k = len(self.chains)
        self.chains.append(chain)
        self.observations.append(observation)
        self.rewards.append(rewards)
        if actions is not None:
            self.actions.append(torch.as_tensor(actions).reshape(-1).long())
        ids = [-1] * len(chain)
        parent, candidates = None, self.roots
        i = len(chain) - 1
        stats = None
        while i >= 0:  # from the final segment backwards, as long as segments merge
            node, stats, terms = self._best_match(chain[i], observation, rewards, candidates)
            if node is None:
                break
            node.stats, node.terms = node.stats + stats, terms
            node.members.append((k, i))
            ids[i], parent = node.id, node.id
            candidates = self.children(node.id)
            i -= 1
        for j in range(i, -1, -1):  # the rest branches off (segment i's own statistics are in hand)
            s = chain[j]
            if j < i:
                stats = self.merge_stats(s.model, observation[s.start:s.end + 1], rewards[s.start:s.end + 1])
            node = SkillNode(len(self.nodes), parent, s.model, s.model_name, stats, [(k, j)])
            self.nodes.append(node)
            ids[j], parent = node.id, node.id
        self.assignment.append(ids)
        return ids

    def _best_match(self, seg: Segment, obs: Tensor, rewards: Tensor, candidates: list[SkillNode]
                    ) -> tuple[SkillNode | None, SufficientStats, tuple[Tensor, Tensor] | None]:
        """The candidate the segment merges with (overlap, then the largest evidence gain), if any,
        with the segment's statistics under the node's abstraction (without one: under its own)
        and the terms of their merged statistics. A node of another abstraction (with the segment's motor abstraction) is a
        candidate too: merged = one model over both in the node's abstraction, separate = the node's
        model and the segment's own (docs/deviations.md, "merging across abstractions"). The
        separate model's evidence comes from the two sides' own terms (the block-diagonal model
        factorises), each factorised once."""
        sl = slice(seg.start, seg.end + 1)
        own = self.merge_stats(seg.model, obs[sl], rewards[sl])
        own_terms = own.terms(self.prior)
        under = {seg.model: own}  # the segment's statistics per abstraction
        motor = self.models[seg.model].abstraction.motor
        best, best_gain, best_stats, best_terms = None, 0.0, own, None
        for node in candidates:
            if self.models[node.model].abstraction.motor != motor or not self.overlaps(node, obs[sl], node.model):
                continue
            if node.model not in under:
                under[node.model] = self.merge_stats(node.model, obs[sl], rewards[sl])
            stats = under[node.model]
            if node.terms is None:
                node.terms = node.stats.terms(self.prior)
            merged_stats = node.stats + stats
            merged_terms = merged_stats.terms(self.prior)
            merged = self.prior.log_evidence(*merged_terms, merged_stats.n, stats.num_features)
            separate = self.prior.log_evidence(node.terms[0] + own_terms[0], node.terms[1] + own_terms[1],
                                               merged_stats.n, stats.num_features + own.num_features)
            gain = float(merged - separate)
            if gain > best_gain:
                best, best_gain, best_stats, best_terms = node, gain, stats, merged_terms
        return best, best_stats, best_terms

    def overlaps(self, node: SkillNode, states: Tensor, model: int) -> bool:
        """The fast test: do ``states [n, D]`` (a segment, in model ``model``'s abstraction) and one
        of the node's segments overlap? Each of the two must have a share ``overlap_share`` of its
        states within ``overlap`` of the other's states; a node whose box lies further than
        ``overlap`` from the segment's fails at once. Members are tested newest first, a block at a
        time, up to the first that overlaps."""
        a = self.models[model].abstraction(states.double())
        x, box, lengths = self.region(node)
        r = self.overlap
        if ((a.amin(0) > box[1] + r) | (a.amax(0) < box[0] - r)).any():
            return False
        ends = torch.cumsum(lengths, 0)
        k = len(lengths)
        for hi in range(k, 0, -_MEMBER_BLOCK):
            lo = max(hi - _MEMBER_BLOCK, 0)
            first = int(ends[lo - 1]) if lo else 0
            close = torch.cdist(a, x[first : int(ends[hi - 1])]) <= r  # [n, states of members lo..hi-1]
            if self.overlap_share <= 0:
                if close.any():
                    return True
                continue
            stop = ends[lo:hi] - first
            count = torch.cat([close.new_zeros(len(a), 1, dtype=torch.long), close.long().cumsum(1)], 1)
            near = (count[:, stop] - count[:, stop - lengths[lo:hi]]) > 0      # [n, block]
            share_seg = near.double().mean(0)                                  # the segment's share near each
            hit = torch.cat([close.new_zeros(1, dtype=torch.long), close.any(0).long().cumsum(0)])
            share_member = (hit[stop] - hit[stop - lengths[lo:hi]]) / lengths[lo:hi]  # each one's share near it
            if ((share_seg >= self.overlap_share) & (share_member >= self.overlap_share)).any():
                return True
        return False

    def region(self, node: SkillNode) -> tuple[Tensor, Tensor, Tensor]:
        """The node's states in its abstraction's coordinates ``[n, d]`` (its members' in order),
        their box ``[2, d]`` (low, high) and each member's number of states ``[k]`` (long), kept and
        extended as members join."""
        if node.region is None or len(node.region[2]) != len(node.members):
            have = 0 if node.region is None else len(node.region[2])
            new = node.members[have:]
            x = self.models[node.model].abstraction(torch.cat(
                [self.observations[k][self.chains[k][j].start : self.chains[k][j].end + 1] for k, j in new]).double())
            lengths = torch.tensor([self.chains[k][j].length for k, j in new])
            if node.region is not None:
                x = torch.cat([node.region[0], x])
                lengths = torch.cat([node.region[2], lengths])
            node.region = (x, torch.stack([x.amin(0), x.amax(0)]), lengths)
        return node.region

    # ------------------------------------------------------------------ reading
    @property
    def roots(self) -> list[SkillNode]:
        return [n for n in self.nodes if n.parent is None]

    def children(self, node_id: int) -> list[SkillNode]:
        return [n for n in self.nodes if n.parent == node_id]

    def __len__(self) -> int:
        return len(self.nodes)

    def is_chain(self) -> bool:
        """One root, and no node with two children."""
        return len(self.roots) == 1 and all(len(self.children(n.id)) <= 1 for n in self.nodes)

    def member_states(self, node_id: int) -> Tensor:
        """All observations ``[n, D]`` of the segments assigned to a node."""
        node = self.nodes[node_id]
        return torch.cat([self.observations[k][self.chains[k][j].start : self.chains[k][j].end + 1]
                          for k, j in node.members])

    def depth(self, node_id: int) -> int:
        """0 for a root (it reaches the goal), 1 for its children, ..."""
        d, n = 0, self.nodes[node_id]
        while n.parent is not None:
            d, n = d + 1, self.nodes[n.parent]
        return d

    def node_labels(self, trajectory: int) -> Tensor:
        """Per-step node id of one trajectory, ``[T]`` (long)."""
        chain = self.chains[trajectory]
        ids = torch.tensor(self.assignment[trajectory])
        return torch.repeat_interleave(ids, torch.tensor([s.length for s in chain]))

    def describe(self) -> str:
        """The tree as indented text, roots first."""
        lines = []

        def walk(n: SkillNode, indent: int) -> None:
            segs = ", ".join(f"demo {k} [{self.chains[k][j].start}-{self.chains[k][j].end}]" for k, j in n.members)
            lines.append(f"{'  ' * indent}skill {n.id} ({n.model_name}): {segs}")
            for c in self.children(n.id):
                walk(c, indent + 1)

        for r in self.roots:
            walk(r, 0)
        return "\n".join(lines)

    # ------------------------------------------------------------------ disk
    def to_payload(self) -> tuple[dict, dict[str, Tensor]]:
        """The tree as JSON-able metadata and named tensors (:meth:`from_payload` inverts it)."""
        meta = {
            "models": [_model_spec(m) for m in self.models],
            "merge_order": self.merge_order,
            "prior": [self.prior.weight_var, self.prior.u, self.prior.v],
            "overlap": self.overlap,
            "overlap_share": self.overlap_share,
            "max_merge_features": self.max_merge_features,
            "gamma": self.gamma,
            "nodes": [{"id": n.id, "parent": n.parent, "model": n.model, "model_name": n.model_name,
                       "members": n.members} for n in self.nodes],
            "chains": [c.to_dict() | {"models": [s.model for s in c]} for c in self.chains],
            "assignment": self.assignment,
        }
        tensors = {f"obs{k}": o for k, o in enumerate(self.observations)}
        tensors |= {f"actions{k}": a for k, a in enumerate(self.actions)}
        tensors |= {f"rewards{k}": r for k, r in enumerate(self.rewards)}
        for n in self.nodes:
            for name, t in n.stats.to_dict().items():
                tensors[f"node{n.id}.{name}"] = torch.as_tensor(t)
        return meta, tensors

    @classmethod
    def from_payload(cls, meta: dict, t: dict[str, Tensor]) -> "SkillTree":
        models = [_model_from_spec(s) for s in meta["models"]]
        tree = cls(models, meta["merge_order"], EvidencePrior(*meta["prior"]), meta["overlap"], meta["gamma"],
                   meta["overlap_share"], meta["max_merge_features"])
        for n in meta["nodes"]:
            stats = SufficientStats(*(t[f"node{n['id']}.{k}"] for k in ("A", "b", "S", "n")))
            tree.nodes.append(SkillNode(n["id"], n["parent"], n["model"], n["model_name"], stats,
                                        [tuple(m) for m in n["members"]]))
        for k, c in enumerate(meta["chains"]):
            segs = [Segment(s["start"], s["end"], q, s["model"], s["log_evidence"])
                    for s, q in zip(c["segments"], c["models"])]
            tree.chains.append(SkillChain(segs, c["length"], c["log_prob"]))
            tree.observations.append(t[f"obs{k}"])
            if f"actions{k}" in t:
                tree.actions.append(t[f"actions{k}"])
            tree.rewards.append(t[f"rewards{k}"])
        tree.assignment = meta["assignment"]
        return tree

    def save(self, path: str | Path) -> Path:
        """A sealed file (:mod:`cst_torchrl.sealed`: versioned, checksummed, ``weights_only``)."""
        return write_sealed(path, TREE_FORMAT, TREE_VERSION, *self.to_payload())

    @classmethod
    def load(cls, path: str | Path) -> "SkillTree":
        """Read a tree written by :meth:`save`; no code runs on load. A corrupt, changed or foreign
        file, or another version, raises ``ValueError`` naming it."""
        meta, t = read_sealed(path, TREE_FORMAT, TREE_VERSION, "cst-torchrl skill tree")
        try:
            return cls.from_payload(meta, t)
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{path}: corrupt skill tree ({type(e).__name__}: {e})") from None


def _model_spec(m: Model) -> dict:
    a = m.abstraction
    return {"name": a.name, "columns": list(a.columns), "low": list(a.low), "high": list(a.high), "motor": a.motor,
            "basis": m.basis.spec(), "prior": m.prior, "label": m.label}


def _model_from_spec(s: dict) -> Model:
    ab = Abstraction(s["name"], tuple(s["columns"]), tuple(s["low"]), tuple(s["high"]), s["motor"])
    b = s["basis"]
    return Model(ab, make_basis(b["kind"], b["dim"], b["order"]), s["prior"], s["label"])
