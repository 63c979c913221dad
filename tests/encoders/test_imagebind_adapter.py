"""The optional ImageBind adapter: checkpoint validation and loading on a tiny module, and a clear
error where the ImageBind package (which needs torchvision) is unavailable."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from raea.encoders import EncoderError
from raea.encoders.imagebind import load_checkpoint, load_imagebind, validate_state_dict


def tiny(seed: int = 0):
    import torch

    torch.manual_seed(seed)
    return torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.ReLU(), torch.nn.Linear(8, 3))


def test_state_dict_validation_names_missing_unexpected_and_mismatched() -> None:
    import torch

    expected = tiny().state_dict()
    validate_state_dict(expected, dict(expected), "ok.pth")
    bad = dict(expected)
    del bad["0.bias"]
    bad["extra.weight"] = torch.zeros(2)
    bad["2.weight"] = torch.zeros(5, 8)
    with pytest.raises(EncoderError) as err:
        validate_state_dict(expected, bad, "bad.pth")
    msg = str(err.value)
    assert "'bad.pth'" in msg and "1 missing: ['0.bias']" in msg and "1 unexpected: ['extra.weight']" in msg
    assert "2.weight: checkpoint (5, 8) vs model (3, 8)" in msg


def test_load_checkpoint_round_trips_outputs_exactly(tmp_path: Path) -> None:
    import torch

    src, dst = tiny(0), tiny(1)
    x = torch.randn(5, 4)
    torch.save({"model": src.state_dict()}, tmp_path / "ckpt.pth")  # wrapped, as some releases ship it
    sha = load_checkpoint(dst, tmp_path / "ckpt.pth")
    assert len(sha) == 64
    with torch.inference_mode():
        np.testing.assert_array_equal(dst(x).numpy(), src(x).numpy())
    assert not any(p.requires_grad for p in dst.parameters())
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(EncoderError, match="could not read checkpoint"):
        load_checkpoint(dst, tmp_path / "junk.pth")


def test_unavailable_imagebind_gives_a_clear_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(EncoderError, match="does not exist"):
        load_imagebind(tmp_path / "imagebind_huge.pth")
    (tmp_path / "imagebind_huge.pth").write_bytes(b"x")
    monkeypatch.setitem(sys.modules, "imagebind", None)  # makes `import imagebind` fail here
    with pytest.raises(EncoderError, match="imagebind-unofficial"):
        load_imagebind(tmp_path / "imagebind_huge.pth")
