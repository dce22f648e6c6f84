"""Sealed checkpoints: a nested state rebuilt exactly, and any damage to the file refused in one line."""

import math

import pytest
import torch

from cst_torchrl.sealed import read_checkpoint, write_checkpoint

FMT, VERSION = "cst-torchrl/test-checkpoint", 3


def state():
    g = torch.Generator().manual_seed(7)
    big = torch.arange(1000, dtype=torch.float64)
    return {
        "empty": {}, "none": None, "flag": True, "count": 2**40, "rate": 0.1, "nan": math.nan, "name": "run/0",
        "steps": torch.tensor([3, -1, 2**62], dtype=torch.int64),
        "done": torch.tensor([[True, False], [False, True]]),
        "weights": torch.randn(2, 3, dtype=torch.float64, generator=g),
        "scalar": torch.tensor(1.5, dtype=torch.float32), "nothing": torch.zeros(0, 4),
        "view": big[10:13],  # a view: only its own three numbers are kept
        "nested": {"lists": [1, [2.5, "x", [None, False]], {"t": torch.ones(2, dtype=torch.int64)}, []],
                   "pair": (1, torch.tensor([7]))},
        "generator": g.get_state(),
    }


def same(a, b) -> bool:
    """Equal values of equal types all the way down (NaN equal to NaN, tensors by dtype, shape, bits)."""
    if type(a) is not type(b):
        return False
    if isinstance(a, torch.Tensor):
        return a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b)
    if isinstance(a, dict):
        return list(a) == list(b) and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    return a == b or (isinstance(a, float) and math.isnan(a) and math.isnan(b))


def test_a_nested_state_comes_back_exactly(tmp_path):
    s = state()
    path = write_checkpoint(tmp_path / "run.ckpt", s, FMT, VERSION)
    back = read_checkpoint(path, FMT, VERSION)
    assert same(back, s) and not same(back, {**s, "count": 2**40 + 1})
    assert not (tmp_path / "run.ckpt.tmp").exists()
    g = torch.Generator()
    g.set_state(back["generator"])  # the generator goes on where it stopped
    h = torch.Generator().manual_seed(7)
    torch.randn(2, 3, dtype=torch.float64, generator=h)
    assert torch.equal(torch.rand(5, generator=g), torch.rand(5, generator=h))
    compact = write_checkpoint(tmp_path / "compact.ckpt", {**s, "view": s["view"].clone()}, FMT, VERSION)
    assert path.stat().st_size == compact.stat().st_size  # the view's base is not in the file


def test_values_a_checkpoint_cannot_hold_are_refused(tmp_path):
    with pytest.raises(TypeError, match="nested/0: a checkpoint holds no set"):
        write_checkpoint(tmp_path / "c", {"nested": [{1, 2}]}, FMT, VERSION)
    with pytest.raises(TypeError, match="keys are strings without '/'"):
        write_checkpoint(tmp_path / "c", {"a/b": 1}, FMT, VERSION)
    assert not (tmp_path / "c").exists()


def refused(path, message=None) -> str:
    with pytest.raises(ValueError, match=message) as e:
        read_checkpoint(path, FMT, VERSION)
    text = str(e.value)
    assert len(text.splitlines()) == 1 and text.startswith(str(path)), text
    return text


def test_another_format_or_version_is_refused(tmp_path):
    path = write_checkpoint(tmp_path / "c", {"x": torch.ones(2)}, FMT, VERSION)
    with pytest.raises(ValueError, match=r"not a other checkpoint \(format"):
        read_checkpoint(path, "other", VERSION)
    with pytest.raises(ValueError, match="version 3, this cst-torchrl reads 4"):
        read_checkpoint(path, FMT, 4)
    torch.save({"x": torch.ones(2)}, tmp_path / "plain.pt")  # a torch.save file, not a checkpoint
    refused(tmp_path / "plain.pt", "no checkpoint frame")


def test_a_truncated_file_is_refused(tmp_path):
    raw = write_checkpoint(tmp_path / "c", state(), FMT, VERSION).read_bytes()
    for n in (0, 10, 40, 95, 96, len(raw) // 2, len(raw) - 1):
        (tmp_path / "t").write_bytes(raw[:n])
        refused(tmp_path / "t")


def test_one_flipped_byte_anywhere_is_refused(tmp_path):
    s = {"w": torch.randn(3, dtype=torch.float64), "step": 12, "log": [1.0, None]}
    raw = write_checkpoint(tmp_path / "c", s, FMT, VERSION).read_bytes()
    bad = tmp_path / "bad"
    for i in range(len(raw)):  # every byte: the frame, the zip headers and padding, the pickle, the data
        damaged = bytearray(raw)
        damaged[i] ^= 0x10
        bad.write_bytes(bytes(damaged))
        refused(bad)
