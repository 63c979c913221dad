"""Helpers for the evaluation tests: RUN dirs written from a config dict."""

import json
from pathlib import Path


def make_run(root: Path, name: str, config: dict) -> Path:
    """Writes ``root/name/config.json`` and returns the RUN dir."""
    run = root / name
    run.mkdir(parents=True, exist_ok=True)
    (run / "config.json").write_text(json.dumps(config))
    return run


def fake_encoder():
    """A MultiModalEncoder of stand-in text and image encoders (hash and colour vectors), 32-d."""
    import zlib

    import numpy as np

    from raea.encoders import MultiModalEncoder

    class Text:
        modality, dim, identity = "text", 384, "text:test-hash:1"

        def encode(self, texts):
            v = np.stack([np.random.default_rng(zlib.crc32(t.encode())).standard_normal(384) for t in texts])
            return (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32)

    class Image:
        modality, dim, identity = "image", 1280, "image:test-colour:1"

        def encode(self, images):
            v = np.asarray(images, np.float32).mean(axis=(1, 2)) @ np.ones((3, 1280), np.float32) + 1.0
            return (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32)

    return MultiModalEncoder({"text": Text(), "image": Image()}, dim=32, seed=0)


def make_bank(root: Path, datasets: list[Path]) -> Path:
    """A real memory bank built from LeRobot dataset folders with the stand-in encoders."""
    from raea.bank import BuildConfig, build_bank
    from raea.datasets import open_dataset

    out = root / "bank"
    sources = [(str(d), open_dataset(d)) for d in datasets]
    prints = {ds.source: {name: "x" for name, _ in sources} for _, ds in sources}
    cfg = BuildConfig(fragment_length=4, stride=2, batch_size=8, commit_every=8)
    build_bank(out, sources, fake_encoder(), cfg, fingerprints=prints, progress=False)
    return out


def write_demos(path: Path, episodes: list[tuple[str, int]]) -> Path:
    """A LeRobot dataset of tiny Meta-World-like episodes: ``(task, start seed)`` each."""
    import numpy as np

    from raea.datasets import LeRobotWriter
    from raea.schema import EmbodimentSpec, Episode

    emb = EmbodimentSpec("sawyer-metaworld", ("dx", "dy", "dz", "g"), ("x", "y", "z", "o"))
    rng = np.random.default_rng(0)
    with LeRobotWriter(
        path, embodiment=emb, fps=80.0, robot_type="sawyer", source="metaworld", cameras={"corner": (16, 16)}
    ) as w:
        for k, (task, seed) in enumerate(episodes):
            w.add_episode(
                Episode(
                    "metaworld",
                    emb,
                    f"{task}/{k:06d}",
                    task,
                    [f"do {task}"],
                    {"corner": rng.integers(0, 255, (3, 16, 16, 3), np.uint8)},
                    np.zeros((3, 4), np.float32),
                    np.zeros((3, 4), np.float32),
                    seed=seed,
                )
            )
    return path
