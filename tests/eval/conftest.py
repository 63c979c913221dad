"""Fixtures for the evaluation tests: RUN dirs of the scripted expert and of a random policy."""

from pathlib import Path

import pytest
from eval_synth import make_run


@pytest.fixture
def expert_run(tmp_path) -> Path:
    return make_run(tmp_path, "expert", {"policy_type": "expert", "image_size": 64})


@pytest.fixture
def random_run(tmp_path) -> Path:
    return make_run(tmp_path, "random", {"policy_type": "random", "image_size": 64, "seed": 3})
