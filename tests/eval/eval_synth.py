"""Helpers for the evaluation tests: RUN dirs written from a config dict."""

import json
from pathlib import Path


def make_run(root: Path, name: str, config: dict) -> Path:
    """Writes ``root/name/config.json`` and returns the RUN dir."""
    run = root / name
    run.mkdir(parents=True, exist_ok=True)
    (run / "config.json").write_text(json.dumps(config))
    return run
