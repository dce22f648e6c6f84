"""CST agent variants on one PinBall skill tree: goal rate and episode length per episode.

Each variant changes some settings of the default :class:`~cst_torchrl.agents.CSTConfig` (the
measured winners; the losers measured against them, ``terminate_outside``, ``demo_negatives`` and
the ``subtree`` imitation scope, are no longer library features, their figures stay in
``benchmarks/RESULTS.md``; ``no-large-margin`` is the defaults before the large-margin step,
``frozen-manager`` a reference (the manager's alpha 0), ``frozen-options`` the options' alpha 0
(the default since issue 12's 50-episode runs), ``options-alpha-0.0005`` the paper's rate (the
default before); the large-margin and ``update_inside_only`` variants change nothing at alpha 0,
so combine them with a rate, e.g. ``options-alpha-0.0005+no-large-margin``; issue 12's
measurements: ``cap-*`` the options' step cap factor, ``ls-termination`` a least-squares start that
holds the termination reward (this script's own init step, not adopted), ``init-*-sweeps`` the
initiation sets' sweeps per new point, ``negatives-*`` their pseudo-negatives per positive in
the first fit, ``*-alpha-*`` the learners' step sizes, ``imitation-ridge`` the regression
imitation, the default before the classifier; issue 25's ``large-margin-100000``; its terminal
time-outs and fixed imitation preference lost to frozen options and left the library, their figures
stay in ``benchmarks/RESULTS.md``); all variants train
``--runs`` agents for ``--episodes`` episodes (cap ``--cap`` actions) from the same tree and seed,
one process per variant (``--jobs`` at a time, one thread each); ``a+b`` applies variant ``a``, then ``b``.

    .venv/bin/python benchmarks/bench_cst_learning.py --tree outputs/pinball/skill_tree.pt --runs 20 --episodes 12

(the tree ``make demo`` writes, with the demonstrations' actions and rewards). Prints, per variant, the goal rate, the mean return and the median steps of
every episode, the option counts (starts, successes), and the first and last 10 episodes compared
(mean return, runs that rose, median successful episode); ``--out DIR`` keeps each
variant's per-episode CSV (``DIR/<variant>.csv``, as the training loop writes it).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from cst_torchrl.skills.option_init import Imitation, LeastSquares

def _margin_1000(c):
    c.options.init = [LeastSquares(), Imitation(margin=1000.0)]


def _learn_anywhere(c):
    _margin_1000(c)
    c.options.update_inside_only = False


def _last_stop(c):  # the defaults before the Figure-4 run's
    _learn_anywhere(c)
    c.options.init = [LeastSquares(), Imitation(margin=1000.0, scope="own")]


def _im_lm(l):
    def f(c):
        c.options.init = [LeastSquares(), Imitation(margin=l)]
        c.options.large_margin = l
    return f


class _LeastSquaresWithTermination(LeastSquares):
    """Least squares whose non-root values also hold the termination reward, as the options' TD
    targets do (added to the constant feature's weight): measured, not adopted (RESULTS)."""

    @torch.no_grad()
    def apply(self, options, tree) -> None:
        super().apply(options, tree)
        for n in tree.nodes:
            if n.parent is not None:
                grp = options.groups[int(options.group[n.id])]
                grp.q.weight[:, int(options.local[n.id]), :, 0] += options.termination_reward  # c = 0: the constant


def _ls_term(c):
    c.options.init = [_LeastSquaresWithTermination(), Imitation()]


def _init_sweeps(n):
    def g(c):
        c.options.initiation.sweeps_per_point = n
        c.options.initiation.max_sweeps = max(c.options.initiation.max_sweeps, n)
    return g


def _set(path: str, value):
    """A variant that sets the config's dotted ``path`` (e.g. ``"options.epsilon"``) to ``value``."""
    *parents, name = path.split(".")

    def g(c):
        for part in parents:
            c = getattr(c, part)
        setattr(c, name, value)
    return g


def _ls_term_sweeps(c):
    _ls_term(c)
    _init_sweeps(1000)(c)


class _RidgeImitation(Imitation):
    """The imitation step before the logistic one: ``margin`` times a ridge regression of the one-hot
    demonstrated actions (the same penalty and scope); measured worse on all five PinBall trees (RESULTS)."""

    @torch.no_grad()
    def apply(self, options, tree) -> None:
        from cst_torchrl.basis import abstract_features
        from cst_torchrl.learners.ridge import ridge
        from cst_torchrl.skills.option import demonstrated_pairs

        for o, x, a in zip(options.options, *demonstrated_pairs(tree, options.options, self.scope)):
            grp = options.groups[o.group]
            phi = abstract_features(grp.abstraction, grp.basis, x)
            lam = float(self.ridge) * float((phi * phi).sum(-1).mean())
            w = ridge(phi, torch.nn.functional.one_hot(a, options.num_actions).double(), lam)  # [m, A]
            grp.q.weight[:, o.local] += float(self.margin) * w.T.to(grp.q.weight)


def _ridge(c):
    c.options.init = [LeastSquares(), _RidgeImitation()]


VARIANTS = {"default": lambda c: None, "margin-1000": _margin_1000, "learn-anywhere": _learn_anywhere,
            "last-stop": _last_stop, "frozen-options": _set("options.alpha", 0.0), "frozen-manager": _set("manager.alpha", 0.0),
            "slow-options": _set("options.alpha", 0.00005), "large-margin-1000": _set("options.large_margin", 1000.0),
            "no-large-margin": _set("options.large_margin", 0.0), "imitation-1000-large-margin-1000": _im_lm(1000.0),
            "cap-1x": _set("options.step_cap_factor", 1.0), "cap-1.5x": _set("options.step_cap_factor", 1.5),
            "cap-3x": _set("options.step_cap_factor", 3.0), "ls-termination": _ls_term,
            "init-1000-sweeps": _init_sweeps(1000), "init-3000-sweeps": _init_sweeps(3000),
            "options-alpha-0.0005": _set("options.alpha", 0.0005), "options-alpha-0.002": _set("options.alpha", 0.002),
            "options-alpha-0.005": _set("options.alpha", 0.005), "manager-alpha-0.002": _set("manager.alpha", 0.002),
            "negatives-2": _set("options.initiation.negative_ratio", 2.0),
            "negatives-4": _set("options.initiation.negative_ratio", 4.0),
            "negatives-0.5": _set("options.initiation.negative_ratio", 0.5),
            "negatives-0.25": _set("options.initiation.negative_ratio", 0.25),
            "negatives-0.1": _set("options.initiation.negative_ratio", 0.1),
            "options-epsilon-0": _set("options.epsilon", 0.0), "manager-epsilon-0.001": _set("manager.epsilon", 0.001),
            "ls-termination-init-1000-sweeps": _ls_term_sweeps, "imitation-ridge": _ridge,
            "options-alpha-0.0001": _set("options.alpha", 0.0001), "options-alpha-0.00005": _set("options.alpha", 0.00005),
            "large-margin-100000": _set("options.large_margin", 100000.0),
}


def apply_variant(name: str, config) -> None:
    """Apply variant ``name`` to ``config``; ``a+b`` applies ``a``, then ``b``."""
    for part in name.split("+"):
        VARIANTS[part](config)


def run_variant(name: str, tree_path: str, layout: str, runs: int, episodes: int, cap: int, seed: int,
                out: str | None) -> tuple:
    torch.set_num_threads(1)
    from cst_torchrl.agents import CSTAgent, CSTConfig, train
    from envs.pinball import PinBallEnv
    from cst_torchrl.skills.tree import SkillTree

    config = CSTConfig()
    apply_variant(name, config)
    agent = CSTAgent(SkillTree.load(tree_path), config)
    t = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(out or tmp) / f"{name}.csv"
        log.parent.mkdir(parents=True, exist_ok=True)
        env = PinBallEnv(layout, batch_size=(runs,), dtype=torch.float64, seed=seed)
        res = train(agent, env, episodes, runs, seed=seed, log_path=log, max_episode_steps=cap, progress=False)
        steps, reached = res.log.steps.numpy(), res.log.reached.numpy()
        returns = res.returns.numpy()
    counts = {"option_starts": res.log.option_starts.sum((0, 1)).tolist(),
              "option_successes": res.log.option_successes.sum((0, 1)).tolist(), "returns": returns}
    return name, time.perf_counter() - t, counts, steps, reached


def _run(job: tuple) -> tuple:
    return run_variant(*job)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tree", default="outputs/pinball/skill_tree.pt")
    p.add_argument("--layout", default="pinball_hard_multi")
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--episodes", type=int, default=12)
    p.add_argument("--cap", type=int, default=10000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--out", default=None, help="keep each variant's per-episode CSV here")
    a = p.parse_args()
    names = a.variants.split(",")
    unknown = [n for n in names for part in n.split("+") if part not in VARIANTS]
    if unknown:
        raise SystemExit(f"unknown variants {unknown}; known: {list(VARIANTS)}")
    jobs = [(n, a.tree, a.layout, a.runs, a.episodes, a.cap, a.seed, a.out) for n in names]
    print(f"{a.runs} runs x {a.episodes} episodes, cap {a.cap}, seed {a.seed}; defaults: CSTConfig()")
    with mp.get_context("spawn").Pool(a.jobs) as pool:
        for name, secs, counts, steps, reached in pool.imap_unordered(_run, jobs):  # each as it ends
            late = slice(min(9, a.episodes - 1), None)
            print(f"\n{name}: {secs:.0f} s; goal rate from episode {late.start + 1}: "
                  f"{reached[:, late].mean():.2f}")
            print("  goal rate    ", " ".join(f"{v:.2f}" for v in reached.mean(0)))
            print("  mean return  ", " ".join(f"{v:.0f}" for v in counts["returns"].mean(0)))
            print("  median steps ", " ".join(f"{int(v)}" for v in np.median(steps, 0)))
            print("  option starts", counts["option_starts"], "successes", counts["option_successes"])
            print("  " + halves(counts["returns"], steps, reached), flush=True)


def halves(returns: np.ndarray, steps: np.ndarray, reached: np.ndarray, k: int = 10) -> str:
    """The first and the last ``k`` episodes of ``[runs, episodes]`` arrays: mean return, how many
    runs rose, the interquartile range of the runs' late means, and the median successful episode."""
    first, last = returns[:, :k].mean(1), returns[:, -k:].mean(1)
    q = np.percentile(last, [25, 75])

    def success(sl):
        ok = reached[:, sl] > 0
        return f"{np.median(steps[:, sl][ok]):.0f}" if ok.any() else "-"

    E = returns.shape[1]
    return (f"episodes 1-{k} -> {E - k + 1}-{E}: mean return {first.mean():.0f} -> {last.mean():.0f}, "
            f"{int((last > first).sum())} of {len(first)} runs rose, runs' IQR {q[0]:.0f} to {q[1]:.0f}; "
            f"median successful episode {success(slice(None, k))} -> {success(slice(-k, None))}")


if __name__ == "__main__":
    main()
