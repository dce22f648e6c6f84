"""uBot door-and-panel (the paper's section 5): demonstrations -> skill chain -> replayed skills.

    .venv/bin/python examples/ubot_skill_chain.py [--config configs/ubot.yaml] [--out outputs/ubot]

1. Generate ``demos.n`` demonstrations (``demos.degraded`` of them with noisy perception).
2. Segment all of them in one batched call over the six abstractions (order-1 Fourier, k = 50,
   M = 60, N = 120; particles only for the engaged motor abstraction).
3. Flag untrustworthy chains (``cst_torchrl.skills.quality``: robust z-score of the per-step
   log-probability) and set them aside.
4. Merge the kept chains (``SkillTree.from_chains``, order-5 statistics, merge noise floor
   ``u = 1e5``: see configs/ubot.yaml); the largest group of demonstrations with the same node
   path is "the single chain".
5. Regress each skill's policy (``cst_torchrl.skills.policy.fit_policy``): observation rows of
   the segments assigned to the skill's node -> the action part of its motor abstraction
   (base: v, omega; hand: 3-D velocity), ridge over an order-5 Fourier basis of its abstraction,
   lambda by 10-fold cross-validation. Rows with an all-zero motor action (the operator's
   reaction delay at the start of a skill, robot at rest) are left out (``policy.drop_idle``):
   kept, they teach the policy to rest where the skill starts, a fixed point it never leaves.
6. Replay in ``UBotEnv`` from perturbed start poses, the regressed skills in sequence. Each skill
   runs until its hard-coded stopping condition (the next skill's initiation set, as the
   demonstrator switches; see ``stop_condition``) or a time limit (``time_factor`` x its longest
   demonstrated segment). A skill SUCCEEDS in a trial when its stopping condition is reached within
   the limit, starting from the state where the previous skill stopped (a trial whose earlier
   skill failed counts as a failure of every later skill). "Demonstrations needed" for skill s:
   the smallest n such that, with s fit from the first n demonstrations of its node and every
   other skill fit from all of them, s succeeds in at least ``success`` of ``trials`` trials.
7. Write segmentation.json, merged_chain.json, replay.json, figure6.png, demos.png, replay.png
   under ``--out`` and print a summary.

The domain knowledge lives here (skill letters, descriptions, action columns of each motor
abstraction, stopping conditions); ``cst_torchrl`` only sees observations, rewards and models.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import yaml
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from cst_torchrl.basis import Abstraction, FourierBasis, Model  # noqa: E402
from cst_torchrl.changepoint import ChangepointDetector  # noqa: E402
from cst_torchrl.regression import EvidencePrior  # noqa: E402
from cst_torchrl.skills.policy import RegressedPolicy, fit_policy  # noqa: E402
from cst_torchrl.skills.quality import assess_chains  # noqa: E402
from cst_torchrl.skills.tree import SkillTree  # noqa: E402
from envs.ubot import ABSTRACTIONS, SKILL_ABSTRACTIONS, SKILLS, UBotEnv, demonstration_set  # noqa: E402

DT = 0.1  # s per step
DESCRIPTIONS = ("drive to door", "open door", "drive toward wall", "turn", "drive to panel", "press panel")
PAPER_DEMOS_NEEDED = (2, 1, 1, 2, 1, 3)
MOTOR_ACTION_COLS = {0: [0, 1], 1: [2, 3, 4]}  # base: (v, omega); hand: end-point velocity (x, y, z)
COL_DIST_P, COL_DIST_O, VIS_P, VIS_O = 0, 2, 16, 17


# ---------------------------------------------------------------------------------------- config
def load_config(path: str | Path | None = None, **overrides) -> dict:
    """The YAML config (default configs/ubot.yaml) with ``section__key=value`` overrides."""
    cfg = yaml.safe_load(Path(path or ROOT / "configs" / "ubot.yaml").read_text())
    for k, v in overrides.items():
        node = cfg
        *head, last = k.split("__")
        for h in head:
            node = node[h]
        node[last] = v
    return cfg


def _prior(d: dict) -> EvidencePrior:
    return EvidencePrior(weight_var=float(d["weight_var"]), u=float(d["u"]), v=float(d["v"]))


# ---------------------------------------------------------------------------------------- steps 1-3
def make_demos(cfg: dict) -> tuple[list[TensorDict], torch.Tensor]:
    return demonstration_set(int(cfg["demos"]["n"]), int(cfg["demos"]["degraded"]), seed=int(cfg["seed"]))


def make_models(cfg: dict) -> list[Model]:
    return [Model.fourier(Abstraction.from_dict(a), int(cfg["detector"]["order"])) for a in ABSTRACTIONS]


def segment_demos(demos: list[TensorDict], models: list[Model], cfg: dict):
    """All demonstrations in one batched call (padded, ``lengths``); returns the chains."""
    d = cfg["detector"]
    det = ChangepointDetector(models, expected_length=float(d["expected_length"]), num_kept=int(d["num_kept"]),
                              max_particles=int(d["max_particles"]), prior=_prior(d["prior"]))
    B, T = len(demos), max(len(td) for td in demos)
    D = demos[0]["observation"].shape[-1]
    obs = torch.zeros(B, T, D, dtype=torch.float64)
    rew = torch.zeros(B, T, dtype=torch.float64)
    motor = torch.zeros(B, T, dtype=torch.long)
    for i, td in enumerate(demos):
        n = len(td)
        obs[i, :n] = td["observation"].double()
        rew[i, :n] = td["next", "reward"].reshape(n).double()
        motor[i, :n] = td["motor"]
        motor[i, n:] = td["motor"][-1]
    lengths = torch.tensor([len(td) for td in demos])
    return det.segment(obs, rew, motor=motor, lengths=lengths, generator=torch.Generator().manual_seed(int(cfg["seed"])))


def true_changepoints(labels: torch.Tensor) -> list[int]:
    """Last step of every ground-truth skill but the final one."""
    return torch.nonzero(labels[1:] != labels[:-1]).squeeze(-1).tolist()


def changepoint_errors(found: list[int], truth: list[int]) -> list[int]:
    """For each true changepoint, found minus true of the nearest found one (steps)."""
    if not found:
        return [None] * len(truth)
    return [min((f - t for f in found), key=abs) for t in truth]


def abstraction_accuracy(chain, labels: torch.Tensor, model_names: list[str]) -> float:
    """Share of steps whose segment's abstraction is the ground-truth skill's."""
    pred = [model_names[int(q)] for q in chain.model_ids()]
    true = [SKILL_ABSTRACTIONS[int(k)] for k in labels]
    return sum(p == t for p, t in zip(pred, true)) / len(true)


# ---------------------------------------------------------------------------------------- step 4
def merge_chains(chains, demos, keep: list[int], models: list[Model], cfg: dict):
    """Tree of the kept chains; returns (tree, main path: node ids first segment first, the kept
    demonstrations on it)."""
    m = cfg["merge"]
    obs = [demos[i]["observation"].double() for i in keep]
    rew = [demos[i]["next", "reward"].reshape(-1).double() for i in keep]
    tree = SkillTree.from_chains([chains[i] for i in keep], obs, models, rewards=rew, merge_order=int(m["order"]),
                                 prior=_prior(m["prior"]), overlap=float(m["overlap"]))
    groups = Counter(tuple(a) for a in tree.assignment)
    path, _ = groups.most_common(1)[0]
    on_path = [keep[k] for k, a in enumerate(tree.assignment) if tuple(a) == path]
    return tree, list(path), on_path


# ---------------------------------------------------------------------------------------- step 5
@dataclass
class SkillData:
    """Training rows of one skill node, one tensor pair per demonstration segment (in demo order)."""

    node: int
    abstraction: Abstraction
    motor: int
    observations: list[torch.Tensor]
    actions: list[torch.Tensor]
    demos: list[int]
    max_length: int


def skill_data(tree, node_id: int, keep: list[int], demos: list[TensorDict], models: list[Model]) -> SkillData:
    node = tree.nodes[node_id]
    ab = models[node.model].abstraction
    cols = MOTOR_ACTION_COLS[ab.motor]
    obs, act, who = [], [], []
    for k, j in sorted(node.members):
        seg = tree.chains[k][j]
        td = demos[keep[k]]
        obs.append(td["observation"][seg.start : seg.end + 1].double())
        act.append(td["action"][seg.start : seg.end + 1][:, cols].double())
        who.append(keep[k])
    return SkillData(node_id, ab, ab.motor, obs, act, who, max(len(o) for o in obs))


def fit_skill(data: SkillData, n: int | None, cfg: dict, seed: int) -> RegressedPolicy:
    """Policy from the first ``n`` demonstrations of the skill (all when ``None``).

    With ``policy.drop_idle`` the rows whose motor action is exactly zero are left out: they are
    the operator's reaction delay after a switch (the robot at rest, no command), which would
    teach the policy to stay at rest where the skill starts."""
    n = len(data.observations) if n is None else n
    X, Y = torch.cat(data.observations[:n]), torch.cat(data.actions[:n])
    if cfg["policy"].get("drop_idle", False):
        moving = Y.abs().sum(-1) > 0
        X, Y = X[moving], Y[moving]
    a = Y.shape[1]
    return fit_policy(X, Y, data.abstraction, order=int(cfg["policy"]["order"]), folds=int(cfg["policy"]["folds"]),
                      generator=torch.Generator().manual_seed(seed), low=-torch.ones(a), high=torch.ones(a))


# ---------------------------------------------------------------------------------------- step 6
def stop_condition(skill: int, obs: torch.Tensor, door_angle: torch.Tensor, terminated: torch.Tensor,
                   cfg: dict, door_open: float) -> torch.Tensor:
    """Hard-coded stopping condition of skill 0..5 (a..f) = the next skill's initiation set, on
    the env's output after a step: a: door marker in view within ``a_door_distance``; b: door wide
    open (``door_angle``) and the orange marker in view; c: orange in view within
    ``c_orange_distance``; d: the panel marker in view; e: panel in view within
    ``e_panel_distance``; f: the panel pressed (terminated). [R] bool."""
    s = cfg["stop"]
    vis_p, vis_o = obs[:, VIS_P] > 0.5, obs[:, VIS_O] > 0.5
    return [
        lambda: vis_p & (obs[:, COL_DIST_P] <= float(s["a_door_distance"])),
        lambda: (door_angle >= door_open - 1e-4) & vis_o,
        lambda: vis_o & (obs[:, COL_DIST_O] <= float(s["c_orange_distance"])),
        lambda: vis_p,
        lambda: vis_p & (obs[:, COL_DIST_P] <= float(s["e_panel_distance"])),
        lambda: terminated,
    ][skill]()


def start_poses(cfg: dict, perturbation=None) -> torch.Tensor:
    """``trials`` start poses [trials, 3]: ``start_pose`` + uniform +-``perturbation`` (default the
    config's), seeded by ``replay.seed``."""
    r = cfg["replay"]
    g = torch.Generator().manual_seed(int(r["seed"]))
    u = torch.rand(int(r["trials"]), 3, generator=g) * 2 - 1
    half = torch.tensor(r["perturbation"] if perturbation is None else perturbation, dtype=torch.float32)
    return torch.tensor(r["start_pose"], dtype=torch.float32) + half * u


def run_replay(skills: list[SkillData], weights: list[torch.Tensor], poses: torch.Tensor, limits: list[int],
               cfg: dict, record: int = 0) -> dict:
    """Roll out R robots, each running skills 0..K-1 in sequence with its own weights.

    weights[k]: [R, m_k, a_k] robot r's policy weights for skill k. poses: [R, 3] start poses.
    Returns reached [R, K] bool (skill k's stopping condition reached within its limit), steps
    [R, K] (steps skill k ran), and the base path of the first ``record`` robots with its labels.
    """
    R, K = poses.shape[0], len(skills)
    env = UBotEnv(batch_size=(R,), seed=int(cfg["replay"]["seed"]), max_steps=sum(limits) + 10,
                  noise_scale=float(cfg["replay"]["noise_scale"]))
    bases = [FourierBasis(s.abstraction.dim, int(cfg["policy"]["order"])) for s in skills]
    motors = torch.tensor([s.motor for s in skills])
    limit = torch.tensor(limits)
    door_open = env.world.door_open_angle
    td = env.reset(TensorDict(start_pose=poses, batch_size=[R]))
    skill = torch.zeros(R, dtype=torch.long)
    t_in = torch.zeros(R, dtype=torch.long)
    active = torch.ones(R, dtype=torch.bool)
    reached = torch.zeros(R, K, dtype=torch.bool)
    steps = torch.zeros(R, K, dtype=torch.long)
    path, lab = [], []
    while active.any():
        obs = td["observation"].double()
        action = torch.zeros(R, 5, dtype=torch.float64)
        for k, s in enumerate(skills):
            rows = active & (skill == k)
            if rows.any():
                feat = bases[k](s.abstraction(obs[rows]))
                a = torch.einsum("rm,rma->ra", feat, weights[k][rows]).clamp(-1.0, 1.0)
                cols = torch.tensor(MOTOR_ACTION_COLS[s.motor])
                sub = action[rows]
                sub[:, cols] = a
                action[rows] = sub
        if record:
            path.append(td["pose"][:record].clone())
            lab.append(torch.where(active[:record], skill[:record], -1))
        td.set("action", action.float())
        td.set("motor", motors[skill.clamp_max(K - 1)])
        td = env.step(td)
        nxt = td["next"]
        o, door, term = nxt["observation"], nxt["door_angle"].reshape(R), nxt["terminated"].reshape(R)
        t_in = t_in + active.long()
        stop = torch.zeros(R, dtype=torch.bool)
        for k in range(K):
            rows = skill == k
            if rows.any():
                stop |= rows & stop_condition(k, o, door, term, cfg, door_open)
        done = stop & active
        idx = skill.clamp_max(K - 1)
        steps[torch.arange(R), idx] = torch.where(active, t_in, steps[torch.arange(R), idx])
        reached[torch.arange(R), idx] |= done
        skill = torch.where(done, skill + 1, skill)
        t_in = torch.where(done, 0, t_in)
        timeout = active & ~done & (t_in >= limit[idx])
        active = active & ~timeout & (skill < K) & ~nxt["truncated"].reshape(R)
        td = step_mdp(td, keep_other=False, exclude_action=True)
    out = {"reached": reached, "steps": steps, "final": td.select("observation", "pose", "hand", "door_angle")}
    if record:
        out["path"], out["labels"] = torch.stack(path, 1), torch.stack(lab, 1)
    return out


def replay_experiments(skills: list[SkillData], cfg: dict, log=print, perturbation=None) -> dict:
    """Full-data replay plus "demonstrations needed" per skill, all trials in one batched env
    (start poses perturbed by ``perturbation``, default the config's)."""
    r = cfg["replay"]
    trials, need = int(r["trials"]), int(r["success"])
    K = len(skills)
    seed = int(cfg["seed"])
    full = [fit_skill(s, None, cfg, seed + 17 * k) for k, s in enumerate(skills)]
    limits = [int(math.ceil(float(r["time_factor"]) * s.max_length)) for s in skills]
    counts = [min(len(s.observations), int(r["max_demos"])) for s in skills]
    partial = {(k, n): fit_skill(s, n, cfg, seed + 17 * k) for k, s in enumerate(skills) for n in range(1, counts[k] + 1)}
    groups = [None] + list(partial)  # None: every skill from all demonstrations
    log(f"  fitted {K + len(partial)} policies (lambda of the full fits: "
        + ", ".join(f"{SKILLS[k]} {p.fit.lam:.2g}" for k, p in enumerate(full)) + ")")
    poses = start_poses(cfg, perturbation).repeat(len(groups), 1)
    weights = []
    for k in range(K):
        w = [partial[g].weight if (g is not None and g[0] == k) else full[k].weight for g in groups]
        weights.append(torch.stack(w).repeat_interleave(trials, 0))
    t0 = time.perf_counter()
    res = run_replay(skills, weights, poses, limits, cfg, record=trials)
    log(f"  replayed {len(groups)} x {trials} trials in one batch of {poses.shape[0]} robots "
        f"({time.perf_counter() - t0:.1f} s)")
    reached = res["reached"].view(len(groups), trials, K)
    full_success = reached[0].sum(0).tolist()
    curves, needed = [], []
    for k in range(K):
        curve = [int(reached[1 + groups[1:].index((k, n)), :, k].sum()) for n in range(1, counts[k] + 1)]
        curves.append(curve)
        needed.append(next((n for n, c in enumerate(curve, 1) if c >= need), None))
    return {
        "trials": trials, "success_threshold": need, "time_limits": limits,
        "perturbation": list(cfg["replay"]["perturbation"] if perturbation is None else perturbation),
        "start_poses": start_poses(cfg, perturbation).tolist(),
        "full": {"success": full_success, "task_success": int(reached[0].all(-1).sum()),
                 "steps": res["steps"][:trials].tolist(), "demos_used": [len(s.observations) for s in skills],
                 "lambda": [p.fit.lam for p in full]},
        "success_by_demos": curves, "demos_needed": needed,
        "_path": res["path"], "_labels": res["labels"],
    }


# ---------------------------------------------------------------------------------------- outputs
def figure6(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.6, 0.3 * len(rows) + 0.6), dpi=120)
    ax.axis("off")
    cells = [[r["skill"], r["abstraction"], r["description"], str(r["demos_needed"] if r["demos_needed"] is not None else "> max"),
              str(r["paper"])] for r in rows]
    table = ax.table(cellText=cells, colLabels=["#", "Abstraction", "Description", "Trajectories required", "paper"],
                     colWidths=[0.06, 0.25, 0.27, 0.28, 0.12], loc="center", cellLoc="center")
    table.auto_set_font_size(False)
    table.set_fontsize(9)
    table.scale(1.0, 1.4)
    ax.set_title("Figure 6 (simulated uBot): skills of the merged chain", fontsize=10)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)


def demo_grid(demos, chains, node_letter, flagged, degraded, path: Path, title_extra=None) -> None:
    from envs.ubot.render import render, save_png

    imgs = []
    for i, (td, c) in enumerate(zip(demos, chains)):
        labels = torch.tensor([node_letter.get((i, j), j % 6) for j in c.segment_ids().tolist()])
        tag = ("degraded" if degraded[i] else "clean") + (", FLAGGED" if flagged[i] else "")
        imgs.append(render(path=td["pose"], labels=labels, title=f"demo {i} ({tag}): {len(c)} segments", dpi=55))
    cols = 4
    blank = np.full_like(imgs[0], 255)
    while len(imgs) % cols:
        imgs.append(blank)
    rows = [np.concatenate(imgs[r : r + cols], 1) for r in range(0, len(imgs), cols)]
    save_png(np.concatenate(rows, 0), str(path))


def replay_figure(res: dict, path: Path) -> None:
    from envs.ubot.render import render, save_png

    p, lab = res["_path"], res["_labels"]
    pts = [(p[i][lab[i] >= 0], lab[i][lab[i] >= 0]) for i in range(p.shape[0])]
    xy = torch.cat([a for a, _ in pts])
    lb = torch.cat([b for _, b in pts])
    save_png(render(path=xy, labels=lb, door_angle=math.pi / 2,
                    title=f"replay from {p.shape[0]} perturbed starts, coloured by skill"), str(path))


# ---------------------------------------------------------------------------------------- pipeline
def run(cfg: dict, out: Path | None, log=print, figures: bool = True) -> dict:
    t_start = time.perf_counter()
    t0 = time.perf_counter()
    demos, degraded = make_demos(cfg)
    log(f"1. {len(demos)} demonstrations ({int(degraded.sum())} degraded: {torch.nonzero(degraded).squeeze(-1).tolist()}), "
        f"{min(len(d) for d in demos)}-{max(len(d) for d in demos)} steps ({time.perf_counter() - t0:.1f} s)")
    models = make_models(cfg)
    names = [m.name for m in models]
    t0 = time.perf_counter()
    chains = segment_demos(demos, models, cfg)
    log(f"2. segmented in one batched call ({time.perf_counter() - t0:.1f} s)")

    q = cfg["quality"]
    quality = assess_chains(chains, z_threshold=float(q["z_threshold"]), min_scale=float(q["min_scale"]),
                            expected_segments=q.get("expected_segments"), min_segment_length=q.get("min_segment_length"))
    flagged = [not x.trustworthy for x in quality]
    keep = [i for i in range(len(demos)) if not flagged[i]]

    true_chain = list(SKILL_ABSTRACTIONS)
    per_demo, errs_ok, accs = [], 0, []
    for i, (td, c) in enumerate(zip(demos, chains)):
        labels = td["skill_label"]
        truth = true_changepoints(labels)
        errors = changepoint_errors(c.changepoints, truth)
        acc = abstraction_accuracy(c, labels, names)
        right = c.model_names == true_chain
        within = right and all(e is not None and abs(e) <= 10 for e in errors)
        if not degraded[i]:
            accs.append(acc)
            errs_ok += int(within)
        per_demo.append({
            "index": i, "degraded": bool(degraded[i]), "flagged": flagged[i], "quality": quality[i].to_dict(),
            "length": len(td), "chain_is_a_to_f": right, "abstraction_accuracy": acc,
            "true_changepoints": truth, "found_changepoints": c.changepoints,
            "changepoint_errors_s": [None if e is None else round(e * DT, 1) for e in errors],
            "log_prob": c.log_prob,
            "segments": [{"start": s.start, "end": s.end, "abstraction": s.model_name,
                          "log_evidence": s.log_evidence} for s in c],
            "labels": "".join(SKILLS[int(k)] for k in labels),
        })
        tag = ("degraded" if degraded[i] else "clean   ") + (" FLAGGED" if flagged[i] else "        ")
        chain_txt = " ".join(f"{s.model_name}[{s.start}-{s.end}]" for s in c)
        log(f"   demo {i:2d} {tag} z={quality[i].z:6.1f} {len(c):2d} segs  {chain_txt}")
        if right:
            log(f"           changepoint errors (s): {per_demo[-1]['changepoint_errors_s']}  abstraction accuracy {acc:.1%}")
    n_clean = int((~degraded).sum())
    flag_ok = sum(f == bool(d) for f, d in zip(flagged, degraded))
    log(f"3. flagged {sum(flagged)} ({[i for i in range(len(demos)) if flagged[i]]}); flag = truth on {flag_ok}/{len(demos)}")
    log(f"   clean demos giving a-f with every changepoint within 1 s: {errs_ok}/{n_clean}; "
        f"per-step abstraction accuracy on clean: mean {np.mean(accs):.1%}, min {min(accs):.1%}")

    t0 = time.perf_counter()
    tree, path, on_path = merge_chains(chains, demos, keep, models, cfg)
    log(f"4. merged {len(keep)} kept chains into {len(tree)} nodes ({len(tree.roots)} roots, is_chain={tree.is_chain()}); "
        f"{len(on_path)}/{len(keep)} share one chain {path} ({time.perf_counter() - t0:.1f} s)")
    chain_names = [tree.nodes[n].model_name for n in path]
    node_letter = {}
    for k, i in enumerate(keep):
        for j, nid in enumerate(tree.assignment[k]):
            if nid in path:
                node_letter[(i, j)] = path.index(nid)
    merged = {
        "demonstrations_kept": keep, "num_nodes": len(tree), "num_roots": len(tree.roots), "is_chain": tree.is_chain(),
        "single_chain_demos": on_path, "merged_count": len(on_path),
        "chain": [{"skill": SKILLS[p] if p < len(SKILLS) else str(p), "node": n, "abstraction": tree.nodes[n].model_name,
                   "members": [[keep[k], j] for k, j in tree.nodes[n].members]} for p, n in enumerate(path)],
        "nodes": [{"id": n.id, "parent": n.parent, "abstraction": n.model_name,
                   "members": [[keep[k], j] for k, j in n.members]} for n in tree.nodes],
        "assignment": {str(keep[k]): a for k, a in enumerate(tree.assignment)},
        "merge": cfg["merge"],
    }

    result = {"segmentation": {"config": {k: cfg[k] for k in ("seed", "demos", "detector", "quality")},
                               "demonstrations": per_demo},
              "merged_chain": merged}
    if chain_names != true_chain:
        log(f"5-6. the merged chain is {chain_names}, not a-f: no replay")
        replay = {"error": "merged chain is not a-f", "chain": chain_names}
    else:
        t0 = time.perf_counter()
        skills = [skill_data(tree, n, keep, demos, models) for n in path]
        log(f"5-6. policies and replay (demos per skill: {[len(s.observations) for s in skills]})")
        replay = replay_experiments(skills, cfg, log)
        extra = []
        for pert in cfg["replay"].get("extra_perturbations") or []:
            e = replay_experiments(skills, cfg, lambda *a: None, perturbation=pert)
            extra.append({k: v for k, v in e.items() if not k.startswith("_")})
        replay["extra_perturbations"] = extra
        log(f"   ({time.perf_counter() - t0:.1f} s)")
    result["replay"] = {k: v for k, v in replay.items() if not k.startswith("_")}
    result["replay"]["config"] = {"replay": cfg["replay"], "stop": cfg["stop"], "policy": cfg["policy"]}

    rows = []
    if "demos_needed" in replay:
        log("   skill  abstraction      description        success (all demos)  success with n = 1, 2, ...  needed  paper")
        for k in range(len(SKILLS)):
            rows.append({"skill": SKILLS[k], "abstraction": chain_names[k], "description": DESCRIPTIONS[k],
                         "demos_needed": replay["demos_needed"][k], "paper": PAPER_DEMOS_NEEDED[k]})
            log(f"   {SKILLS[k]}      {chain_names[k]:16s} {DESCRIPTIONS[k]:18s} {replay['full']['success'][k]:2d}/{replay['trials']}"
                f"                {str(replay['success_by_demos'][k]):27s} {str(replay['demos_needed'][k]):7s} {PAPER_DEMOS_NEEDED[k]}")
        log(f"   whole task from perturbed starts: {replay['full']['task_success']}/{replay['trials']}")
        for e in replay["extra_perturbations"]:
            log(f"   perturbation +-{e['perturbation']}: success (all demos) {e['full']['success']}, "
                f"whole task {e['full']['task_success']}/{e['trials']}, demos needed {e['demos_needed']}")
    result["figure6"] = rows

    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "segmentation.json").write_text(json.dumps(result["segmentation"], indent=1))
        (out / "merged_chain.json").write_text(json.dumps(merged, indent=1))
        (out / "replay.json").write_text(json.dumps(result["replay"], indent=1))
        if figures:
            if rows:
                figure6(rows, out / "figure6.png")
            demo_grid(demos, chains, node_letter, flagged, degraded.tolist(), out / "demos.png")
            if "_path" in replay:
                replay_figure(replay, out / "replay.png")
        log(f"7. wrote {', '.join(sorted(p.name for p in out.iterdir()))} to {out}")
    log(f"done in {time.perf_counter() - t_start:.0f} s")
    return result


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(ROOT / "configs" / "ubot.yaml"))
    ap.add_argument("--out", default="outputs/ubot")
    ap.add_argument("--seed", type=int, default=None, help="override the config's seed")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch intra-op threads (default 1: the tensors are small, and more threads than free cores slow it down many times)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg = load_config(args.config)
    if args.seed is not None:
        cfg["seed"] = args.seed
    run(cfg, Path(args.out))


if __name__ == "__main__":
    main()
