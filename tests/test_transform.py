"""CSTTransform: whole-trajectory segmentation on a replay buffer's write path, idempotent samples."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import RandomPolicy

from cst_torchrl.basis import Abstraction, Model
from cst_torchrl.changepoint import AlignmentBias, ChangepointDetector
from cst_torchrl.presets import load_preset
from cst_torchrl.regression import EvidencePrior
from cst_torchrl.skills.tree import SkillTree
from cst_torchrl.transform import CSTTransform
from envs.pinball import PinBallEnv, demonstrate

XY = Abstraction("xy", (0, 1), (0.0, 0.0), (1.0, 1.0))
PRIOR = EvidencePrior(1e4, 1e-2, 1.0)
SEED = 7


def detector(**kw):
    return ChangepointDetector([Model.fourier(XY, 1)], expected_length=40, prior=PRIOR, **kw)


def pinball_detector():
    return load_preset("pinball").detector()


def trajectory(seed, T):
    """A path from (0.1, 0.1) to (0.9, 0.9) whose reward changes three times, done at the end."""
    g = torch.Generator().manual_seed(seed)
    s = torch.linspace(0.1, 0.9, T, dtype=torch.float64)
    obs = torch.stack([s, 1 - s], -1) + 0.01 * torch.randn(T, 2, generator=g, dtype=torch.float64)
    r = torch.tensor([-1.0, -4.0, 2.0], dtype=torch.float64).repeat_interleave(T // 3 + 1)[:T]
    r = r + 0.05 * torch.randn(T, generator=g, dtype=torch.float64)
    done = torch.zeros(T, 1, dtype=torch.bool)
    done[-1] = True
    return TensorDict({"observation": obs, "action": torch.zeros(T, dtype=torch.long),
                       "next": {"reward": r[:, None], "done": done}}, [T])


TRAJS = [trajectory(0, 90), trajectory(1, 120), trajectory(2, 105)]


def padded(trajs):
    """``[B, T_max]`` with ("collector", "mask"), zero padding."""
    T = max(t.shape[0] for t in trajs)
    rows = []
    for t in trajs:
        pad = t[:1].expand(T - t.shape[0]).clone().zero_() if T > t.shape[0] else t[:0]
        row = torch.cat([t, pad])
        mask = torch.arange(T) < t.shape[0]
        row.set(("collector", "mask"), mask)
        rows.append(row)
    return torch.stack(rows)


def truth(det, trajs, seed=SEED, alignment=None):
    """The detector's own segmentation of the trajectories (one batched call, same seed)."""
    td = padded(trajs)
    lengths = torch.tensor([t.shape[0] for t in trajs])
    return det.segment(td["observation"], td["next", "reward"].squeeze(-1), lengths=lengths, alignment=alignment,
                       generator=torch.Generator().manual_seed(seed))


def buffer(transform, size=2000):
    return ReplayBuffer(storage=LazyTensorStorage(size), transform=transform)


def stored(rb):
    return rb.storage[: len(rb)]


def test_extend_stores_the_detectors_segmentation():
    det = detector()
    t = CSTTransform(det, merge_order=2, generator=torch.Generator().manual_seed(SEED))
    rb = buffer(t)
    rb.extend(torch.cat(TRAJS))
    data = stored(rb)
    assert data["skill_id"].dtype == torch.long and data["changepoint"].dtype == torch.bool
    assert data["skill_id"].shape == data["model_id"].shape == data["changepoint"].shape == (315,)
    chains = truth(det, TRAJS)
    assert [c.changepoints for c in t.chains] == [c.changepoints for c in chains]
    assert any(c.changepoints for c in chains)  # a non-trivial segmentation
    tree = SkillTree.from_chains(chains, [x["observation"] for x in TRAJS], det.models, merge_order=2, prior=PRIOR,
                                 rewards=[x["next", "reward"].reshape(-1) for x in TRAJS])
    assert t.tree.assignment == tree.assignment
    lo = 0
    for k, (x, c) in enumerate(zip(TRAJS, chains)):
        sl = slice(lo, lo + x.shape[0])
        lo += x.shape[0]
        assert torch.equal(data["skill_id"][sl], tree.node_labels(k))
        assert torch.equal(data["model_id"][sl], c.model_ids())
        assert torch.nonzero(data["changepoint"][sl]).squeeze(-1).tolist() == c.changepoints
    # the rest of the data is stored as it came
    assert torch.equal(data["observation"], torch.cat(TRAJS)["observation"])


def test_samples_pass_unchanged_and_never_resegment():
    t = CSTTransform(detector(), merge_order=2, generator=torch.Generator().manual_seed(SEED))
    rb = buffer(t)
    rb.extend(torch.cat(TRAJS))
    nodes, chains = len(t.tree), len(t.chains)
    data = stored(rb).clone()
    sample, info = rb.sample(64, return_info=True)
    for key in ("skill_id", "model_id", "changepoint"):
        assert torch.equal(sample[key], data[key][info["index"]])
    again = t(sample.clone())
    assert (again == sample).all()
    rb.extend(sample)  # labelled data is stored as it is
    assert (len(t.tree), len(t.chains)) == (nodes, chains)
    assert torch.equal(stored(rb)["skill_id"][-64:], sample["skill_id"])


def test_forward_on_unlabelled_data_raises():
    with pytest.raises(KeyError, match="cannot be segmented"):
        CSTTransform(detector(), merge_order=2)(TRAJS[0].clone())


def test_flat_batch_equals_padded_batch():
    flat_t = CSTTransform(detector(), merge_order=2, generator=torch.Generator().manual_seed(SEED))
    pad_t = CSTTransform(detector(), merge_order=2, generator=torch.Generator().manual_seed(SEED))
    flat = flat_t.segment_batch(torch.cat(TRAJS))
    rb = buffer(pad_t)
    rb.extend(padded(TRAJS))  # a [B, T] write stores B rows of T steps
    pad = stored(rb)
    assert pad.batch_size == (3, 120)
    mask = pad["collector", "mask"]
    for key in ("skill_id", "model_id", "changepoint"):
        assert torch.equal(pad[key][mask], flat[key])
    assert (pad["skill_id"][~mask] == -1).all() and not pad["changepoint"][~mask].any()
    assert pad_t.tree.assignment == flat_t.tree.assignment


def test_trajectory_ids_split_a_flat_batch_without_done():
    data = torch.cat(TRAJS)
    ids = torch.cat([torch.full((x.shape[0],), k) for k, x in enumerate(TRAJS)])
    data.set(("collector", "traj_ids"), ids)
    ref = CSTTransform(detector(), merge_order=2, generator=torch.Generator().manual_seed(SEED)).segment_batch(data.clone())
    data["next", "done"][:] = False
    out = CSTTransform(detector(), merge_order=2, generator=torch.Generator().manual_seed(SEED),
                       incomplete="segment").segment_batch(data)
    assert torch.equal(out["skill_id"], ref["skill_id"])
    shuffled = torch.cat([TRAJS[0][:40], TRAJS[1], TRAJS[0][40:]])
    shuffled.set(("collector", "traj_ids"), torch.cat([torch.zeros(40), torch.ones(120), torch.zeros(50)]).long())
    with pytest.raises(ValueError, match="two separate runs"):
        CSTTransform(detector(), merge_order=2).segment_batch(shuffled)


def test_incomplete_trajectories_raise_skip_or_segment():
    data = torch.cat([TRAJS[0], TRAJS[1][:60]])  # the second never ends
    with pytest.raises(ValueError, match="do not end"):
        CSTTransform(detector(), merge_order=2).segment_batch(data.clone())
    skip = CSTTransform(detector(), merge_order=2, incomplete="skip")
    out = skip.segment_batch(data.clone())
    assert len(skip.chains) == 1 and (out["skill_id"][90:] == -1).all() and (out["skill_id"][:90] >= 0).all()
    seg = CSTTransform(detector(), merge_order=2, incomplete="segment")
    seg.segment_batch(data.clone())
    assert [c.length for c in seg.chains] == [90, 60]


def test_tree_grows_with_writes_and_extends_a_given_tree():
    t = CSTTransform(detector(), merge_order=2, generator=torch.Generator().manual_seed(SEED))
    rb = buffer(t)
    assert t.tree is None
    rb.extend(torch.cat(TRAJS[:2]))
    n1 = len(t.tree)
    assert len(t.tree.assignment) == 2 and n1 >= 1
    rb.extend(TRAJS[2])
    assert len(t.tree.assignment) == 3 and len(t.chains) == 3 and t.tree_indices == [0, 1, 2]
    assert len(t.tree) >= n1
    assert stored(rb)["skill_id"].max() == len(t.tree) - 1
    # a second transform extends the same tree
    more = CSTTransform(detector(), tree=t.tree, generator=torch.Generator().manual_seed(1))
    out = more.segment_batch(trajectory(5, 99))
    assert more.tree is t.tree and len(t.tree.assignment) == 4 and more.tree_indices == [3]
    assert torch.equal(out["skill_id"], t.tree.node_labels(3))


def test_alignment_biases_toward_earlier_changepoints():
    det = detector()
    t = CSTTransform(det, merge_order=2, generator=torch.Generator().manual_seed(SEED), alignment_variance=0.05**2)
    t.segment_batch(TRAJS[0].clone())
    first = truth(det, TRAJS[:1])  # the first write has nothing to align to
    assert t.chains[0].changepoints == first[0].changepoints
    t.generator = torch.Generator().manual_seed(SEED)
    t.segment_batch(torch.cat(TRAJS[1:]))
    bias = AlignmentBias.from_changepoints(TRAJS[0]["observation"], first[0].changepoints, XY, 0.05**2)
    aligned = [c.changepoints for c in truth(det, TRAJS[1:], alignment=bias)]
    assert [c.changepoints for c in t.chains[1:]] == aligned
    assert aligned != [c.changepoints for c in truth(det, TRAJS[1:])]  # the bias did move changepoints


def test_construction_errors():
    with pytest.raises(ValueError, match="merge_order"):
        CSTTransform(detector())  # neither a tree nor the order to build one with
    assert CSTTransform(detector(), merge_order=2).merge_order == 2


def test_cannot_sit_in_an_env():
    env = PinBallEnv(layout="pinball_simple_single", max_steps=5)
    with pytest.raises(ValueError, match="cannot sit in an environment"):
        TransformedEnv(env, CSTTransform(pinball_detector(), merge_order=3))
    with pytest.raises(ValueError, match="cannot sit in an environment"):
        env.append_transform(CSTTransform(pinball_detector(), merge_order=3))


def test_collector_complete_trajectories_and_rollouts():
    env = PinBallEnv(layout="pinball_simple_single", batch_size=(3,), max_steps=40, dtype=torch.float64)
    env.set_seed(0)
    collector = Collector(env, RandomPolicy(env.action_spec), frames_per_batch=120, trajs_per_batch=4,
                          traj_format="cat", total_frames=-1)
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    det = pinball_detector()
    t = CSTTransform(det, merge_order=3, generator=torch.Generator().manual_seed(SEED))
    out = t.segment_batch(batch.clone())
    ids = batch["collector", "traj_ids"]
    trajs = [batch[ids == i] for i in ids.unique_consecutive()]
    assert len(t.chains) == len(trajs) == 4
    assert [c.changepoints for c in t.chains] == [c.changepoints for c in truth(det, trajs)]
    assert (out["skill_id"] >= 0).all() and out["skill_id"].shape == ids.shape
    # a [B, T] rollout that never resets: each row is one (truncated, hence done) trajectory
    roll = env.rollout(40, break_when_any_done=False)
    assert roll["next", "done"][:, -1].all()
    r = CSTTransform(det, merge_order=3, generator=torch.Generator().manual_seed(SEED)).segment_batch(roll)
    assert r["skill_id"].shape == (3, 40) and len(r.get("changepoint")) == 3


@pytest.fixture(scope="module")
def demos():
    return demonstrate("pinball_simple_single", n_per_start=2, seed=0, dtype=torch.float64).trajectories


def test_pinball_demonstrations_into_a_buffer(demos):
    det = pinball_detector()
    t = CSTTransform(det, merge_order=3, generator=torch.Generator().manual_seed(SEED))
    rb = buffer(t)
    for d in demos:
        rb.extend(d)
    assert len(t.tree.assignment) == 2
    data = stored(rb)
    lo = 0
    for k, d in enumerate(demos):
        labels = data["skill_id"][lo : lo + d.shape[0]]
        lo += d.shape[0]
        assert torch.equal(labels, t.tree.node_labels(k))
    print(t.tree.describe())


def test_motor_key_forces_a_changepoint_at_a_switch():
    data = TRAJS[0].clone()
    motor = torch.zeros(90, dtype=torch.long)
    motor[50:] = 1
    data.set("motor", motor)
    det = detector()
    t = CSTTransform(det, merge_order=2, motor_key="motor", generator=torch.Generator().manual_seed(SEED))
    out = t.segment_batch(data)
    assert bool(out["changepoint"][49])
    ref = det.segment(data["observation"], data["next", "reward"].squeeze(-1), motor=motor,
                      generator=torch.Generator().manual_seed(SEED))
    assert t.chains[0].changepoints == ref.changepoints
