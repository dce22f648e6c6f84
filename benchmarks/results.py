"""The benchmarks' one shared helper: each replaces its own section of ``benchmarks/RESULTS.md``."""

from __future__ import annotations

from pathlib import Path

RESULTS = Path(__file__).with_name("RESULTS.md")


def write_section(title: str, text: str) -> None:
    """Replace the section headed ``title`` (``"## ..."``, up to the next ``"## "``) with ``text``, or append it."""
    old = RESULTS.read_text() if RESULTS.exists() else "# Benchmark results\n"
    start = old.find(f"\n{title}\n")
    if start >= 0:
        nxt = old.find("\n## ", start + 1)
        old = old[:start] + (old[nxt:] if nxt >= 0 else "\n")
    RESULTS.write_text(old.rstrip("\n") + "\n\n" + text.rstrip("\n") + "\n")
