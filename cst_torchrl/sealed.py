"""Versioned, checksummed ``torch.save`` files that load with ``weights_only=True``.

A sealed file holds ``{"format", "version", "meta": JSON text, "tensors": {name: Tensor},
"sha256"}``; the digest covers the format, the version, the JSON and every tensor's name, dtype,
shape and bytes, so a flipped byte anywhere in the content is refused on load (``ValueError``
naming the file) instead of giving changed numbers. No code runs on load.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import torch
from torch import Tensor

__all__ = ["write_sealed", "read_sealed", "write_checkpoint", "read_checkpoint"]


def _digest(fmt: str, version: int, meta: str, tensors: dict[str, Tensor]) -> str:
    h = hashlib.sha256(f"{fmt}\0{version}\0{meta}".encode())
    for name in sorted(tensors):
        t = tensors[name].detach().cpu().contiguous()
        h.update(f"\0{name}\0{t.dtype}\0{tuple(t.shape)}\0".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def write_sealed(path: str | Path, fmt: str, version: int, meta: dict, tensors: dict[str, Tensor]) -> Path:
    """Write ``meta`` (JSON-able) and ``tensors`` (moved to the CPU) to ``path`` atomically."""
    path = Path(path)
    text = json.dumps(meta)
    tensors = {k: v.detach().cpu() for k, v in tensors.items()}
    payload = {"format": fmt, "version": version, "meta": text, "tensors": tensors,
               "sha256": _digest(fmt, version, text, tensors)}
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


def read_sealed(path: str | Path, fmt: str, version: int, what: str) -> tuple[dict, dict[str, Tensor]]:
    """``(meta, tensors)`` of a file written by :func:`write_sealed` with this ``fmt`` and
    ``version``; anything else (unreadable, truncated, foreign, another version, a failed
    checksum) is a ``ValueError`` of one line naming ``path`` and ``what`` it should be."""
    path = Path(path)
    try:
        payload = torch.load(path, weights_only=True, map_location="cpu")
    except FileNotFoundError:
        raise
    except Exception as e:  # noqa: BLE001 - anything unreadable is "not such a file"
        raise ValueError(f"{path}: not a readable {what} (truncated or corrupt: {type(e).__name__})") from None
    if not isinstance(payload, dict) or payload.get("format") != fmt:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise ValueError(f"{path}: not a {what} (format {found!r})")
    if payload.get("version") != version:
        raise ValueError(f"{path}: {what} version {payload.get('version')}, this cst-torchrl reads {version}")
    meta, tensors = payload.get("meta"), payload.get("tensors")
    if not isinstance(meta, str) or not isinstance(tensors, dict) or payload.get("sha256") != _digest(
            fmt, version, meta, tensors):
        raise ValueError(f"{path}: {what} fails its checksum (the file was changed or damaged)")
    return json.loads(meta), tensors


def _split(obj, name: str, tensors: dict):
    """``obj`` (nested dicts and lists of tensors and JSON values) as JSON, its tensors moved to ``tensors``."""
    if isinstance(obj, Tensor):
        tensors[name] = obj
        return {"tensor": name}
    if isinstance(obj, dict):
        return {"dict": [[k, _split(v, f"{name}/{k}", tensors)] for k, v in obj.items()]}
    if isinstance(obj, (list, tuple)):
        return {"list": [_split(v, f"{name}/{i}", tensors) for i, v in enumerate(obj)]}
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return {"value": obj}
    raise TypeError(f"{name}: a {type(obj).__name__} cannot go into a checkpoint")


def _join(meta, tensors: dict):
    if "tensor" in meta:
        return tensors[meta["tensor"]]
    if "dict" in meta:
        return {k: _join(v, tensors) for k, v in meta["dict"]}
    if "list" in meta:
        return [_join(v, tensors) for v in meta["list"]]
    return meta["value"]


def write_checkpoint(path: str | Path, state: dict, fmt: str, version: int) -> Path:
    """A nested ``state`` (dicts and lists of tensors, numbers, strings, ``None``) as a sealed file."""
    tensors: dict[str, Tensor] = {}
    return write_sealed(path, fmt, version, _split(state, "", tensors), tensors)


def read_checkpoint(path: str | Path, fmt: str, version: int, what: str) -> dict:
    """The ``state`` :func:`write_checkpoint` wrote (lists come back as lists); a damaged,
    foreign or other-version file is a ``ValueError`` of one line (:func:`read_sealed`)."""
    meta, tensors = read_sealed(path, fmt, version, what)
    try:
        return _join(meta, tensors)
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"{path}: not a {what} (its contents do not fit)") from None
