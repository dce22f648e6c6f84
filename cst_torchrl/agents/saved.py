"""A trained agent in one file: :func:`save_agent` and :func:`load_agent`.

The file is sealed (:mod:`cst_torchrl.sealed`: versioned, checksummed, loads with
``weights_only=True``, no code runs on load) and holds everything the agent needs to act and to go
on learning: its kind (``"cst"``, ``"flat"`` or ``"skill_chaining"``), its settings (:class:`CSTConfig` /
:class:`FlatConfig` / :class:`SkillChainingConfig`, init steps by class name), the manager's abstraction, the number of runs and
env rows per run, the action encoding, the skill tree (CST) and every learner tensor of the
manager and its options (``OptionManager.state_dict``; a skill-chaining agent's options as its
runs have grown them). A skill-chaining agent loads as a :class:`SkillChainingAgent` without its
demonstrations: its replay, like a pre-learned start, is in the saved weights. A flipped byte, a truncated file or a file
of another format or version is a ``ValueError`` of one line.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch

from cst_torchrl.actions import DiscreteActions, env_actions
from cst_torchrl.agents.config import (CSTConfig, FlatConfig, InitiationConfig, ManagerConfig, OptionConfig,
                                       SkillChainingConfig)
from cst_torchrl.agents.cst_agent import CSTAgent
from cst_torchrl.agents.flat import FlatAgent
from cst_torchrl.agents.skill_chaining import SkillChainingAgent
from cst_torchrl.basis import Abstraction
from cst_torchrl.manager import OptionManager
from cst_torchrl.sealed import read_sealed, write_sealed
from cst_torchrl.skills.option_init import INIT_STEPS

__all__ = ["save_agent", "load_agent", "AGENT_FORMAT", "AGENT_VERSION"]

AGENT_FORMAT = "cst-torchrl/agent"
AGENT_VERSION = 2  # 2: the tree of TREE_VERSION 3
_STEPS = {c.__name__: c for c in INIT_STEPS}


def _config_dict(config) -> dict:
    d = dataclasses.asdict(config)
    if isinstance(config, CSTConfig):  # init steps by class name (asdict drops the type)
        d["options"]["init"] = [{"step": type(s).__name__} | dataclasses.asdict(s) for s in config.options.init]
    return d


def _config_from(kind: str, d: dict):
    if kind == "flat":
        return FlatConfig(**d)
    if kind == "skill_chaining":
        return SkillChainingConfig(**(d | {"manager": ManagerConfig(**d["manager"]),
                                           "initiation": InitiationConfig(**d["initiation"])}))
    o = dict(d["options"])
    unknown = [st["step"] for st in o["init"] if st["step"] not in _STEPS]
    if unknown:
        raise ValueError(f"unknown init step {unknown[0]!r}")
    o["init"] = [_STEPS[st["step"]](**{k: v for k, v in st.items() if k != "step"}) for st in o["init"]]
    o["initiation"] = InitiationConfig(**o["initiation"])
    return CSTConfig(ManagerConfig(**d["manager"]), OptionConfig(**o))


def save_agent(path: str | Path, agent, manager: OptionManager | None = None) -> Path:
    """Write ``agent`` (a :class:`CSTAgent`, :class:`FlatAgent` or :class:`SkillChainingAgent`)
    with its trained ``manager`` (default: ``agent.manager``, which :func:`~cst_torchrl.agents.train`
    sets) to ``path``."""
    manager = getattr(agent, "manager", None) if manager is None else manager
    if manager is None:
        raise ValueError(f"save_agent: the {agent.name} agent has no trained learners (train it first)")
    kind = "cst" if isinstance(agent, CSTAgent) else "skill_chaining" if isinstance(agent, SkillChainingAgent) else "flat"
    ab = agent.abstraction
    meta = {"kind": kind, "name": agent.name, "config": _config_dict(agent.config),
            "abstraction": {"name": ab.name, "columns": list(ab.columns), "low": list(ab.low), "high": list(ab.high),
                            "motor": ab.motor},
            "runs": manager.num_runs, "envs_per_run": manager.envs_per_run,
            "actions": manager.actions.to_dict()}
    tensors = {f"manager.{k}": v for k, v in manager.state_dict().items()}
    if kind == "cst":
        meta["tree"], tree_tensors = agent.tree.to_payload()
        tensors |= {f"tree.{k}": v for k, v in tree_tensors.items()}
    return write_sealed(path, AGENT_FORMAT, AGENT_VERSION, meta, tensors)


def load_agent(path: str | Path, device=None, action_spec=None) -> tuple[CSTAgent | FlatAgent | SkillChainingAgent,
                                                                         OptionManager]:
    """``(agent, manager)`` from a file written by :func:`save_agent`, the manager's learners on
    ``device`` (default: CPU), ready to act (``manager(td)``, :func:`evaluate(agent, ...)
    <cst_torchrl.agents.evaluate>`) or to go on learning; ``agent.manager`` is the manager.
    ``manager.actions`` are those the agent was built for; given the env's ``action_spec``, they are
    checked against it (:func:`~cst_torchrl.actions.env_actions`: another number of actions is a
    ``ValueError``) and ``manager(td)`` writes ``"action"`` in the env's encoding."""
    meta, t = read_sealed(path, AGENT_FORMAT, AGENT_VERSION, "cst-torchrl agent")
    try:
        from cst_torchrl.skills.tree import SkillTree

        config = _config_from(meta["kind"], meta["config"])
        ab = Abstraction.from_dict(meta["abstraction"])
        if meta["kind"] == "cst":
            tree = SkillTree.from_payload(meta["tree"], {k[5:]: v for k, v in t.items() if k.startswith("tree.")})
            agent = CSTAgent(tree, config, ab, name=meta["name"])
        elif meta["kind"] == "skill_chaining":
            agent = SkillChainingAgent(ab, config, name=meta["name"])
        else:
            agent = FlatAgent(ab, config, name=meta["name"])
        actions = DiscreteActions.from_dict(meta["actions"])
        manager = agent.build(meta["runs"], actions, torch.Generator(), meta["envs_per_run"], initialise=False)
        manager.load_state_dict({k[8:]: v for k, v in t.items() if k.startswith("manager.")})
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise ValueError(f"{path}: corrupt cst-torchrl agent ({type(e).__name__}: {str(e).splitlines()[0]})") from None
    if action_spec is not None:
        try:
            manager.actions = env_actions(action_spec, manager)
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None
    agent.manager = manager.to(device) if device is not None else manager
    return agent, agent.manager
