"""The changepoint code's choice between its torch path (the reference, and the one for CUDA) and
its compiled kernels, per call (the backends of :mod:`cst_torchrl._kernels`)."""

from __future__ import annotations

import torch

from cst_torchrl._kernels import check_backend


def choose_backend(backend: str, device: torch.device | str, dtype: torch.dtype = torch.float64) -> str:
    """``"torch"`` or ``"numba"`` for work on ``device`` in ``dtype``: ``"auto"`` takes numba for
    float64 on the CPU and torch otherwise; ``"numba"`` elsewhere is refused."""
    check_backend(backend)
    cpu64 = torch.device(device).type == "cpu" and dtype == torch.float64
    if backend == "numba" and not cpu64:
        raise ValueError(f"backend='numba' computes in float64 on the CPU, not {dtype} on {device}")
    if backend == "auto":
        return "numba" if cpu64 else "torch"
    return backend
