"""Fixtures for the baseline tests: tiny collected Meta-World datasets and a private feature cache."""

from pathlib import Path

import pytest


def _drawer_demos(out: Path, **options) -> Path:
    """Scripted-expert episodes of drawer-open-v3 at 64² in a LeRobot v3.0 dataset."""
    from raea.sim.collect import CollectCmd, collect

    collect(CollectCmd("metaworld", tasks="drawer-open-v3", out=out, size=64, workers=1, **options))
    return out


@pytest.fixture(scope="session")
def tiny_demos(tmp_path_factory) -> Path:
    """Two episodes, two cameras."""
    return _drawer_demos(tmp_path_factory.mktemp("demos") / "drawer", episodes=2, cameras="corner,corner2")


@pytest.fixture(scope="session")
def tiny_cloud_demos(tmp_path_factory) -> Path:
    """One episode with its point clouds (one camera, 256 points)."""
    out = tmp_path_factory.mktemp("demos") / "drawer-clouds"
    options = {"depth": True, "pointcloud": True, "pointcloud_points": 256}
    return _drawer_demos(out, episodes=1, cameras="corner", **options)


@pytest.fixture
def cache(tmp_path) -> Path:
    return tmp_path / "features"
