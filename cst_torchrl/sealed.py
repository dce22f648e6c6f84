"""Versioned, checksummed ``torch.save`` files that load with ``weights_only=True``.

A sealed file holds ``{"format", "version", "meta": JSON text, "tensors": {name: Tensor},
"sha256"}``; the digest covers the format, the version, the JSON and every tensor's name, dtype,
shape and bytes, so a flipped byte anywhere in the content is refused on load (``ValueError``
naming the file) instead of giving changed numbers. No code runs on load.

A checkpoint (:func:`write_checkpoint`, :func:`read_checkpoint`) holds a nested dict of tensors
and plain values as such a payload (tensors under their ``/``-joined keys, the rest as JSON),
framed by a digest of the whole serialized payload: the zip container's own headers and padding
are not in the content digest, so only the frame refuses a flipped byte anywhere in the file.
"""

from __future__ import annotations

import hashlib
import io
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


def _payload(fmt: str, version: int, meta: dict, tensors: dict[str, Tensor]) -> dict:
    text = json.dumps(meta)
    tensors = {k: v.detach().cpu() for k, v in tensors.items()}
    return {"format": fmt, "version": version, "meta": text, "tensors": tensors,
            "sha256": _digest(fmt, version, text, tensors)}


def _replace(path: Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (a temporary file beside it, then ``os.replace``)."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def write_sealed(path: str | Path, fmt: str, version: int, meta: dict, tensors: dict[str, Tensor]) -> Path:
    """Write ``meta`` (JSON-able) and ``tensors`` (moved to the CPU) to ``path`` atomically."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(_payload(fmt, version, meta, tensors), tmp)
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
    return _open(payload, path, fmt, version, what)


def _open(payload, path: Path, fmt: str, version: int, what: str) -> tuple[dict, dict[str, Tensor]]:
    """``(meta, tensors)`` of a loaded payload, checked: its format, version and checksum."""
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


_FRAME = b"cst-torchrl checkpoint sha256="
_HEAD = len(_FRAME) + 64 + 1  # the frame, the hex digest of the rest, a newline


def _flatten(x, key: list[str], tensors: dict[str, Tensor]):
    """``x`` as a tagged JSON node; its tensors (compact CPU copies) into ``tensors`` under ``key``."""
    where = "/".join(key)
    if isinstance(x, Tensor):
        tensors[where] = x.detach().cpu().clone()  # a view's copy: no unused storage in the file
        return {"tensor": where}
    if isinstance(x, dict):
        bad = [k for k in x if not isinstance(k, str) or "/" in k]
        if bad:
            raise TypeError(f"state key {where}/{bad[0]!r}: keys are strings without '/'")
        return {"dict": {k: _flatten(v, [*key, k], tensors) for k, v in x.items()}}
    if isinstance(x, (list, tuple)):
        items = [_flatten(v, [*key, str(i)], tensors) for i, v in enumerate(x)]
        return {"list" if isinstance(x, list) else "tuple": items}
    if x is None or isinstance(x, (bool, int, float, str)):
        return {"value": x}
    raise TypeError(f"state value {where or '/'}: a checkpoint holds no {type(x).__name__}")


def _unflatten(node: dict, tensors: dict[str, Tensor]):
    (tag, x), = node.items()
    if tag == "tensor":
        return tensors[x]
    if tag == "dict":
        return {k: _unflatten(v, tensors) for k, v in x.items()}
    if tag in ("list", "tuple"):
        items = [_unflatten(v, tensors) for v in x]
        return items if tag == "list" else tuple(items)
    return x


def write_checkpoint(path: str | Path, state: dict, format: str, version: int) -> Path:
    """Write the nested dict ``state`` (of dicts with string keys, lists, tuples, tensors, e.g.
    ``torch.Generator.get_state()``, and ``None``, bools, ints, floats, strings) to ``path``
    atomically, as a ``format`` file of ``version`` that :func:`read_checkpoint` rebuilds exactly."""
    if not isinstance(state, dict):
        raise TypeError(f"a checkpoint's state is a dict, not a {type(state).__name__}")
    tensors: dict[str, Tensor] = {}
    meta = {"state": _flatten(state, [], tensors)}
    buf = io.BytesIO()
    torch.save(_payload(format, version, meta, tensors), buf)
    body = buf.getvalue()
    return _replace(Path(path), _FRAME + hashlib.sha256(body).hexdigest().encode() + b"\n" + body)


def read_checkpoint(path: str | Path, format: str, version: int) -> dict:
    """The state written by :func:`write_checkpoint` to ``path`` as ``format`` of ``version``; a
    file of another format or version, truncated, or with any byte changed is a ``ValueError`` of
    one line naming ``path``."""
    path = Path(path)
    raw, what = path.read_bytes(), f"{format} checkpoint"
    if not raw.startswith(_FRAME):
        kind = "truncated" if _FRAME.startswith(raw) else "no checkpoint frame"
        raise ValueError(f"{path}: not a {what} ({kind})")
    body = raw[_HEAD:]
    if len(raw) < _HEAD or raw[_HEAD - 1:_HEAD] != b"\n" or raw[len(_FRAME):_HEAD - 1] != hashlib.sha256(
            body).hexdigest().encode():
        raise ValueError(f"{path}: {what} fails its checksum (truncated, changed or damaged)")
    try:
        payload = torch.load(io.BytesIO(body), weights_only=True, map_location="cpu")
    except Exception as e:  # noqa: BLE001 - a sound frame around a body torch cannot read
        raise ValueError(f"{path}: not a readable {what} ({type(e).__name__})") from None
    meta, tensors = _open(payload, path, format, version, what)
    return _unflatten(meta["state"], tensors)
