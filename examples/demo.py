"""`make demo`: CST's changepoint segmentation on the paper's kinds of data.

1. Figure 2: linear, quadratic, linear pieces plus noise -> three segments with the right models.
2. PinBall (`pinball_hard_multi`, the paper's instance): one automatic demonstration from each
   start, segmented on the return with the paper's settings (k = 100, M = 30, N = 50, order-1
   Fourier over the 4-D state).
3. uBot (simulated): demonstrations segmented over the six sensorimotor abstractions with the
   motor-abstraction constraint, against the demonstrator's ground-truth skills.

Writes figures and the chains (JSON) under ``--out`` and prints each chain.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from cst_torchrl.basis import Abstraction, Model, PolynomialBasis
from cst_torchrl.changepoint import ChangepointDetector
from cst_torchrl.plotting import plot_segmentation
from cst_torchrl.presets import load_preset


def chain_line(chain) -> str:
    return " | ".join(f"{s.start}-{s.end} {s.model_name}" for s in chain)


def figure2(out: Path) -> dict:
    g = torch.Generator().manual_seed(0)
    T = 120
    x = torch.linspace(0, 1, T, dtype=torch.float64)
    i = torch.arange(T)
    y = torch.where(i < 40, 0.5 + 3 * x, torch.where(i < 80, 3.5 - 40 * (x - 0.5) ** 2, 4.0 - 3 * x))
    y = y + 0.1 * torch.randn(T, generator=g, dtype=torch.float64)
    t = Abstraction("t", (0,), (0.0,), (1.0,))
    models = [Model(t, PolynomialBasis(1, 1), label="linear"), Model(t, PolynomialBasis(1, 2), label="quadratic")]
    chain = ChangepointDetector(models, expected_length=40).segment(x[:, None], target=y, generator=g)
    print(f"Figure 2 (true: 0-39 linear | 40-79 quadratic | 80-119 linear)\n  found: {chain_line(chain)}")
    plot_segmentation(y, chain, path=out / "figure2.png", title="Figure 2: piecewise data, MAP segmentation")
    return chain.to_dict()


def pinball(out: Path, seed: int) -> list[dict]:
    from envs.pinball import demonstrate
    from envs.pinball.render import render_frame

    t0 = time.perf_counter()
    demos = demonstrate("pinball_hard_multi", n_per_start=1, seed=seed, dtype=torch.float64)
    print(f"PinBall: {len(demos)} demonstrations planned in {time.perf_counter() - t0:.0f} s")
    det = load_preset("pinball").detector()  # configs/models/pinball.yaml: models, k, M, N and prior
    chains, frames = [], []
    for k, td in enumerate(demos.trajectories):
        obs, r = td["observation"], td["next", "reward"].squeeze(-1)
        chain = det.segment(obs, r, generator=torch.Generator().manual_seed(seed + k))
        print(f"  demonstration {k} ({len(obs)} actions, return {float(r.sum()):.0f}): {chain_line(chain)}")
        frames.append(render_frame("pinball_hard_multi", state=obs[-1], trajectory=obs, segments=chain.segment_ids(), size=360))
        chains.append(chain.to_dict())
    from PIL import Image

    Image.fromarray(np.concatenate(frames, axis=1)).save(out / "pinball_segments.png")
    return chains


def ubot(out: Path, seed: int, n: int) -> list[dict]:
    from envs.ubot import SKILLS, generate_demonstrations
    from envs.ubot.render import render, save_png

    demos = generate_demonstrations(n, seed=seed)
    det = load_preset("ubot").detector()  # configs/models/ubot.yaml: the six abstractions, k, M, N and prior
    out_chains = []
    print(f"uBot: {n} demonstrations, six abstractions (true chain: " +
          ", ".join(f"{s}" for s in SKILLS) + ")")
    for k, td in enumerate(demos):
        obs, r = td["observation"].double(), td["next", "reward"].squeeze(-1).double()
        chain = det.segment(obs, r, motor=td["motor"], generator=torch.Generator().manual_seed(seed + k))
        labels = td["skill_label"]
        print(f"  demonstration {k} ({len(obs)} steps): {chain_line(chain)}")
        true_cp = (torch.nonzero(labels[1:] != labels[:-1]).squeeze(-1)).tolist()
        print(f"    true changepoints {true_cp}, found {chain.changepoints}")
        if k == 0:
            img = render(path=td["pose"], labels=chain.segment_ids(), title="uBot demonstration 0, coloured by segment")
            save_png(img, str(out / "ubot_segments.png"))
        out_chains.append(chain.to_dict())
    return out_chains


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="outputs/demo")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ubot-demos", type=int, default=3)
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    doc = {"figure2": figure2(out), "pinball": pinball(out, args.seed), "ubot": ubot(out, args.seed, args.ubot_demos)}
    (out / "chains.json").write_text(json.dumps(doc, indent=1))
    print(f"wrote {out}/figure2.png, pinball_segments.png, ubot_segments.png, chains.json "
          f"({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
