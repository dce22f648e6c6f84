"""The paper's Figure 4 on PinBall (``cst-torchrl pinball figure4=true``): every agent over the same seeds.

Agents (``fig4.agents``): CST, skill chaining from scratch, pre-learned skills (``fig4.prelearn_episodes``
episodes of skill chaining per run, cached by config hash, then a fresh manager), replay + skill
chaining, and flat Sarsa. Each agent runs ``train.runs`` runs of ``train.episodes`` episodes
(cap ``train.max_actions`` actions). ``fig4.pairs`` demonstration pairs: pair ``p`` holds the
demonstrations of seed ``seed + p`` (the merge experiment's pairs for ``seed=0``), their skill tree,
and a contiguous block of the runs. A *shard* is one batch of runs of one agent:

* CST (:data:`PER_PAIR`: its options come from the pair's tree) runs one shard per pair, that
  pair's block of runs from env and agent seed ``seed + p``, so its runs spread over the trees;
* the others run all ``train.runs`` runs as one shard from seed ``seed`` (flat, skill chaining and
  pre-learned see only the layout's full state; replay + skill chaining replays each run's pair's
  demonstrations into that run's manager): a batch of 20 rows costs about 1.3x a batch of 4 per
  step (``benchmarks/RESULTS.md``, "Figure 4, all agents").

A shard's numbers depend on nothing but the config. The shards run longest first (:data:`COST_ORDER`)
on the ``engine`` (:mod:`cst_torchrl.engine`): spawned processes here (``local``, ``workers`` of them)
or Ray tasks (``ray``: a local instance of ``workers`` CPUs, or the cluster at ``ray_address``); the
results are the same either way.

Writes under ``out``: ``pair<p>/`` (demonstrations, ``skill_tree.pt``, ``figure3.png``),
``figure4.png`` (mean return per episode with the interquartile band, one line per agent),
``goal_rate.png``, ``cst_pairs.png`` / ``cst_pairs_goal_rate.png`` (CST per pair), ``figure4.csv``
(agent, run, pair (CST's; empty for the others), episode, return, steps, reached), ``figure4.md``
(the summary table) and ``summary.json``.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch

from cst_torchrl.engine import check_engine, imap
from cst_torchrl.experiments.config import FIGURE4_AGENTS, PinballConfig

__all__ = ["run", "shards", "run_shard", "map_shards", "summary_table", "ShardProgress"]

WINDOW = 5  # episodes per column of the summary table (the 5-episode windows)

#: Agents that run one shard per demonstration pair (the others: one shard of all the runs).
PER_PAIR = ("cst",)
#: The agents' shards from the longest to the shortest, the order they start in (measured: 20 runs
#: x 5 episodes, ``benchmarks/RESULTS.md``, "Figure 4, all agents").
COST_ORDER = ("prelearned", "skill_chaining", "replay_skill_chaining", "flat", "cst")


def shards(cfg: PinballConfig) -> list[tuple[str, int | None, list[int]]]:
    """``(agent, pair, runs)`` of every shard, longest first: per pair-using agent, the ``train.runs``
    runs split into ``fig4.pairs`` contiguous blocks (``np.array_split``; empty blocks dropped) for a
    :data:`PER_PAIR` agent; all the runs (``pair`` ``None``) for the others."""
    f, R = cfg.fig4, cfg.train.runs
    unknown = sorted(set(f.agents) - set(FIGURE4_AGENTS))
    if unknown:
        raise ValueError(f"fig4.agents: unknown agent {unknown[0]!r} (known: {', '.join(FIGURE4_AGENTS)})")
    if len(set(f.agents)) < len(f.agents) or not f.agents:
        raise ValueError(f"fig4.agents: name each agent once, at least one (got {f.agents})")
    if f.pairs < 1 or R < 1 or cfg.train.episodes < 1:
        raise ValueError(f"figure4 needs fig4.pairs, train.runs and train.episodes >= 1 (got {f.pairs}, {R}, "
                         f"{cfg.train.episodes})")
    check_engine(cfg)
    work = []
    for a in sorted(f.agents, key=COST_ORDER.index):
        work += [(a, p, b) for p, b in enumerate(blocks(cfg))] if a in PER_PAIR else [(a, None, list(range(R)))]
    return work


def blocks(cfg: PinballConfig) -> list[list[int]]:
    """The runs of each demonstration pair: ``train.runs`` split into ``fig4.pairs`` contiguous
    blocks (``np.array_split``; empty blocks dropped)."""
    return [b.tolist() for b in np.array_split(np.arange(cfg.train.runs), cfg.fig4.pairs) if len(b)]


def _pair_cfg(cfg: PinballConfig, pair: int) -> PinballConfig:
    return dataclasses.replace(cfg, seed=cfg.seed + pair, out=str(Path(cfg.out) / f"pair{pair}"))


def build_pairs(cfg: PinballConfig, pairs: list[int]) -> dict:
    """The skill tree of each pair (its demonstrations, tree and Figure 3 saved under ``pair<p>``)."""
    from cst_torchrl.experiments.pinball import build_tree, demonstrations, figure3

    trees = {}
    for p in pairs:
        c = _pair_cfg(cfg, p)
        Path(c.out).mkdir(parents=True, exist_ok=True)
        ds = demonstrations(c)
        ds.save(Path(c.out) / "demonstrations")
        trees[p] = build_tree(c, ds.trajectories)
        trees[p].save(Path(c.out) / "skill_tree.pt")
        figure3(c.layout, trees[p], Path(c.out) / "figure3.png")
        print(f"  pair {p} (seed {c.seed}): demonstrations {[len(td) for td in ds.trajectories]}, "
              f"{len(trees[p])} skills, {len(trees[p].roots)} root(s)", flush=True)
    return trees


def make_agent(cfg: PinballConfig, kind: str, pair: int | None, trees: dict, env, runs: int, seed: int):
    """The agent ``kind`` of shard ``pair`` (``None``: all the runs), on the pairs' ``trees``: every
    agent's abstraction, CST's tree, replay's demonstrations (each pair's into its block of runs);
    ``prelearned`` first runs (or finds cached) :func:`~cst_torchrl.agents.prelearn`."""
    from cst_torchrl.agents import CSTAgent, FlatAgent, PrelearnedAgent, SkillChainingAgent, prelearn

    t, f = cfg.train, cfg.fig4
    ab = trees[min(trees)].models[0].abstraction  # the layout's full state, the same in every tree
    if kind == "cst":
        return CSTAgent(trees[pair], t.cst, ab)
    if kind == "flat":
        return FlatAgent(ab, t.flat)
    if kind == "skill_chaining":
        return SkillChainingAgent(ab, f.skill_chaining)
    if kind == "replay_skill_chaining":
        demos, who = [], []
        for p, b in ([(pair, range(runs))] if pair is not None else enumerate(blocks(cfg))):
            tree = trees[p]
            demos += [{"observation": o, "action": a, "reward": r}
                      for o, a, r in zip(tree.observations, tree.actions, tree.rewards)]
            who += [list(b)] * len(tree.observations)
        return SkillChainingAgent.after_replay(ab, demos, f.skill_chaining, passes=f.replay_passes,
                                               demonstration_runs=who)
    path = prelearn(SkillChainingAgent(ab, f.skill_chaining), env, runs, f.prelearn_episodes, seed,
                    cache_dir=f.cache_dir, env_id=cfg.layout, max_episode_steps=t.max_actions,
                    logger=ShardProgress("pre-learning", runs * f.prelearn_episodes))
    return PrelearnedAgent.from_file(path)


class ShardProgress:
    """A logger for :func:`~cst_torchrl.agents.train` (``log_scalar`` as TorchRL's loggers have it)
    that prints one line, from the worker, each time another tenth of ``total`` episodes has ended:
    the shard's progress comes back from spawned processes and Ray workers alike."""

    def __init__(self, label: str, total: int):
        self.label, self.total, self.done, self.t0 = label, int(total), 0, time.perf_counter()

    def log_scalar(self, name: str, value, step: int = 0) -> None:
        if not name.endswith("/return"):
            return
        self.done += 1
        if self.done * 10 // self.total > (self.done - 1) * 10 // self.total:
            print(f"  {self.label}: {self.done}/{self.total} episodes, {time.perf_counter() - self.t0:.0f} s",
                  flush=True)


def run_shard(cfg: PinballConfig, kind: str, pair: int | None, runs: list[int], trees: dict) -> dict:
    """Train shard ``(kind, pair, runs)`` (one thread) on the pairs' ``trees`` and return its record:
    ``returns``, ``steps``, ``reached`` ``[len(runs), episodes]`` as lists, its ``seconds``, of which
    ``build_seconds`` making the agent (for ``prelearned``: the pre-learning, or loading its cache)."""
    torch.set_num_threads(1)
    from cst_torchrl.agents import train
    from cst_torchrl.experiments.pinball import preset
    from cst_torchrl.experiments.train import make_env

    t, seed, n = cfg.train, cfg.seed + (pair or 0), len(runs)
    t0 = time.perf_counter()
    env = make_env(dataclasses.replace(preset(cfg), seed=seed), n)
    agent = make_agent(cfg, kind, pair, trees, env, n, seed)
    built = time.perf_counter() - t0
    env.set_seed(seed)
    res = train(agent, env, t.episodes, n, seed=seed, max_episode_steps=t.max_actions, progress=False,
                logger=ShardProgress(f"shard {_name(kind, pair)}", n * t.episodes))
    log, sec = res.log, time.perf_counter() - t0
    longest = int(log.steps.sum(1).max())  # the batch's steps: its longest run's
    print(f"figure4 shard {_name(kind, pair)} (runs {runs[0]}-{runs[-1]}): {sec:.0f} s ({built:.0f} s making the "
          f"agent; {longest} batch steps, {(sec - built) / longest * 1e3:.2f} ms each), goal rate "
          f"{log.reached.double().mean():.2f}, mean return {log.returns.mean():.0f}", flush=True)
    return {"agent": kind, "pair": pair, "runs": runs, "returns": log.returns.tolist(), "steps": log.steps.tolist(),
            "reached": log.reached.tolist(), "seconds": sec, "build_seconds": built}


def _name(kind: str, pair: int | None) -> str:
    return kind if pair is None else f"{kind} pair {pair}"


def _run_shard(args):
    return run_shard(*args)


def map_shards(cfg: PinballConfig, work: list[tuple[str, int, list[int]]], trees: dict):
    """Run the shards ``work`` on ``cfg``'s engine (:func:`cst_torchrl.engine.imap`); yield each
    record as its shard finishes."""
    args = [(cfg, kind, p, runs, trees) for kind, p, runs in work]
    for _, record in imap(_run_shard, args, cfg):
        yield record


def _window_cells(ret: np.ndarray) -> list[str]:
    """``mean [q1, q3]`` over runs of each run's mean return over each ``WINDOW``-episode window."""
    cells = []
    for a in range(0, ret.shape[1], WINDOW):
        per_run = ret[:, a:a + WINDOW].mean(1)
        q1, q3 = np.percentile(per_run, [25, 75])
        cells.append(f"{per_run.mean():,.0f} [{q1:,.0f}, {q3:,.0f}]")
    return cells


def summary_table(rows: dict[str, dict]) -> str:
    """A markdown table: per line (agent, or CST on one pair) its runs, the mean return per
    ``WINDOW``-episode window with the interquartile range of the runs' window means, the goal rate
    overall and from episode 10, the median successful episode's steps over the last 10 episodes (or all),
    and its shards' seconds."""
    E = next(iter(rows.values()))["returns"].shape[1]
    late = min(9, E - 1)
    head = " | ".join(f"ep {a + 1}-{min(a + WINDOW, E)}" for a in range(0, E, WINDOW))
    lines = [(f"| agent | runs | {head} | goal rate | goal rate, ep {late + 1}- | median successful steps, "
              f"last {min(10, E)} episodes | time |"), "|---" * (6 + len(range(0, E, WINDOW))) + "|"]
    for name, r in rows.items():
        ret, reached, steps = r["returns"], r["reached"], r["steps"]
        ok = steps[:, -10:][reached[:, -10:]]
        med = f"{np.median(ok):,.0f}" if ok.size else "-"
        lines.append(f"| {name} | {ret.shape[0]} | " + " | ".join(_window_cells(ret)) + f" | {reached.mean():.2f} | "
                     f"{reached[:, late:].mean():.2f} | {med} | {r['seconds']:.0f} s |")
    return "\n".join(lines)


def _collect(records: list[dict], key) -> dict[str, dict]:
    """Records grouped by ``key(record)``, run order, as arrays ``[runs, episodes]``."""
    groups: dict[str, list] = {}
    for rec in sorted(records, key=lambda r: r["runs"][0]):
        groups.setdefault(key(rec), []).append(rec)
    return {k: {"returns": np.concatenate([np.array(r["returns"]) for r in g]),
                "steps": np.concatenate([np.array(r["steps"]) for r in g]),
                "reached": np.concatenate([np.array(r["reached"], dtype=bool) for r in g]),
                "seconds": sum(r["seconds"] for r in g), "build_seconds": sum(r["build_seconds"] for r in g)}
            for k, g in groups.items()}


def write_csv(path: Path, records: list[dict]) -> None:
    """One row per (agent, run, episode): agent, run, pair, episode (1-based), return, steps, reached."""
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["agent", "run", "pair", "episode", "return", "steps", "reached"])
        for rec in sorted(records, key=lambda r: (FIGURE4_AGENTS.index(r["agent"]), r["runs"][0])):
            for i, run in enumerate(rec["runs"]):
                for e, (g, s, ok) in enumerate(zip(rec["returns"][i], rec["steps"][i], rec["reached"][i])):
                    w.writerow([rec["agent"], run, "" if rec["pair"] is None else rec["pair"], e + 1, g, s, int(ok)])


def run(cfg: PinballConfig) -> dict:
    """The whole Figure-4 experiment; returns the summary (also ``summary.json`` under ``cfg.out``)."""
    from cst_torchrl.plotting import plot_learning_curves

    work = shards(cfg)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    if "prelearned" in cfg.fig4.agents:
        Path(cfg.fig4.cache_dir).mkdir(parents=True, exist_ok=True)
    t, t0 = cfg.train, time.perf_counter()
    pairs = list(range(len(blocks(cfg))))
    print(f"[1/3] figure4: {len(pairs)} demonstration pairs of {cfg.layout} (seeds {cfg.seed}-{cfg.seed + pairs[-1]})")
    trees = build_pairs(cfg, pairs)
    print(f"[2/3] {len(work)} shards ({', '.join(_name(a, p) for a, p, _ in work)}): {t.runs} runs x "
          f"{t.episodes} episodes per agent, cap {t.max_actions} actions, engine {cfg.engine.value}", flush=True)
    records = []
    for rec in map_shards(cfg, work, trees):
        records.append(rec)
        print(f"  [{len(records)}/{len(work)}] {_name(rec['agent'], rec['pair'])} done ({rec['seconds']:.0f} s; "
              f"{time.perf_counter() - t0:.0f} s elapsed)", flush=True)
    agents = _collect(records, lambda r: r["agent"])
    agents = {a: agents[a] for a in cfg.fig4.agents}
    per_pair = _collect([r for r in records if r["agent"] == "cst"], lambda r: f"cst pair {r['pair']}")
    write_csv(out / "figure4.csv", records)
    title = f"PinBall ({cfg.layout}): Figure 4"
    plot_learning_curves({a: r["returns"] for a, r in agents.items()}, path=out / "figure4.png", title=title)
    plot_learning_curves({a: r["reached"].astype(float) for a, r in agents.items()}, path=out / "goal_rate.png",
                         ylabel="runs reaching the goal (fraction)", title=title, band=False)
    if per_pair:
        plot_learning_curves({k: r["returns"] for k, r in per_pair.items()}, path=out / "cst_pairs.png",
                             title=f"{title}: CST per demonstration pair")
        plot_learning_curves({k: r["reached"].astype(float) for k, r in per_pair.items()},
                             path=out / "cst_pairs_goal_rate.png", ylabel="runs reaching the goal (fraction)",
                             title=f"{title}: CST per demonstration pair", band=False)
    table = summary_table(agents | per_pair)
    seconds = time.perf_counter() - t0
    (out / "figure4.md").write_text(table + "\n")
    print(f"[3/3] wrote figure4.png, goal_rate.png, figure4.csv, figure4.md under {out}\n{table}")
    summary = {"seconds": seconds, "engine": cfg.engine.value, "pairs": {p: len(trees[p]) for p in pairs},
               "agents": {k: {"goal_rate": float(r["reached"].mean()), "mean_return": float(r["returns"].mean()),
                              "mean_return_per_episode": r["returns"].mean(0).tolist(),
                              "goal_rate_per_episode": r["reached"].mean(0).tolist(), "seconds": r["seconds"],
                              "build_seconds": r["build_seconds"], "max_run_steps": int(r["steps"].sum(1).max())}
                          for k, r in (agents | per_pair).items()}}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    print(f"done in {seconds:.0f} s; outputs in {out}")
    return summary
