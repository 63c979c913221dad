"""Episode datasets on disk (paper §3.2: the data the policy memory bank is built from; §4: the demos).

One entry point, :func:`open_dataset`, returns an :class:`EpisodeSource` for any supported format; every
reader in raea goes through it. Today's formats: LeRobot v3.0 (raea writes it) and v2.1/v2.0.

Adding a format: write a class that satisfies :class:`EpisodeSource` (one file) and add one line to
:data:`FORMATS`: a function that tells whether a folder holds that format, and the class.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

from raea.datasets.format import DatasetError
from raea.datasets.reader import LeRobotDataset, is_lerobot
from raea.datasets.writer import LeRobotWriter
from raea.schema import EmbodimentSpec, Episode


@runtime_checkable
class EpisodeSource(Protocol):
    """A dataset of episodes with random access, as every raea reader uses it.

    Attributes:
        root: the dataset folder.
        info: the format's top-level metadata (LeRobot's ``meta/info.json``).
        features: feature name -> ``{dtype, shape, names}``.
        cameras: camera names.
        fps: control frequency in Hz.
        source: the dataset's source name (every episode's ``source``).
        robot_type: the robot's type string.
        tasks: the task strings the dataset lists.
        raea: raea's own metadata when raea wrote the dataset (``meta/raea.json``), else ``None``.
    """

    root: Path
    info: dict[str, Any]
    features: dict[str, dict[str, Any]]
    cameras: list[str]
    fps: float
    source: str
    robot_type: str
    tasks: list[str]
    raea: dict[str, Any] | None

    def __len__(self) -> int: ...

    def __iter__(self) -> Iterator[Episode]: ...

    @property
    def lengths(self) -> list[int]:
        """Steps of every episode, from the metadata alone."""
        ...

    @property
    def embodiment(self) -> EmbodimentSpec:
        """The embodiment every episode uses."""
        ...

    def episode_meta(self, i: int) -> dict[str, Any]:
        """Cheap per-episode facts (no frames): episode_index, length, task, episode_id, seed, instructions, ..."""
        ...

    def episode_key(self, i: int) -> str:
        """Episode ``i``'s identity across datasets (a content hash)."""
        ...

    def load_episode(self, i: int, cameras: Sequence[str] | None = None, images: bool = True) -> Episode:
        """Episode ``i`` with the frames of ``cameras`` (default: all; none when ``images`` is False);
        :data:`raea.schema.STATE_VIEW` among them asks for the environment state (``Episode.view``)."""
        ...


def dataset_views(ds: EpisodeSource) -> list[str]:
    """What a policy or bank can see of ``ds``: its cameras, and :data:`raea.schema.STATE_VIEW` when it
    stores the environment state."""
    from raea.datasets.format import ENV_STATE
    from raea.schema import STATE_VIEW

    return list(ds.cameras) + ([STATE_VIEW] if ENV_STATE in getattr(ds, "features", {}) else [])


def environment_state_dim(ds: EpisodeSource) -> int:
    """The size of ``ds``'s environment state vector (the state view's).

    Raises:
        DatasetError: the dataset stores no environment state.
    """
    from raea.datasets.format import ENV_STATE
    from raea.schema import STATE_VIEW

    feature = ds.features.get(ENV_STATE)
    if feature is None:
        raise DatasetError(
            f"{ds.root}: has no {ENV_STATE}, so no {STATE_VIEW!r} view; its cameras are {list(ds.cameras)}"
        )
    return int(feature["shape"][0])


FORMATS: dict[str, tuple[Callable[[Path], bool], Callable[..., EpisodeSource]]] = {
    "lerobot": (is_lerobot, LeRobotDataset),
}
"""Format name -> (does this folder hold it?, the reader class)."""


def open_dataset(path: str | Path, **kwargs: Any) -> EpisodeSource:
    """Opens the dataset at ``path`` with the reader of its format.

    Keyword arguments go to the reader (LeRobot: ``embodiment=``, ``source=``).

    Raises:
        DatasetError: the path is missing, is not a folder, or holds no known format (each named).
    """
    root = Path(path)
    if not root.exists():
        raise DatasetError(f"{root}: dataset folder not found")
    if not root.is_dir():
        raise DatasetError(f"{root}: is a file, not a dataset folder")
    for detect, reader in FORMATS.values():
        if detect(root):
            return reader(root, **kwargs)
    raise DatasetError(
        f"{root}: holds no dataset raea can read (formats: {', '.join(FORMATS)}; a LeRobot dataset has "
        "meta/info.json)"
    )


__all__ = [
    "FORMATS",
    "DatasetError",
    "EpisodeSource",
    "LeRobotDataset",
    "LeRobotWriter",
    "dataset_views",
    "environment_state_dim",
    "open_dataset",
]
