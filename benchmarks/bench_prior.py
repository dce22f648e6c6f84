"""The data-set prior (issue 24): changepoints found on synthetic sets with known ones.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_prior.py [--seeds 0-9] [--window K]

Sets (``synthetic``): piecewise regression with continuous targets (``direct``: 4 segments of
40-160 steps, each a linear function of one of two 1-D abstractions (slope 2-4, its sign alternating), noise 0.1 of the
signal), the same as rewards (``reward``: the return target of rewards that are the piecewise
function's increments), and Waypoints (the scripted demonstrator, 10% random actions, its phase
switches). Prints, for each prior, the changepoint F1 (a found changepoint within 5 steps of an
unmatched true one is a hit) and the seconds of the fit against those of the segmentation.
"""

from __future__ import annotations

import argparse
import math
import time

import torch

from cst_torchrl.basis import Abstraction, Model
from cst_torchrl.changepoint import ChangepointDetector
from cst_torchrl.regression import EvidencePrior, discounted_returns

AB = [Abstraction(f"x{k}", (k,), (0.0,), (1.0,)) for k in range(2)]


def synthetic(seed: int, kind: str, scale: float = 1.0):
    """``(obs [T, 2], y [T], true changepoints)``: a random walk, 4 segments on alternating models."""
    g = torch.Generator().manual_seed(seed)
    lengths = torch.randint(40, 161, (4,), generator=g).tolist()
    T = sum(lengths)
    obs = (0.5 + torch.cumsum(0.03 * torch.randn(T, 2, generator=g, dtype=torch.float64), 0)).remainder(2.0)
    obs = torch.where(obs > 1, 2 - obs, obs)
    y, cps, t = torch.empty(T, dtype=torch.float64), [], 0
    for k, n in enumerate(lengths):
        q = (k + int(seed)) % 2
        a = float(torch.randn(1, generator=g, dtype=torch.float64))
        b = float((2.0 + 2.0 * torch.rand(1, generator=g, dtype=torch.float64)) * (1 - 2 * (k % 2)))
        y[t:t + n] = a + b * obs[t:t + n, q]
        t += n
        cps.append(t - 1)
    y = y + 0.1 * y.std() * torch.randn(T, generator=g, dtype=torch.float64)
    if kind == "reward":  # rewards whose return to the end is y: r_i = y_i - y_{i+1} per segment
        r = y.clone()
        start = 0
        for end in cps:
            seg = y[start:end + 1]
            r[start:end] = seg[:-1] - seg[1:]
            r[end] = seg[-1]
            start = end + 1
        y = r
    return obs, scale * y, cps[:-1]


def waypoints(seed: int, episodes: int = 10):
    from envs.waypoints import WaypointsEnv, scripted_action
    from torchrl.envs.utils import step_mdp

    env = WaypointsEnv(batch_size=(episodes,), seed=seed, dtype=torch.float64)
    g, td = torch.Generator().manual_seed(seed), env.reset()
    obs, rew, phase, done = [], [], [], torch.zeros(episodes, dtype=torch.bool)
    for _ in range(env.max_steps):
        td = env.step(scripted_action(td, env, eps=0.1, generator=g))
        obs.append(td["observation"]); rew.append(td["next", "reward"].squeeze(-1)); phase.append(td["phase"])
        done = done | td["next", "done"].squeeze(-1)
        td = step_mdp(td)
        if done.all():
            break
    obs, rew, phase = torch.stack(obs, 1), torch.stack(rew, 1), torch.stack(phase, 1)
    out = []
    for e in range(episodes):
        ends = torch.nonzero(torch.cat([torch.zeros(1, dtype=torch.bool), rew[e] == 100])).flatten()
        n = int(ends[0]) if len(ends) else obs.shape[1]
        p = phase[e, :n]
        out.append((obs[e, :n].double(), rew[e, :n].double(), torch.nonzero(p[1:] != p[:-1]).flatten().tolist()))
    return out


def f1(found: list[int], true: list[int], tol: int = 5) -> tuple[int, int, int]:
    """``(hits, found, true)``: greedy one-to-one matching within ``tol`` steps."""
    left, hits = list(true), 0
    for c in found:
        near = [t for t in left if abs(t - c) <= tol]
        if near:
            left.remove(min(near, key=lambda t: abs(t - c)))
            hits += 1
    return hits, len(found), len(true)


def score(counts) -> float:
    h, f, t = (sum(c[i] for c in counts) for i in range(3))
    return 2 * h / (f + t) if f + t else 1.0


def old_rule(rewards, gamma):
    """Today's rule before issue 24 (smallest nonzero |reward| as the unit), for comparison."""
    r = torch.cat([x.reshape(-1) for x in rewards]).abs()
    scale = float(r[r > 0].min())
    big = max(float(discounted_returns(x, gamma).abs().max()) for x in rewards)
    return EvidencePrior(max((big / scale) ** 2, 1.0), (10.0 * scale) ** 2, 1.0)


def run_set(name, data, det, direct, priors):
    rows = {}
    for label, make in priors.items():
        counts, t_fit, t_seg = [], 0.0, 0.0
        for sets in data:
            obs, ys = [o for o, _, _ in sets], [y for _, y, _ in sets]
            t0 = time.perf_counter()
            prior = make(det, obs, ys, direct)
            t1 = time.perf_counter()
            d = ChangepointDetector(det.models, expected_length=det.expected_length, exact_below=det.exact_below,
                                    gamma=det.gamma, prior=prior)
            for o, y, cps in sets:
                chain = d.segment(o, **({"target": y} if direct else {"reward": y}))
                counts.append(f1(chain.changepoints, cps))
            t_seg += time.perf_counter() - t1
            t_fit += t1 - t0
        rows[label] = (score(counts), t_fit, t_seg, prior)
        print(f"{name:9s} {label:22s} F1 {score(counts):.3f}  fit {t_fit:6.2f} s  segmentation {t_seg:6.2f} s  (last {prior})",
              flush=True)
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    models = [Model.fourier(a, 1) for a in AB]
    priors = {
        "fixed EvidencePrior()": lambda det, o, y, direct: EvidencePrior(),
        "old rule": lambda det, o, y, direct: old_rule(y, 0.0 if direct else det.gamma),
        "fitted, windows k": lambda det, o, y, direct: det.prior_for(o, y, direct, window=det.expected_length),
        "fitted, windows 2k": lambda det, o, y, direct: det.prior_for(o, y, direct, window=2 * det.expected_length),
        "fitted, windows 4k (the default)": lambda det, o, y, direct: det.prior_for(o, y, direct),
        "fitted, whole": lambda det, o, y, direct: det.prior_for(o, y, direct, window=10**9),
    }
    det = ChangepointDetector(models, expected_length=100, exact_below=1000)
    for kind in ("direct", "reward"):
        data = [[synthetic(10 * s + k, kind) for k in range(5)] for s in range(args.seeds)]
        run_set(kind, data, det, kind == "direct", priors)
    from envs.waypoints import ABSTRACTIONS
    wdet = ChangepointDetector([Model.fourier(Abstraction.from_dict(a), 1) for a in ABSTRACTIONS], expected_length=50,
                               exact_below=1000)
    run_set("waypoints", [waypoints(s) for s in range(args.seeds)], wdet, False, priors)


if __name__ == "__main__":
    main()
