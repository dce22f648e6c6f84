"""The explicit choice between the torch path (the reference, and the one for CUDA) and the
compiled numba kernels of the changepoint code: no global switch, an argument per call."""

from __future__ import annotations

import torch

BACKENDS = ("auto", "torch", "numba")


def choose_backend(backend: str, device: torch.device | str, dtype: torch.dtype = torch.float64) -> str:
    """``"torch"`` or ``"numba"`` for work on ``device`` in ``dtype``: ``"auto"`` takes numba for
    float64 on the CPU and torch otherwise; ``"numba"`` elsewhere is refused."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    cpu64 = torch.device(device).type == "cpu" and dtype == torch.float64
    if backend == "numba" and not cpu64:
        raise ValueError(f"backend='numba' computes in float64 on the CPU, not {dtype} on {device}")
    if backend == "auto":
        return "numba" if cpu64 else "torch"
    return backend
