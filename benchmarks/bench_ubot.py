"""The uBot pipeline (``cst-torchrl ubot``) on many seeds: the distribution of its figures.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_ubot.py [--seeds 0-29] [--no-write]
        [--variant NAME=KEY=VALUE,KEY=VALUE ...]

Per seed (12 demonstrations, 3 degraded): the flags equal the degraded set; clean demonstrations
(of 9) segmented into a-f with the paper's abstractions, and of those with every changepoint
within 1 s of the true switch; demonstrations merged into the one chain; replay success of each
skill fit from all its segments (of 10) and the demonstrations each needed. The targets: flags
right, a-f >= 8, merged >= 8, every skill >= 9/10. A ``--variant`` runs the same seeds with
config overrides and without replay (segmentation and merging only), for comparisons; the
default config always runs, with replay. Replaces the "## uBot across seeds" section of
benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import statistics

import torch
from tqdm.auto import tqdm

from cst_torchrl.experiments.compose import load_config
from results import write_section
from cst_torchrl.experiments.ubot import data, metrics, run
from cst_torchrl.regression import EvidencePrior
from cst_torchrl.skills.tree import SkillTree

SECTION = "## uBot across seeds"


def seed_rows(seeds: list[int], overrides: list[str], replay: bool, desc: str) -> list[dict]:
    """One summary per seed (``cst_torchrl.experiments.ubot.run``'s ``summary``)."""
    rows = []
    for s in tqdm(seeds, desc=desc, unit="seed"):
        cfg = load_config("ubot", [f"seed={s}", "out=null", *overrides])
        rows.append({"seed": s} | run(cfg, with_replay=replay, figures_out=False, verbose=False)["summary"])
    return rows


PAIRS = {"same skill": [(k, k) for k in range(6)], "a with e": [(0, 4), (4, 0)], "b with f": [(1, 5), (5, 1)]}


def pair_gains(seeds: list[int], noise_priors: list[float]) -> list[str]:
    """The merge test on pairs of segments of two clean a-f chains, without the overlap test or the
    successor rule: how often one model of both beats two (gain > 0), per noise prior ``u``.
    "a with e" and "b with f" are different skills over one abstraction."""
    gains = {}
    for seed in seeds:
        cfg = load_config("ubot", [f"seed={seed}"])
        demos, degraded = data.demonstrations(cfg)
        det = data.detector(cfg)
        row_chains, picked = data.segment(demos, det, cfg, torch.Generator().manual_seed(seed))
        stats = SkillTree(det.models, int(cfg.merge.order))  # for its merge statistics alone
        ok = [[stats.merge_stats(s.model, demos[i]["observation"][rows][s.start:s.end + 1], r[s.start:s.end + 1])
               for s in c] for i, (c, (rows, r)) in enumerate(zip(row_chains, picked))
              if not degraded[i] and metrics.is_a_to_f(data.expand(c, rows, len(demos[i])))]
        for u in noise_priors:
            prior = EvidencePrior(float(cfg.merge.prior.weight_var), u, float(cfg.merge.prior.v))
            for x in range(len(ok)):
                for y in range(x + 1, len(ok)):
                    for kind, pairs in PAIRS.items():
                        for i, j in pairs:
                            a, b = ok[x][i], ok[y][j]
                            g = (a + b).log_evidence(prior) - a.block_diag(b).log_evidence(prior)
                            gains.setdefault((u, kind), []).append(float(g))
    lines = ["| noise prior u | " + " | ".join(f"{k}: merged (median gain, nats)" for k in PAIRS) + " |",
             "|---:|" + "---:|" * len(PAIRS)]
    for u in noise_priors:
        cells = [f"{sum(g > 0 for g in gains[u, k]) / len(gains[u, k]):.2f} ({statistics.median(gains[u, k]):.0f})"
                 for k in PAIRS]
        lines.append(f"| {u:g} | " + " | ".join(cells) + " |")
    n = len(gains[noise_priors[0], "same skill"])
    return lines + ["", f"({n} same-skill pairs from seeds {seeds[0]}-{seeds[-1]}.)"]


def _dist(values: list[int]) -> str:
    """``min / median / max`` of integer counts."""
    return f"{min(values)} / {statistics.median(values):g} / {max(values)}"


def _met(rows: list[dict]) -> dict:
    """Seeds meeting each target, and the distributions behind them."""
    n = len(rows)
    return {"flags": f"{sum(r['flag_correct'] for r in rows)}/{n}",
            "a_to_f": f"{sum(r['clean_a_to_f'] >= 8 for r in rows)}/{n} ({_dist([r['clean_a_to_f'] for r in rows])})",
            "within": _dist([r["clean_a_to_f_within_1s"] for r in rows]),
            "merged": f"{sum(r['merged'] >= 8 for r in rows)}/{n} ({_dist([r['merged'] for r in rows])})"}


def table(rows: list[dict]) -> list[str]:
    """Markdown: one line per seed, then the targets met over the seeds."""
    lines = ["| seed | flags right | clean a-f (of 9) | a-f, changepoints within 1 s | merged into the chain | "
             "replay success a-f (of 10) | demonstrations needed a-f |", "|---:|:---:|---:|---:|---:|---|---|"]
    for r in rows:
        lines.append(f"| {r['seed']} | {'yes' if r['flag_correct'] else 'NO'} | {r['clean_a_to_f']} | "
                     f"{r['clean_a_to_f_within_1s']} | {r['merged']} | {r['replay_success'] or '-'} | "
                     f"{r['demos_needed'] or '-'} |")
    m = _met(rows)
    worst = [min(r["replay_success"]) if r["replay_success"] else 0 for r in rows]
    return lines + ["", f"Targets met over {len(rows)} seeds: flags right on {m['flags']}; a-f >= 8 of 9 on "
                    f"{m['a_to_f']} (min / median / max); of those, changepoints within 1 s {m['within']}; merged "
                    f">= 8 on {m['merged']}; every skill >= 9/10 on {sum(w >= 9 for w in worst)}/{len(rows)} "
                    f"(worst skill per seed {_dist(worst)})."]


def variant_table(variants: list[tuple[str, list[str], list[dict]]]) -> list[str]:
    """Markdown: one line per variant (segmentation and merging only), the seeds meeting each target."""
    lines = ["| variant | overrides | flags right | a-f >= 8 of 9 (min / median / max) | a-f within 1 s "
             "(min / median / max) | merged >= 8 (min / median / max) |", "|---|---|---:|---:|---:|---:|"]
    for name, overrides, rows in variants:
        m = _met(rows)
        lines.append(f"| {name} | {' '.join(f'`{o}`' for o in overrides) or '(the config)'} | {m['flags']} | "
                     f"{m['a_to_f']} | {m['within']} | {m['merged']} |")
    return lines


def _seeds(spec: str) -> list[int]:
    lo, _, hi = spec.partition("-")
    return list(range(int(lo), int(hi or lo) + 1))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="uBot pipeline across seeds")
    ap.add_argument("--seeds", default="0-29", help="a range, e.g. 0-29")
    ap.add_argument("--variant", action="append", default=[],
                    help="NAME=KEY=VALUE,KEY=VALUE: also run these overrides (no replay)")
    ap.add_argument("--no-write", action="store_true", help="do not update RESULTS.md")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    seeds = _seeds(args.seeds)
    t0 = datetime.datetime.now()
    rows = seed_rows(seeds, [], True, "default")
    u = platform.uname()
    cmd = " ".join(["benchmarks/bench_ubot.py", f"--seeds {args.seeds}", *(f"--variant '{v}'" for v in args.variant)])
    lines = [SECTION, "", f"`OMP_NUM_THREADS=1 .venv/bin/python {cmd}`, {t0.date().isoformat()}; "
             f"`{u.system} {u.release} {u.machine}`, nproc {os.cpu_count()}, torch {torch.__version__}, 1 thread; "
             f"{(datetime.datetime.now() - t0).total_seconds() / len(seeds):.0f} s a seed with replay.", "",
             "Default config (`configs/ubot.yaml`):", "", *table(rows)]
    if args.variant:
        variants = [("default", [], rows)]
        for v in args.variant:
            name, _, spec = v.partition("=")
            overrides = [o for o in spec.split(",") if o]
            variants.append((name, overrides, seed_rows(seeds, overrides, False, name)))
        lines += ["", "Variants, segmentation and merging only:", "", *variant_table(variants)]
    lines += ["", "Merge evidence on segment pairs (`configs/ubot.yaml` merge prior but for u):", "",
              *pair_gains(list(range(6)), [100.0, 1e3, 1e4, 1e5])]
    text = "\n".join(lines) + "\n"
    print(text)
    if not args.no_write:
        write_section(SECTION, text)


if __name__ == "__main__":
    main()
