"""Our datasets open the way LeRobot 0.4 opens them (pandas + Hugging Face ``datasets``, no lerobot).

``lerobot`` itself cannot be installed here (it pins torch<2.11 and imports torchvision), so this
replays its reading path: ``pandas.read_parquet`` of ``meta/tasks.parquet`` with the task as index,
``datasets.Dataset.from_parquet`` of every ``meta/episodes`` and ``data`` file with the features
LeRobot derives from ``info.json`` (``get_hf_features_from_features``), and frame lookup at
``from_timestamp + timestamp``. Skipped where pandas or ``datasets`` are not installed (they are not
raea dependencies); run it in an environment that has them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from store_synth import make_episode, writer_kwargs

from raea.datasets import LeRobotWriter
from raea.datasets.video import decode_video

pd = pytest.importorskip("pandas")
hf = pytest.importorskip("datasets")


def _hf_features(features: dict[str, Any]) -> Any:
    """LeRobot's ``get_hf_features_from_features``."""
    out = {}
    for key, ft in features.items():
        shape = tuple(ft["shape"])
        if ft["dtype"] == "video":
            continue
        if ft["dtype"] == "image":
            out[key] = hf.Image()
        elif shape == (1,):
            out[key] = hf.Value(dtype=ft["dtype"])
        elif len(shape) == 1:
            out[key] = hf.Sequence(length=shape[0], feature=hf.Value(dtype=ft["dtype"]))
        elif len(shape) == 2:
            out[key] = hf.Array2D(shape=shape, dtype=ft["dtype"])
    return hf.Features(out)


def test_lerobot_reading_path(tmp_path: Path) -> None:
    import json

    root = tmp_path / "ds"
    eps = [make_episode(k, T=6 + k) for k in range(3)]
    with LeRobotWriter(root, **writer_kwargs()) as w:
        for e in eps:
            w.add_episode(e)
    info = json.loads((root / "meta/info.json").read_text())
    tasks = pd.read_parquet(root / "meta/tasks.parquet")
    assert (
        tasks.iloc[0].name == eps[0].instructions[0]
        and int(tasks.loc[eps[0].instructions[0]].task_index) == 0
    )
    episodes = hf.concatenate_datasets(
        [hf.Dataset.from_parquet(str(p)) for p in sorted((root / "meta/episodes").glob("*/*.parquet"))]
    )
    feats = _hf_features(info["features"])
    data = hf.concatenate_datasets(
        [hf.Dataset.from_parquet(str(p), features=feats) for p in sorted((root / "data").glob("*/*.parquet"))]
    )
    assert len(data) == info["total_frames"] and len(episodes) == info["total_episodes"]
    data = data.with_format("numpy")
    for i, e in enumerate(eps):
        ep = episodes[i]
        rows = data[ep["dataset_from_index"] : ep["dataset_to_index"]]
        assert np.array_equal(np.asarray(rows["action"], np.float32), e.actions)
        assert np.array_equal(np.asarray(rows["observation.depth.corner"], np.float32), e.depth["corner"])
        key = "observation.images.corner"
        video = root / info["video_path"].format(
            video_key=key,
            chunk_index=ep[f"videos/{key}/chunk_index"],
            file_index=ep[f"videos/{key}/file_index"],
        )
        ts = ep[f"videos/{key}/from_timestamp"] + np.asarray(rows["timestamp"], np.float64)
        assert np.array_equal(decode_video(video, ts, info["fps"]), e.images["corner"])
        assert tasks.iloc[int(rows["task_index"][0])].name == ep["tasks"][0]
