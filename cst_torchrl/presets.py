"""Segmentation presets: a domain's models, with the detector settings and the prior that go with them.

A preset is a YAML file (``configs/models/<domain>.yaml`` ships one per domain, installed as
``cst_torchrl.configs.models``)::

    detector:               # optional: ChangepointDetector settings (defaults: the library's)
      expected_length: 100  # k, mean skill length in steps
      num_kept: 30          # M
      max_particles: 50     # N
      gamma: 1.0            # discount of the return target
      exact_below: 1000     # the exact MAP (DP) for trajectories shorter than this
    prior: {weight_var: 1.0e8, u: 100.0, v: 1.0}   # optional: the evidence prior (EvidencePrior;
                                                   # without it, the data-set prior of the rewards)
    models:
      - name: full            # label in the output
        columns: [0, 1, 2, 3] # observation columns of the abstraction
        low: [0, 0, -1, -1]   # their bounds (scaled to [0, 1])
        high: [1, 1, 1, 1]
        basis: fourier        # or polynomial
        order: 1
        prior: 1.0            # optional model prior
        motor: null           # optional motor abstraction

The CLI (``cst-torchrl segment --models pinball``), the experiment configs (``segment.preset``),
the examples and :class:`cst_torchrl.transform.CSTTransform` (``CSTTransform("pinball", ...)``)
all read their settings from here; explicit arguments override the preset's values.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from cst_torchrl.basis import Abstraction, Model, make_basis
from cst_torchrl.changepoint import ChangepointDetector
from cst_torchrl.regression import EvidencePrior

__all__ = ["Preset", "PresetError", "load_preset", "shipped_presets"]

_DETECTOR_KEYS = {"expected_length", "num_kept", "max_particles", "gamma", "exact_below"}
_MODEL_KEYS = {"name", "columns", "low", "high", "basis", "order", "prior", "motor"}


class PresetError(ValueError):
    """A malformed preset file; the message names the file and the problem in one line."""


@dataclass(frozen=True)
class Preset:
    """Models, detector settings (``ChangepointDetector`` keyword arguments) and the evidence prior
    (``None``: the data-set prior of the rewards segmented, ``ChangepointDetector.prior_for``)."""

    models: tuple[Model, ...]
    detector_kw: dict = field(default_factory=dict)
    prior: EvidencePrior | None = None
    source: str = "<preset>"

    def detector(self, **overrides) -> ChangepointDetector:
        """A :class:`ChangepointDetector` of the preset; ``overrides`` (``None`` values ignored)
        replace its settings or add others (``prior``, ``batch_chunk``, ...)."""
        kw = {"prior": self.prior, **self.detector_kw, **{k: v for k, v in overrides.items() if v is not None}}
        return ChangepointDetector(list(self.models), **kw)

    def with_prior(self, **values) -> "Preset":
        """The preset with some prior fields (``weight_var``, ``u``, ``v``) replaced (``None`` ignored).
        A preset with the data-set prior gets a fixed one: the given fields, ``EvidencePrior``'s
        defaults for the others."""
        values = {k: float(v) for k, v in values.items() if v is not None}
        if not values:
            return self
        base = self.prior if self.prior is not None else EvidencePrior()
        return dataclasses.replace(self, prior=dataclasses.replace(base, **values))


def shipped_presets() -> dict[str, Path]:
    """The presets installed with the package, by name (``pinball``, ``ubot``)."""
    folder = Path(str(resources.files("cst_torchrl.configs"))) / "models"
    return {p.stem: p for p in sorted(folder.glob("*.yaml"))}


def load_preset(source: str | Path) -> Preset:
    """The preset in a YAML file, or a shipped one by name (see the module docstring)."""
    import yaml

    path = Path(source)
    if not path.is_file() and str(source).isidentifier():  # a name (even where a folder of that name exists)
        shipped = shipped_presets()
        if str(source) not in shipped:
            raise PresetError(f"{source}: no such models file, nor a shipped preset ({', '.join(shipped)})")
        path = shipped[str(source)]
    try:
        spec = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise PresetError(f"{path}: no such models file") from None
    except yaml.YAMLError as e:
        raise PresetError(f"{path}: not valid YAML ({str(e).splitlines()[0]})") from None
    if not isinstance(spec, dict) or not isinstance(spec.get("models"), list) or not spec["models"]:
        raise PresetError(f"{path}: expected a top-level 'models:' list with at least one model")
    unknown = set(spec) - {"models", "detector", "prior"}
    if unknown:
        raise PresetError(f"{path}: unknown section(s) {', '.join(sorted(unknown))} (models, detector, prior)")
    detector = _mapping(spec, "detector", _DETECTOR_KEYS, path)
    prior = _mapping(spec, "prior", {"weight_var", "u", "v"}, path)
    try:
        prior = EvidencePrior(**{k: float(v) for k, v in prior.items()}) if prior else None
        detector = {k: (int(v) if k in ("num_kept", "max_particles", "exact_below") else float(v))
                    for k, v in detector.items()}
    except (TypeError, ValueError) as e:
        raise PresetError(f"{path}: {e}") from None
    models = tuple(_model(m, f"{path}: model {k + 1}") for k, m in enumerate(spec["models"]))
    return Preset(models, detector, prior, str(path))


def _mapping(spec: dict, key: str, allowed: set, path: Path) -> dict:
    value = spec.get(key) or {}
    if not isinstance(value, dict):
        raise PresetError(f"{path}: '{key}' must be a mapping")
    unknown = set(value) - allowed
    if unknown:
        raise PresetError(f"{path}: unknown {key} field(s) {', '.join(sorted(unknown))} ({', '.join(sorted(allowed))})")
    return value


def _model(m, where: str) -> Model:
    if not isinstance(m, dict):
        raise PresetError(f"{where}: expected a mapping")
    missing = [f for f in ("name", "columns", "low", "high") if f not in m]
    if missing:
        raise PresetError(f"{where}: missing {', '.join(missing)}")
    unknown = set(m) - _MODEL_KEYS
    if unknown:
        raise PresetError(f"{where}: unknown field(s) {', '.join(sorted(unknown))}")
    try:
        ab = Abstraction(str(m["name"]), tuple(m["columns"]), tuple(m["low"]), tuple(m["high"]), m.get("motor"))
        return Model(ab, make_basis(m.get("basis", "fourier"), ab.dim, int(m.get("order", 1))), float(m.get("prior", 1.0)))
    except (TypeError, ValueError) as e:
        raise PresetError(f"{where}: {e}") from None
