"""``verify`` catches every kind of corruption and names the file; the CLI exits non-zero."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from bank_synth import fake_encoder, toy_source

from raea.bank import BankError, BuildConfig, MemoryBank, build_bank, verify_bank
from raea.bank.manifest import vectors_shape
from raea.cli import main


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("clean") / "bank"
    cfg = BuildConfig(fragment_length=4, stride=2, commit_every=10)
    build_bank(root, [("toy", toy_source(per_task=2, T=10))], fake_encoder(), cfg, progress=False)
    return root


@pytest.fixture
def bank(clean, tmp_path) -> Path:
    shutil.copytree(clean, tmp_path / "bank")
    return tmp_path / "bank"


def flip_byte(path: Path, offset: int) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= 0xFF
    path.write_bytes(bytes(data))


def test_clean_bank_verifies(clean, capsys):
    assert verify_bank(clean, progress=False) == []
    assert main(["bank", *["verify", "--bank", str(clean), "--no-progress"]]) == 0
    assert "OK" in capsys.readouterr().out


def test_corrupted_vector_file_is_caught(bank, capsys):
    (_, dim), offset = vectors_shape(bank / "vectors.npy")
    flip_byte(bank / "vectors.npy", offset + 4 * dim * 5 + 2)  # one byte of row 5
    problems = verify_bank(bank, progress=False)
    assert problems and all("vectors.npy" in p for p in problems)
    assert any("rows 0.." in p and "checksum" in p for p in problems)
    assert main(["bank", *["verify", "--bank", str(bank), "--no-progress"]]) == 1
    assert "vectors.npy" in capsys.readouterr().out


def test_truncated_vector_file_is_caught(bank):
    (_, dim), offset = vectors_shape(bank / "vectors.npy")
    with open(bank / "vectors.npy", "r+b") as f:
        f.truncate(offset + 4 * dim * 3)
    assert any("vectors.npy" in p and "truncated" in p for p in verify_bank(bank, progress=False))
    with pytest.raises(BankError, match="truncated"):
        MemoryBank.open(bank)


def test_corrupted_segment_is_caught(bank):
    seg = sorted((bank / "segments").glob("*.parquet"))[1]
    flip_byte(seg, seg.stat().st_size // 2)
    problems = verify_bank(bank, progress=False)
    assert any(seg.name in p and "checksum" in p for p in problems), problems


def test_missing_segment_and_index_are_caught(bank):
    m = json.loads((bank / "manifest.json").read_text())
    (bank / m["segments"][0]["file"]).unlink()
    (bank / m["index"]["file"]).unlink()
    problems = verify_bank(bank, progress=False)
    assert any("seg-000000.parquet: missing" in p for p in problems)
    assert any(m["index"]["file"] in p and "missing" in p for p in problems)


def test_corrupted_index_is_caught(bank):
    m = json.loads((bank / "manifest.json").read_text())
    flip_byte(bank / m["index"]["file"], 100)
    assert any(m["index"]["file"] in p for p in verify_bank(bank, progress=False))


@pytest.mark.parametrize("how", ["edit", "garbage", "truncate"])
def test_corrupted_manifest_is_caught(bank, how):
    path = bank / "manifest.json"
    if how == "edit":  # a plausible edit: still valid JSON, but the self-checksum no longer matches
        m = json.loads(path.read_text())
        m["counts"]["fragments"] += 1
        path.write_text(json.dumps(m))
    elif how == "garbage":
        path.write_bytes(b"\x00\xffnot json")
    else:
        path.write_text(path.read_text()[:50])
    problems = verify_bank(bank, progress=False)
    assert len(problems) == 1 and "manifest.json" in problems[0]
    with pytest.raises(BankError, match="manifest.json"):
        MemoryBank.open(bank)


def test_info_cli(clean, capsys):
    assert main(["bank", *["info", "--bank", str(clean)]]) == 0
    out = capsys.readouterr().out
    assert "hammer-v3" in out and "toy-arm" in out and "text:fake-hash:v1" in out
    assert main(["bank", "info", "--bank", str(clean / "nope")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert np.isfinite(MemoryBank.open(clean).vectors).all()
