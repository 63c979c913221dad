"""The interface other work relies on, with the real frozen encoders (slow: loads MiniLM and
EfficientNet-Lite0): ``raea train --demos DS --bank BANK --out RUN --steps 20`` and ``--k 0``."""

from __future__ import annotations

import json

import numpy as np
import pytest
from train_synth import CAMS, build_toy_bank, make_episode, write_demos

from raea.cli import main
from raea.policy.policy import RAEAPolicy

pytestmark = pytest.mark.slow


def test_raea_train_interface(tmp_path) -> None:
    from raea.encoders import load_encoders

    demos = write_demos(tmp_path / "demos", n=2, T=6)
    bank = build_toy_bank(tmp_path / "bank", load_encoders(("text", "image")))
    for run, extra in (("with-bank", ["--bank", str(bank)]), ("k0", ["--k", "0"])):
        out = tmp_path / run
        argv = ["train", "--demos", str(demos), *extra, "--out", str(out), "--steps", "20"]
        argv += ["--cache-dir", str(tmp_path / "features"), "--no-progress"]
        assert main(argv) == 0
        assert (out / "model.safetensors").is_file() and (out / "config.json").is_file()
        cfg = json.loads((out / "config.json").read_text())
        assert cfg["retrieval"] is (run == "with-bank")
        policy = RAEAPolicy.from_pretrained(out)
        ep = make_episode("drawer-open-v3", 9, T=2)
        obs = {
            "images": {c: ep.images[c][0] for c in CAMS},
            "proprio": ep.proprio[0],
            "instruction": "open it",
        }
        action = policy.select_action(obs)
        assert action.shape == (4,) and np.all(np.isfinite(action))
