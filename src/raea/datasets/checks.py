"""Does an :class:`~raea.schema.Episode` fit the dataset a :class:`~raea.datasets.writer.LeRobotWriter`
writes? Source, embodiment, fps, cameras and frame shapes, and the optional streams (depth, point
cloud, audio, environment state) the dataset was opened with.

The checks that need the writer's state (an ``episode_id`` already committed, warning once about
extras that are not stored) stay in :mod:`raea.datasets.writer`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from raea.datasets.format import DatasetError
from raea.schema import EmbodimentSpec, Episode


@dataclass(frozen=True)
class DatasetSpec:
    """What every episode of one dataset must match (a writer's settings; see its Args).

    Attributes:
        source: every episode's ``source``.
        embodiment: every episode's embodiment.
        fps: every episode's control frequency.
        cameras: camera name -> (H, W) of its frames.
        depth: every episode has ``depth`` for every camera.
        pointcloud_points: every episode has a point cloud with this many points (None: none has one).
        audio: episodes may carry audio.
        environment_state_dim: every episode has ``extra["environment_state"]`` ``(T, n)`` (None: none has).
    """

    source: str
    embodiment: EmbodimentSpec
    fps: float
    cameras: Mapping[str, tuple[int, int]]
    depth: bool = False
    pointcloud_points: int | None = None
    audio: bool = False
    environment_state_dim: int | None = None


def check_fits(ep: Episode, spec: DatasetSpec, name: str) -> None:
    """Checks a validated episode against ``spec``.

    Args:
        ep: the episode (already passed :meth:`~raea.schema.Episode.validate`).
        spec: the dataset's settings.
        name: how messages name the episode (e.g. ``"<root>: episode 'id'"``).

    Raises:
        DatasetError: the first mismatch, naming the episode, the value and what the dataset holds.
    """
    if ep.source != spec.source:
        raise DatasetError(f"{name} has source {ep.source!r}, the dataset holds {spec.source!r}")
    if ep.embodiment != spec.embodiment:
        raise DatasetError(
            f"{name} has embodiment {ep.embodiment.to_dict()}, the dataset holds {spec.embodiment.to_dict()}"
        )
    if abs(ep.fps - spec.fps) > 1e-9:
        raise DatasetError(f"{name} has fps {ep.fps}, the dataset holds {spec.fps}")
    if set(ep.images) != set(spec.cameras):
        raise DatasetError(
            f"{name} has cameras {sorted(ep.images)}, the dataset holds {sorted(spec.cameras)}"
        )
    T = ep.length
    for cam, (h, w) in spec.cameras.items():
        if ep.images[cam].shape != (T, h, w, 3):
            raise DatasetError(
                f"{name}: images[{cam!r}] has shape {ep.images[cam].shape}, expected {(T, h, w, 3)}"
            )
    _check_extras(ep, spec, name)


def _check_extras(ep: Episode, spec: DatasetSpec, name: str) -> None:
    T = ep.length
    if spec.depth:
        depth = ep.depth or {}
        if set(depth) != set(spec.cameras):
            raise DatasetError(
                f"{name} has depth for {sorted(depth)}, the dataset needs {sorted(spec.cameras)}"
            )
        for cam, (h, w) in spec.cameras.items():
            if depth[cam].shape != (T, h, w):
                raise DatasetError(
                    f"{name}: depth[{cam!r}] has shape {depth[cam].shape}, expected {(T, h, w)}"
                )
    elif ep.depth:
        raise DatasetError(f"{name} has depth but the dataset was opened with depth=False")
    if spec.pointcloud_points is not None:
        want = (T, spec.pointcloud_points, 3)
        if ep.pointcloud is None or ep.pointcloud.shape != want:
            got = None if ep.pointcloud is None else ep.pointcloud.shape
            raise DatasetError(f"{name}: pointcloud has shape {got}, expected {want}")
    elif ep.pointcloud is not None:
        raise DatasetError(f"{name} has a pointcloud but the dataset was opened with pointcloud_points=None")
    if ep.audio and not spec.audio:
        raise DatasetError(f"{name} has audio but the dataset was opened with audio=False")
    env = ep.extra.get("environment_state")
    if spec.environment_state_dim is not None:
        want_env = (T, spec.environment_state_dim)
        got_env = None if env is None else np.shape(env)
        if got_env != want_env:
            raise DatasetError(f"{name}: extra['environment_state'] has shape {got_env}, expected {want_env}")
    elif env is not None:
        raise DatasetError(f"{name} has extra['environment_state'] but environment_state_dim is None")
