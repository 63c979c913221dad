"""The episode store: Episodes on disk in the LeRobot dataset layout (paper §3.2, the source of the
policy memory bank; §4, the demonstrations of the evaluated tasks).

raea writes LeRobot **v3.0** and reads **v3.0** and **v2.1**, so that a user's LeRobot dataset opens in
raea and ours opens in LeRobot. The files, as LeRobot 0.4 lays them out::

    meta/info.json                  codebase_version "v3.0", fps, robot_type, totals, path templates,
                                    features {name: {dtype, shape, names[, info]}}
    meta/stats.json                 per feature: min, max, mean, std, count, q01, q10, q50, q90, q99
    meta/tasks.parquet              task strings (pandas index "task") -> task_index
    meta/episodes/chunk-CCC/file-FFF.parquet   one row per episode: tasks, length, file indices,
                                    dataset_from/to_index, videos/<key>/{..., from/to_timestamp},
                                    stats/<feature>/<stat>, and raea's extra columns raea/...
    data/chunk-CCC/file-FFF.parquet one row per frame: action, observation.state, ..., timestamp,
                                    frame_index, episode_index, index, task_index
    videos/<key>/chunk-CCC/file-FFF.mp4        camera streams

raea's additions stay inside what the format allows: extra numeric features (depth, point cloud,
environment state) in the data files, extra ``raea/...`` columns in ``meta/episodes``,
``meta/raea.json`` (embodiment, fingerprint, what was stored) and WAV files in ``meta/raea/audio/``.
See :mod:`raea.datasets.layout` for the field mapping, :mod:`raea.datasets.video` for the codec
(lossless H.264 RGB, chosen by measurement) and :mod:`raea.datasets.writer` for crash safety.

Round trip: actions, proprio, depth, point clouds, environment state and audio are bit-exact; video
frames are bit-exact (lossless codec).
"""

from __future__ import annotations

from raea.datasets.format import DatasetError
from raea.datasets.reader import LeRobotDataset
from raea.datasets.writer import LeRobotWriter

__all__ = ["DatasetError", "LeRobotDataset", "LeRobotWriter"]
