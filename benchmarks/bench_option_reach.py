"""How often each option of a PinBall skill tree reaches its target from its demonstrated segments'
first states, under each option initialisation (``OptionConfig.init``).

Every option runs alone (epsilon-greedy, epsilon 0.01) from the exact first state of each of its
segments, ``--balls`` times, until its target holds (success) or its step cap (failure).

    .venv/bin/python benchmarks/bench_option_reach.py --tree outputs/pinball/skill_tree.pt

(the tree ``make demo`` writes, with the demonstrations' actions and rewards). Prints one line per option, segment and initialisation.
"""

from __future__ import annotations

import argparse

import torch

from envs.pinball import Geometry, load_layout, pinball_step
from cst_torchrl.skills.option import OptionConfig, OptionSet
from cst_torchrl.skills.option_init import Imitation, LeastSquares, Replay
from cst_torchrl.skills.tree import SkillTree


INITS = {"replay": lambda: [Replay()], "lstsq+imitation": lambda: [LeastSquares(), Imitation()],
         "lstsq+imitation-own-1000": lambda: [LeastSquares(), Imitation(margin=1000.0, scope="own")],
         "none": list}


@torch.no_grad()
def reach(opts: OptionSet, step_fn, s: torch.Tensor, option: int, generator: torch.Generator) -> torch.Tensor:
    """Success flags ``[B]`` of option ``option`` run from states ``s [B, D]``."""
    B = s.shape[0]
    run, opt = torch.zeros(B, dtype=torch.long), torch.full((B,), option)
    done, success = torch.zeros(B, dtype=torch.bool), torch.zeros(B, dtype=torch.bool)
    for t in range(int(opts.step_cap[option])):
        nxt, _, goal = step_fn(s, opts.act(s, run, opt, generator))
        s = torch.where(done.unsqueeze(1), s, nxt)
        ended, ok = opts.terminates(s, run, opt, torch.full((B,), t + 1), goal)
        success |= ok & ~done
        done |= ended | goal
        if bool(done.all()):
            break
    return success


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tree", default="outputs/pinball/skill_tree.pt")
    p.add_argument("--layout", default="pinball_hard_multi")
    p.add_argument("--balls", type=int, default=16)
    p.add_argument("--inits", default="replay,lstsq+imitation,none", help="of " + ", ".join(INITS))
    a = p.parse_args()
    torch.set_num_threads(1)
    tree = SkillTree.load(a.tree)
    geom = Geometry(load_layout(a.layout))

    def step_fn(s, act):
        nxt, goal, _ = pinball_step(geom, s, act)
        return nxt, None, goal

    for init in a.inits.split(","):
        g = torch.Generator().manual_seed(0)
        opts = OptionSet.from_tree(tree, 1, 5, OptionConfig(init=INITS[init]()), generator=g, dtype=torch.float64)
        for o in opts.options:
            for k, st, _ in o.segments:
                s0 = tree.observations[k][st].double().expand(a.balls, -1).clone()
                ok = reach(opts, step_fn, s0, o.id, g)
                print(f"init {init:>16}  option {o.id} (target {o.parent:>2})  from demo {k} step {st:>3}: "
                      f"{int(ok.sum()):>2}/{a.balls}")


if __name__ == "__main__":
    main()
