"""Synthetic encoders, episodes and datasets with known answers, for the memory bank's tests.

The encoders are deterministic stand-ins with the real interface (tests only; never used by the CLI):
the text encoder maps each distinct string to a fixed random unit vector, the image encoder maps an
image to a fixed random projection of its 4x4-block mean colours (similar images -> similar vectors).
They are wrapped in the real :class:`raea.encoders.MultiModalEncoder`.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence

import numpy as np

from raea.encoders import MultiModalEncoder
from raea.schema import EmbodimentSpec, Episode

EMB = EmbodimentSpec(name="toy-arm", action_names=("dx", "dy", "dz", "grip"), proprio_names=("x", "y", "z"))
EMB2 = EmbodimentSpec(name="toy-arm-2", action_names=("dx", "dy"), proprio_names=("x", "y", "z", "w"))
CAMS = ("corner", "topview")
SIZE = 32


def _unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


class FakeText:
    """Each distinct string -> a fixed random unit vector (384-d)."""

    modality = "text"
    dim = 384

    def __init__(self, version: str = "v1") -> None:
        self.identity = f"text:fake-hash:{version}"
        self.calls = 0

    def encode(self, texts: Sequence[str]) -> np.ndarray:
        self.calls += 1
        return _unit(
            np.stack([np.random.default_rng(zlib.crc32(t.encode())).standard_normal(384) for t in texts])
        )


class FakeImage:
    """An image -> a fixed random projection of its 4x4-block mean colours (1280-d)."""

    modality = "image"
    dim = 1280

    def __init__(self, fail_after: int | None = None) -> None:
        self.identity = "image:fake-blocks:v1"
        self.w = np.random.default_rng(7).standard_normal((48, 1280)).astype(np.float32)
        self.calls = 0
        self.fail_after = fail_after

    def encode(self, images: np.ndarray) -> np.ndarray:
        self.calls += 1
        if self.fail_after is not None and self.calls > self.fail_after:
            raise KeyboardInterrupt("injected crash")  # like a kill: not an ordinary error
        b, h, w, _ = images.shape
        blocks = images.reshape(b, 4, h // 4, 4, w // 4, 3).mean(axis=(2, 4)).reshape(b, 48) / 255.0
        return _unit((blocks - 0.5) @ self.w)


def fake_encoder(fail_after: int | None = None, text_version: str = "v1", seed: int = 0) -> MultiModalEncoder:
    return MultiModalEncoder(
        {"text": FakeText(text_version), "image": FakeImage(fail_after)}, dim=64, seed=seed
    )


TASK_COLOURS = {
    "drawer-open-v3": (200, 30, 30),
    "button-press-topdown-v3": (30, 200, 30),
    "hammer-v3": (30, 30, 200),
}


def make_episode(
    task: str,
    k: int,
    T: int = 20,
    source: str = "synth",
    emb: EmbodimentSpec = EMB,
    cams: Sequence[str] = CAMS,
) -> Episode:
    """Episode ``k`` of ``task`` seen by ``cams``: images in the task's colour with a moving bright square;
    actions ``a[t, j] = 1000 * k + 10 * t + j`` so every fragment's payload is checkable."""
    rng = np.random.default_rng(zlib.crc32(f"{source}/{task}/{k}".encode()))
    colour = np.asarray(TASK_COLOURS.get(task, (128, 128, 128)), np.uint8)
    images = {}
    for c, cam in enumerate(cams):
        img = np.broadcast_to(colour, (T, SIZE, SIZE, 3)).copy()
        for t in range(T):
            y = (t + 3 * c + k) % (SIZE - 4)
            img[t, y : y + 4, 4:8] = 255
        images[cam] = img
    a = np.array([[1000 * k + 10 * t + j for j in range(emb.action_dim)] for t in range(T)], np.float32)
    return Episode(
        source=source,
        embodiment=emb,
        episode_id=f"{task}/{k:06d}",
        task=task,
        instructions=[f"do the {task} task", f"please {task.replace('-', ' ')}"],
        images=images,
        proprio=rng.standard_normal((T, emb.proprio_dim)).astype(np.float32),
        actions=a,
    )


class ListSource:
    """An in-memory dataset with the ``EpisodeSource`` interface of the bank builder."""

    def __init__(self, episodes: list[Episode]) -> None:
        self.episodes = episodes
        self.cameras = list(episodes[0].cameras) if episodes else list(CAMS)
        self.loads = 0

    @property
    def embodiment(self) -> EmbodimentSpec:
        return self.episodes[0].embodiment if self.episodes else EMB

    def __len__(self) -> int:
        return len(self.episodes)

    def episode_meta(self, i: int) -> dict:
        e = self.episodes[i]
        return {"source": e.source, "episode_id": e.episode_id, "task": e.task, "length": e.length}

    def episode_key(self, i: int) -> str:
        e = self.episodes[i]
        return f"{e.source}:{e.episode_id}"

    def load_episode(self, i: int, cameras: Sequence[str] | None = None, images: bool = True) -> Episode:
        self.loads += 1
        return self.episodes[i]


def toy_source(
    tasks: Sequence[str] = tuple(TASK_COLOURS), per_task: int = 3, T: int = 20, source: str = "synth"
):
    return ListSource([make_episode(t, k, T, source) for t in tasks for k in range(per_task)])
