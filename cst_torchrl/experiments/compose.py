"""The experiment configs composed: :func:`load_config` reads ``configs/<name>.yaml`` (or a
``--config-dir``'s) with Hydra overrides into its typed schema (:mod:`cst_torchrl.experiments.config`).
Every problem with a config (a file that is not YAML, no schema, an unknown key, a value of the
wrong type, a bad init step, a logger that cannot be made) is one
:class:`~cst_torchrl.trajectories.InputError` line, before any work.
"""

from __future__ import annotations

import dataclasses
import shutil
import tempfile
from importlib import resources
from pathlib import Path

import yaml
from hydra import compose, initialize_config_dir
from hydra.errors import HydraException
from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import ConfigAttributeError, ConfigKeyError, OmegaConfBaseException

from cst_torchrl.experiments.config import SCHEMAS
from cst_torchrl.trajectories import InputError

__all__ = ["default_config_dir", "load_config"]


def default_config_dir() -> Path:
    """The configs installed with the package (``cst_torchrl.configs``: the repository's ``configs/``)."""
    return Path(str(resources.files("cst_torchrl.configs")))


def load_config(name: str, overrides: list[str] = (), config_dir: str | None = None, schema: type | None = None):
    """The typed config of ``config_dir/name.yaml`` (default ``configs/``) with ``key=value``
    overrides: an instance of the schema its defaults list names (:data:`~cst_torchrl.experiments.config.SCHEMAS`),
    which must be ``schema`` where given (e.g. :class:`~cst_torchrl.experiments.config.PinballConfig`)."""
    cdir = Path(config_dir) if config_dir else default_config_dir()
    path = cdir / f"{name}.yaml"
    if not path.exists():
        raise InputError(f"no config {name}.yaml in {cdir} (give --config-dir)")
    _check_file(path, schema)
    try:
        cfg = _compose(path, overrides)
        _refuse_unknown_keys(cfg)
        return OmegaConf.to_object(cfg)
    except yaml.YAMLError as e:
        raise InputError(_yaml_message(e, path)) from None
    except (HydraException, OmegaConfBaseException, TypeError, ValueError) as e:
        raise InputError(f"config {name}: {_message(e)}") from None


def _compose(path: Path, overrides) -> DictConfig:
    """Hydra's composition of the file ``path`` alone: from a folder of its own, since Hydra takes
    any folder beside the file as a config group (an ``out=...`` beside an existing ``out/`` fails)."""
    with tempfile.TemporaryDirectory() as tmp:
        shutil.copyfile(path, Path(tmp) / path.name)
        with initialize_config_dir(config_dir=tmp, version_base=None):
            return compose(config_name=path.stem, overrides=list(overrides))


def _check_file(path: Path, schema: type | None) -> None:
    """Refuse a file that is not YAML, or whose defaults list names no schema (or another one than
    ``schema``), before Hydra reads it."""
    try:
        doc = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise InputError(_yaml_message(e, path)) from None
    names = {t: n for n, t in SCHEMAS.items()}
    want = f"defaults: [{names.get(schema, ' | '.join(SCHEMAS))}, _self_]"
    defaults = doc.get("defaults") if isinstance(doc, dict) else None
    named = [d for d in defaults if isinstance(d, str) and d in SCHEMAS] if isinstance(defaults, list) else []
    if not named:
        raise InputError(f"{path}: names no schema in its defaults list (it should begin with {want})")
    if schema is not None and SCHEMAS[named[0]] is not schema:
        raise InputError(f"{path}: is a {SCHEMAS[named[0]].__name__} ({named[0]}), this command reads a "
                         f"{schema.__name__} ({want})")


def _yaml_message(e: yaml.YAMLError, path: Path) -> str:
    """``file: not valid YAML: problem (line, column)`` of a YAML error (its own file, where it names one)."""
    mark = getattr(e, "problem_mark", None)
    where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
    source = mark.name if mark is not None and mark.name and not mark.name.startswith("<") else path
    return f"{source}: not valid YAML: {getattr(e, 'problem', None) or str(e).splitlines()[0]}{where}"


def _first_line(e: BaseException) -> str:
    return str(e).splitlines()[0].split(", set env var HYDRA_FULL_ERROR")[0] if str(e) else type(e).__name__


def _message(e: BaseException) -> str:
    """One line for a Hydra or OmegaConf error: the full dotted key (or the override) and the problem."""
    chain, x = [], e
    while x is not None:
        chain.append(x)
        x = x.__cause__
    keyed = next((x for x in chain if getattr(x, "full_key", None)), None)
    if keyed is None:  # e.g. an override that does not parse: its message's next line says why
        lines = [ln for ln in str(e).splitlines()[1:2] if not ln.startswith("See ")]
        return ": ".join([_first_line(e), *lines, *(_first_line(x) for x in chain[1:])])
    if isinstance(keyed, (ConfigAttributeError, ConfigKeyError)) and " not in " in str(keyed):
        return _unknown(keyed.full_key, keyed.object_type)
    top = _first_line(e)
    override = top.removeprefix("Error merging override ") if top.startswith("Error merging override ") else None
    return f"{override or keyed.full_key}: {_first_line(keyed)}"


def _unknown(key: str, typ) -> str:
    """``unknown key a.b.c (Node has x, y)``."""
    if not dataclasses.is_dataclass(typ):
        return f"unknown key {key}"
    known = ", ".join(sorted(f.name for f in dataclasses.fields(typ))) or "no keys"
    return f"unknown key {key} ({typ.__name__} has {known})"


def _refuse_unknown_keys(cfg, where: str = "") -> None:
    """Hydra's ``+key=value`` adds keys even to a typed (structured) node: refuse any key that the
    node's dataclass does not declare."""
    if isinstance(cfg, DictConfig):
        typ = OmegaConf.get_type(cfg)
        if dataclasses.is_dataclass(typ):
            known = {f.name for f in dataclasses.fields(typ)}
            extra = sorted(str(k) for k in cfg.keys() if k not in known)
            if extra:
                raise InputError(_unknown(f"{where}{extra[0]}", typ))
        for k in cfg.keys():
            _refuse_unknown_keys(cfg._get_node(k), f"{where}{k}.")
    elif isinstance(cfg, ListConfig):
        for i in range(len(cfg)):
            _refuse_unknown_keys(cfg._get_node(i), f"{where}{i}.")
