"""The feature cache's integrity (``raea.train.features.cache_features``): a damaged entry is re-encoded,
never used; an entry written before sums sidecars existed is kept (checked by loading it) and gets its
sidecar; unchanged files are not hashed again."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import raea.train.features as features
from crash_synth import fake_encoder, flip_byte, truncate, write_dataset
from raea.datasets import open_dataset
from raea.train.features import SUMS_SUFFIX, cache_features


@pytest.fixture
def ds(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setenv("RAEA_CACHE", str(tmp_path / "raea-cache"))
    return open_dataset(write_dataset(tmp_path / "ds", ["drawer-open-v3"], 3, 8))


@pytest.fixture
def encodes(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """The episode indices :func:`cache_features` encodes (appended as it encodes them)."""
    seen: list[int] = []
    real = features._encode_episode

    def counting(dataset, i, encoder, cameras):  # noqa: ANN001, ANN202
        seen.append(i)
        return real(dataset, i, encoder, cameras)

    monkeypatch.setattr(features, "_encode_episode", counting)
    return seen


def _state(feats: list) -> list[dict]:
    return [{k: np.array(v) if isinstance(v, np.ndarray) else v for k, v in vars(f).items()} for f in feats]


def _same(a: list[dict], b: list[dict]) -> bool:
    return len(a) == len(b) and all(
        x.keys() == y.keys()
        and all(np.array_equal(x[k], y[k]) if isinstance(x[k], np.ndarray) else x[k] == y[k] for k in x)
        for x, y in zip(a, b, strict=True)
    )


def _run(ds, cache: Path, tokens: str = "spatial") -> list[dict]:  # noqa: ANN001
    return _state(cache_features(ds, fake_encoder(), list(ds.cameras), cache, tokens=tokens, progress=False))


def _folder(cache: Path) -> Path:
    (folder,) = [p for p in cache.iterdir() if p.is_dir()]
    return folder


def test_entries_get_a_sidecar_and_a_rerun_encodes_nothing(ds, tmp_path: Path, encodes: list[int]) -> None:
    clean = _run(ds, tmp_path / "c")
    assert encodes == [0, 1, 2]
    folder = _folder(tmp_path / "c")
    sums = json.loads((folder / f"ep-00001{SUMS_SUFFIX}").read_text())["files"]
    assert sorted(sums) == ["ep-00001.npz", "ep-00001.tokens.npy"]
    assert _same(_run(ds, tmp_path / "c"), clean) and encodes == [0, 1, 2]


@pytest.mark.parametrize("name", ["npz", "tokens.npy", "sums.json"])
@pytest.mark.parametrize("damage", [truncate, flip_byte])
def test_a_damaged_entry_is_reencoded(ds, tmp_path: Path, encodes: list[int], name: str, damage) -> None:  # noqa: ANN001
    clean = _run(ds, tmp_path / "c")
    damage(_folder(tmp_path / "c") / f"ep-00001.{name}")
    assert _same(_run(ds, tmp_path / "c"), clean)
    assert encodes == [0, 1, 2, 1]
    assert _same(_run(ds, tmp_path / "c"), clean) and encodes == [0, 1, 2, 1]  # repaired for good


def test_an_entry_without_a_sidecar_is_kept_and_back_filled(ds, tmp_path: Path, encodes: list[int]) -> None:
    clean = _run(ds, tmp_path / "c")
    folder = _folder(tmp_path / "c")
    for p in folder.glob(f"*{SUMS_SUFFIX}"):  # a cache written before sidecars existed
        p.unlink()
    assert _same(_run(ds, tmp_path / "c"), clean) and encodes == [0, 1, 2]  # nothing re-encoded
    assert len(list(folder.glob(f"*{SUMS_SUFFIX}"))) == 3  # back-filled
    flip_byte(folder / "ep-00002.tokens.npy")  # now recorded: damage is found
    assert _same(_run(ds, tmp_path / "c"), clean) and encodes == [0, 1, 2, 2]


@pytest.mark.parametrize("damage", ["truncate npz", "no tokens", "other shape"])
def test_an_unreadable_entry_without_a_sidecar_is_reencoded(
    ds, tmp_path: Path, encodes: list[int], damage: str
) -> None:
    clean = _run(ds, tmp_path / "c")
    folder = _folder(tmp_path / "c")
    for p in folder.glob(f"*{SUMS_SUFFIX}"):
        p.unlink()
    if damage == "truncate npz":
        truncate(folder / "ep-00000.npz")
    elif damage == "no tokens":
        (folder / "ep-00000.tokens.npy").unlink()
    else:
        np.save(folder / "ep-00000.tokens.npy", np.zeros((3, 1, 16, 1280), np.float16))
    assert _same(_run(ds, tmp_path / "c"), clean) and encodes == [0, 1, 2, 0]


def test_pooled_mode_checks_its_pooled_vectors(ds, tmp_path: Path, encodes: list[int]) -> None:
    clean = _run(ds, tmp_path / "c", tokens="pooled")
    folder = _folder(tmp_path / "c")
    assert not list(folder.glob("*.tokens.npy"))  # pooled mode stores no token maps
    pooled = folder / "ep-00001.pooled.npy"
    assert "ep-00001.pooled.npy" in json.loads((folder / f"ep-00001{SUMS_SUFFIX}").read_text())["files"]
    flip_byte(pooled, offset=pooled.stat().st_size - 3)  # a value, not the header
    assert _same(_run(ds, tmp_path / "c", tokens="pooled"), clean)
    assert encodes == [0, 1, 2]  # rewritten from the verified .npz, no encoding needed
    # the same cache in spatial mode: token maps are missing, so the entries are encoded
    spatial = _run(ds, tmp_path / "c")
    assert encodes == [0, 1, 2, 0, 1, 2] and len(spatial) == 3
    assert _same(_run(ds, tmp_path / "c", tokens="pooled"), clean) and encodes == [0, 1, 2, 0, 1, 2]


def test_unchanged_files_are_not_hashed_again(ds, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import raea.integrity

    _run(ds, tmp_path / "c")
    hashed: list[str] = []
    real = raea.integrity.sha256_file

    def counting(path, chunk: int = 1 << 22) -> str:  # noqa: ANN001
        hashed.append(Path(path).name)
        return real(path, chunk)

    monkeypatch.setattr(raea.integrity, "sha256_file", counting)
    monkeypatch.setattr(features, "sha256_file", counting)
    _run(ds, tmp_path / "c")
    assert hashed == []
