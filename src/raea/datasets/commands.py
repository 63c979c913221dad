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

from raea.datasets import open_dataset
from raea.datasets.format import DatasetError
from raea.datasets.verify import summary, verify_dataset


@dataclass(frozen=True)
class InfoCmd:
    """Print a dataset's version, fps, episodes, frames, tasks, cameras and features."""

    root: Annotated[Path, tyro.conf.Positional]
    """Dataset folder (holding meta/info.json)."""
    json: bool = False
    """Print the summary as JSON."""

    def __post_init__(self) -> None:
        if not self.root.is_dir():
            what = "is a file, not a dataset folder" if self.root.exists() else "does not exist"
            raise DatasetError(f"dataset folder {str(self.root)!r} {what}")


@dataclass(frozen=True)
class VerifyCmd:
    """Check every file of a dataset (metadata, data parquet, every video frame, audio)."""

    root: Annotated[Path, tyro.conf.Positional]
    """Dataset folder (holding meta/info.json)."""
    progress: bool = True
    """Show a progress bar."""

    def __post_init__(self) -> None:
        if not self.root.is_dir():
            what = "is a file, not a dataset folder" if self.root.exists() else "does not exist"
            raise DatasetError(f"dataset folder {str(self.root)!r} {what}")


def run_info(cfg: InfoCmd) -> int:
    """The ``raea data info`` command."""
    s = summary(open_dataset(cfg.root))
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


def run_verify(cfg: VerifyCmd) -> int:
    """The ``raea data verify`` command: every problem on a line; exit status 1 if there is any."""
    notes: list[str] = []
    problems = verify_dataset(cfg.root, progress=cfg.progress, notes=notes)
    for n in notes:
        print(f"note: {n}")
    for p in problems:
        print(f"problem: {p}")
    if problems:
        print(f"{cfg.root}: {len(problems)} problem(s)", file=sys.stderr)
        return 1
    print(f"{cfg.root}: OK")
    return 0
