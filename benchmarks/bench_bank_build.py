"""Memory bank build throughput with the real encoders on a real collected dataset (paper §3.2).

The machine is shared, so wall-clock rates swing with other jobs; the CPU time of the build (user + system,
all threads) and the load average are reported beside them.

Builds the bank ``--repeats`` times into fresh folders and reports fragments/s, episode frames/s (steps
covered per second) and images/s (keyframes x cameras encoded per second), as medians with min/max, plus
the peak resident memory of the process. The encoders are loaded and warmed up (ONNX export cached) before
timing; a decode-only pass measures how much of the time is video decoding.

    MUJOCO_GL=egl .venv/bin/raea collect metaworld --tasks drawer-open-v3,button-press-topdown-v3 \
        --episodes 3 --cameras corner,topview --size 128 --out /tmp/bankdemo
    .venv/bin/python benchmarks/bench_bank_build.py --source /tmp/bankdemo --repeats 3
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from raea.bank import BuildConfig, build_bank
from raea.datasets import LeRobotDataset
from raea.encoders import load_encoders


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def decode_pass(datasets: list[tuple[str, LeRobotDataset]], cameras: list[str]) -> tuple[float, int]:
    t, frames = time.perf_counter(), 0
    for _, ds in datasets:
        for i in range(len(ds)):
            frames += ds.load_episode(i, cameras=cameras).length
    return time.perf_counter() - t, frames


def cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def stats(xs: list[float]) -> dict[str, float]:
    return {"median": round(float(np.median(xs)), 2), "min": round(min(xs), 2), "max": round(max(xs), 2)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--source", type=Path, action="append", required=True)
    ap.add_argument("--fragment-length", type=int, default=BuildConfig.fragment_length)
    ap.add_argument("--stride", type=int, default=BuildConfig.stride)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=None, help="write the result JSON here")
    args = ap.parse_args()
    datasets = [(str(p), LeRobotDataset(p)) for p in args.source]
    cameras = datasets[0][1].cameras
    t = time.perf_counter()
    enc = load_encoders(("text", "image"))
    ep = datasets[0][1].load_episode(0, cameras=cameras)
    enc.encoders["image"].encode(ep.images[cameras[0]][:8])  # warm up (ONNX export / session)
    enc.encoders["text"].encode(ep.instructions[:1])
    load_s = time.perf_counter() - t
    decode_s, frames = decode_pass(datasets, cameras)
    cfg = BuildConfig(fragment_length=args.fragment_length, stride=args.stride, batch_size=args.batch_size)
    walls, cpus, n_frag = [], [], 0
    for _ in range(args.repeats):
        out = Path(tempfile.mkdtemp(prefix="bench_bank_")) / "bank"
        t, c = time.perf_counter(), cpu_s()
        m = build_bank(out, datasets, enc, cfg, progress=False)
        walls.append(time.perf_counter() - t)
        cpus.append(cpu_s() - c)
        n_frag = m["counts"]["fragments"]
        shutil.rmtree(out.parent)
    images = n_frag * len(cameras)
    result = {
        "machine": "2-core CPU container",
        "sources": [str(p) for p in args.source],
        "cameras": cameras,
        "image_size": list(ep.images[cameras[0]].shape[1:3]),
        "episodes": sum(len(ds) for _, ds in datasets),
        "episode_frames": frames,
        "fragments": n_frag,
        "fragment_length": args.fragment_length,
        "stride": args.stride,
        "encoder_load_and_warmup_s": round(load_s, 2),
        "decode_only_s": round(decode_s, 2),
        "build_wall_s": stats(walls),
        "fragments_per_s": stats([n_frag / w for w in walls]),
        "episode_frames_per_s": stats([frames / w for w in walls]),
        "images_encoded_per_s": stats([images / w for w in walls]),
        "build_cpu_s": stats(cpus),
        "episode_frames_per_cpu_s": stats([frames / c for c in cpus]),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "peak_rss_mib": round(peak_rss_mib(), 1),
        "repeats": args.repeats,
    }
    print(json.dumps(result, indent=1))
    if args.out:
        args.out.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
