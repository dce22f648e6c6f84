"""The experiment configs composed: :func:`load_config` reads ``configs/<name>.yaml`` (or a
``--config-dir``'s) with Hydra overrides into its typed schema (:mod:`cst_torchrl.experiments.config`).
Every problem with a config is one :class:`~cst_torchrl.trajectories.InputError` line, before any work.
"""

from __future__ import annotations

import dataclasses
from importlib import resources
from pathlib import Path

from hydra import compose, initialize_config_dir
from hydra.errors import HydraException
from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

import cst_torchrl.experiments.config  # noqa: F401 - registers the schemas
from cst_torchrl.trajectories import InputError

__all__ = ["default_config_dir", "load_config"]


def default_config_dir() -> Path:
    """The configs installed with the package (``cst_torchrl.configs``: the repository's ``configs/``)."""
    return Path(str(resources.files("cst_torchrl.configs")))


def load_config(name: str, overrides: list[str], config_dir: str | None = None):
    """The typed config (``cst_torchrl.experiments.config``; e.g. a :class:`PinballConfig`) of
    ``config_dir/name.yaml`` (default ``configs/``) with ``key=value`` overrides. An unknown key, a
    value of the wrong type or a bad init step is one :class:`InputError` line, before any work."""
    cdir = Path(config_dir) if config_dir else default_config_dir()
    if not (cdir / f"{name}.yaml").exists():
        raise InputError(f"no config {name}.yaml in {cdir} (give --config-dir)")
    try:
        with initialize_config_dir(config_dir=str(cdir.resolve()), version_base=None):
            cfg = compose(config_name=name, overrides=overrides)
        _refuse_unknown_keys(cfg)
        typed = dataclasses.is_dataclass(OmegaConf.get_type(cfg))  # a config with a schema (pinball)
        return OmegaConf.to_object(cfg) if typed else cfg
    except (HydraException, OmegaConfBaseException, TypeError, ValueError) as e:
        lines = [str(e).splitlines()[0]] + ([str(e.__cause__).splitlines()[0]] if e.__cause__ else [])
        raise InputError(f"config {name}: " + ": ".join(ln.split(", set env var HYDRA_FULL_ERROR")[0] for ln in lines)) from None


def _refuse_unknown_keys(cfg, where: str = "") -> None:
    """Hydra's ``+key=value`` adds keys even to a typed (structured) node: refuse any key that the
    node's dataclass does not declare."""
    if isinstance(cfg, DictConfig):
        typ = OmegaConf.get_type(cfg)
        if dataclasses.is_dataclass(typ):
            known = {f.name for f in dataclasses.fields(typ)}
            extra = sorted(str(k) for k in cfg.keys() if k not in known)
            if extra:
                raise ValueError(f"unknown key {where}{extra[0]} ({typ.__name__} has {', '.join(sorted(known))})")
        for k in cfg.keys():
            _refuse_unknown_keys(cfg._get_node(k), f"{where}{k}.")
    elif isinstance(cfg, ListConfig):
        for i in range(len(cfg)):
            _refuse_unknown_keys(cfg._get_node(i), f"{where}{i}.")
