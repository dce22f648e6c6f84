"""The README's Python snippets run as written (issue 24), each in a fresh interpreter in a tmp
folder (what it writes stays there), and print what the README says they print."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
BLOCKS = re.findall(r"^```python\n(.*?)^```", README.read_text(), flags=re.S | re.M)


def test_the_readme_has_its_snippets():
    assert len(BLOCKS) >= 2  # segmenting your own trajectories; training CST agents


@pytest.mark.parametrize("k", range(len(BLOCKS)))
def test_a_readme_snippet_runs_as_written(tmp_path, k):
    code = BLOCKS[k]
    env = os.environ | {"OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    # a print whose comment says what it prints ("# ...: <output>") prints that
    for expected in re.findall(r"^print\(.*#.*?: (.+)$", code, flags=re.M):
        assert expected.strip() in done.stdout, (expected, done.stdout)
