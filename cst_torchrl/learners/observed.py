"""``Observed``: a batch of observations and what the learners computed at them, each once.

The training loop makes one per state ``s`` of its env rows; the manager, the options and their
initiation sets read it and fill it. An abstraction's ``[0, 1]^d`` view and a basis's features over
it are computed once per state however many learners share them (PinBall's manager, options and
initiation sets share one abstraction); an owner keeps its own results under its own key
(:meth:`memo`, e.g. the option set's initiation sets) and drops them when they change
(:meth:`forget`, e.g. after a refinement).
"""

from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor

from cst_torchrl._kernels import uses_kernels, view
from cst_torchrl._kernels.initiation import abstract

__all__ = ["Observed"]

_BY_ID: dict = {}     # (kind, id(a), id(b), dtype) -> key: the fast lookup
_BY_VALUE: dict = {}  # (kind, a, b, dtype) -> key: equal abstractions and bases share one
_KEPT: list = []      # the objects behind the ids, so that no id is reused while it is a key
_BOUNDS: dict = {}    # (unit key, D) -> numpy views of the abstraction's columns, low, span


def key(kind: str, a, b, dtype) -> int:
    """A small int naming what ``kind`` of ``a`` (an abstraction) and ``b`` (a basis or ``None``) in ``dtype``."""
    ident = (kind, id(a), id(b), dtype)
    k = _BY_ID.get(ident)
    if k is None:
        k = _BY_ID[ident] = _BY_VALUE.setdefault((kind, a, b, dtype), len(_BY_VALUE))
        _KEPT.append((a, b))
    return k


class Observed:
    """Observations ``obs [B, D]`` of env rows of runs ``run [B]`` (long) and ``kept``, what was
    computed at them: a dict from a key (:func:`key`, or an owner's own) to a tensor."""

    __slots__ = ("obs", "run", "kept", "_run_np", "_views")

    def __init__(self, obs: Tensor, run: Tensor):
        self.obs, self.run, self.kept, self._run_np, self._views = obs, run, {}, None, {}

    def np(self, t: Tensor):
        """The numpy view of ``t`` (a CPU tensor, e.g. the features this state keeps), made once."""
        v = self._views.get(id(t))
        if v is None or v[1] is not t:
            v = self._views[id(t)] = (view(t), t)
        return v[0]

    @property
    def run_np(self):
        """``run`` as a numpy view (for the kernels)."""
        if self._run_np is None:
            self._run_np = view(self.run)
        return self._run_np

    def memo(self, key, make: Callable[[], Tensor]) -> Tensor:
        """The value kept under ``key``, made by ``make()`` the first time."""
        v = self.kept.get(key)
        if v is None:
            v = self.kept[key] = make()
        return v

    def forget(self, key) -> None:
        self.kept.pop(key, None)

    def unit(self, abstraction, dtype: torch.dtype, backend: str = "auto") -> Tensor:
        """``abstraction(obs)`` in ``dtype`` (the observations cast first): ``[B, d]`` in ``[0, 1]``."""
        k = key("unit", abstraction, None, dtype)
        u = self.kept.get(k)
        if u is None:
            u = self.kept[k] = self._unit(k, abstraction, dtype, backend)
        return u

    def _unit(self, k: int, abstraction, dtype: torch.dtype, backend: str) -> Tensor:
        if not uses_kernels(backend, self.obs):
            return abstraction(self.obs.to(dtype))
        D = self.obs.shape[-1]
        bounds = _BOUNDS.get((k, D))
        if bounds is None:
            bounds = _BOUNDS[(k, D)] = tuple(view(t) for t in abstraction.bounds(dtype, columns_of=D))
        u = torch.empty(self.obs.shape[0], abstraction.dim, dtype=dtype)
        abstract(view(self.obs.contiguous()), *bounds, view(u))
        return u

    def features(self, abstraction, basis, dtype: torch.dtype, backend: str = "auto") -> Tensor:
        """``basis(abstraction(obs))`` in ``dtype``: ``[B, m]``
        (:func:`~cst_torchrl.basis.abstract_features`, the same numbers)."""
        k = key("features", abstraction, basis, dtype)
        v = self.kept.get(k)
        if v is None:
            v = self.kept[k] = basis(self.unit(abstraction, dtype, backend))
        return v
