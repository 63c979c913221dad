"""Fixtures for the baseline tests: a tiny collected Meta-World dataset and a private feature cache."""

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def tiny_demos(tmp_path_factory) -> Path:
    """Two scripted-expert episodes of drawer-open-v3, two cameras at 64², in a LeRobot v3.0 dataset."""
    from raea.sim.collect import CollectCmd, collect

    out = tmp_path_factory.mktemp("demos") / "drawer"
    collect(
        CollectCmd(
            "metaworld",
            tasks="drawer-open-v3",
            out=out,
            episodes=2,
            cameras="corner,corner2",
            size=64,
            workers=1,
        )
    )
    return out


@pytest.fixture
def cache(tmp_path) -> Path:
    return tmp_path / "features"


@pytest.fixture(scope="session")
def tiny_cloud_demos(tmp_path_factory) -> Path:
    """One scripted-expert episode of drawer-open-v3 with its point clouds (one camera at 64², 256 points)."""
    from raea.sim.collect import CollectCmd, collect

    out = tmp_path_factory.mktemp("demos") / "drawer-clouds"
    collect(
        CollectCmd(
            "metaworld",
            tasks="drawer-open-v3",
            out=out,
            episodes=1,
            cameras="corner",
            size=64,
            depth=True,
            pointcloud=True,
            pointcloud_points=256,
            workers=1,
        )
    )
    return out
