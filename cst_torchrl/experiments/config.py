"""Typed schemas of the experiment configs (``configs/*.yaml``), registered in Hydra's ConfigStore.

``configs/pinball.yaml`` names ``pinball_schema`` (:class:`PinballConfig`) in its defaults list, so
composing it checks every key and value against these dataclasses: ``train.runs=abc`` or
``+train.foo=1`` is refused before any work, and
:func:`cst_torchrl.experiments.compose.load_config` returns the typed objects
(``OmegaConf.to_object``), the agents' settings as :class:`CSTConfig` and :class:`FlatConfig`
themselves.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Any, Dict, List, Optional

from hydra.core.config_store import ConfigStore

from cst_torchrl.agents.config import CSTConfig, FlatConfig, SkillChainingConfig

__all__ = ["Logger", "Engine", "Figure4Config", "PinballConfig", "DemosConfig", "SegmentConfig", "TrainConfig",
           "TrainCommandConfig", "EnvConfig", "DemoSourceConfig"]


@dataclass
class DemosConfig:
    """``path``: a saved DemonstrationSet directory (``None``: the automatic demonstrator);
    ``per_start``: demonstrations per start state (the paper: one pair, one per start)."""

    path: Optional[str] = None
    per_start: int = 1


@dataclass
class SegmentConfig:
    """Segmentation and merging (docs/algorithm.md). The detector and its prior come from the
    preset (``configs/models/<preset>.yaml``, :mod:`cst_torchrl.presets`); a key set here overrides
    the preset's value."""

    preset: str = "???"                     # a shipped preset's name (pinball, ubot, ...) or a YAML path
    expected_length: Optional[float] = None  # k
    num_kept: Optional[int] = None           # M
    max_particles: Optional[int] = None      # N
    gamma: Optional[float] = None
    weight_var: Optional[float] = None       # evidence prior
    u: Optional[float] = None
    v: Optional[float] = None
    merge_order: int = 3                     # the learner's basis, used for merging
    alignment_variance: float = 0.25  # isotropic Gaussians at the first demonstration's changepoints; 0: none
    overlap: float = 0.05             # merge overlap test distance in the abstraction's [0, 1]^d
    overlap_share: float = 0.1        # ... and the share of each segment's states that must lie that close


class Logger(str, Enum):
    """The TorchRL logger of the per-episode records (``torchrl.record.loggers.get_logger``; the
    CSV files of each agent are written whatever this says)."""

    csv = "csv"
    tensorboard = "tensorboard"
    wandb = "wandb"
    mlflow = "mlflow"
    none = "none"


@dataclass
class TrainConfig:
    """Learning: ``runs`` agents per method for ``episodes`` episodes each, capped at
    ``max_actions`` actions; the CST agent's settings ``cst`` and the flat baseline's ``flat``;
    ``logger`` the TorchRL logger (under ``out/logs``)."""

    runs: int = 4
    episodes: int = 4
    max_actions: int = 10000
    flat_baseline: bool = True
    resume: bool = False
    logger: Logger = Logger.csv
    cst: CSTConfig = field(default_factory=CSTConfig)
    flat: FlatConfig = field(default_factory=FlatConfig)


class Engine(str, Enum):
    """Where independent runs execute: ``local``, spawned processes on this machine (``workers`` of
    them); ``ray``, Ray tasks on a local instance (``workers`` CPUs) or the cluster at ``ray_address``
    (the ``[ray]`` extra)."""

    local = "local"
    ray = "ray"


FIGURE4_AGENTS = ["cst", "skill_chaining", "prelearned", "replay_skill_chaining", "flat"]


@dataclass
class Figure4Config:
    """The paper's Figure 4 (``figure4=true``): ``agents`` (of :data:`FIGURE4_AGENTS`) each run
    ``train.runs`` runs, spread over ``pairs`` demonstration pairs (pair ``p``: the demonstrations
    of seed ``seed + p``, as in the merge experiment); the pre-learned agents' ``prelearn_episodes``
    of skill chaining (the paper's 250) are cached in ``cache_dir``; replay + skill chaining replays
    its pair's demonstrations ``replay_passes`` times; ``skill_chaining``: the three skill-chaining
    agents' settings."""

    pairs: int = 5
    agents: List[str] = field(default_factory=lambda: list(FIGURE4_AGENTS))
    prelearn_episodes: int = 250
    cache_dir: str = "outputs/prelearned"
    replay_passes: int = 10
    skill_chaining: SkillChainingConfig = field(default_factory=SkillChainingConfig)


@dataclass
class PinballConfig:
    """The paper's PinBall pipeline (``cst-torchrl pinball``); with ``figure4`` the Figure-4
    comparison of ``fig4`` instead, its runs sharded over ``engine``."""

    layout: str = "pinball_hard_multi"
    seed: int = 0
    out: str = "outputs/pinball"
    demos: DemosConfig = field(default_factory=DemosConfig)
    segment: SegmentConfig = field(default_factory=SegmentConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    figure4: bool = False
    fig4: Figure4Config = field(default_factory=Figure4Config)
    engine: Engine = Engine.local
    workers: int = 2
    ray_address: Optional[str] = None


@dataclass
class EnvConfig:
    """The env of ``cst-torchrl train``: a gymnasium ``id`` (through TorchRL's ``GymEnv``, after
    importing the modules in ``imports``, e.g. one that registers its ids) or a ``factory``
    (``"module:function"`` returning an ``EnvBase``), called with ``kwargs``; ``batched``: the
    factory takes ``batch_size=(runs,)`` (else ``runs`` unbatched copies run in a ``SerialEnv``)."""

    id: Optional[str] = None
    factory: Optional[str] = None
    kwargs: Dict[str, Any] = field(default_factory=dict)
    imports: List[str] = field(default_factory=list)
    batched: bool = False


@dataclass
class DemoSourceConfig:
    """The demonstrations of ``cst-torchrl train``: a ``path`` (a saved TensorDict directory or an
    ``.npz`` set, as ``cst-torchrl segment`` reads them, with ``action``) or a ``demonstrator``
    (``"module:function"`` returning TensorDicts ``[T]`` with ``observation``, ``action``,
    ``("next", "reward")``), called with ``kwargs``."""

    path: Optional[str] = None
    demonstrator: Optional[str] = None
    kwargs: Dict[str, Any] = field(default_factory=dict)


@dataclass
class TrainCommandConfig:
    """``cst-torchrl train``: env, demonstrations, segmentation (its preset: the models, detector
    settings and prior) and merging, learning."""

    env: EnvConfig = field(default_factory=EnvConfig)
    demos: DemoSourceConfig = field(default_factory=DemoSourceConfig)
    seed: int = 0
    out: str = "outputs/train"
    segment: SegmentConfig = field(default_factory=SegmentConfig)
    train: TrainConfig = field(default_factory=TrainConfig)


ConfigStore.instance().store(name="pinball_schema", node=PinballConfig)
ConfigStore.instance().store(name="train_schema", node=TrainCommandConfig)
