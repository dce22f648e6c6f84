"""Feature bases and abstractions.

An :class:`Abstraction` is a named view of an observation: a subset of its columns and their
bounds, scaled to ``[0, 1]^d``. A basis maps that unit cube to ``m`` features. A :class:`Model` is
what the changepoint detector compares: an abstraction, a basis over it, and a prior weight.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Mapping

import torch
from torch import Tensor

__all__ = ["Abstraction", "FourierBasis", "PolynomialBasis", "Model", "make_basis", "abstract_features",
           "FEATURE_BUDGET", "fourier_plan", "fourier_size"]


@dataclass(frozen=True)
class Abstraction:
    """A named view of an observation.

    Args:
        name: e.g. ``"torso-purple"``.
        columns: indices of the observation's last dimension that make up this view.
        low, high: bounds of those columns (same length as ``columns``); values are scaled to
            ``[0, 1]`` by ``(x - low) / (high - low)`` and clipped.
        motor: the motor abstraction this view belongs to (``None``: any).
    """

    name: str
    columns: tuple[int, ...]
    low: tuple[float, ...]
    high: tuple[float, ...]
    motor: int | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "columns", tuple(int(c) for c in self.columns))
        object.__setattr__(self, "low", tuple(float(v) for v in self.low))
        object.__setattr__(self, "high", tuple(float(v) for v in self.high))
        if not self.columns:
            raise ValueError(f"abstraction {self.name!r}: no columns")
        if not (len(self.columns) == len(self.low) == len(self.high)):
            raise ValueError(
                f"abstraction {self.name!r}: columns, low and high differ in length "
                f"({len(self.columns)}, {len(self.low)}, {len(self.high)})"
            )
        if any(h <= l for l, h in zip(self.low, self.high)):
            raise ValueError(f"abstraction {self.name!r}: every high must exceed its low")
        if any(c < 0 for c in self.columns):
            raise ValueError(f"abstraction {self.name!r}: negative column index")
        object.__setattr__(self, "_cached", {})

    @classmethod
    def from_dict(cls, d: Mapping) -> "Abstraction":
        """Build from plain data (as the domains in ``envs`` publish them)."""
        return cls(d["name"], tuple(d["columns"]), tuple(d["low"]), tuple(d["high"]), d.get("motor"))

    @property
    def dim(self) -> int:
        return len(self.columns)

    def bounds(self, dtype: torch.dtype, device=None, columns_of: int | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """``(columns [d] long, low [d], high - low [d])`` as tensors of ``dtype`` on ``device``
        (made once per dtype and device); ``columns_of``: the observation's width, refused if this
        view reads beyond it."""
        if columns_of is not None and columns_of <= max(self.columns):
            raise ValueError(
                f"abstraction {self.name!r} reads column {max(self.columns)} but the observation "
                f"has {columns_of} columns"
            )
        key = (dtype, torch.device(device if device is not None else "cpu"))
        cached = self._cached.get(key)
        if cached is None:
            low = torch.tensor(self.low, dtype=dtype, device=key[1])
            cached = self._cached[key] = (torch.tensor(self.columns, device=key[1]), low,
                                          torch.tensor(self.high, dtype=dtype, device=key[1]) - low)
        return cached

    def __call__(self, observation: Tensor) -> Tensor:
        """``[..., D]`` observation -> ``[..., d]`` in ``[0, 1]``."""
        columns, low, span = self.bounds(observation.dtype, observation.device, observation.shape[-1])
        x = observation.index_select(-1, columns)
        return ((x - low) / span).clamp(0.0, 1.0)


class _Basis:
    """Features ``phi(x)`` of points ``x`` in ``[0, 1]^d``: ``[..., d] -> [..., m]``."""

    kind: str
    dim: int
    order: int
    coefficients: Tensor  # [m, d] integer exponents / frequencies

    @property
    def num_features(self) -> int:
        return self.coefficients.shape[0]

    def spec(self) -> dict:
        return {"kind": self.kind, "dim": self.dim, "order": self.order}

    def __repr__(self) -> str:
        return f"{type(self).__name__}(dim={self.dim}, order={self.order}, m={self.num_features})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, _Basis) and self.spec() == other.spec()

    def __hash__(self) -> int:
        return hash(tuple(self.spec().items()))


#: The feature budget: the most features a Fourier basis has (:func:`fourier_plan`). 4,096 keeps every
#: full basis of the shipped domains (PinBall 4-D order 3: 256, order 5: 1,296; uBot 3-D order 5: 216;
#: a 6-D order-3 basis: 4,096) and bounds a learner's weights (10 runs x 100 options x 18 actions x
#: 4,096 float64 features: 0.6 GB); an 8-D state at the library's orders (3, 5) gets 277 and 741.
FEATURE_BUDGET = 4096


def fourier_size(dim: int, order: int, coupling: int) -> int:
    """Features of a Fourier basis whose vectors ``c in {0..order}^dim`` have at most ``coupling``
    nonzero entries: ``sum_{j <= coupling} C(dim, j) order^j`` (``coupling = dim``: ``(order+1)^dim``)."""
    return sum(math.comb(dim, j) * order**j for j in range(min(coupling, dim) + 1))


def fourier_plan(dim: int, order: int, budget: int = FEATURE_BUDGET) -> tuple[int, int]:
    """The feature-budget rule, ``(order, coupling)``: the full basis (coupling ``dim``) when its
    ``(order+1)^dim`` features fit ``budget``; beyond it the limited coupling of Konidaris, Osentoski
    and Thomas (2011): every single-variable and pairwise term up to the order (coupling 2); then
    the highest order whose pairwise basis fits. Refused, in one line, when not even order 1 fits."""
    if fourier_size(dim, order, dim) <= budget:
        return order, dim
    for n in range(order, 0, -1):
        if fourier_size(dim, n, 2) <= budget:
            return n, min(2, dim)
    raise ValueError(f"FourierBasis(dim={dim}, order={order}): even its order-1 pairwise basis has "
                     f"{fourier_size(dim, 1, 2):,} features, more than the budget of {budget:,}: lower the "
                     f"abstraction's dimension or raise the budget")


def fourier_coefficients(dim: int, order: int, coupling: int) -> Tensor:
    """``[m, dim]``: the vectors of ``{0..order}^dim`` with at most ``coupling`` nonzero entries, in
    the full product's (lexicographic) order, built without enumerating the full product."""
    rows = []
    for k in range(min(coupling, dim) + 1):
        for cols in itertools.combinations(range(dim), k):
            for values in itertools.product(range(1, order + 1), repeat=k):
                c = [0] * dim
                for col, v in zip(cols, values):
                    c[col] = v
                rows.append(tuple(c))
    rows.sort()
    return torch.tensor(rows, dtype=torch.float64).reshape(len(rows), dim)


class FourierBasis(_Basis):
    """Fourier cosine basis of order ``n`` (Konidaris, Osentoski, Thomas 2011).

    Features ``cos(pi c . x)`` for the integer vectors ``c`` in ``{0..n}^d`` with at most ``coupling``
    nonzero entries; ``coupling = None`` (the default): the feature-budget rule :func:`fourier_plan`,
    the full basis, ``(n+1)^d`` features (order 1 in 4-D: 16; order 3: 256; order 5: 1296), wherever
    it fits :data:`FEATURE_BUDGET`, and beyond it the pairwise basis, or a lower order. ``order`` and
    ``coupling`` are then the basis's own.
    """

    kind = "fourier"

    def __init__(self, dim: int, order: int, coupling: int | None = None, budget: int = FEATURE_BUDGET):
        if dim < 1 or order < 0:
            raise ValueError(f"FourierBasis needs dim >= 1 and order >= 0, got {dim}, {order}")
        if coupling is None:
            order, coupling = fourier_plan(int(dim), int(order), budget) if order > 0 else (0, dim)
        elif not 0 <= coupling <= dim or fourier_size(dim, order, coupling) > budget:
            raise ValueError(f"FourierBasis(dim={dim}, order={order}, coupling={coupling}): coupling must be in "
                             f"[0, {dim}] and its {fourier_size(dim, order, min(max(coupling, 0), dim)):,} features "
                             f"within the budget of {budget:,}")
        self.dim, self.order, self.coupling = int(dim), int(order), int(coupling)
        self.coefficients = fourier_coefficients(self.dim, self.order, self.coupling)
        self._cast: dict = {}

    def spec(self) -> dict:
        """``kind``, ``dim``, ``order``, and ``coupling`` where it is not the full basis's."""
        return super().spec() if self.coupling == self.dim else {**super().spec(), "coupling": self.coupling}

    def __repr__(self) -> str:
        return (f"FourierBasis(dim={self.dim}, order={self.order}, coupling={self.coupling}, "
                f"m={self.num_features})")

    def __call__(self, x: Tensor, out: Tensor | None = None) -> Tensor:
        """``[..., d] -> [..., m]``; ``out``: a ``[B, m]`` tensor to write them into (``x [B, d]``;
        the same numbers, no new tensors)."""
        key = (x.dtype, x.device)
        ct = self._cast.get(key)
        if ct is None:  # the coefficients' transpose, made once per dtype and device
            ct = self._cast[key] = self.coefficients.to(dtype=x.dtype, device=x.device).T
        if out is None:
            return torch.cos(torch.pi * (x @ ct))
        torch.mm(x, ct, out=out)
        return torch.cos(out.mul_(torch.pi), out=out)

    def step_scales(self) -> Tensor:
        """Per-feature learning-rate scale ``1 / ||c||_2`` (1 for ``c = 0``), shape ``[m]``."""
        norm = self.coefficients.norm(dim=-1)
        return torch.where(norm > 0, 1.0 / norm.clamp_min(1e-12), torch.ones_like(norm))


class PolynomialBasis(_Basis):
    """All monomials ``prod_i x_i^{k_i}`` of total degree at most ``order`` (constant included)."""

    kind = "polynomial"

    def __init__(self, dim: int, order: int):
        if dim < 1 or order < 0:
            raise ValueError(f"PolynomialBasis needs dim >= 1 and order >= 0, got {dim}, {order}")
        self.dim, self.order = int(dim), int(order)
        exps = [e for e in itertools.product(range(order + 1), repeat=dim) if sum(e) <= order]
        exps.sort(key=lambda e: (sum(e), tuple(-v for v in e)))
        self.coefficients = torch.tensor(exps, dtype=torch.float64)

    def __call__(self, x: Tensor) -> Tensor:
        c = self.coefficients.to(dtype=x.dtype, device=x.device)
        return torch.prod(x.unsqueeze(-2) ** c, dim=-1)

    def step_scales(self) -> Tensor:
        return torch.ones(self.num_features, dtype=torch.float64)


_BASES = {"fourier": FourierBasis, "polynomial": PolynomialBasis}


def make_basis(kind: str, dim: int, order: int) -> _Basis:
    """``make_basis("fourier", 4, 3)``; ``kind`` is ``"fourier"`` or ``"polynomial"``."""
    if kind not in _BASES:
        raise ValueError(f"unknown basis {kind!r}; choose one of {sorted(_BASES)}")
    return _BASES[kind](dim, order)



def abstract_features(abstraction: "Abstraction", basis, observation: Tensor, dtype: torch.dtype | None = None) -> Tensor:
    """The features of an abstraction of an observation, ``basis(abstraction(observation))``:
    ``[..., D]`` -> ``[..., m]``, the observation first cast to ``dtype`` when given (the one place
    the manager, the options, the policies, the merge statistics and the models compute them)."""
    return basis(abstraction(observation if dtype is None else observation.to(dtype)))


@dataclass(frozen=True)
class Model:
    """A candidate model for a segment: an abstraction, a basis over it, a prior weight.

    ``features(observation)`` maps ``[..., D]`` to ``[..., m]``. ``label`` names the model where
    several share an abstraction (default: the abstraction's name).
    """

    abstraction: Abstraction
    basis: _Basis = field(compare=False)
    prior: float = 1.0
    label: str | None = None

    def __post_init__(self) -> None:
        if self.basis.dim != self.abstraction.dim:
            raise ValueError(
                f"model {self.name!r}: basis is {self.basis.dim}-D, abstraction {self.abstraction.dim}-D"
            )
        if not self.prior > 0:
            raise ValueError(f"model {self.name!r}: prior must be positive")

    @property
    def name(self) -> str:
        return self.label or self.abstraction.name

    @property
    def num_features(self) -> int:
        return self.basis.num_features

    def features(self, observation: Tensor, dtype: torch.dtype | None = None) -> Tensor:
        return abstract_features(self.abstraction, self.basis, observation, dtype)

    def with_basis(self, basis: _Basis) -> "Model":
        """The same abstraction and prior with another basis (e.g. the learner's, for merging)."""
        return Model(self.abstraction, basis, self.prior, self.label)

    @classmethod
    def fourier(cls, abstraction: Abstraction, order: int, prior: float = 1.0) -> "Model":
        return cls(abstraction, FourierBasis(abstraction.dim, order), prior)
