"""What a training run records per episode, and where it goes (a CSV, a TorchRL logger).

Per run ``r`` and episode ``e``: ``returns [R, N]`` (float64, NaN until it ends), ``steps [R, N]``,
``reached [R, N]`` (bool: ended at the goal), ``option_starts [R, N, O]`` and ``option_successes
[R, N, O]`` (executions of each option begun / ended at their target in that episode),
``primitive_choices [R, N]`` and ``choices [R, N]`` (the manager's decisions; their ratio is the
primitive share). Env rows accumulate their current episode's counts and hand them over when it
ends; rows of one run finishing at the same step take the run's next episode numbers in row order.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Optional

import torch
from torch import Tensor

__all__ = ["EpisodeLog", "CSV_FIELDS"]

CSV_FIELDS = ["run", "episode", "return", "steps", "reached_goal"]
_RUN_FIELDS = ("returns", "steps", "reached", "option_starts", "option_successes", "primitive_choices", "choices",
               "count", "row_starts", "row_successes", "row_primitives", "row_choices")


class EpisodeLog:
    """The per-episode record of ``R`` runs x ``N`` episodes with ``O`` options, fed by ``B`` env rows."""

    def __init__(self, runs: int, episodes: int, num_options: int, rows: int, envs_per_run: int = 1):
        R, N, O, B = runs, episodes, num_options, rows
        self.R, self.N, self.O, self.E = R, N, O, envs_per_run
        self.returns = torch.full((R, N), float("nan"), dtype=torch.float64)
        self.steps = torch.zeros(R, N, dtype=torch.long)
        self.reached = torch.zeros(R, N, dtype=torch.bool)
        self.option_starts = torch.zeros(R, N, O, dtype=torch.long)
        self.option_successes = torch.zeros(R, N, O, dtype=torch.long)
        self.primitive_choices = torch.zeros(R, N, dtype=torch.long)
        self.choices = torch.zeros(R, N, dtype=torch.long)
        self.count = torch.zeros(R, dtype=torch.long)  # finished episodes per run
        self.row_starts = torch.zeros(B, O, dtype=torch.long)
        self.row_successes = torch.zeros(B, O, dtype=torch.long)
        self.row_primitives = torch.zeros(B, dtype=torch.long)
        self.row_choices = torch.zeros(B, dtype=torch.long)
        self.pending: list[tuple[int, int]] = []  # (run, episode) recorded since the last flush
        self._np = None

    @property
    def np(self) -> tuple:
        """Numpy views of ``row_choices, row_primitives, row_starts`` (for the loop's kernel)."""
        if self._np is None:
            self._np = (self.row_choices.numpy(), self.row_primitives.numpy(), self.row_starts.numpy())
        return self._np

    @property
    def num_done(self) -> int:
        return int(self.count.sum())

    @property
    def finished(self) -> bool:
        return bool((self.count >= self.N).all())

    def active(self, run: Tensor) -> Tensor:
        """Rows ``[B]`` whose run is still short of its episodes."""
        return self.count.to(run.device)[run] < self.N

    def count_choices(self, rows: Tensor, choice: Tensor, num_actions: int) -> None:
        """New decisions ``choice [n]`` of env rows ``rows [n]``: option starts and primitive choices."""
        rows, choice = rows.cpu(), choice.cpu()
        self.row_choices.index_add_(0, rows, torch.ones_like(rows))
        self.row_primitives.index_add_(0, rows, (choice < num_actions).long())
        opt = choice >= num_actions
        if self.O and bool(opt.any()):
            self.row_starts.index_put_((rows[opt], choice[opt] - num_actions), torch.ones_like(rows[opt]),
                                       accumulate=True)

    def count_outcomes(self, rows: Tensor, option: Tensor, success: Tensor) -> None:
        """Executions of ``option [n]`` that ended in rows ``rows [n]``, ``success [n]`` at their target."""
        rows, option, success = rows.cpu(), option.cpu(), success.cpu()
        self.row_successes.index_put_((rows, option), success.long(), accumulate=True)

    def record(self, rows: Tensor, ret: Tensor, steps: Tensor, goal: Tensor) -> None:
        """Episodes that ended in env rows ``rows [n]`` (ascending) with ``ret``, ``steps``, ``goal [n]``."""
        rows, ret, steps, goal = rows.cpu(), ret.cpu(), steps.cpu(), goal.cpu()
        run = rows // self.E
        order = torch.argsort(run, stable=True)  # rank of each row among its run's finishers
        first = torch.searchsorted(run[order], run[order])
        rank = torch.empty_like(run)
        rank[order] = torch.arange(run.numel()) - first
        epi = self.count[run] + rank
        keep = epi < self.N
        r, e, i = run[keep], epi[keep], rows[keep]
        self.returns[r, e], self.steps[r, e], self.reached[r, e] = ret[keep].double(), steps[keep], goal[keep]
        self.option_starts[r, e], self.option_successes[r, e] = self.row_starts[i], self.row_successes[i]
        self.primitive_choices[r, e], self.choices[r, e] = self.row_primitives[i], self.row_choices[i]
        self.count += torch.bincount(run, minlength=self.R)
        self.count.clamp_(max=self.N)
        for t in (self.row_starts, self.row_successes, self.row_primitives, self.row_choices):
            t[rows] = 0
        self.pending += list(zip(r.tolist(), e.tolist()))

    # ------------------------------------------------------------------ output
    def sink(self, csv_path=None, logger=None, name: str = "agent", deferred: bool = False) -> "_Sink":
        """Where :meth:`record`'s episodes go on ``flush()``: a CSV (rewritten now with the episodes
        already done, e.g. after a resume) and/or a TorchRL logger; ``deferred``: the logger gets
        them only on ``commit()`` (at each checkpoint, so that a resume, which repeats the episodes
        after the last checkpoint, never logs one twice)."""
        return _Sink(self, None if csv_path is None else Path(csv_path), logger, name, deferred)

    def row(self, r: int, e: int) -> list:
        return [r, e, float(self.returns[r, e]), int(self.steps[r, e]), int(self.reached[r, e])]

    def scalars(self, r: int, e: int) -> dict[str, float]:
        """The logged values of episode ``e`` of run ``r``."""
        out = {"return": float(self.returns[r, e]), "length": float(self.steps[r, e]),
               "reached_goal": float(self.reached[r, e]),
               "primitive_share": float(self.primitive_choices[r, e]) / max(int(self.choices[r, e]), 1)}
        for o in range(self.O):
            out[f"option_{o}_starts"] = float(self.option_starts[r, e, o])
            out[f"option_{o}_successes"] = float(self.option_successes[r, e, o])
        return out

    def state_dict(self) -> dict:
        return {k: getattr(self, k) for k in _RUN_FIELDS}

    def load_state_dict(self, d: dict) -> None:
        for k in _RUN_FIELDS:
            setattr(self, k, d[k])
        self.pending, self._np = [], None


class _Sink:
    def __init__(self, log: EpisodeLog, path: Optional[Path], logger, name: str, deferred: bool):
        self.log, self.path, self.logger, self.name, self.deferred = log, path, logger, name, deferred
        self.uncommitted: list[tuple[int, int]] = []
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            done = [(r, e) for r in range(log.R) for e in range(log.N) if not torch.isnan(log.returns[r, e])]
            with open(path, "w", newline="") as f:
                w = csv.writer(f)
                w.writerow(CSV_FIELDS)
                w.writerows(log.row(r, e) for r, e in done)

    def flush(self) -> None:
        pending, self.log.pending = self.log.pending, []
        if self.path is not None and pending:
            with open(self.path, "a", newline="") as f:
                csv.writer(f).writerows(self.log.row(r, e) for r, e in pending)
        if self.logger is not None:
            self.uncommitted += pending
            if not self.deferred:
                self.commit()

    def commit(self) -> None:
        """Send the flushed episodes to the logger."""
        for r, e in self.uncommitted:
            for key, v in self.log.scalars(r, e).items():
                self.logger.log_scalar(f"{self.name}/{key}", v, step=r * self.log.N + e)
        self.uncommitted = []
