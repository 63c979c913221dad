"""Feature statistics in LeRobot's form (``meta/stats.json`` and ``stats/...`` episode columns).

Paper §3.3 pads actions and proprio to nine dims; policies normalise them with these statistics. For
each feature: ``min, max, mean, std, count, q01, q10, q50, q90, q99``, per dim for vectors and per
channel (shape ``(3, 1, 1)``, values scaled to [0, 1]) for camera streams, as LeRobot lays them out.
Episode stats are aggregated exactly for min/max/mean/std/count; quantiles are count-weighted means
of the episodes' quantiles (LeRobot's approximation).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
STAT_NAMES = ("min", "max", "mean", "std", "count", *QUANTILES)

Stats = dict[str, np.ndarray]


def vector_stats(x: np.ndarray) -> Stats:
    """Stats over the first axis of ``x`` ``(T, d)``; each stat has shape ``(d,)`` (count: ``(1,)``)."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    out: Stats = {
        "min": x.min(axis=0),
        "max": x.max(axis=0),
        "mean": x.mean(axis=0),
        "std": x.std(axis=0),
        "count": np.array([x.shape[0]], dtype=np.int64),
    }
    for name, q in QUANTILES.items():
        out[name] = np.quantile(x, q, axis=0)
    return out


def image_stats(frames: np.ndarray) -> Stats:
    """Per-channel stats of ``(T, H, W, 3)`` uint8 frames scaled to [0, 1]; shapes ``(3, 1, 1)``.

    Exact over every frame and every second pixel in each direction (LeRobot also subsamples), from a
    256-bin histogram per channel; quantiles are the smallest value whose cumulative share reaches q.
    """
    sub = frames[:, ::2, ::2]
    hist = np.stack([np.bincount(sub[..., c].reshape(-1), minlength=256) for c in range(3)]).astype(
        np.float64
    )
    values = np.arange(256, dtype=np.float64) / 255.0
    n = hist.sum(axis=1)
    mean = hist @ values / n
    var = hist @ values**2 / n - mean**2
    present = hist > 0
    out: Stats = {
        "min": values[present.argmax(axis=1)],
        "max": values[255 - present[:, ::-1].argmax(axis=1)],
        "mean": mean,
        "std": np.sqrt(np.maximum(var, 0.0)),
    }
    cdf = np.cumsum(hist, axis=1) / n[:, None]
    for name, q in QUANTILES.items():
        out[name] = values[(cdf < q - 1e-12).sum(axis=1)]
    out = {k: v.reshape(3, 1, 1) for k, v in out.items()}
    out["count"] = np.array([len(frames)], dtype=np.int64)
    return out


def aggregate(stats: Sequence[Mapping[str, Mapping[str, np.ndarray]]]) -> dict[str, Stats]:
    """Combines per-episode stats into dataset stats (features present in every episode's stats).

    Mean and std are combined exactly from counts, means and variances; quantiles are count-weighted.
    """
    if not stats:
        return {}
    keys = set(stats[0])
    for s in stats[1:]:
        keys &= set(s)
    out: dict[str, Stats] = {}
    for key in sorted(keys):
        parts = [{k: np.asarray(v, dtype=np.float64) for k, v in s[key].items()} for s in stats]
        counts = np.array([float(p["count"].reshape(-1)[0]) for p in parts])
        w = counts / counts.sum()
        shape = parts[0]["mean"].shape
        wb = w.reshape((-1,) + (1,) * len(shape))
        means = np.stack([p["mean"] for p in parts])
        mean = (wb * means).sum(axis=0)
        var = (wb * (np.stack([p["std"] for p in parts]) ** 2 + (means - mean) ** 2)).sum(axis=0)
        agg: Stats = {
            "min": np.min(np.stack([p["min"] for p in parts]), axis=0),
            "max": np.max(np.stack([p["max"] for p in parts]), axis=0),
            "mean": mean,
            "std": np.sqrt(np.maximum(var, 0.0)),
            "count": np.array([int(counts.sum())], dtype=np.int64),
        }
        for q in QUANTILES:
            if all(q in p for p in parts):
                agg[q] = (wb * np.stack([p[q] for p in parts])).sum(axis=0)
        out[key] = agg
    return out


def to_json(stats: Mapping[str, Mapping[str, np.ndarray]]) -> dict[str, dict[str, list]]:
    """Stats as plain lists, as LeRobot writes ``meta/stats.json``."""
    return {k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in stats.items()}


def from_columns(row: Mapping[str, object]) -> dict[str, Stats]:
    """Per-episode stats from a ``meta/episodes`` row's ``stats/<feature>/<stat>`` columns."""
    out: dict[str, Stats] = {}
    for col, value in row.items():
        if not col.startswith("stats/") or value is None:
            continue
        feature, _, stat = col[len("stats/") :].rpartition("/")
        out.setdefault(feature, {})[stat] = np.asarray(value)
    return {k: v for k, v in out.items() if "count" in v and "mean" in v and "std" in v}
