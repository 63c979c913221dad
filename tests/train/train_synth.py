"""Stand-in encoders, demos datasets and banks for the training and policy tests (tests only).

The encoders have the real interface and are wrapped in the real ``MultiModalEncoder``: text maps each
string to a fixed random unit vector; the image encoder maps a 4x4 grid of block-mean colours to 16
tokens of 1280 dims (a fixed random projection), pooled = their mean, L2-normalised.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from raea.encoders import MultiModalEncoder
from raea.schema import EmbodimentSpec, Episode

EMB = EmbodimentSpec(
    name="toy-sawyer", action_names=("dx", "dy", "dz", "grip"), proprio_names=("x", "y", "z", "g")
)
OTHER = EmbodimentSpec(
    name="toy-other", action_names=("a", "b", "c", "d", "e", "f"), proprio_names=("q0", "q1")
)
CAMS = {"corner": (32, 32), "topview": (32, 32)}


def _unit(x: np.ndarray) -> np.ndarray:
    return (x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)).astype(np.float32)


class FakeText:
    modality = "text"
    dim = 384
    identity = "text:fake-train:v1"

    def __init__(self) -> None:
        self.calls = 0

    def encode(self, texts: Sequence[str]) -> np.ndarray:
        self.calls += 1
        return _unit(
            np.stack([np.random.default_rng(zlib.crc32(t.encode())).standard_normal(384) for t in texts])
        )


class FakeImage:
    modality = "image"
    dim = 1280
    identity = "image:fake-train-tokens:v1"

    def __init__(self) -> None:
        self.w = np.random.default_rng(3).standard_normal((3, 1280)).astype(np.float32)
        self.pos = np.random.default_rng(4).standard_normal((16, 1280)).astype(np.float32) * 0.1
        self.calls = 0

    def encode_tokens(self, images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self.calls += 1
        b, h, w, _ = images.shape
        blocks = images.reshape(b, 4, h // 4, 4, w // 4, 3).mean(axis=(2, 4)).reshape(b, 16, 3) / 255.0
        tokens = (blocks - 0.5) @ self.w + self.pos  # (B, 16, 1280)
        return _unit(tokens.mean(axis=1)), tokens.astype(np.float32)

    def encode(self, images: np.ndarray) -> np.ndarray:
        return self.encode_tokens(images)[0]


def fake_encoder() -> MultiModalEncoder:
    return MultiModalEncoder({"text": FakeText(), "image": FakeImage()}, dim=64, seed=0)


def make_episode(task: str, k: int, T: int = 10, emb: EmbodimentSpec = EMB, source: str = "toy") -> Episode:
    rng = np.random.default_rng(zlib.crc32(f"{source}/{task}/{k}".encode()))
    images = {c: rng.integers(0, 256, (T, h, w, 3), dtype=np.uint8) for c, (h, w) in CAMS.items()}
    return Episode(
        source=source,
        embodiment=emb,
        episode_id=f"{task}/{k:06d}",
        task=task,
        instructions=[f"do {task}", f"please {task.replace('-', ' ')}"],
        images=images,
        proprio=rng.standard_normal((T, emb.proprio_dim)).astype(np.float32),
        actions=rng.standard_normal((T, emb.action_dim)).astype(np.float32),
        seed=k,
        fps=10.0,
    )


def write_demos(root: Path, task: str = "drawer-open-v3", n: int = 3, T: int = 10) -> Path:
    from raea.datasets import LeRobotWriter

    with LeRobotWriter(root, embodiment=EMB, fps=10.0, robot_type="sawyer", source="toy", cameras=CAMS) as w:
        for k in range(n):
            w.add_episode(make_episode(task, k, T))
    return root


class ListSource:
    def __init__(self, episodes: list[Episode]) -> None:
        self.episodes, self.cameras = episodes, list(CAMS)
        self.embodiment = episodes[0].embodiment  # every robot here is seen by the same cameras

    def __len__(self) -> int:
        return len(self.episodes)

    def episode_meta(self, i: int) -> dict:
        e = self.episodes[i]
        return {"source": e.source, "episode_id": e.episode_id, "task": e.task, "length": e.length}

    def episode_key(self, i: int) -> str:
        e = self.episodes[i]
        return f"{e.source}:{e.episode_id}"

    def load_episode(self, i: int, cameras: Sequence[str] | None = None, images: bool = True) -> Episode:
        return self.episodes[i]


def build_toy_bank(
    root: Path,
    encoder: MultiModalEncoder,
    extra: Sequence[Episode] = (),
    L: int = 4,
    datasets: Sequence[Path] = (),
) -> Path:
    """A bank of toy episodes of two other tasks (and ``extra`` episodes, and the episodes of ``datasets``)."""
    from raea.bank import BuildConfig, build_bank
    from raea.datasets import open_dataset

    eps = [
        make_episode(t, k, 12, emb) for t, emb in (("hammer-v3", EMB), ("reach-v3", OTHER)) for k in range(3)
    ]
    sources = [("toy", ListSource(eps + list(extra)))] + [(str(d), open_dataset(d)) for d in datasets]
    build_bank(root, sources, encoder, BuildConfig(fragment_length=L, stride=2), progress=False)
    return root


def train_cmd(root: Path, demos: Path, bank: Path | None, name: str, **overrides: object):
    """A tiny ``raea train`` command (k 2, 1 step, batch 2, chunk 2, d_model 32) writing to ``root/name``."""
    from raea.train.commands import TrainCmd

    base: dict = dict(
        demos=demos,
        out=root / name,
        bank=bank,
        k=2,
        steps=1,
        batch_size=2,
        chunk=2,
        d_model=32,
        cache_dir=root / "cache",
        progress=False,
    )
    base.update(overrides)
    return TrainCmd(**base)
