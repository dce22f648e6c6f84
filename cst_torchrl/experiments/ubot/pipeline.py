"""The uBot pipeline's stages in order, their JSON outputs and figures.

1. ``demos.n`` demonstrations, ``demos.degraded`` of them degraded (``data.demonstrations``).
2. One batched segmentation over the six abstractions (``data.segment``).
3. Flagging (``cst_torchrl.skills.quality``: robust z-score of the per-step log-probability).
4. Merging the kept chains (``SkillTree.from_chains``); the largest group of demonstrations with
   the same node path is "the chain".
5-6. A regressed policy per skill of the chain, replayed from perturbed starts (``replay``).
7. ``segmentation.json``, ``merged_chain.json``, ``replay.json``, ``summary.json``,
   ``figure6.png``, ``demos.png``, ``replay.png`` under ``cfg.out``.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections import Counter
from pathlib import Path

import torch

from cst_torchrl.skills.quality import assess_chains
from cst_torchrl.skills.tree import SkillTree
from cst_torchrl.experiments.config import UBotConfig
from cst_torchrl.experiments.ubot import data, figures, metrics
from cst_torchrl.experiments.ubot.policies import skill_data
from cst_torchrl.experiments.ubot.replay import replay_experiment
from envs.ubot import PAPER_DEMOS_NEEDED, SKILL_ABSTRACTIONS, SKILL_DESCRIPTIONS, SKILLS

__all__ = ["run", "merge", "score", "merged_doc"]

DT = 0.1  # s per control step


def merge(row_chains, demos, picked, keep: list[int], models, cfg: UBotConfig) -> tuple[SkillTree, list[int], list[int]]:
    """The tree of the kept chains over their regression rows (``picked``: rows and rewards per
    demonstration, so the merge statistics are the segmentation's data), its main path (node ids,
    first segment first) and the kept demonstrations on that path (the largest group sharing one
    node path)."""
    m = cfg.merge
    tree = SkillTree.from_chains([row_chains[i] for i in keep], [demos[i]["observation"][picked[i][0]].double() for i in keep],
                                 models, rewards=[picked[i][1] for i in keep], merge_order=int(m.order),
                                 prior=data.prior(m.prior), overlap=float(m.overlap),
                                 overlap_share=float(m.overlap_share))
    path, _ = Counter(tuple(a) for a in tree.assignment).most_common(1)[0]
    return tree, list(path), [keep[k] for k, a in enumerate(tree.assignment) if tuple(a) == path]


def score(i: int, td, chain, degraded: bool, quality) -> dict:
    """One demonstration's segmentation against its ground-truth labels (JSON-ready)."""
    labels = td["skill_label"]
    truth = metrics.true_changepoints(labels)
    errors = metrics.changepoint_errors(chain.changepoints, truth)
    return {
        "index": i, "degraded": degraded, "flagged": not quality.trustworthy, "quality": quality.to_dict(),
        "length": len(td), "chain_is_a_to_f": metrics.is_a_to_f(chain),
        "abstraction_accuracy": metrics.abstraction_accuracy(chain, labels),
        "true_changepoints": truth, "found_changepoints": chain.changepoints,
        "changepoint_errors_s": [None if e is None else round(e * DT, 1) for e in errors],
        "log_prob": chain.log_prob,
        "segments": [{"start": s.start, "end": s.end, "abstraction": s.model_name, "log_evidence": s.log_evidence}
                     for s in chain],
        "labels": "".join(SKILLS[int(k)] for k in labels),
    }


def merged_doc(tree: SkillTree, path: list[int], keep: list[int], on_path: list[int]) -> dict:
    """The merged tree as JSON: its chain (skill letters), every node and each kept chain's node ids,
    with demonstrations named by their index in the full set (``keep[k]`` for tree chain k)."""
    def members(node):
        return [[keep[k], j] for k, j in node.members]

    return {
        "demonstrations_kept": keep, "num_nodes": len(tree), "num_roots": len(tree.roots), "is_chain": tree.is_chain(),
        "single_chain_demos": on_path, "merged_count": len(on_path),
        "chain": [{"skill": SKILLS[p] if p < len(SKILLS) else str(p), "node": n, "abstraction": tree.nodes[n].model_name,
                   "members": members(tree.nodes[n])} for p, n in enumerate(path)],
        "nodes": [{"id": n.id, "parent": n.parent, "abstraction": n.model_name, "members": members(n)}
                  for n in tree.nodes],
        "assignment": {str(keep[k]): a for k, a in enumerate(tree.assignment)},
    }


def _log(verbose: bool, *msg) -> None:
    if verbose:
        print(*msg, flush=True)


def run(cfg: UBotConfig, *, with_replay: bool = True, figures_out: bool = True, verbose: bool = True) -> dict:
    """The whole pipeline; returns {segmentation, merged_chain, replay, figure6, summary}, also
    written under ``cfg.out`` (unless it is null). ``with_replay=False`` stops after merging."""
    t_start = time.perf_counter()
    out = None if cfg.out is None else Path(cfg.out)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    demos, degraded = data.demonstrations(cfg)
    _log(verbose, f"[1/6] {len(demos)} demonstrations ({int(degraded.sum())} degraded: "
         f"{degraded.nonzero().squeeze(-1).tolist()}), {min(map(len, demos))}-{max(map(len, demos))} steps")
    models, row_chains, picked, chains, per_demo = _segment(cfg, demos, degraded, verbose)
    flagged, keep, clean, a_to_f = _flags(per_demo, degraded, verbose)
    tree, path, on_path = merge(row_chains, demos, picked, keep, models, cfg)
    chain_names = [tree.nodes[n].model_name for n in path]
    _log(verbose, f"[4/6] merged {len(keep)} kept chains into {len(tree)} nodes ({len(tree.roots)} roots); "
         f"{len(on_path)}/{len(keep)} share one chain {chain_names}")
    node_letter = {(i, j): path.index(nid) for k, i in enumerate(keep)
                   for j, nid in enumerate(tree.assignment[k]) if nid in path}
    merged = merged_doc(tree, path, keep, on_path) | {"merge": dataclasses.asdict(cfg.merge)}

    replay, rows = {"error": "merged chain is not a-f", "chain": chain_names}, []
    if not with_replay:
        replay = {"error": "replay not run"}
    elif chain_names == list(SKILL_ABSTRACTIONS):
        replay, rows = _replay([skill_data(tree, n, keep, demos, chains, models) for n in path], chain_names, cfg,
                               verbose)
    else:
        _log(verbose, f"[5/6] the merged chain is {chain_names}, not a-f: no replay")

    summary = {
        "flag_correct": flagged == degraded.tolist(), "flagged": sum(flagged), "clean": len(clean),
        "clean_a_to_f": len(a_to_f),
        "clean_a_to_f_within_1s": sum(all(e is not None and abs(e) <= 1.0 for e in d["changepoint_errors_s"])
                                      for d in a_to_f),
        "merged": len(on_path), "chain": chain_names,
        "replay_success": replay.get("full", {}).get("success"), "demos_needed": replay.get("demos_needed"),
        "seconds": round(time.perf_counter() - t_start, 1),
    }
    result = {
        "segmentation": {"config": _sub(cfg, "seed", "demos", "target", "detector", "quality"),
                         "demonstrations": per_demo},
        "merged_chain": merged,
        "replay": {k: v for k, v in replay.items() if not k.startswith("_")}
        | {"config": _sub(cfg, "replay", "stop", "policy")},
        "figure6": rows, "summary": summary,
    }
    if out is not None:
        for name in ("segmentation", "merged_chain", "replay", "summary"):
            (out / f"{name}.json").write_text(json.dumps(result[name], indent=1))
        if figures_out:
            if rows:
                figures.figure6(rows, out / "figure6.png")
                figures.replay_figure(replay["_path"], replay["_labels"], out / "replay.png")
            figures.demo_grid(demos, chains, node_letter, flagged, degraded.tolist(), out / "demos.png")
        _log(verbose, f"[6/6] wrote {', '.join(sorted(p.name for p in out.iterdir()))} to {out}")
    _log(verbose, f"done in {summary['seconds']:.0f} s")
    return result


def _segment(cfg: UBotConfig, demos, degraded, verbose: bool):
    """Stage 2: the detector's models, the chains over the regression rows and those rows, the
    chains over every step, and each demonstration's score (flag included)."""
    det = data.detector(cfg)
    t0 = time.perf_counter()
    row_chains, picked = data.segment(demos, det, cfg, torch.Generator().manual_seed(int(cfg.seed)))
    chains = [data.expand(c, rows, len(td)) for c, td, (rows, _) in zip(row_chains, demos, picked)]
    q = cfg.quality
    quality = assess_chains(chains, z_threshold=float(q.z_threshold), min_scale=float(q.min_scale),
                            expected_segments=q.expected_segments, min_segment_length=q.min_segment_length)
    per_demo = [score(i, td, c, bool(degraded[i]), qi) for i, (td, c, qi) in enumerate(zip(demos, chains, quality))]
    _log(verbose, f"[2/6] segmented in one batched call ({time.perf_counter() - t0:.1f} s)")
    for d in per_demo:
        tag = ("degraded" if d["degraded"] else "clean   ") + (" FLAGGED" if d["flagged"] else "        ")
        _log(verbose, f"   demo {d['index']:2d} {tag} z={d['quality']['z']:6.1f} {len(d['segments']):2d} segs  "
             + " ".join(f"{s['abstraction']}[{s['start']}-{s['end']}]" for s in d["segments"]))
    return det.models, row_chains, picked, chains, per_demo


def _flags(per_demo: list[dict], degraded, verbose: bool):
    """Stage 3: each demonstration's flag, the kept ones, the clean ones and those giving a-f."""
    flagged = [d["flagged"] for d in per_demo]
    keep = [i for i, f in enumerate(flagged) if not f]
    clean = [d for d in per_demo if not d["degraded"]]
    a_to_f = [d for d in clean if d["chain_is_a_to_f"]]
    _log(verbose, f"[3/6] flagged {[i for i, f in enumerate(flagged) if f]}; flag = truth on "
         f"{sum(f == bool(g) for f, g in zip(flagged, degraded))}/{len(per_demo)}; clean demos giving a-f: "
         f"{len(a_to_f)}/{len(clean)}")
    return flagged, keep, clean, a_to_f


def _replay(skills, chain_names: list[str], cfg: UBotConfig, verbose: bool) -> tuple[dict, list[dict]]:
    """Stage 5: the regressed skills replayed (and at the extra perturbations); Figure 6's rows."""
    t0 = time.perf_counter()
    replay = replay_experiment(skills, cfg, list(cfg.replay.perturbation), progress=verbose)
    replay["extra_perturbations"] = [
        {k: v for k, v in replay_experiment(skills, cfg, list(p), progress=verbose).items() if not k.startswith("_")}
        for p in cfg.replay.extra_perturbations or []]
    rows = [{"skill": SKILLS[k], "abstraction": chain_names[k], "description": SKILL_DESCRIPTIONS[k],
             "demos_needed": replay["demos_needed"][k], "paper": PAPER_DEMOS_NEEDED[k]} for k in range(len(SKILLS))]
    _log(verbose, f"[5/6] replayed the regressed skills ({time.perf_counter() - t0:.1f} s); "
         f"demonstrations per skill {[len(s.observations) for s in skills]}")
    for k, r in enumerate(rows):
        _log(verbose, f"   {r['skill']}  {r['abstraction']:16s} {r['description']:18s} "
             f"{replay['full']['success'][k]:2d}/{replay['trials']}  by n: {replay['success_by_demos'][k]}  "
             f"needed {r['demos_needed']} (paper {r['paper']})")
    for e in replay["extra_perturbations"]:
        _log(verbose, f"   perturbation +-{e['perturbation']}: success {e['full']['success']}, "
             f"whole task {e['full']['task_success']}/{e['trials']}, needed {e['demos_needed']}")
    return replay, rows


def _sub(cfg: UBotConfig, *keys: str) -> dict:
    """The config's entries ``keys``, its blocks as plain dicts."""
    return {k: dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v for k, v in
            ((k, getattr(cfg, k)) for k in keys)}
