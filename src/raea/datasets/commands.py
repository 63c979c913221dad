"""``raea data``: inspect and validate an episode dataset (LeRobot v2.1 / v3.0; paper §3.2's bank data).

``raea data info DIR`` prints version, fps, episodes, frames, tasks, cameras and features;
``raea data verify DIR`` checks every file and exits 1 on any problem.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

from raea.datasets.format import DatasetError
from raea.datasets.reader import LeRobotDataset
from raea.datasets.verify import summary, verify_dataset


@dataclass(frozen=True)
class InfoCfg:
    """Print a dataset's version, fps, episodes, frames, tasks, cameras and features."""

    root: Annotated[Path, tyro.conf.Positional]
    """Dataset folder (holding meta/info.json)."""
    json: bool = False
    """Print the summary as JSON."""

    def __post_init__(self) -> None:
        if not self.root.is_dir():
            raise DatasetError(f"dataset folder not found: {self.root}")


@dataclass(frozen=True)
class VerifyCfg:
    """Check every file of a dataset (metadata, data parquet, every video frame, audio)."""

    root: Annotated[Path, tyro.conf.Positional]
    """Dataset folder (holding meta/info.json)."""
    quiet: bool = False
    """No progress bar."""

    def __post_init__(self) -> None:
        if not self.root.is_dir():
            raise DatasetError(f"dataset folder not found: {self.root}")


def _info(cfg: InfoCfg) -> int:
    s = summary(LeRobotDataset(cfg.root))
    if cfg.json:
        print(json.dumps(s, indent=2))
        return 0
    tasks = s["tasks"]
    print(f"dataset   {s['root']}")
    print(f"version   {s['version']}   fps {s['fps']}   robot_type {s['robot_type']}   source {s['source']}")
    print(f"episodes  {s['episodes']}   frames {s['frames']}   tasks {len(tasks)}")
    print(f"cameras   {', '.join(map(str, s['cameras'])) or '(none)'}")
    for t in tasks[:10]:
        print(f"  task    {t}")
    if len(tasks) > 10:
        print(f"  ... and {len(tasks) - 10} more tasks")
    print("features")
    for k, f in s["features"].items():
        print(f"  {k:<40} {f['dtype']:<8} {f['shape']}")
    return 0


def _verify(cfg: VerifyCfg) -> int:
    problems = verify_dataset(cfg.root, progress=not cfg.quiet)
    for p in problems:
        print(f"problem: {p}")
    if problems:
        print(f"{cfg.root}: {len(problems)} problem(s)", file=sys.stderr)
        return 1
    print(f"{cfg.root}: OK")
    return 0


def cli(argv: list[str], prog: str) -> int:
    """Entry point of ``raea data``; returns the exit status."""
    try:
        cfg = tyro.extras.subcommand_cli_from_dict(
            {"info": InfoCfg, "verify": VerifyCfg}, args=argv, prog=prog
        )
        if isinstance(cfg, InfoCfg):
            return _info(cfg)
        assert isinstance(cfg, VerifyCfg)
        return _verify(cfg)
    except DatasetError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 1
