"""Shared helpers of the crash-kill and corruption tests (``tests/test_crash_kills.py``,
``tests/test_corruption.py``) and of ``benchmarks/bench_crash.py`` (tests only).

- Stand-in encoders with the real interface (text: a fixed random unit vector per string; image: a fixed
  projection of 4x4 block-mean colours, with tokens), wrapped in the real ``MultiModalEncoder``.
- Small synthetic LeRobot datasets written by the real ``LeRobotWriter``.
- A launcher for real ``raea`` CLI processes: ``python -m raea.cli ARGS`` (real encoders), or
  ``python tests/crash_synth.py --fake-encoders ARGS``, which swaps only the encoder factories
  (``raea.encoders.load_encoders`` / ``encoders_for``) for the stand-ins and then runs ``raea.cli.main``
  unchanged, so every other code path is the real command's.
- The kill harness: each job (``collect``, ``bank-build``, ``bank-add``, ``train``) is started as a
  subprocess, SIGKILLed at seeded moments chosen by polling its progress on disk, rerun, and checked
  after every kill (the committed state only moves forward, a consumer gets a verified object or a
  ``UserError``) and at the end (bit-identical to an uninterrupted run, ``verify`` passes).
- The corruptions of the corruption suite (truncate, random bytes, one-byte flip).
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve()
REPO = HERE.parent.parent

# ------------------------------------------------------------------------------------------ encoders


def _unit(x: np.ndarray) -> np.ndarray:
    return (x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)).astype(np.float32)


class FakeText:
    """Each distinct string -> a fixed random unit vector (384-d)."""

    modality = "text"
    dim = 384
    identity = "text:fake-crash:v1"

    def encode(self, texts: Sequence[str]) -> np.ndarray:
        return _unit(
            np.stack([np.random.default_rng(zlib.crc32(t.encode())).standard_normal(384) for t in texts])
        )


class FakeImage:
    """An image -> 16 tokens from its 4x4 block-mean colours (fixed random projection, 1280-d)."""

    modality = "image"
    dim = 1280
    identity = "image:fake-crash-tokens:v1"

    def __init__(self) -> None:
        self.w = np.random.default_rng(3).standard_normal((3, 1280)).astype(np.float32)
        self.pos = np.random.default_rng(4).standard_normal((16, 1280)).astype(np.float32) * 0.1

    def encode_tokens(self, images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        b, h, w, _ = images.shape
        blocks = images.reshape(b, 4, h // 4, 4, w // 4, 3).mean(axis=(2, 4)).reshape(b, 16, 3) / 255.0
        tokens = (blocks - 0.5) @ self.w + self.pos
        return _unit(tokens.mean(axis=1)), tokens.astype(np.float32)

    def encode(self, images: np.ndarray) -> np.ndarray:
        return self.encode_tokens(images)[0]


def fake_encoder() -> Any:
    from raea.encoders import MultiModalEncoder

    return MultiModalEncoder({"text": FakeText(), "image": FakeImage()}, dim=64, seed=0)


# ------------------------------------------------------------------------------------------ datasets

SIZE = 32
CAMERA = "corner"


def embodiment() -> Any:
    from raea.schema import EmbodimentSpec

    return EmbodimentSpec(
        name="toy-sawyer", action_names=("dx", "dy", "dz", "grip"), proprio_names=("x", "y", "z", "g")
    )


def make_episode(task: str, k: int, T: int, source: str = "synth") -> Any:
    """Episode ``k`` of ``task``: seeded random actions/proprio, frames in the task's colour with a moving
    square (so the stand-in image encoder tells frames apart)."""
    from raea.schema import Episode

    rng = np.random.default_rng(zlib.crc32(f"{source}/{task}/{k}".encode()))
    colour = rng.integers(40, 220, 3).astype(np.uint8)
    img = np.broadcast_to(colour, (T, SIZE, SIZE, 3)).copy()
    for t in range(T):
        y = (t + k) % (SIZE - 8)
        img[t, y : y + 8, 8:16] = 255
    return Episode(
        source=source,
        embodiment=embodiment(),
        episode_id=f"{task}/{k:06d}",
        task=task,
        instructions=[f"do {task}", f"please {task.replace('-', ' ')}"],
        images={CAMERA: img},
        proprio=rng.standard_normal((T, 4)).astype(np.float32),
        actions=rng.standard_normal((T, 4)).astype(np.float32),
        success=np.arange(T) >= T - 2,
        seed=k,
        fps=10.0,
    )


def write_dataset(root: Path, tasks: Sequence[str], per_task: int, T: int, source: str = "synth") -> Path:
    """A LeRobot v3.0 dataset of ``per_task`` synthetic episodes of each task (one camera, 32x32)."""
    from raea.datasets import LeRobotWriter

    with LeRobotWriter(
        root,
        embodiment=embodiment(),
        fps=10.0,
        robot_type="sawyer",
        source=source,
        cameras={CAMERA: (SIZE, SIZE)},
        fingerprint={"generator": "crash_synth", "version": 1},
    ) as w:
        for task in tasks:
            for k in range(per_task):
                w.add_episode(make_episode(task, k, T, source))
    return root


# ---------------------------------------------------------------------------------------- processes


def cli_argv(args: Sequence[str], fake: bool) -> list[str]:
    """The command line of a ``raea`` CLI process (see the module docstring)."""
    if not fake:
        return [sys.executable, "-m", "raea.cli", *args]
    return [sys.executable, str(HERE), "--fake-encoders", *args]


def child_env(cache: Path) -> dict[str, str]:
    env = os.environ.copy()
    env.update(
        RAEA_CACHE=str(cache),
        MUJOCO_GL=env.get("MUJOCO_GL", "egl"),
        HF_HUB_OFFLINE="1",
        TRANSFORMERS_OFFLINE="1",
        TOKENIZERS_PARALLELISM="false",
        OMP_NUM_THREADS="1",
        PYTHONUNBUFFERED="1",
    )
    return env


def seed_cache(cache: Path) -> None:
    """Links the user's exported ONNX image encoders into a fresh raea cache (saves a 7 s export)."""
    cache.mkdir(parents=True, exist_ok=True)
    user = Path.home() / ".cache" / "raea" / "onnx"
    if user.is_dir() and not (cache / "onnx").exists():
        (cache / "onnx").mkdir()
        for p in user.glob("*.onnx"):
            (cache / "onnx" / p.name).symlink_to(p)


def run_cli(argv: list[str], env: dict[str, str], timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run(argv, env=env, capture_output=True, text=True, timeout=timeout, cwd=REPO)


def _patch_fake_encoders() -> None:
    import raea.encoders as enc

    enc.load_encoders = lambda *a, **k: fake_encoder()  # type: ignore[assignment]
    enc.encoders_for = lambda identity=None, state_dim=None: fake_encoder()  # type: ignore[assignment]


def _main(argv: list[str]) -> int:
    if "--fake-encoders" in argv:
        argv.remove("--fake-encoders")
        _patch_fake_encoders()
    from raea.cli import main

    return main(argv)


# ------------------------------------------------------------------------------------- comparisons


def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def temp_leftovers(root: Path) -> list[Path]:
    """Hidden temp files and folders of interrupted writes (``.NAME.XXXX.tmp``, ``.tmp-XXXX``)."""
    if not root.exists():
        return []
    return sorted(p for p in root.rglob(".*") if p.name.endswith(".tmp") or p.name.startswith(".tmp-"))


def dataset_content(root: Path, check: str = "cheap") -> list[dict[str, Any]]:
    """Every episode of the dataset at ``root`` as plain arrays (through the real reader)."""
    from raea.datasets import open_dataset

    ds = open_dataset(root, check=check)
    out = []
    for i in range(len(ds)):
        ep = ds.load_episode(i)
        out.append(
            {
                "episode_id": ep.episode_id,
                "task": ep.task,
                "instructions": list(ep.instructions),
                "actions": ep.actions,
                "proprio": ep.proprio,
                "images": {c: ep.images[c] for c in sorted(ep.images)},
                "success": ep.success,
                "seed": ep.seed,
                "fps": ep.fps,
                "embodiment": ep.embodiment.to_dict(),
                "source": ep.source,
                "key": ds.episode_key(i),
            }
        )
    return out


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        if a is None or b is None:
            return a is b
        return bool(np.asarray(a).shape == np.asarray(b).shape and np.array_equal(a, b))
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return bool(a == b)


def diff_episodes(got: list[dict], want: list[dict]) -> list[str]:
    """What differs between two :func:`dataset_content` lists (``got`` may be a prefix of ``want``)."""
    out = []
    if len(got) > len(want):
        out.append(f"{len(got)} episodes, the reference has {len(want)}")
    for i, (g, w) in enumerate(zip(got, want, strict=False)):
        bad = [k for k in w if not _same(g.get(k), w[k])]
        if bad:
            out.append(f"episode {i} differs from the reference in {bad}")
    return out


def bank_content(root: Path) -> dict[str, Any]:
    """A complete or partial bank's committed vectors and segment payloads, read without raea's reader
    (rows are fragment ids, whatever the segmentation)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    m = json.loads((root / "manifest.json").read_text())
    rows = int(m["vectors"]["rows"])
    vec = np.load(root / "vectors.npy", mmap_mode="r")
    tables = [pq.read_table(root / s["file"]) for s in m["segments"]]
    table = pa.concat_tables(tables) if tables else None
    return {
        "rows": rows,
        "vectors": np.array(vec[:rows]),
        "payload": {} if table is None else {c: table.column(c).to_pylist() for c in table.column_names},
        "counts": m["counts"],
        "tasks": m["tasks"],
        "complete": bool(m.get("complete")),
    }


def diff_bank_prefix(got: dict, want: dict) -> list[str]:
    """Problems unless ``got``'s committed rows are the first rows of ``want``'s."""
    n = got["rows"]
    out = []
    if n > want["rows"]:
        return [f"{n} committed rows, the reference has {want['rows']}"]
    if not np.array_equal(got["vectors"], want["vectors"][:n]):
        out.append(f"vectors of rows 0..{n - 1} differ from the reference")
    for col, values in got["payload"].items():
        if values != want["payload"].get(col, [])[:n]:
            out.append(f"segment column {col!r} of rows 0..{n - 1} differs from the reference")
    if n and set(got["payload"]) != set(want["payload"]):
        out.append("segment columns differ from the reference")
    return out


def safetensors_equal(a: Path, b: Path) -> bool:
    from safetensors.numpy import load_file

    x, y = load_file(str(a)), load_file(str(b))
    return x.keys() == y.keys() and all(x[k].dtype == y[k].dtype and np.array_equal(x[k], y[k]) for k in x)


def checkpoint_problems(folder: Path) -> list[str]:
    """Independent re-check of a checkpoint folder: every file of its checksums.json matches."""
    try:
        sums = json.loads((folder / "checksums.json").read_text())
    except (OSError, ValueError) as e:
        return [f"{folder}: unreadable checksums.json ({e})"]
    return [
        f"{folder / name}: missing or changed"
        for name, sha in sums.items()
        if not (folder / name).is_file() or sha256(folder / name) != sha
    ]


def complete_checkpoints(run: Path) -> dict[int, Path]:
    root = run / "checkpoints"
    out = {}
    for p in sorted(root.glob("step-*")) if root.is_dir() else []:
        if (p / "checksums.json").is_file():
            out[int(p.name.split("-")[1])] = p
    return out


# ------------------------------------------------------------------------------------------ harness


@dataclass
class Phase:
    """When to kill: once ``trigger(job, work, at_start)`` holds (polled), after a seeded delay."""

    name: str
    trigger: Callable[[Any, Path, Any], bool]
    delay: tuple[float, float]
    poll: float = 0.004


@dataclass
class KillRecord:
    job: str
    chain: int
    phase: str
    delay: float
    delivered: bool
    landed: str = ""
    outcome: str = ""
    problems: list[str] = field(default_factory=list)

    @property
    def survived(self) -> bool:
        return self.delivered and not self.problems


@dataclass
class JobResult:
    job: str
    records: list[KillRecord] = field(default_factory=list)
    chains: int = 0
    identical: list[bool] = field(default_factory=list)
    verified: list[bool] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    notes: set[str] = field(default_factory=set)
    wall_s: float = 0.0
    reference_s: float = 0.0

    @property
    def attempted(self) -> int:
        return sum(r.delivered for r in self.records)

    @property
    def survived(self) -> int:
        return sum(r.survived for r in self.records)

    @property
    def ok(self) -> bool:
        return (
            not self.problems
            and self.survived == self.attempted
            and all(self.identical)
            and all(self.verified)
            and bool(self.identical)
        )

    def phases(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for r in self.records:
            if r.delivered:
                out[r.landed] = out.get(r.landed, 0) + 1
        return out

    def report(self) -> str:
        lines = [
            f"{self.job}: {self.survived}/{self.attempted} kills survived, {self.chains} chain(s), "
            f"reruns identical {self.identical}, verify {self.verified}, {self.wall_s:.1f} s"
        ]
        lines += [f"  landed {k}: {v}" for k, v in sorted(self.phases().items())]
        for r in self.records:
            mark = "ok " if r.survived else ("-- " if not r.delivered else "BAD")
            lines.append(
                f"  {mark} chain {r.chain} phase {r.phase} +{r.delay:.3f}s -> {r.landed}: {r.outcome}"
            )
            lines += [f"      problem: {p}" for p in r.problems]
        lines += [f"  problem: {p}" for p in self.problems]
        lines += [f"  note: {n}" for n in sorted(self.notes)]
        return "\n".join(lines)


class Job:
    """One crash-tested command; subclasses say how to run, poll, check and compare it."""

    name = ""
    chain_length = 4

    def __init__(self, base: Path, fake: bool, cache: Path) -> None:
        self.base, self.fake, self.cache = Path(base), fake, Path(cache)
        self.env = child_env(self.cache)
        self.ref: Any = None
        self.reference_s = 0.0
        self.notes: set[str] = set()

    # to override ----------------------------------------------------------------------------------
    def args(self, work: Path) -> list[str]:
        raise NotImplementedError

    def reset(self, work: Path) -> None:
        """Makes the state a chain starts from (default: nothing there)."""
        for p in (work, self.scratch(work)):
            if p.exists():
                shutil.rmtree(p)

    def scratch(self, work: Path) -> Path:
        """A job-owned folder beside ``work`` (e.g. a feature cache)."""
        return work.parent / f"{work.name}-scratch"

    def load_reference(self, ref: Path) -> Any:
        raise NotImplementedError

    def phases(self) -> list[Phase]:
        raise NotImplementedError

    def state(self, work: Path) -> Any:
        """A summary of the committed state (compared across kills)."""
        raise NotImplementedError

    def check(self, work: Path, before: Any) -> tuple[Any, str, str, list[str]]:
        """After a kill: (new state, where the kill landed, what the consumer got, problems)."""
        raise NotImplementedError

    def done(self, work: Path) -> bool:
        """Whether the job has completed (its rerun would change nothing)."""
        raise NotImplementedError

    def rerun_ok(self, proc: subprocess.CompletedProcess, work: Path) -> list[str]:
        return [] if proc.returncode == 0 else [_failed(proc)]

    def final(self, work: Path) -> tuple[bool, bool, list[str]]:
        """(bit-identical to the reference, verify passed, problems) of a finished chain."""
        raise NotImplementedError

    # shared ---------------------------------------------------------------------------------------
    def argv(self, work: Path) -> list[str]:
        return cli_argv(self.args(work), self.fake)

    def reference(self) -> None:
        ref = self.base / "reference"
        self.reset(ref)
        t0 = time.perf_counter()
        proc = run_cli(self.argv(ref), self.env)
        self.reference_s = time.perf_counter() - t0
        if proc.returncode != 0:
            raise RuntimeError(f"{self.name}: the uninterrupted reference run failed: {_failed(proc)}")
        self.ref = self.load_reference(ref)


def _failed(proc: subprocess.CompletedProcess) -> str:
    tail = (proc.stderr or proc.stdout or "").strip().splitlines()[-3:]
    return f"exit status {proc.returncode}: {' | '.join(tail)}"


def _cli_quiet(argv: list[str]) -> int:
    """``raea.cli.main(argv)`` in this process, its output swallowed; returns the exit status."""
    import contextlib
    import io

    from raea.cli import main

    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        return main(argv)


def _consume(fn: Callable[[], Any]) -> tuple[str, Any, str | None]:
    """Runs a consumer: ("ok", value, None), ("refused", None, message) or ("crash", None, message)."""
    from raea.errors import UserError

    try:
        return "ok", fn(), None
    except UserError as e:
        return "refused", None, f"{type(e).__name__}: {str(e)[:160]}"
    except Exception as e:  # noqa: BLE001 - any other type is what the harness reports
        return "crash", None, f"{type(e).__name__}: {str(e)[:300]}"


def _wait(proc: subprocess.Popen, until: Callable[[], bool], poll: float, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while proc.poll() is None and time.monotonic() < deadline:
        try:
            if until():
                return True
        except (OSError, ValueError):
            pass
        time.sleep(poll)
    return False


def run_job(
    job: Job, kills: int, seed: int = 0, log: Callable[[str], None] | None = None, timeout: float = 300
) -> JobResult:
    """SIGKILLs ``job`` ``kills`` times at seeded moments over chains of kills, each ending with a rerun to
    completion; returns what was checked. ``job.reference()`` must have run."""
    rng = random.Random(f"{seed}/{job.name}")
    result = JobResult(job.name, reference_s=job.reference_s)
    phases = job.phases()
    t0 = time.perf_counter()
    attempts = 0
    while result.attempted < kills and attempts < 3 * kills + 3:
        chain = result.chains
        result.chains += 1
        work = job.base / f"chain-{chain:02d}"
        job.reset(work)
        state = job.state(work)
        in_chain = 0
        while in_chain < job.chain_length and result.attempted < kills and not job.done(work):
            attempts += 1
            phase = phases[in_chain % len(phases)]
            delay = rng.uniform(*phase.delay)
            record = KillRecord(job.name, chain, phase.name, delay, delivered=False)
            proc = subprocess.Popen(
                job.argv(work), env=job.env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=REPO
            )
            try:
                _wait(
                    proc,
                    lambda phase=phase, work=work, state=state: phase.trigger(job, work, state),
                    phase.poll,
                    timeout,
                )
                end = time.monotonic() + delay
                while proc.poll() is None and time.monotonic() < end:
                    time.sleep(0.002)
                if proc.poll() is None:
                    proc.send_signal(signal.SIGKILL)
                    record.delivered = True
                out, err = proc.communicate(timeout=timeout)
            finally:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
            if not record.delivered:
                done = subprocess.CompletedProcess(proc.args, proc.returncode, out, err)
                record.landed, record.outcome = "missed", "the process finished before the kill"
                record.problems = job.rerun_ok(done, work)
                result.records.append(record)
                if record.problems:
                    break
                continue
            in_chain += 1
            state, record.landed, record.outcome, record.problems = job.check(work, state)
            result.records.append(record)
            if log:
                log(f"{job.name} chain {chain} kill {result.attempted}: {record.landed}: {record.outcome}")
        proc_done = run_cli(job.argv(work), job.env, timeout=timeout)
        problems = job.rerun_ok(proc_done, work)
        if problems:
            result.problems += [f"chain {chain} final rerun: {p}" for p in problems]
            result.identical.append(False)
            result.verified.append(False)
            continue
        identical, verified, problems = job.final(work)
        result.identical.append(identical)
        result.verified.append(verified)
        result.problems += [f"chain {chain}: {p}" for p in problems]
        if log:
            log(f"{job.name} chain {chain} done: identical {identical}, verify {verified}")
    result.wall_s = time.perf_counter() - t0
    result.notes |= job.notes
    return result


# ------------------------------------------------------------------------------------------- collect


class CollectJob(Job):
    """``raea collect metaworld`` of a few episodes of one task (32x32, one camera, one worker)."""

    name = "collect"

    def __init__(self, base: Path, fake: bool, cache: Path, episodes: int = 3, task: str = "drawer-open-v3"):
        super().__init__(base, fake, cache)
        self.episodes, self.task = episodes, task

    def args(self, work: Path) -> list[str]:
        return [
            "collect", "metaworld", "--tasks", self.task, "--episodes", str(self.episodes), "--out", str(work),
            "--workers", "1", "--cameras", CAMERA, "--size", str(SIZE), "--seed", "0", "--no-progress",
        ]  # fmt: skip

    def argv(self, work: Path) -> list[str]:
        return cli_argv(self.args(work), fake=False)  # no encoder: always the plain CLI

    def load_reference(self, ref: Path) -> Any:
        return dataset_content(ref)

    def phases(self) -> list[Phase]:
        def started(job: Job, work: Path, at: Any) -> bool:
            return True

        def staging(job: Job, work: Path, at: Any) -> bool:
            return any(p.name.endswith(".tmp") for d in ("data", "videos") for p in (work / d).rglob(".*"))

        def committed(job: Job, work: Path, at: Any) -> bool:
            return len(_committed_ids(work)) > len(at)

        return [
            Phase("startup", started, (0.0, 0.6 * self.reference_s)),
            Phase("staging an episode", staging, (0.0, 0.03), poll=0.002),
            Phase("just after a commit", committed, (0.0, 0.05), poll=0.002),
            Phase("between commits", committed, (0.1, 1.0)),
        ]

    def state(self, work: Path) -> list[str]:
        return _committed_ids(work)

    def done(self, work: Path) -> bool:
        return len(_committed_ids(work)) >= self.episodes and not temp_leftovers(work)

    def check(self, work: Path, before: list[str]) -> tuple[Any, str, str, list[str]]:
        ids = _committed_ids(work)
        want = [e["episode_id"] for e in self.ref]
        problems = []
        if ids != want[: len(ids)]:
            problems.append(f"committed ids {ids} are not a prefix of the reference's {want}")
        if len(ids) < len(before) or ids[: len(before)] != before:
            problems.append(f"committed ids went from {before} to {ids}")
        status, content, msg = _consume(lambda: dataset_content(work))
        if status == "ok":
            outcome = f"opened, {len(content)} verified episode(s)"
            problems += diff_episodes(content, self.ref)
            if len(content) != len(ids):
                problems.append(f"the reader sees {len(content)} episodes, {len(ids)} are committed")
        elif status == "refused":
            outcome = f"refused ({msg})"
            if ids:
                problems.append(f"{len(ids)} committed episode(s), yet the dataset is refused: {msg}")
        else:
            outcome = f"CRASH ({msg})"
            problems.append(f"opening the dataset raised {msg}")
        return ids, _collect_landed(work, ids), outcome, problems

    def final(self, work: Path) -> tuple[bool, bool, list[str]]:
        from raea.datasets.verify import verify_dataset

        content = dataset_content(work, check="full")
        problems = diff_episodes(content, self.ref)
        if len(content) != len(self.ref):
            problems.append(f"{len(content)} episodes, the reference has {len(self.ref)}")
        verified = _cli_quiet(["data", "verify", str(work), "--no-progress"]) == 0
        if not verified:
            problems += [f"raea data verify: {p}" for p in verify_dataset(work, progress=False)]
        return not diff_episodes(content, self.ref) and len(content) == len(self.ref), verified, problems


def _committed_ids(root: Path) -> list[str]:
    """Episode ids of the committed rows of ``meta/episodes`` (read with pyarrow, not raea)."""
    import pyarrow.parquet as pq

    ids: list[str] = []
    for p in sorted((root / "meta" / "episodes").glob("*/*.parquet")):
        ids += pq.read_table(p, columns=["raea/episode_id"]).column(0).to_pylist()
    return ids


def _collect_landed(work: Path, ids: list[str]) -> str:
    if not (work / "meta" / "info.json").is_file():
        return "before the dataset existed"
    files = list(work.glob("data/*/*.parquet")) + list(work.glob("videos/*/*/*.mp4"))
    orphans = [p for p in files if int(p.stem.split("-")[1]) >= len(ids)]
    info = json.loads((work / "meta" / "info.json").read_text())
    if temp_leftovers(work):
        return "mid-write (staged temp files left)"
    if orphans:
        return "between publishing an episode's files and its commit"
    if info.get("total_episodes") != len(ids):
        return "after a commit, before info.json"
    return "before the first commit" if not ids else "between commits (simulating)"


# ---------------------------------------------------------------------------------------------- bank


class BankBuildJob(Job):
    """``raea bank build`` of a synthetic dataset, committing a segment every ``commit_every`` fragments."""

    name = "bank-build"

    def __init__(self, base: Path, fake: bool, cache: Path, source: Path, commit_every: int = 12):
        super().__init__(base, fake, cache)
        self.source, self.commit_every = source, commit_every

    def args(self, work: Path) -> list[str]:
        return [
            "bank", "build", "--source", str(self.source), "--out", str(work),
            "--commit-every", str(self.commit_every), "--batch-size", "16", "--no-progress",
        ]  # fmt: skip

    def load_reference(self, ref: Path) -> Any:
        return bank_content(ref)

    def phases(self) -> list[Phase]:
        def started(job: Job, work: Path, at: Any) -> bool:
            return True

        def staged(job: Job, work: Path, at: Any) -> bool:
            m = _manifest(work)
            n = len(m["segments"]) if m else 0
            return len(list((work / "segments").glob("seg-*.parquet"))) > n

        def committed(job: Job, work: Path, at: Any) -> bool:
            m = _manifest(work)
            return m is not None and m["counts"]["fragments"] > (at or {}).get("fragments", 0)

        def all_rows(job: Job, work: Path, at: Any) -> bool:
            m = _manifest(work)
            return m is not None and m["counts"]["fragments"] == self.ref["rows"]

        return [
            Phase("startup", started, (0.0, 0.6 * self.reference_s)),
            Phase("segment written, not committed", staged, (0.0, 0.01), poll=0.001),
            Phase("after a segment commit", committed, (0.0, 0.15), poll=0.002),
            Phase("finishing (index, complete manifest)", all_rows, (0.0, 0.03), poll=0.001),
        ]

    def state(self, work: Path) -> dict | None:
        m = _manifest(work)
        return None if m is None else dict(m["counts"])

    def done(self, work: Path) -> bool:
        m = _manifest(work)
        return m is not None and bool(m.get("complete"))

    def check(self, work: Path, before: dict | None) -> tuple[Any, str, str, list[str]]:
        from raea.bank import MemoryBank
        from raea.bank.manifest import read_manifest

        problems = []
        status, m, msg = _consume(lambda: read_manifest(work))
        if status == "crash":
            problems.append(f"reading the manifest raised {msg}")
        if status != "ok":
            landed = "before the first manifest" if not (work / "manifest.json").exists() else "?"
            if (work / "manifest.json").exists():
                problems.append(f"a manifest exists but is unreadable: {msg}")
            bstatus, _, bmsg = _consume(lambda: MemoryBank.open(work))
            if bstatus != "refused":
                problems.append(f"MemoryBank.open of a folder without a bank: {bstatus} {bmsg}")
            return before, landed, f"no bank yet; MemoryBank.open refused ({bmsg})", problems
        counts = dict(m["counts"])
        if before and any(counts[k] < before[k] for k in ("fragments", "episodes", "segments")):
            problems.append(f"manifest counts went backwards: {before} -> {counts}")
        problems += diff_bank_prefix(bank_content(work), self.ref)
        bstatus, bank, bmsg = _consume(lambda: MemoryBank.open(work))
        if bstatus == "ok":
            outcome = f"opened a complete bank of {len(bank)} fragments"
            if not m.get("complete") or len(bank) != self.ref["rows"]:
                problems.append(f"MemoryBank.open accepted an unfinished bank ({counts})")
            problems += _search_problems(bank)
        elif bstatus == "refused":
            outcome = f"refused ({bmsg})"
            if m.get("complete"):
                problems.append(f"a complete bank is refused: {bmsg}")
        else:
            outcome = f"CRASH ({bmsg})"
            problems.append(f"MemoryBank.open raised {bmsg}")
        return counts, _bank_landed(work, m, self.ref["rows"]), outcome, problems

    def final(self, work: Path) -> tuple[bool, bool, list[str]]:
        from raea.bank import MemoryBank, verify_bank

        got = bank_content(work)
        problems = diff_bank_prefix(got, self.ref)
        if got["rows"] != self.ref["rows"] or got["counts"]["episodes"] != self.ref["counts"]["episodes"]:
            problems.append(f"counts {got['counts']}, the reference has {self.ref['counts']}")
        if got["tasks"] != self.ref["tasks"]:
            problems.append(f"task counts {got['tasks']}, the reference has {self.ref['tasks']}")
        identical = not problems
        verified = _cli_quiet(["bank", "verify", "--bank", str(work), "--no-progress"]) == 0
        if not verified:
            problems += [f"raea bank verify: {p}" for p in verify_bank(work, progress=False)]
        status, bank, msg = _consume(lambda: MemoryBank.open(work, check="full"))
        if status != "ok":
            problems.append(f"MemoryBank.open of the finished bank: {msg}")
        return identical, verified, problems


def _manifest(work: Path) -> dict | None:
    try:
        return json.loads((work / "manifest.json").read_text())
    except (OSError, ValueError):
        return None


def _search_problems(bank: Any) -> list[str]:
    """A search for the bank's own first and last vectors finds a fragment with that very vector."""
    q = np.asarray(bank.vectors[[0, len(bank) - 1]], np.float32)
    scores, ids = bank.search(q, k=min(3, len(bank)))
    if (ids[:, 0] < 0).any() or not np.allclose(bank.vectors_of(ids[:, 0]), q, atol=1e-6):
        return [f"searching the bank for its own vectors found {ids[:, 0]} (scores {scores[:, 0]})"]
    return []


def _bank_landed(work: Path, m: dict, total: int) -> str:
    rows = int(m["vectors"]["rows"])
    on_disk = np.load(work / "vectors.npy", mmap_mode="r").shape[0]
    segs = len(list((work / "segments").glob("seg-*.parquet"))) if (work / "segments").is_dir() else 0
    if m.get("complete"):
        return "after the build completed"
    if rows == total:
        return "finishing (all rows committed; index, complete manifest pending)"
    if temp_leftovers(work) or segs > len(m["segments"]) or on_disk > rows:
        return "mid-commit (uncommitted segment/rows left)"
    return "before the first commit" if rows == 0 else "between commits"


class BankAddJob(Job):
    """``raea bank add`` of a synthetic dataset to a copy of a finished bank (one commit)."""

    name = "bank-add"

    def __init__(self, base: Path, fake: bool, cache: Path, bank: Path, source: Path):
        super().__init__(base, fake, cache)
        self.bank, self.source = bank, source
        self.before = bank_content(bank)
        self.before_manifest = (bank / "manifest.json").read_bytes()

    def reset(self, work: Path) -> None:
        super().reset(work)
        shutil.copytree(self.bank, work)

    def args(self, work: Path) -> list[str]:
        return ["bank", "add", "--bank", str(work), "--source", str(self.source), "--no-progress"]

    def load_reference(self, ref: Path) -> Any:
        return {**bank_content(ref), "manifest": (ref / "manifest.json").read_bytes()}

    def phases(self) -> list[Phase]:
        n0 = len(json.loads(self.before_manifest)["segments"])
        rows0 = self.before["rows"]

        def started(job: Job, work: Path, at: Any) -> bool:
            return True

        def staged(job: Job, work: Path, at: Any) -> bool:
            return len(list((work / "segments").glob("seg-*.parquet"))) > n0

        def rows(job: Job, work: Path, at: Any) -> bool:
            return np.load(work / "vectors.npy", mmap_mode="r").shape[0] > rows0

        def committed(job: Job, work: Path, at: Any) -> bool:
            return (work / "manifest.json").read_bytes() != self.before_manifest

        return [
            Phase("startup", started, (0.0, 0.6 * self.reference_s)),
            Phase("segment staged", staged, (0.0, 0.01), poll=0.001),
            Phase("vector rows appended", rows, (0.0, 0.01), poll=0.001),
            Phase("just after the commit", committed, (0.0, 0.02), poll=0.001),
        ]

    def state(self, work: Path) -> str:
        return self._which(work)

    def _which(self, work: Path) -> str:
        data = (work / "manifest.json").read_bytes()
        return "before" if data == self.before_manifest else "after" if data == self.ref["manifest"] else "?"

    def done(self, work: Path) -> bool:
        return self._which(work) == "after"

    def rerun_ok(self, proc: subprocess.CompletedProcess, work: Path) -> list[str]:
        if self._which(work) == "after" and proc.returncode == 2 and "already in the bank" in proc.stderr:
            return []  # the add committed before the kill: a rerun is refused cleanly, nothing changes
        return super().rerun_ok(proc, work)

    def check(self, work: Path, before: str) -> tuple[Any, str, str, list[str]]:
        from raea.bank import MemoryBank

        which = self._which(work)
        problems = []
        if which == "?":
            problems.append("the manifest is neither the bank's before the add nor the finished add's")
        if before == "after" and which != "after":
            problems.append("a committed add was undone")
        status, bank, msg = _consume(lambda: MemoryBank.open(work))
        want = self.before if which == "before" else self.ref
        if status == "ok":
            outcome = f"opened, {len(bank)} fragments ({which} the add)"
            if len(bank) != want["rows"]:
                problems.append(f"{len(bank)} fragments, expected {want['rows']}")
            problems += _search_problems(bank)
            content = bank_content(work)
            problems += diff_bank_prefix(content, want)
            if content["rows"] != want["rows"]:
                problems.append(f"{content['rows']} committed rows, expected {want['rows']}")
        else:
            outcome = f"{status} ({msg})"
            problems.append(f"MemoryBank.open of a finished bank: {status} {msg}")
        if which == "before":
            segs = len(list((work / "segments").glob("seg-*.parquet")))
            extra = np.load(work / "vectors.npy", mmap_mode="r").shape[0] > self.before["rows"]
            landed = (
                "before the commit, uncommitted segment/rows left"
                if extra or segs > len(json.loads(self.before_manifest)["segments"]) or temp_leftovers(work)
                else "before the commit, nothing staged yet"
            )
        else:
            landed = "after the commit"
        return which, landed, outcome, problems

    def final(self, work: Path) -> tuple[bool, bool, list[str]]:
        from raea.bank import verify_bank

        got = bank_content(work)
        problems = diff_bank_prefix(got, self.ref)
        if got["rows"] != self.ref["rows"]:
            problems.append(f"{got['rows']} rows, the reference has {self.ref['rows']}")
        if (work / "manifest.json").read_bytes() != self.ref["manifest"]:
            problems.append("manifest.json differs from the uninterrupted add's")
        identical = not problems
        verified = _cli_quiet(["bank", "verify", "--bank", str(work), "--no-progress"]) == 0
        if not verified:
            problems += [f"raea bank verify: {p}" for p in verify_bank(work, progress=False)]
        return identical, verified, problems


# --------------------------------------------------------------------------------------------- train


class TrainJob(Job):
    """``raea train`` with a bank, checkpointing every few steps (the feature cache is per chain)."""

    name = "train"

    def __init__(
        self,
        base: Path,
        fake: bool,
        cache: Path,
        demos: Path,
        bank: Path,
        steps: int = 24,
        every: int = 6,
        d_model: int = 32,
        batch: int = 8,
    ):
        super().__init__(base, fake, cache)
        self.demos, self.bank, self.steps, self.every = demos, bank, steps, every
        self.d_model, self.batch = d_model, batch
        self._encoder: Any = None

    def args(self, work: Path) -> list[str]:
        return [
            "train", "--demos", str(self.demos), "--bank", str(self.bank), "--out", str(work),
            "--steps", str(self.steps), "--checkpoint-every", str(self.every), "--batch-size", str(self.batch),
            "--d-model", str(self.d_model), "--k", "2", "--chunk", "2", "--threads", "1",
            "--cache-dir", str(self.scratch(work)), "--no-progress",
        ]  # fmt: skip

    def load_reference(self, ref: Path) -> Any:
        return {"model": ref / "model.safetensors", "checkpoints": complete_checkpoints(ref)}

    def phases(self) -> list[Phase]:
        def started(job: Job, work: Path, at: Any) -> bool:
            return True

        def checkpoint(job: Job, work: Path, at: Any) -> bool:
            return max(complete_checkpoints(work), default=0) > at["step"]

        def writing(job: Job, work: Path, at: Any) -> bool:
            root = work / "checkpoints"
            return root.is_dir() and any(p.name.startswith(".tmp-") for p in root.iterdir())

        def last(job: Job, work: Path, at: Any) -> bool:
            return self.steps in complete_checkpoints(work)

        return [
            Phase("startup (features)", started, (0.0, 0.6 * self.reference_s)),
            Phase("between checkpoints", checkpoint, (0.0, 0.3), poll=0.003),
            Phase("writing a checkpoint", writing, (0.0, 0.01), poll=0.001),
            Phase("final save", last, (0.0, 0.05), poll=0.001),
        ]

    def state(self, work: Path) -> dict:
        return {"step": max(complete_checkpoints(work), default=0), "final": (work / "config.json").is_file()}

    def done(self, work: Path) -> bool:
        return (work / "train_summary.json").is_file()

    def _policy(self, folder: Path) -> Any:
        from raea.run import load_policy

        if self._encoder is None:
            from raea.encoders import encoders_for

            identity = json.loads((self.bank / "manifest.json").read_text())["encoder"]
            self._encoder = fake_encoder() if self.fake else encoders_for(identity)
        return load_policy(folder, encoder=self._encoder)

    def check(self, work: Path, before: dict) -> tuple[Any, str, str, list[str]]:
        now = self.state(work)
        problems = []
        if now["step"] < before["step"] or (before["final"] and not now["final"]):
            problems.append(f"the committed training state went backwards: {before} -> {now}")
        ckpts = complete_checkpoints(work)
        for step, folder in ckpts.items():
            problems += checkpoint_problems(folder)
            ref = self.ref["checkpoints"].get(step)
            if ref is not None and not safetensors_equal(
                folder / "model.safetensors", ref / "model.safetensors"
            ):
                problems.append(f"checkpoint {step}'s weights differ from the uninterrupted run's")
        if ckpts:
            latest = ckpts[max(ckpts)]
            status, _, msg = _consume(lambda: self._policy(latest))
            if status != "ok":
                problems.append(f"loading the newest checkpoint {latest.name}: {status} {msg}")
        status, policy, msg = _consume(lambda: self._policy(work))
        if status == "ok":
            outcome = "load_policy: the finished run"
            if not safetensors_equal(work / "model.safetensors", self.ref["model"]):
                problems.append("the loadable run's weights differ from the uninterrupted run's")
        elif status == "refused":
            outcome = f"load_policy refused ({msg})"
            if now["final"]:
                problems.append(f"a run with config.json is refused: {msg}")
        else:
            outcome = f"CRASH ({msg})"
            problems.append(f"load_policy raised {msg}")
        outcome += f"; newest checkpoint step {now['step']}"
        return now, self._landed(work, now), outcome, problems

    def _landed(self, work: Path, now: dict) -> str:
        root = work / "checkpoints"
        if now["final"]:
            return "after the run's config.json"
        if root.is_dir() and any(p.name.startswith(".tmp-") for p in root.iterdir()):
            return "mid-checkpoint (temp folder left)"
        if now["step"] == self.steps:
            return "final save (last checkpoint done, run files pending)"
        if now["step"] == 0:
            return "before the first checkpoint"
        return "between checkpoints"

    def final(self, work: Path) -> tuple[bool, bool, list[str]]:
        problems = []
        identical = safetensors_equal(work / "model.safetensors", self.ref["model"])
        if not identical:
            problems.append("final weights differ from the uninterrupted run's")
        status, _, msg = _consume(lambda: self._policy(work))
        verified = status == "ok"
        if not verified:
            problems.append(f"load_policy of the finished run: {msg}")
        for folder in complete_checkpoints(work).values():
            problems += checkpoint_problems(folder)
        left = temp_leftovers(work / "checkpoints")
        if left:  # a rerun removes what a killed checkpoint write left
            problems.append(f"temp checkpoint files of killed runs left after the finished rerun: {left}")
        return identical, verified and not problems, problems


# ----------------------------------------------------------------------------------------- table


def markdown_table(results: Sequence[JobResult]) -> str:
    lines = [
        "| job | kills survived / attempted | reruns bit-identical | verify | chains | wall time | kills landed |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in results:
        ident = "yes" if r.identical and all(r.identical) else "no"
        ver = "pass" if r.verified and all(r.verified) else "FAIL"
        landed = "; ".join(f"{k}: {v}" for k, v in sorted(r.phases().items()))
        lines.append(
            f"| {r.job} | {r.survived} / {r.attempted} | {ident} ({sum(r.identical)}/{len(r.identical)}) | "
            f"{ver} | {r.chains} | {r.wall_s + r.reference_s:.0f} s | {landed} |"
        )
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------- corrupt


def truncate(path: Path) -> None:
    """Keeps the first half of the file."""
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def random_bytes(path: Path, seed: int = 0) -> None:
    """Replaces the content with random bytes of the same length."""
    n = path.stat().st_size
    path.write_bytes(np.random.default_rng(seed).integers(0, 256, n, dtype=np.uint8).tobytes())


def flip_byte(path: Path, offset: int | None = None) -> int:
    """Inverts every bit of one byte (default: the middle one), in place; returns the offset."""
    data = bytearray(path.read_bytes())
    offset = len(data) // 2 if offset is None else offset
    data[offset] ^= 0xFF
    path.write_bytes(bytes(data))
    return offset


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
