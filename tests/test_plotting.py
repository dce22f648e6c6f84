"""Figures are written without pyplot: importing the library leaves the user's matplotlib backend alone."""

import subprocess
import sys

CODE = """
import matplotlib, numpy as np
matplotlib.use("template")  # the user's choice: a backend that cannot write a PNG itself
from cst_torchrl.plotting import plot_learning_curves
from envs.ubot.render import render
import cst_torchrl.experiments.pinball
plot_learning_curves({"a": np.zeros((2, 3))}, path="curves.png")
assert render().shape[-1] == 3
print(matplotlib.get_backend())
"""


def test_library_leaves_the_backend_alone_and_writes_figures(tmp_path):
    run = subprocess.run([sys.executable, "-c", CODE], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "template"
    assert (tmp_path / "curves.png").stat().st_size > 1000
