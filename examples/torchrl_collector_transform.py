"""CSTTransform on a replay buffer: demonstrations and Collector episodes labelled with skills.

Planner demonstrations of PinBall (they reach the goal) and episodes of a random policy from a
TorchRL ``Collector`` (``trajs_per_batch``: whole episodes, truncated at ``max_steps``) are written
into one ``ReplayBuffer`` whose transform is a :class:`CSTTransform`. Each write is segmented in
one batched detector call and merged into the skill tree; every stored step carries ``skill_id``,
``model_id`` and ``changepoint``, and samples come back with them unchanged.

CST merges chains from the goal backwards, so only episodes that reached it should shape the tree:
the transform reads ``("next", "terminated")`` as the end of a trajectory and skips the others
(stored, labelled ``-1``). ``--merge-truncated`` merges truncated episodes too.

    python examples/torchrl_collector_transform.py [--layout pinball_hard_multi] [--episodes 4]
"""

from __future__ import annotations

import argparse
import time

import torch
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs.utils import RandomPolicy

from cst_torchrl.basis import Abstraction, Model
from cst_torchrl.changepoint import ChangepointDetector
from cst_torchrl.regression import EvidencePrior
from cst_torchrl.transform import CSTTransform
from envs.pinball import PINBALL_ABSTRACTIONS, PinBallEnv, demonstrate


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--layout", default="pinball_hard_multi")
    p.add_argument("--demos-per-start", type=int, default=1)
    p.add_argument("--episodes", type=int, default=4, help="random-policy episodes from the Collector")
    p.add_argument("--max-steps", type=int, default=150)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--merge-truncated", action="store_true", help="merge episodes that did not reach the goal")
    args = p.parse_args(argv)
    torch.manual_seed(args.seed)

    model = Model.fourier(Abstraction.from_dict(PINBALL_ABSTRACTIONS[0]), 1)
    detector = ChangepointDetector([model], expected_length=100, num_kept=30, max_particles=50,
                                   prior=EvidencePrior(weight_var=1e8, u=100.0, v=1.0))
    transform = CSTTransform(
        detector, merge_order=3, generator=torch.Generator().manual_seed(args.seed),
        done_key=("next", "done") if args.merge_truncated else ("next", "terminated"),
        incomplete="raise" if args.merge_truncated else "skip",
    )
    rb = ReplayBuffer(storage=LazyTensorStorage(100_000), transform=transform)

    t0 = time.perf_counter()
    demos = demonstrate(args.layout, n_per_start=args.demos_per_start, seed=args.seed, dtype=torch.float64)
    print(f"{len(demos)} planner demonstrations of {args.layout} ({time.perf_counter() - t0:.1f} s), "
          f"lengths {[d.shape[0] for d in demos.trajectories]}")
    t0 = time.perf_counter()
    rb.extend(torch.cat(demos.trajectories))  # one write, one batched segmentation
    print(f"segmented and merged in {time.perf_counter() - t0:.2f} s: {len(transform.tree)} skills")

    env = PinBallEnv(layout=args.layout, batch_size=(args.episodes,), max_steps=args.max_steps, dtype=torch.float64)
    env.set_seed(args.seed)
    collector = Collector(env, RandomPolicy(env.action_spec), frames_per_batch=args.episodes * args.max_steps,
                          trajs_per_batch=args.episodes, traj_format="cat", total_frames=-1)
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    reached = int(batch["next", "terminated"].sum())
    print(f"collector: {args.episodes} random-policy episodes, {batch.shape[0]} steps, {reached} reached the goal")
    t0 = time.perf_counter()
    rb.extend(batch)
    print(f"written in {time.perf_counter() - t0:.2f} s; the tree holds {len(transform.tree.chains)} chains, "
          f"{len(transform.tree)} skills")

    print("\nskill tree:")
    print(transform.tree.describe())
    for k, chain in enumerate(transform.tree.chains):
        print(f"chain {k}: {chain.length} steps, changepoints {chain.changepoints}, skills {transform.tree.assignment[k]}")

    sample, info = rb.sample(12, return_info=True)
    print("\nsample of 12 stored steps (index: skill_id, model_id, changepoint):")
    for i, s, m, c in zip(info["index"].tolist(), sample["skill_id"].tolist(), sample["model_id"].tolist(),
                          sample["changepoint"].tolist()):
        print(f"  step {i:5d}: skill {s:3d}  model {m:2d}  changepoint {c}")
    again = rb.storage[info["index"]]
    assert torch.equal(again["skill_id"], sample["skill_id"]), "samples must carry the stored labels"


if __name__ == "__main__":
    main()
