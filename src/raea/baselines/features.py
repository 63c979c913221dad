"""Frozen pretrained image features of demonstration frames, computed once and cached (paper §4 baselines).

Both baselines (the R3M-style MLP and VINN) see each camera through the bundled ImageNet encoder
(EfficientNet-Lite0, :class:`raea.encoders.image.ImageEncoder`): one L2-normalised pooled 1280-d vector per
camera, concatenated in camera order. Demo features are cached per episode under the cache folder, keyed
by the dataset, the episode's metadata, the encoder identity and the cameras, so training a second
baseline (or a second seed) on the same demos re-encodes nothing and an interrupted extraction resumes.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from raea.atomic import save_npz_atomic
from raea.errors import UserError, suggest


def encoder_threads() -> int:
    """Encoder threads: ``OMP_NUM_THREADS`` if set (the rollout pool sets 1 per worker), else 2."""
    try:
        return max(1, int(os.environ.get("OMP_NUM_THREADS", "2")))
    except ValueError:
        return 2


def make_image_encoder(cache_dir: Path | None = None) -> Any:
    """The frozen ImageNet encoder both baselines use, at each image's native size."""
    from raea.encoders.image import ImageConfig, ImageEncoder

    return ImageEncoder(ImageConfig(threads=encoder_threads(), cache_dir=cache_dir))


def frame_features(encoder: Any, images: Mapping[str, np.ndarray], cameras: Sequence[str]) -> np.ndarray:
    """Per-camera pooled features, concatenated: ``{cam: (B, H, W, 3) uint8}`` -> ``(B, C * dim)`` float32."""
    missing = [c for c in cameras if c not in images]
    if missing:
        raise KeyError(f"no images for camera(s) {missing}; have {sorted(images)}")
    return np.concatenate([np.asarray(encoder.encode(images[c]), np.float32) for c in cameras], axis=1)


@dataclass(frozen=True)
class DemoFeatures:
    """Every demo frame of the selected episodes, as arrays aligned on the frame axis.

    Attributes:
        features: ``(N, C * dim)`` float32 concatenated per-camera features.
        proprio: ``(N, P)`` float32.
        actions: ``(N, A)`` float32.
        task_index: ``(N,)`` int64 index into ``tasks``.
        episode_index: ``(N,)`` int64 dataset episode index.
        tasks: task names, sorted.
        cameras: camera order of ``features``.
        image_size: image side of the demo frames.
        episodes_per_task: how many episodes of each task were used.
        encoder_identity: identity string of the encoder that made ``features``.
        embodiment: the embodiment spec (as a dict) of the episodes.
        source: the dataset's source name (a suite's name for collected demos).
        pointcloud: ``(N, V * dim)`` float32 point-cloud vectors (one pooled vector per depth view of
            :class:`raea.encoders.pointcloud.PointCloudEncoder`, concatenated), or ``None`` (not asked for).
        pointcloud_points: points per stored cloud of the dataset (``None`` with no point cloud).
    """

    features: np.ndarray
    proprio: np.ndarray
    actions: np.ndarray
    task_index: np.ndarray
    episode_index: np.ndarray
    tasks: tuple[str, ...]
    cameras: tuple[str, ...]
    image_size: int
    episodes_per_task: dict[str, int]
    encoder_identity: str
    embodiment: dict
    source: str = ""
    pointcloud: np.ndarray | None = None
    pointcloud_points: int | None = None

    @property
    def num_demos(self) -> int | None:
        """Episodes per task if every task has the same number, else ``None``."""
        counts = set(self.episodes_per_task.values())
        return counts.pop() if len(counts) == 1 else None


def _pick(names: Sequence[str] | None, known: Sequence[str], what: str, source: Path) -> list[str]:
    if names is None:
        return list(known)
    for n in names:
        if n not in known:
            raise UserError(
                f"dataset {str(source)!r} has no {what} {n!r} (it has {list(known)}).{suggest(n, known)}"
            )
    if not names:
        raise UserError(f"choose at least one {what} from {list(known)}")
    return list(names)


def select_episodes(
    metas: Sequence[Mapping[str, Any]], tasks: Sequence[str], demos_per_task: int | None
) -> list[int]:
    """Indices of the first ``demos_per_task`` episodes (dataset order) of each task in ``tasks``."""
    taken: dict[str, int] = {t: 0 for t in tasks}
    out = []
    for i, m in enumerate(metas):
        t = str(m["task"])
        if t in taken and (demos_per_task is None or taken[t] < demos_per_task):
            taken[t] += 1
            out.append(i)
    short = {t: n for t, n in taken.items() if demos_per_task is not None and n < demos_per_task}
    if short:
        raise UserError(f"asked for {demos_per_task} demos per task but the dataset has only {short}")
    return out


def _cache_file(cache: Path, root: Path, meta: Mapping[str, Any], identity: str, cams: Sequence[str]) -> Path:
    blob = json.dumps([str(root.resolve()), dict(meta), identity, list(cams)], sort_keys=True, default=str)
    return cache / f"ep-{hashlib.sha256(blob.encode()).hexdigest()[:24]}.npz"


def default_feature_cache() -> Path:
    """``$RAEA_CACHE/baseline-features`` (default ``~/.cache/raea/baseline-features``)."""
    return Path(os.environ.get("RAEA_CACHE", Path.home() / ".cache" / "raea")) / "baseline-features"


def _episode_features(
    ds: Any, i: int, path: Path, encoder: Any, cams: Sequence[str]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, dict]:
    """(features, proprio, actions, image side, embodiment) of episode ``i``: from the cache file, or encoded
    and then cached atomically."""
    if path.is_file():
        with np.load(path) as z:
            return (
                z["features"],
                z["proprio"],
                z["actions"],
                int(z["image_size"]),
                json.loads(str(z["embodiment"])),
            )
    ep = ds.load_episode(i, cameras=cams)
    f = frame_features(encoder, ep.images, cams)
    p, a = ep.proprio.astype(np.float32), ep.actions.astype(np.float32)
    size, embodiment = int(ep.images[cams[0]].shape[1]), ep.embodiment.to_dict()
    emb = np.array(json.dumps(embodiment))
    save_npz_atomic(path, features=f, proprio=p, actions=a, image_size=np.int64(size), embodiment=emb)
    return f, p, a, size, embodiment


def _episode_clouds(ds: Any, i: int, path: Path, encoder: Any) -> np.ndarray:
    """``(T, V * dim)`` point-cloud vectors of episode ``i``: from the cache file, or encoded and then cached
    atomically."""
    if path.is_file():
        with np.load(path) as z:
            return z["pointcloud"]
    ep = ds.load_episode(i, images=False)
    vecs = encoder.encode_episode(ep.pointcloud)
    vecs = vecs.reshape(len(vecs), -1)
    save_npz_atomic(path, pointcloud=vecs)
    return vecs


def pointcloud_encoder(image_encoder: Any, bounds: Any) -> Any:
    """The frozen point-cloud encoder over ``image_encoder`` for the workspace box ``bounds``."""
    from raea.encoders.pointcloud import PointCloudConfig, PointCloudEncoder

    return PointCloudEncoder(image_encoder, PointCloudConfig(bounds))


def load_demo_features(
    demos: str | Path,
    *,
    cameras: Sequence[str] | None = None,
    tasks: Sequence[str] | None = None,
    demos_per_task: int | None = None,
    encoder: Any = None,
    cache_dir: str | Path | None = None,
    pointcloud_bounds: Any = None,
    progress: bool = True,
) -> DemoFeatures:
    """Encodes (or loads from the cache) every frame of the selected demo episodes.

    Args:
        demos: a dataset folder (:func:`raea.datasets.open_dataset`).
        cameras: cameras to use, in order (default: all of the dataset's).
        tasks: tasks to use (default: all of the dataset's).
        demos_per_task: use the first N episodes of each task (default: all).
        encoder: the frozen image encoder (default :func:`make_image_encoder`).
        cache_dir: per-episode feature cache (default :func:`default_feature_cache`).
        pointcloud_bounds: also encode each frame's point cloud (the dataset's ``observation.pointcloud``)
            in this workspace box, ``((xmin, ymin, zmin), (xmax, ymax, zmax))`` (default: no point cloud).
        progress: show a progress bar.

    Raises:
        UserError: point clouds are asked for but the dataset holds none.
    """
    from raea.datasets import open_dataset
    from raea.datasets.format import POINTCLOUD

    root = Path(demos)
    ds = open_dataset(root)
    if pointcloud_bounds is not None and POINTCLOUD not in ds.features:
        raise UserError(
            f"point-cloud features need demos with point clouds, but the dataset {str(root)!r} has none; "
            "collect them with `raea collect SUITE ... --pointcloud`"
        )
    cams = _pick(cameras, ds.cameras, "camera", root)
    metas = [ds.episode_meta(i) for i in range(len(ds))]
    chosen_tasks = sorted(_pick(tasks, sorted({str(m["task"]) for m in metas}), "task", root))
    indices = select_episodes(metas, chosen_tasks, demos_per_task)
    if not indices:
        raise UserError(f"dataset {str(root)!r} has no episodes of tasks {chosen_tasks}")
    encoder = encoder if encoder is not None else make_image_encoder()
    cache = Path(cache_dir) if cache_dir is not None else default_feature_cache()
    clouds = pointcloud_encoder(encoder, pointcloud_bounds) if pointcloud_bounds is not None else None
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("f", "p", "a", "t", "e", "c")}
    size, embodiment = 0, dict[str, Any]()  # set by each episode (all share one embodiment)
    for i in tqdm(indices, desc="demo features", unit="ep", disable=not progress, file=sys.stderr):
        path = _cache_file(cache, root, metas[i], encoder.identity, cams)
        f, p, a, size, embodiment = _episode_features(ds, i, path, encoder, cams)
        parts["f"].append(f)
        parts["p"].append(p)
        parts["a"].append(a)
        parts["t"].append(np.full(len(a), chosen_tasks.index(str(metas[i]["task"])), np.int64))
        parts["e"].append(np.full(len(a), i, np.int64))
        if clouds is not None:
            c = _episode_clouds(
                ds, i, _cache_file(cache, root, metas[i], clouds.identity, ["pointcloud"]), clouds
            )
            if len(c) != len(a):
                raise UserError(f"{root} episode {i}: {len(c)} point clouds for {len(a)} steps")
            parts["c"].append(c)
    counts = {t: sum(1 for i in indices if str(metas[i]["task"]) == t) for t in chosen_tasks}
    return DemoFeatures(
        np.concatenate(parts["f"]),
        np.concatenate(parts["p"]),
        np.concatenate(parts["a"]),
        np.concatenate(parts["t"]),
        np.concatenate(parts["e"]),
        tuple(chosen_tasks),
        tuple(cams),
        size,
        counts,
        encoder.identity,
        embodiment,
        ds.source,
        np.concatenate(parts["c"]) if clouds is not None else None,
        int(ds.features[POINTCLOUD]["shape"][0]) if clouds is not None else None,
    )
