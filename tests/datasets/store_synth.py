"""Synthetic episodes and hand-made LeRobot datasets with known contents, for the store's tests."""

from __future__ import annotations

import json
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from raea.schema import EmbodimentSpec, Episode

CAMS = {"corner": (24, 32), "topview": (24, 32)}
EMB = EmbodimentSpec(
    name="sawyer-test",
    action_names=("dx", "dy", "dz", "grip"),
    proprio_names=tuple(f"p{i}" for i in range(9)),
)
FPS = 80.0


def make_episode(k: int, T: int = 12, *, extras: bool = True, task: str = "drawer-open-v3") -> Episode:
    """Episode ``k`` with random (seeded by ``k``) but exactly reproducible contents."""
    rng = np.random.default_rng(1000 + k)
    return Episode(
        source="synthetic",
        embodiment=EMB,
        episode_id=f"{task}/{k:06d}",
        task=task,
        instructions=[f"{task} instruction", f"{task} paraphrase {k}"],
        images={c: rng.integers(0, 256, (T, h, w, 3), dtype=np.uint8) for c, (h, w) in CAMS.items()},
        proprio=rng.standard_normal((T, 9)).astype(np.float32),
        actions=rng.standard_normal((T, 4)).astype(np.float32),
        depth={c: rng.random((T, h, w)).astype(np.float32) for c, (h, w) in CAMS.items()} if extras else None,
        pointcloud=rng.random((T, 16, 3)).astype(np.float32) if extras else None,
        audio=[(16000, rng.standard_normal(400).astype(np.float32))] if extras else None,
        success=np.arange(T) >= T - 3,
        seed=k,
        fps=FPS,
        extra={"environment_state": rng.random((T, 5)).astype(np.float32)} if extras else {},
    )


def writer_kwargs(extras: bool = True, **over: Any) -> dict[str, Any]:
    """Keyword arguments of a LeRobotWriter matching :func:`make_episode`."""
    kw: dict[str, Any] = dict(
        embodiment=EMB,
        fps=FPS,
        robot_type="sawyer",
        source="synthetic",
        cameras=CAMS,
        fingerprint={"simulator": "test", "version": 1},
    )
    if extras:
        kw.update(depth=True, pointcloud_points=16, audio=True, environment_state_dim=5)
    kw.update(over)
    return kw


# ----------------------------------------------------------------- foreign datasets, laid out by hand
def color_frames(T: int, h: int, w: int, base: int) -> np.ndarray:
    """Frames of one flat colour each, ``(base + 9 t) % 256`` in all channels: identifiable after lossy coding."""
    vals = (base + 9 * np.arange(T)) % 256
    return np.broadcast_to(vals[:, None, None, None], (T, h, w, 3)).astype(np.uint8).copy()


def write_mp4(path: Path, frames: np.ndarray, fps: int, codec: str = "libx264", gop: int = 5) -> None:
    """Encodes frames the way other tools do (lossy yuv420p, a keyframe every ``gop`` frames)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as c:
        s = c.add_stream(codec, rate=fps)
        assert isinstance(s, av.VideoStream)
        s.width, s.height, s.pix_fmt = frames.shape[2], frames.shape[1], "yuv420p"
        s.options = {"g": str(gop), "keyint_min": str(gop)} if codec == "libx264" else {}
        if codec == "libsvtav1":
            s.options = {"preset": "12", "svtav1-params": f"keyint={gop}"}
        for t, img in enumerate(frames):
            f = av.VideoFrame.from_ndarray(img, format="rgb24")
            f.pts, f.time_base = t, Fraction(1, fps)
            c.mux(s.encode(f))
        c.mux(s.encode(None))


def frame_ids(frames: np.ndarray, base: int) -> list[int]:
    """Inverse of :func:`color_frames`: which frame index each decoded frame shows."""
    means = frames.reshape(len(frames), -1).mean(axis=1)
    cand = (base + 9 * np.arange(28)) % 256
    return [int(np.abs(cand - m).argmin()) for m in means]


def frames_table(
    actions: np.ndarray, state: np.ndarray, episode: int, start: int, fps: int, task: int = 0
) -> pa.Table:
    """One episode's rows as LeRobot writes them (fixed-size lists, float32 timestamps)."""
    T = len(actions)
    fi = np.arange(T)
    return pa.table(
        {
            "observation.state": pa.FixedSizeListArray.from_arrays(
                pa.array(state.reshape(-1)), state.shape[1]
            ),
            "action": pa.FixedSizeListArray.from_arrays(pa.array(actions.reshape(-1)), actions.shape[1]),
            "timestamp": pa.array((fi / fps).astype(np.float32)),
            "frame_index": pa.array(fi, pa.int64()),
            "episode_index": pa.array(np.full(T, episode), pa.int64()),
            "index": pa.array(fi + start, pa.int64()),
            "task_index": pa.array(np.full(T, task), pa.int64()),
        }
    )


def base_features(
    a_dim: int, s_dim: int, cams: dict[str, tuple[int, int]], names: bool = True
) -> dict[str, Any]:
    feats: dict[str, Any] = {
        "action": {
            "dtype": "float32",
            "shape": [a_dim],
            "names": [f"j{i}" for i in range(a_dim)] if names else None,
        },
        "observation.state": {
            "dtype": "float32",
            "shape": [s_dim],
            "names": {"motors": [f"m{i}" for i in range(s_dim)]} if names else None,
        },
    }
    for c, (h, w) in cams.items():
        feats[f"observation.images.{c}"] = {
            "dtype": "video",
            "shape": [h, w, 3],
            "names": ["height", "width", "channels"],
        }
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        feats[k] = {"dtype": "float32" if k == "timestamp" else "int64", "shape": [1], "names": None}
    return feats


def write_json(path: Path, data: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2))


def write_jsonl(path: Path, rows: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def write_parquet(path: Path, table: pa.Table) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)
