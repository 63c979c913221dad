"""One CLI convention for every command: a user's mistake ends in one or two lines naming the value, exit 2.

Each case runs ``raea ...`` in this process and checks the exit status, that no traceback was printed, that
the message is short, and that it names the offending value. ``--help`` works for every command.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from raea.cli import COMMANDS, main

GROUPS = {
    "data": ("info", "verify"),
    "bank": ("build", "add", "info", "verify", "query"),
    "baseline": ("mlp", "vinn", "play"),
}


def _help_argv() -> list[list[str]]:
    out = []
    for name in COMMANDS:
        if name in GROUPS:
            out += [[name, sub, "--help"] for sub in GROUPS[name]]
        out.append(
            [name, "--help"]
            if name not in ("collect", "eval", "reproduce")
            else [name, "metaworld", "--help"]
        )
    return [*out, ["reproduce", "metaworld-generalist", "--help"]]


@pytest.mark.parametrize("argv", _help_argv(), ids=lambda a: " ".join(a[:-1]))
def test_every_command_has_help(argv, capsys) -> None:
    assert main(argv) == 0
    assert "usage" in capsys.readouterr().out.lower()


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> dict[str, Path]:
    """A file, an empty folder, a tiny dataset, an empty dataset and a run folder to point commands at."""
    from raea.datasets import LeRobotWriter
    from raea.schema import EmbodimentSpec, Episode

    root = tmp_path_factory.mktemp("cli")
    (root / "file.txt").write_text("not a folder")
    (root / "empty").mkdir()
    emb = EmbodimentSpec("toy", ("a", "b"), ("p", "q"))
    rng = np.random.default_rng(0)
    with LeRobotWriter(
        root / "ds", embodiment=emb, fps=10.0, robot_type="toy", source="toy", cameras={"c": (32, 32)}
    ) as w:
        w.add_episode(
            Episode(
                "toy",
                emb,
                "t/0",
                "t",
                ["do it"],
                {"c": rng.integers(0, 255, (4, 32, 32, 3), np.uint8)},
                np.zeros((4, 2), np.float32),
                np.zeros((4, 2), np.float32),
                fps=10.0,
            )
        )
    with LeRobotWriter(
        root / "ds-empty", embodiment=emb, fps=10.0, robot_type="toy", source="toy", cameras={"c": (32, 32)}
    ):
        pass
    (root / "run").mkdir()
    (root / "run" / "config.json").write_text(
        json.dumps({"policy_type": "expert", "cameras": [], "image_size": 64})
    )
    (root / "bad-run").mkdir()
    (root / "bad-run" / "config.json").write_text("{not json")
    (root / "raea-run").mkdir()
    (root / "raea-run" / "config.json").write_text(
        json.dumps({"policy_type": "raea", "schema_version": 1, "suite": "metaworld"})
    )
    (root / "newer-run").mkdir()
    (root / "newer-run" / "config.json").write_text(
        json.dumps({"policy_type": "expert", "schema_version": 99})
    )
    names = ("empty", "ds", "ds-empty", "run", "bad-run", "raea-run", "newer-run")
    return {k: root / k for k in names} | {"root": root, "file": root / "file.txt"}


CASES = [
    # (argv with {placeholders}, a word the message must contain)
    (["collect", "metawrld", "--tasks", "x", "--out", "{root}/o"], "metawrld"),
    (["collect", "metaworld", "--tasks", "drawer-opn-v3", "--out", "{root}/o"], "drawer-opn-v3"),
    (["collect", "metaworld", "--tasks", "", "--out", "{root}/o"], "no tasks"),
    (["collect", "metaworld", "--tasks", "reach-v3", "--out", "{file}"], "file.txt"),
    (["collect", "metaworld", "--tasks", "reach-v3", "--out", "{root}/o", "--episodes", "0"], "--episodes"),
    (["collect", "metaworld", "--tasks", "reach-v3", "--out", "{root}/o", "--size", "4"], "--size"),
    (["collect", "metaworld", "--tasks", "reach-v3", "--out", "{root}/o", "--cameras", ""], "no cameras"),
    (["collect", "metaworld", "--tasks", "reach-v3", "--out", "{root}/o", "--workers", "1000"], "--workers"),
    (["data", "info", "{root}/missing"], "missing"),
    (["data", "info", "{file}"], "file.txt"),
    (["data", "info", "{empty}"], "empty"),
    (["data", "verify", "{empty}"], "holds no dataset"),
    (["bank", "build", "--source", "{root}/missing", "--out", "{root}/b"], "missing"),
    (["bank", "build", "--source", "{file}", "--out", "{root}/b"], "file.txt"),
    (["bank", "build", "--source", "{empty}", "--out", "{root}/b"], "empty"),
    (["bank", "build", "--source", "{ds}", "--out", "{root}/b", "--stride", "0"], "--stride"),
    (["bank", "build", "--source", "{ds}", "--out", "{file}"], "file.txt"),
    (["bank", "info", "--bank", "{root}/missing"], "missing"),
    (["bank", "info", "--bank", "{empty}"], "not a memory bank"),
    (["bank", "verify", "--bank", "{empty}"], "not a memory bank"),
    (["bank", "query", "--bank", "{empty}", "--text", "hi"], "not a memory bank"),
    (["bank", "query", "--bank", "{empty}", "--text", "hi", "--k", "0"], "--k"),
    (["bank", "query", "--bank", "{empty}", "--text", "hi", "--k", "1000000"], "1000000"),
    (["bank", "query", "--bank", "{empty}"], "--text, --image or --audio"),
    (["train", "--demos", "{root}/missing", "--out", "{root}/r", "--k", "0"], "missing"),
    (["train", "--demos", "{file}", "--out", "{root}/r", "--k", "0"], "file.txt"),
    (["train", "--demos", "{empty}", "--out", "{root}/r", "--k", "0"], "empty"),
    (["train", "--demos", "{ds-empty}", "--out", "{root}/r", "--k", "0"], "no episodes"),
    (["train", "--demos", "{ds}", "--out", "{file}", "--k", "0"], "file.txt"),
    (["train", "--demos", "{ds}", "--out", "{root}/r", "--k", "-1"], "--k"),
    (["train", "--demos", "{ds}", "--out", "{root}/r", "--steps", "0"], "--steps"),
    (["train", "--demos", "{ds}", "--out", "{root}/r", "--bank", "{root}/nobank"], "nobank"),
    (["train", "--demos", "{ds}", "--out", "{root}/r", "--lr", "-1"], "--lr"),
    (["train", "--demos", "{ds}", "--out", "{root}/r", "--query", "txt"], "'txt'"),
    (["train", "--demos", "{ds}", "--out", "{root}/r", "--cameras", ","], "--cameras"),
    (["train", "--demos", "{ds}", "--out", "{root}/r", "--k", "0", "--cameras", "nope"], "nope"),
    (["train", "--demos", "{ds}", "--out", "{root}/r", "--k", "0", "--cameras", "state"], "['state']"),
    (
        ["bank", "build", "--source", "{ds}", "--out", "{root}/b", "--cameras", "c,state"],
        "cannot be combined",
    ),
    (["bank", "build", "--source", "{ds}", "--out", "{root}/b", "--cameras", "state"], "environment_state"),
    (["train", "--demos", "{ds}", "--out", "{root}/r", "--pointcloud-bounds", "1,2"], "--pointcloud-bounds"),
    (["train", "--demos", "{ds}", "--out", "{root}/r", "--retrieval-scope", "tsk"], "'tsk'"),
    (
        ["train", "--demos", "{ds}", "--out", "{root}/r", "--instruction-dropout", "2"],
        "--instruction-dropout",
    ),
    (["train", "--demos", "{ds}", "--out", "{root}/r", "--memory-demos", "5-1"], "--memory-demos"),
    (
        ["train", "--demos", "{ds}", "--out", "{root}/r", "--k", "0", "--memory-demos", "1-3"],
        "--retrieval-scope task",
    ),
    (["train", "--demos", "{ds}", "--out", "{root}/r", "--tokens", "flat"], "'flat'"),
    (["train", "--demos", "{ds}", "--out", "{root}/r", "--anchor", "-1"], "--anchor"),
    (["train", "--demos", "{ds}", "--out", "{root}/r", "--method", "../x"], "--method"),
    (["train", "--demos", "{ds}", "--out", "{root}/r", "--layers", "0"], "--layers"),
    (["train", "--demos", "{ds}", "--out", "{root}/r", "--init", "{root}/missing"], "missing"),
    (["train", "--demos", "{ds}", "--out", "{root}/r", "--init", "{run}", "--steps", "0"], "not a RAEA"),
    (["train", "--demos", "{ds}", "--out", "{root}/r", "--k", "0", "--tasks", "nope-v3"], "nope-v3"),
    (["validate", "--policy", "{root}/missing", "--demos", "{ds}"], "missing"),
    (["validate", "--policy", "{run}", "--demos", "{ds}"], "not a 'raea train' run"),
    (["validate", "--policy", "{run}", "--demos", "{ds}", "--memory-demos", "0"], "--memory-demos"),
    (["baseline", "mlp", "--demos", "{root}/missing", "--out", "{root}/m"], "missing"),
    (["baseline", "mlp", "--demos", "{ds}", "--out", "{file}"], "file.txt"),
    (["baseline", "mlp", "--demos", "{ds}", "--out", "{root}/m", "--steps", "0"], "steps"),
    (["baseline", "vinn", "--demos", "{ds}", "--out", "{root}/v", "--k", "0"], "k"),
    (["baseline", "vinn", "--demos", "{ds}", "--out", "{root}/v", "--tasks", ""], "--tasks"),
    (["baseline", "play", "--bank", "{root}/missing", "--demos", "{ds}", "--out", "{root}/p"], "missing"),
    (["baseline", "play", "--bank", "{empty}", "--demos", "{ds}", "--out", "{root}/p"], "not a memory bank"),
    (["eval", "metawrld", "--policy", "{run}"], "metawrld"),
    (["eval", "metaworld", "--policy", "{root}/missing"], "missing"),
    (["eval", "metaworld", "--policy", "{empty}"], "no config.json"),
    (["eval", "metaworld", "--policy", "{bad-run}"], "not valid JSON"),
    (["eval", "metaworld", "--policy", "{newer-run}"], "schema_version 99"),
    (["eval", "metaworld", "--policy", "{raea-run}", "--tasks", "reach-v3"], "model.safetensors"),
    (["eval", "metaworld", "--policy", "{run}", "--tasks", ""], "no tasks"),
    (["eval", "metaworld", "--policy", "{run}", "--rollouts", "0"], "--rollouts"),
    (["eval", "metaworld", "--policy", "{run}", "--max-steps", "9999"], "--max-steps"),
    (["eval", "metaworld", "--policy", "{run}", "--seeds", "0,x"], "'x'"),
    (["eval", "metaworld", "--policy", "{run}", "--out", "{file}"], "file.txt"),
    (["eval", "--policy", "{run}", "--suite", "metaworld"], "positional"),
    (["reproduce", "metawrld"], "metawrld"),
    (["reproduce", "metaworld", "--preset", "quik"], "quik"),
    (["reproduce", "metaworld", "--demos", "ten"], "ten"),
    (["reproduce", "metaworld", "--tasks", ""], "--tasks"),
    (["reproduce", "metaworld", "--workers", "0"], "--workers"),
    (["reproduce", "metaworld", "--work", "{file}"], "file.txt"),
    (["reproduce", "metaworld-generalist", "--preset", "quik"], "quik"),
    (["reproduce", "metaworld-generalist", "--demos", "0"], "--demos"),
    (["reproduce", "metaworld-generalist", "--methods", "gen,gne"], "gne"),
    (["reproduce", "metaworld-generalist", "--gen-steps", "0"], "--gen-steps"),
    (["reproduce", "metawrld-generalist"], "metawrld"),
]


@pytest.mark.parametrize(("argv", "word"), CASES, ids=lambda c: " ".join(c) if isinstance(c, list) else c)
def test_a_user_mistake_is_one_line_and_exit_2(world, argv, word, capsys) -> None:
    args = [a.format(**{k: str(v) for k, v in world.items()}) for a in argv]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert word in err, err
    assert len(err.strip().splitlines()) <= 2, err


def test_a_corrupt_weights_file_is_named(world, tmp_path, capsys) -> None:
    run = tmp_path / "mlp"
    run.mkdir()
    cfg = {
        "policy_type": "mlp",
        "cameras": ["c"],
        "image_size": 32,
        "mlp": {"hidden": 8, "layers": 1, "use_proprio": True},
    }
    (run / "config.json").write_text(json.dumps(cfg | {"encoder_identity": "x"}))
    (run / "model.safetensors").write_bytes(b"\x00" * 40)
    from raea.run import RunError, load_policy

    with pytest.raises(RunError, match="model.safetensors"):
        load_policy(run)


def test_a_closed_pipe_ends_quietly(world) -> None:
    """``raea data info DS | head -1``: the reader goes away; no BrokenPipeError traceback."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "raea.cli", "data", "info", str(world["ds"])],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.readline()
    proc.stdout.close()  # like head after its first line
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=60) in (0, 141) and "Traceback" not in err and "BrokenPipe" not in err
