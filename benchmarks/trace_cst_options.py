"""Trace of CST option learning on one PinBall tree: why options unlearn (issue 12).

Per run and episode, per option: executions and successes, mean |TD error| of its updates, the
share of its demonstrated states (own segments) where the demonstrated action is greedy, the median
margin ``Q(s, a_E) - max_{a != a_E} Q(s, a)`` and the median ``max_a Q(s, a)`` there; and the
manager's primitive share. A variant of ``bench_cst_learning.py`` changes the defaults.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/trace_cst_options.py --tree T/skill_tree.pt --seed 1 --variant default

(``T`` from ``cst-torchrl pinball seed=1 train.episodes=0 out=T``). Prints the per-episode rows and
saves them as ``--out`` (an ``.npz``).
"""
import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cst_torchrl.agents import CSTAgent, CSTConfig  # noqa: E402
from cst_torchrl.agents.loop import Trainer  # noqa: E402
from cst_torchrl.learners.linear_q import LinearQ  # noqa: E402
from cst_torchrl.skills.tree import SkillTree  # noqa: E402
from envs.pinball import PinBallEnv  # noqa: E402

import bench_cst_learning as bench  # noqa: E402

p = argparse.ArgumentParser()
p.add_argument("--tree")
p.add_argument("--runs", type=int, default=10)
p.add_argument("--episodes", type=int, default=20)
p.add_argument("--seed", type=int, default=0)
p.add_argument("--variant", default="default")
p.add_argument("--cap", type=int, default=10000)
p.add_argument("--out", default=None, help="an .npz of the per-run, per-episode figures")
a = p.parse_args()
torch.set_num_threads(1)
cfg = CSTConfig()
bench.apply_variant(a.variant, cfg)
tree = SkillTree.load(a.tree)
agent = CSTAgent(tree, cfg)
env = PinBallEnv("pinball_hard_multi", batch_size=(a.runs,), dtype=torch.float64, seed=a.seed)
tr = Trainer(agent, env, a.episodes, a.runs, seed=a.seed, max_episode_steps=a.cap)
man = tr.manager
opts = man.options
O = opts.num_options
R, N = a.runs, a.episodes
grp = opts.groups[0]
if len(opts.groups) != 1:
    raise SystemExit("the trace reads one abstraction group (PinBall's trees)")

# demo states per option (own segments)
demo = []
for o in opts.options:
    x = torch.cat([tree.observations[k][st:en + 1] for k, st, en in o.segments]).double()
    act = torch.cat([torch.as_tensor(tree.actions[k]).reshape(-1)[st:en + 1] for k, st, en in o.segments]).long()
    demo.append((grp.features(x), act))

td_abs = np.zeros((R, N, O))
td_n = np.zeros((R, N, O))
agree = np.full((R, N + 1, O), np.nan)
margin = np.full((R, N + 1, O), np.nan)
qmax = np.full((R, N + 1, O), np.nan)

orig = LinearQ.td_update
cur = {"run_ep": None}


def td_update(self, phi, action, target, run_idx, option_idx=None, alpha=None):
    d = orig(self, phi, action, target, run_idx, option_idx, alpha)
    if self is grp.q and d.numel():
        r = run_idx.long().numpy()
        e = np.minimum(tr.log.count.numpy()[r], N - 1)
        o = option_idx.long().numpy()
        np.add.at(td_abs, (r, e, o), d.abs().double().numpy())
        np.add.at(td_n, (r, e, o), 1)
    return d


LinearQ.td_update = td_update


def snap(runs, e):
    W = grp.q.weight  # [R, O, A, m]
    for o in range(O):
        phi, act = demo[o]
        for r in runs:
            q = phi.to(W.dtype) @ W[r, o].T  # [n, A]
            agree[r, e, o] = float((q.argmax(1) == act).double().mean())
            qa = q.gather(1, act[:, None]).squeeze(1)
            other = q.scatter(1, act[:, None], float("-inf")).max(1).values
            margin[r, e, o] = float((qa - other).median())
            qmax[r, e, o] = float(q.max(1).values.median())


snap(range(R), 0)
t0 = time.perf_counter()
while not tr.finished:
    before = tr.log.count.clone()
    tr.step()
    ch = (tr.log.count != before).nonzero().squeeze(-1).tolist()
    if ch:
        for r in ch:
            snap([r], int(tr.log.count[r]))
print(f"{a.variant} seed {a.seed}: {time.perf_counter() - t0:.0f} s")
L = tr.log
reached = L.reached.numpy()
steps = L.steps.numpy()
print("goal rate   ", " ".join(f"{v:.1f}" for v in reached.mean(0)))
print("median steps", " ".join(f"{int(v)}" for v in np.median(steps, 0)))
prim = (L.primitive_choices.double() / L.choices.clamp(min=1).double()).numpy()
print("prim share  ", " ".join(f"{v:.2f}" for v in prim.mean(0)))
st, su = L.option_starts.numpy(), L.option_successes.numpy()
for o in range(O):
    print(f"option {o} (parent {opts.options[o].parent}):")
    print("  starts/ep   ", " ".join(f"{v:.0f}" for v in st[:, :, o].mean(0)))
    print("  success rate", " ".join(f"{v:.2f}" for v in su[:, :, o].sum(0) / np.maximum(st[:, :, o].sum(0), 1)))
    print("  |TD| mean   ", " ".join(f"{v:.0f}" for v in td_abs[:, :, o].sum(0) / np.maximum(td_n[:, :, o].sum(0), 1)))
    print("  updates/ep  ", " ".join(f"{v:.0f}" for v in td_n[:, :, o].mean(0)))
    print("  agree demo  ", " ".join(f"{v:.2f}" for v in np.nanmean(agree[:, :, o], 0)))
    print("  margin med  ", " ".join(f"{v:.0f}" for v in np.nanmedian(margin[:, :, o], 0)))
    print("  maxQ med    ", " ".join(f"{v:.0f}" for v in np.nanmedian(qmax[:, :, o], 0)))
if a.out:
    np.savez(a.out, td_abs=td_abs, td_n=td_n, agree=agree, margin=margin, qmax=qmax,
             reached=reached, steps=steps, starts=st, succ=su, prim=prim, returns=L.returns.numpy())
