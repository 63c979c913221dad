"""``raea data info`` and ``raea data verify`` through the real CLI entry point."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from store_synth import make_episode, writer_kwargs

from raea.cli import main
from raea.datasets import LeRobotWriter


@pytest.fixture()
def ds_root(tmp_path: Path) -> Path:
    root = tmp_path / "ds"
    with LeRobotWriter(root, **writer_kwargs()) as w:
        w.add_episode(make_episode(0, T=6))
        w.add_episode(make_episode(1, T=5, task="door-open-v3"))
    return root


def test_info_prints_version_counts_tasks_cameras_features(
    ds_root: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["data", "info", str(ds_root)]) == 0
    out = capsys.readouterr().out
    assert "version   v3.0   fps 80.0" in out
    assert "episodes  2   frames 11   tasks 2" in out
    assert "cameras   corner, topview" in out
    assert "door-open-v3 instruction" in out
    assert "observation.images.corner" in out and "observation.pointcloud" in out
    assert main(["data", "info", str(ds_root), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert (s["episodes"], s["frames"], s["cameras"], s["raea"]) == (2, 11, ["corner", "topview"], True)


def test_verify_ok_then_reports_each_kind_of_damage(
    ds_root: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["data", "verify", str(ds_root), "--no-progress"]) == 0
    assert "OK" in capsys.readouterr().out
    video = ds_root / "videos/observation.images.topview/chunk-000/file-001.mp4"
    video.write_bytes(b"\0" * 100)
    info = json.loads((ds_root / "meta/info.json").read_text())
    info["total_frames"] = 99
    (ds_root / "meta/info.json").write_text(json.dumps(info))
    (ds_root / "data/chunk-000/file-007.parquet").write_bytes(b"stray")
    assert main(["data", "verify", str(ds_root), "--no-progress"]) == 1
    out = capsys.readouterr().out
    assert "episode 1:" in out and "file-001.mp4: cannot decode video" in out
    assert "total_frames is 99 but the metadata holds 11" in out
    assert "file-007.parquet: no episode references this file" in out


def test_errors_are_messages_not_tracebacks(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["data", "info", str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err
    assert "missing" in err and "does not exist" in err and "Traceback" not in err
    (tmp_path / "empty").mkdir()
    assert main(["data", "verify", str(tmp_path / "empty"), "--no-progress"]) == 2
    assert "holds no dataset" in capsys.readouterr().err
