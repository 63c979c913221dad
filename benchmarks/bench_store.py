"""Episode store speed: episodes/s written and read (LeRobot v3.0, lossless H.264 RGB video).

Default workload, as the collection writes it: 2 cameras at 128x128, 150 steps, 4-D actions, 9-D
proprio. Frames are either a rendered-looking scene (smooth gradients, moving boxes: what the codec
sees from MuJoCo) or uniform noise (the codec's worst case). Reports median and spread (min, max,
interquartile range) per episode, and the bytes per episode on disk.

    .venv/bin/python benchmarks/bench_store.py --episodes 20 --frames scene
    .venv/bin/python benchmarks/bench_store.py --episodes 10 --frames noise --depth --pointcloud 1024
    .venv/bin/python benchmarks/bench_store.py --codecs --from-dataset DIR   # the codec table in video.py
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from raea.datasets import LeRobotDataset, LeRobotWriter
from raea.schema import EmbodimentSpec, Episode

EMB = EmbodimentSpec("sawyer", ("dx", "dy", "dz", "grip"), tuple(f"p{i}" for i in range(9)))


def scene(T: int, size: int, rng: np.random.Generator) -> np.ndarray:
    """Render-like frames: a lit gradient background and two boxes moving smoothly."""
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    base = np.stack([0.3 + 0.4 * yy, 0.35 + 0.3 * xx, 0.5 - 0.2 * yy * xx], -1)
    out = np.empty((T, size, size, 3), np.uint8)
    colors = rng.uniform(0.2, 1.0, (2, 3))
    for t in range(T):
        img = base.copy()
        for k in range(2):
            cx = int(size * (0.3 + 0.4 * np.sin(0.03 * t + k)))
            cy = int(size * (0.5 + 0.2 * np.cos(0.02 * t + 2 * k)))
            img[max(cy - 10, 0) : cy + 10, max(cx - 14, 0) : cx + 14] = colors[k]
        out[t] = (img * 255).astype(np.uint8)
    return out


def make(k: int, T: int, size: int, frames: str, depth: bool, points: int) -> Episode:
    rng = np.random.default_rng(k)
    cams = ("corner", "topview")
    if frames == "noise":
        images = {c: rng.integers(0, 256, (T, size, size, 3), dtype=np.uint8) for c in cams}
    else:
        images = {c: scene(T, size, rng) for c in cams}
    return Episode(
        source="bench",
        embodiment=EMB,
        episode_id=f"bench/{k:06d}",
        task="drawer-open-v3",
        instructions=["open the drawer", "pull the drawer open"],
        images=images,
        proprio=rng.standard_normal((T, 9)).astype(np.float32),
        actions=rng.standard_normal((T, 4)).astype(np.float32),
        depth={c: rng.random((T, size, size)).astype(np.float32) for c in cams} if depth else None,
        pointcloud=rng.random((T, points, 3)).astype(np.float32) if points else None,
        success=np.arange(T) > T - 5,
        seed=k,
    )


CODECS = [
    ("libx264rgb", "rgb24", {"qp": "0", "preset": "ultrafast"}),
    ("libx264rgb", "rgb24", {"qp": "0", "preset": "medium", "threads": "1", "g": "16"}),
    ("libx264", "yuv444p", {"qp": "0", "preset": "medium", "threads": "1", "g": "16"}),
    ("libsvtav1", "yuv420p", {"crf": "30", "preset": "12"}),
]


def compare_codecs(frames: np.ndarray, fps: int = 80) -> None:
    """Encode/decode CPU time, size and max error of the candidate codecs (the table in raea/datasets/video.py)."""
    import av

    for codec, pix, opts in CODECS:
        path = Path(tempfile.mkdtemp()) / "v.mp4"
        t0 = time.process_time()
        with av.open(str(path), "w") as c:
            s = c.add_stream(codec, rate=fps)
            assert isinstance(s, av.VideoStream)
            s.width, s.height, s.pix_fmt, s.options = frames.shape[2], frames.shape[1], pix, opts
            for img in frames:
                c.mux(s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")))
            c.mux(s.encode(None))
        enc = time.process_time() - t0
        t0 = time.process_time()
        with av.open(str(path)) as c:
            out = np.stack([f.to_ndarray(format="rgb24") for f in c.decode(video=0)])
        dec = time.process_time() - t0
        err = int(np.abs(out.astype(int) - frames).max())
        print(
            f"{codec:>10} {pix:<8} {opts}: encode CPU {enc * 1e3:5.0f} ms  decode CPU {dec * 1e3:5.0f} ms  "
            f"{path.stat().st_size / 1e6:5.2f} MB  max|error| {err}"
        )


def spread(xs: list[float]) -> str:
    q = statistics.quantiles(xs, n=4) if len(xs) > 1 else [xs[0]] * 3
    return f"median {statistics.median(xs) * 1e3:7.1f} ms  IQR {q[0] * 1e3:.1f}-{q[2] * 1e3:.1f}  min {min(xs) * 1e3:.1f}  max {max(xs) * 1e3:.1f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--frames", choices=["scene", "noise"], default="scene")
    ap.add_argument("--depth", action="store_true")
    ap.add_argument("--pointcloud", type=int, default=0, help="points per step (0: none)")
    ap.add_argument("--dir", type=Path, default=None, help="where to write (default: a temp folder)")
    ap.add_argument("--codecs", action="store_true", help="only compare candidate codecs on camera streams")
    ap.add_argument(
        "--from-dataset", type=Path, default=None, help="with --codecs: use this dataset's frames"
    )
    a = ap.parse_args()
    if a.codecs:
        if a.from_dataset is None:
            compare_codecs(make(0, a.steps, a.size, a.frames, False, 0).images["corner"])
            return
        real = LeRobotDataset(a.from_dataset)
        for i in range(len(real)):
            for cam, frames in real[i].images.items():
                print(f"episode {i} camera {cam}: {frames.shape}")
                compare_codecs(frames, fps=round(real.fps))
        return
    eps = [make(k, a.steps, a.size, a.frames, a.depth, a.pointcloud) for k in range(a.episodes)]
    root = (a.dir or Path(tempfile.mkdtemp(prefix="bench_store_"))) / "ds"
    kw = dict(
        embodiment=EMB,
        fps=80.0,
        robot_type="sawyer",
        source="bench",
        cameras={"corner": (a.size, a.size), "topview": (a.size, a.size)},
        depth=a.depth,
        pointcloud_points=a.pointcloud or None,
    )
    write, write_cpu = [], []
    with LeRobotWriter(root, **kw) as w:  # type: ignore[arg-type]
        for ep in eps:
            t0, c0 = time.perf_counter(), time.process_time()
            w.add_episode(ep)
            write.append(time.perf_counter() - t0)
            write_cpu.append(time.process_time() - c0)
    ds = LeRobotDataset(root)
    read, read_cpu, read_meta = [], [], []
    for i in np.random.default_rng(0).permutation(len(ds)):
        t0, c0 = time.perf_counter(), time.process_time()
        ds.load_episode(int(i))
        read.append(time.perf_counter() - t0)
        read_cpu.append(time.process_time() - c0)
        t0 = time.perf_counter()
        ds.load_episode(int(i), images=False)
        read_meta.append(time.perf_counter() - t0)
    size = sum(p.stat().st_size for p in root.rglob("*") if p.is_file()) / len(eps)
    print(
        f"2-core CPU container, {os.cpu_count()} visible CPUs; {a.episodes} episodes x {a.steps} steps, "
        f"2 cameras {a.size}x{a.size} ({a.frames}), depth={a.depth}, pointcloud={a.pointcloud}"
    )
    print(
        f"load average during the run: {os.getloadavg()[0]:.1f} (other jobs on the 2 cores inflate wall times)"
    )
    print(f"write  {len(eps) / sum(write):6.2f} episodes/s   per episode: {spread(write)}")
    print(f"       CPU time per episode: {spread(write_cpu)}")
    print(f"read   {len(eps) / sum(read):6.2f} episodes/s   per episode: {spread(read)}")
    print(f"       CPU time per episode: {spread(read_cpu)}")
    print(
        f"read without images {len(eps) / sum(read_meta):6.1f} episodes/s   per episode: {spread(read_meta)}"
    )
    print(f"disk   {size / 1e6:.2f} MB per episode ({root})")


if __name__ == "__main__":
    main()
