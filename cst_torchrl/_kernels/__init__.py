"""Compiled CPU kernels (numba) of the learners' small sequential work, one module per owner.

Each kernel implements one rule of its owner (named in its docstring) and nothing else; the owner
calls it on CPU tensors through zero-copy numpy views (:func:`view`) where its ``backend`` says so
(:func:`uses_kernels`) and otherwise takes its torch path, the plain reference the tests compare
against and the path on other devices. Compiled on first use (``cache=True``).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

__all__ = ["BACKENDS", "KernelModule", "view", "flat", "uses_kernels", "check_backend", "set_backend"]

#: ``"auto"``: the kernels on CPU tensors, torch elsewhere; ``"torch"``: torch everywhere;
#: ``"numba"``: the kernels (CPU tensors only).
BACKENDS = ("auto", "torch", "numba")


def check_backend(backend: str) -> str:
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    return backend


def uses_kernels(backend: str, t: Tensor) -> bool:
    """Whether work on ``t`` goes through the kernels under ``backend`` (:data:`BACKENDS`)."""
    if backend == "torch":
        return False
    if t.device.type == "cpu":
        return True
    if backend == "numba":
        raise ValueError(f"backend 'numba' runs on the CPU only, the tensors are on {t.device}")
    return False


def set_backend(module: nn.Module, backend: str) -> nn.Module:
    """Set ``backend`` on ``module`` and every submodule that has one (the learners); returns ``module``."""
    check_backend(backend)
    for m in module.modules():
        if hasattr(m, "backend"):
            m.backend = backend
    return module


def flat(t: Tensor, dtype: torch.dtype) -> Tensor:
    """``t`` as a contiguous 1-D tensor of ``dtype`` (itself when it already is one)."""
    if t.dtype == dtype and t.dim() == 1 and t.is_contiguous():
        return t
    return t.reshape(-1).to(dtype).contiguous()


#: ``view(t)``: a zero-copy numpy view of a CPU tensor that needs no gradient (writes go through
#: to ``t``); ``Tensor.numpy`` itself, called per step on the per-step tensors (no wrapper's frame).
view = Tensor.numpy


class KernelModule(nn.Module):
    """A learner whose rules may run as kernels: its ``backend`` (set by the subclass) and numpy
    views of its persistent tensors (:meth:`np`), made once and dropped when its tensors are
    replaced (``.to()``, ``_apply``) or re-registered (:meth:`drop_views`)."""

    backend: str

    def np(self, name: str, shape: tuple | None = None) -> np.ndarray:
        """The numpy view of attribute ``name`` (a CPU tensor updated only in place), reshaped to ``shape``."""
        cache = self.__dict__.setdefault("_np_views", {})
        v = cache.get((name, shape))
        if v is None:
            v = view(getattr(self, name))
            v = cache[(name, shape)] = v if shape is None else v.reshape(shape)
        return v

    def drop_views(self) -> None:
        self.__dict__.pop("_np_views", None)

    def _apply(self, fn, *args, **kwargs):
        self.drop_views()
        return super()._apply(fn, *args, **kwargs)
