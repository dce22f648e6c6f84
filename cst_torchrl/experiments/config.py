"""Typed schemas of the experiment configs (``configs/*.yaml``), registered in Hydra's ConfigStore.

``configs/pinball.yaml`` names ``pinball_schema`` (:class:`PinballConfig`) in its defaults list
(``configs/ubot.yaml``: ``ubot_schema``, :class:`UBotConfig`; ``cst-torchrl train``'s configs:
``train_schema``, :class:`TrainCommandConfig`), so composing it checks every key and value against these dataclasses: ``train.runs=abc`` or
``+train.foo=1`` is refused before any work, and
:func:`cst_torchrl.experiments.compose.load_config` returns the typed objects
(``OmegaConf.to_object``), the agents' settings as :class:`CSTConfig` and :class:`FlatConfig`
themselves.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, Dict, List, Optional

from hydra.core.config_store import ConfigStore

from cst_torchrl.agents.config import CSTConfig, FlatConfig, SkillChainingConfig
from cst_torchrl.engine import Engine, EngineConfig

__all__ = ["Logger", "Engine", "EngineConfig", "Figure4Config", "PinballConfig", "DemosConfig", "SegmentConfig", "TrainConfig",
           "TrainCommandConfig", "EnvConfig", "DemoSourceConfig", "UBotConfig", "PriorConfig", "SCHEMAS",
           "logger_kind"]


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


_LOGGER_PACKAGES = {"tensorboard": "tensorboard", "wandb": "wandb", "mlflow": "mlflow"}


def logger_kind(kind) -> str:
    """``kind`` (a :class:`Logger`) as TorchRL's name; a backend whose package is missing is one
    clear ``ValueError``."""
    kind = getattr(kind, "value", kind)
    package = _LOGGER_PACKAGES.get(kind)
    if package is not None and importlib.util.find_spec(package) is None:
        raise ValueError(f"train.logger={kind} needs the {package} package (pip install {package})")
    return kind


@dataclass
class TrainConfig:
    """Learning: ``runs`` agents per method for ``episodes`` episodes each, capped at
    ``max_actions`` actions; the CST agent's settings ``cst`` and the flat baseline's ``flat``;
    ``logger`` the TorchRL logger (under ``out/logs``); ``success_key`` the env step's bool key that
    marks the task's goal (its "goal rate"; ``None``: ``terminated``, where every terminal state is
    the goal)."""

    runs: int = 4
    episodes: int = 4
    max_actions: int = 10000
    flat_baseline: bool = True
    success_key: Optional[str] = None
    resume: bool = False
    logger: Logger = Logger.csv
    cst: CSTConfig = field(default_factory=CSTConfig)
    flat: FlatConfig = field(default_factory=FlatConfig)

    def __post_init__(self) -> None:
        logger_kind(self.logger)  # a logger that cannot be made is refused with the config, before any work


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
class PinballConfig(EngineConfig):
    """The paper's PinBall pipeline (``cst-torchrl pinball``); with ``figure4`` the Figure-4
    comparison of ``fig4`` instead. Its independent runs (the agents, or Figure 4's shards) run on
    the engine of :class:`~cst_torchrl.engine.EngineConfig` (``engine``, ``workers``, ``ray_address``)."""

    layout: str = "pinball_hard_multi"
    seed: int = 0
    out: str = "outputs/pinball"
    demos: DemosConfig = field(default_factory=DemosConfig)
    segment: SegmentConfig = field(default_factory=SegmentConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    figure4: bool = False
    fig4: Figure4Config = field(default_factory=Figure4Config)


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
    """The demonstrations of ``cst-torchrl train``, exactly one of: a ``path`` (a saved TensorDict
    directory or an ``.npz`` set, as ``cst-torchrl segment`` reads them, with ``action``), a
    ``demonstrator`` (``"module:function"`` returning TensorDicts ``[T]`` with ``observation``,
    ``action``, ``("next", "reward")``), called with ``kwargs``, or ``minari``: the id of a local
    Minari dataset (every episode; ``MINARI_DATASETS_PATH``, nothing downloaded;
    :func:`~cst_torchrl.trajectories.load_minari`)."""

    path: Optional[str] = None
    demonstrator: Optional[str] = None
    kwargs: Dict[str, Any] = field(default_factory=dict)
    minari: Optional[str] = None


@dataclass
class TrainCommandConfig(EngineConfig):
    """``cst-torchrl train``: env, demonstrations, segmentation (its preset: the models, detector
    settings and prior) and merging, learning; each agent trains as one work item of the engine
    (:class:`~cst_torchrl.engine.EngineConfig`: ``engine``, ``workers``, ``ray_address``)."""

    env: EnvConfig = field(default_factory=EnvConfig)
    demos: DemoSourceConfig = field(default_factory=DemoSourceConfig)
    seed: int = 0
    out: str = "outputs/train"
    segment: SegmentConfig = field(default_factory=SegmentConfig)
    train: TrainConfig = field(default_factory=TrainConfig)


@dataclass
class PriorConfig:
    """An evidence prior (:class:`~cst_torchrl.regression.EvidencePrior`): ``weight_var``, ``u``, ``v``."""

    weight_var: float
    u: float
    v: float


@dataclass
class UBotDemosConfig:
    n: int          # demonstrations generated ...
    degraded: int   # ... of which this many have degraded perception


@dataclass
class UBotTargetConfig:
    drop_idle: bool  # idle steps are not regression points (cst_torchrl.experiments.ubot.data)


@dataclass
class UBotDetectorConfig:
    preset: str  # a shipped preset's name or a YAML path (cst_torchrl.presets)


@dataclass
class UBotQualityConfig:
    """:func:`cst_torchrl.skills.quality.assess_chains`'s settings."""

    z_threshold: float
    min_scale: float
    expected_segments: Optional[int]
    min_segment_length: Optional[int]


@dataclass
class UBotMergeConfig:
    """:meth:`cst_torchrl.skills.tree.SkillTree.from_chains`'s settings."""

    order: int
    overlap: float
    overlap_share: float
    prior: PriorConfig


@dataclass
class UBotPolicyConfig:
    order: int       # Fourier order of the regressed policies
    folds: int       # cross-validation folds of the ridge penalty
    drop_idle: bool  # leave out rows with a zero motor action


@dataclass
class UBotReplayConfig:
    """Replays from perturbed starts (:mod:`cst_torchrl.experiments.ubot.replay`)."""

    trials: int
    success: int
    max_demos: int
    time_factor: float
    start_pose: List[float]
    perturbation: List[float]
    extra_perturbations: Optional[List[List[float]]]
    noise_scale: float
    seed: int


@dataclass
class UBotStopConfig:
    a_door_distance: float
    c_orange_distance: float
    e_panel_distance: float


@dataclass
class UBotConfig:
    """The paper's uBot experiment (``cst-torchrl ubot``). No defaults: every value lives in
    ``configs/ubot.yaml`` (with its meaning), this only types them; ``out`` ``None``: write nothing."""

    seed: int
    out: Optional[str]
    threads: int
    demos: UBotDemosConfig
    target: UBotTargetConfig
    detector: UBotDetectorConfig
    quality: UBotQualityConfig
    merge: UBotMergeConfig
    policy: UBotPolicyConfig
    replay: UBotReplayConfig
    stop: UBotStopConfig


#: Each schema under the name a config's defaults list gives it.
SCHEMAS = {"pinball_schema": PinballConfig, "ubot_schema": UBotConfig, "train_schema": TrainCommandConfig}
for _name, _node in SCHEMAS.items():
    ConfigStore.instance().store(name=_name, node=_node)
