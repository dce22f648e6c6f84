"""uBot door-and-panel (the paper's section 5, appendix B) from Python: demonstrations -> flagged,
segmented and merged chain -> regressed skills replayed -> Figure 6. The same as ``cst-torchrl ubot``.

    .venv/bin/python examples/ubot_skill_chain.py [key=value ...]   # e.g. seed=3 out=outputs/ubot3
"""

import sys

import torch

from cst_torchrl.experiments.compose import load_config
from cst_torchrl.experiments.ubot import run

if __name__ == "__main__":
    cfg = load_config("ubot", sys.argv[1:])  # configs/ubot.yaml with Hydra overrides
    torch.set_num_threads(int(cfg.threads))
    summary = run(cfg)["summary"]
    print(f"{summary['clean_a_to_f']}/{summary['clean']} clean demonstrations give a-f, {summary['merged']} merged; "
          f"replay success {summary['replay_success']}")
