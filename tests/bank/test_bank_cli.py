"""``raea bank build / info / verify / query`` end to end on LeRobot datasets written by the store.

The fast tests swap the CLI's encoder loader for the deterministic test encoder; the slow one runs the
real encoders (all-MiniLM-L6-v2, EfficientNet-Lite0).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from bank_synth import CAMS, EMB, EMB2, SIZE, fake_encoder, make_episode

from raea.bank import MemoryBank
from raea.bank import commands as bank_commands
from raea.cli import main
from raea.datasets import LeRobotWriter

PROG = "raea bank"


def write_dataset(
    root: Path, tasks: list[str], per_task: int, source: str, emb=EMB, cams: tuple[str, ...] = CAMS
) -> Path:
    with LeRobotWriter(
        root,
        embodiment=emb,
        fps=80.0,
        robot_type="toy",
        source=source,
        cameras={c: (SIZE, SIZE) for c in cams},
    ) as w:
        for t in tasks:
            for k in range(per_task):
                w.add_episode(make_episode(t, k, T=12, source=source, emb=emb, cams=cams))
    return root


@pytest.fixture(scope="module")
def datasets(tmp_path_factory) -> tuple[Path, Path]:
    base = tmp_path_factory.mktemp("ds")
    a = write_dataset(base / "a", ["drawer-open-v3", "button-press-topdown-v3"], 2, "synth-a")
    b = write_dataset(base / "b", ["hammer-v3"], 2, "synth-b")
    return a, b


@pytest.fixture
def fake_loader(monkeypatch):
    monkeypatch.setattr(
        bank_commands, "_encoders", lambda identity, dim=0, seed=0, state_dim=None: fake_encoder()
    )


def test_build_two_sources_info_verify_query(datasets, tmp_path, fake_loader, capsys):
    a, b = datasets
    bank = tmp_path / "bank"
    argv = [
        "build",
        "--source",
        str(a),
        "--source",
        str(b),
        "--out",
        str(bank),
        "--stride",
        "4",
        "--no-progress",
    ]
    assert main(["bank", *argv]) == 0
    m = MemoryBank.open(bank).manifest
    assert set(m["sources"]) == {"synth-a", "synth-b"} and m["counts"]["episodes"] == 6
    assert m["stride"] == 4 and m["cameras"] == list(CAMS)
    assert set(m["sources"]["synth-a"]["datasets"]) == {str(a.resolve())}  # fingerprint per dataset
    assert main(["bank", "verify", "--bank", str(bank), "--no-progress"]) == 0
    capsys.readouterr()
    q = ["query", "--bank", str(bank), "--text", "do the hammer-v3 task", "--k", "2", "--no-diversity"]
    assert main(["bank", *q]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 3 and "task" in lines[0]  # header + one line per result (2 fragments hold the text)
    assert all("hammer-v3" in ln and "synth-b" in ln and "toy-arm" in ln for ln in lines[1:])
    assert float(lines[1].split()[1]) >= float(lines[2].split()[1])  # ranked by score
    excl = ["query", "--bank", str(bank), "--text", "do the hammer-v3 task", "--exclude-task", "hammer-v3"]
    assert main(["bank", *excl]) == 0
    assert "hammer-v3" not in capsys.readouterr().out  # the leakage guard


def test_a_bank_of_two_robots_with_their_own_cameras(datasets, tmp_path, fake_loader, capsys):
    a, _ = datasets
    other = write_dataset(tmp_path / "f", ["hammer-v3"], 2, "franka", emb=EMB2, cams=("front",))
    bank = tmp_path / "bank"
    assert main(["bank", "build", "--source", str(a), "--source", str(other), "--out", str(bank)]) == 0
    capsys.readouterr()
    assert main(["bank", "info", "--bank", str(bank)]) == 0
    info = capsys.readouterr().out
    assert f"embodiment  toy-arm: 4 fragments, cameras {', '.join(CAMS)}" in info
    assert "embodiment  toy-arm-2: 2 fragments, cameras front" in info
    q = [
        "query",
        "--bank",
        str(bank),
        "--text",
        "do the hammer-v3 task",
        "--k",
        "3",
        "--no-diversity",
        "--embodiment",
        "toy-arm",
    ]
    assert main(["bank", *q]) == 0
    rows = capsys.readouterr().out.strip().splitlines()[1:]
    assert len(rows) == 3 and all(" toy-arm " in r and "synth-a" in r for r in rows)
    assert main(["bank", *q[:-1], "toy-arm-3"]) == 2
    assert "embodiments not in the bank: 'toy-arm-3'" in capsys.readouterr().err


def test_build_resumes_and_appends_without_duplicates(datasets, tmp_path, fake_loader):
    a, b = datasets
    bank = tmp_path / "bank"
    assert main(["bank", "build", "--source", str(a), "--out", str(bank), "--no-progress"]) == 0
    n_a = len(MemoryBank.open(bank))
    assert main(["bank", "build", "--source", str(a), "--out", str(bank), "--no-progress"]) == 0
    assert len(MemoryBank.open(bank)) == n_a  # rerun: nothing added
    argv = ["build", "--source", str(a), "--source", str(b), "--out", str(bank), "--no-progress"]
    assert main(["bank", *argv]) == 0
    assert len(MemoryBank.open(bank)) == n_a + n_a // 2  # b's 2 episodes added; a's 4 not again
    argv = ["build", "--source", str(b), "--out", str(bank), "--stride", "3", "--no-progress"]
    assert main(["bank", *argv]) == 2  # other fragment parameters: refused


def test_user_errors_name_the_value(tmp_path, capsys):
    assert main(["bank", "build", "--source", str(tmp_path / "nope"), "--out", str(tmp_path / "b")]) == 2
    assert "nope" in capsys.readouterr().err
    assert main(["bank", "query", "--bank", str(tmp_path)]) == 2
    assert "--text, --image or --audio" in capsys.readouterr().err
    assert main(["bank", "info", "--bank", str(tmp_path)]) == 2
    assert "not a memory bank" in capsys.readouterr().err


@pytest.mark.slow
def test_real_encoders_end_to_end(datasets, tmp_path):
    """The installed ``raea`` command with the real encoders: build, verify, query by text and image."""
    a, b = datasets
    bank = tmp_path / "bank"
    raea = [sys.executable, "-m", "raea.cli", "bank"]
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    run = lambda *args: subprocess.run([*raea, *args], capture_output=True, text=True, env=env, timeout=600)  # noqa: E731
    r = run("build", "--source", str(a), "--source", str(b), "--out", str(bank), "--no-progress")
    assert r.returncode == 0, r.stderr
    assert run("verify", "--bank", str(bank), "--no-progress").returncode == 0
    r = run("query", "--bank", str(bank), "--text", "do the hammer-v3 task", "--k", "2")
    assert r.returncode == 0 and "hammer-v3" in r.stdout.splitlines()[1], r.stdout + r.stderr
    from PIL import Image

    frame = make_episode("drawer-open-v3", 0, T=12).images["corner"][5]
    Image.fromarray(frame).save(tmp_path / "q.png")
    r = run("query", "--bank", str(bank), "--image", str(tmp_path / "q.png"), "--k", "1")
    assert r.returncode == 0 and "drawer-open-v3" in r.stdout.splitlines()[1], r.stdout + r.stderr
    vecs = np.load(bank / "vectors.npy", mmap_mode="r")
    assert np.allclose(np.linalg.norm(vecs, axis=1), 1, atol=1e-4)
    if shutil.which("espeak-ng"):
        subprocess.run(["espeak-ng", "-w", str(tmp_path / "q.wav"), "do the hammer task"], check=True)
        r = run("query", "--bank", str(bank), "--audio", str(tmp_path / "q.wav"), "--k", "1")
        assert r.returncode == 0 and "transcript" in r.stdout, r.stdout + r.stderr
