"""``raea bank``: build, inspect, verify and query a policy memory bank (paper §3.2).

raea bank build --source DIR [--source DIR ...] --out BANK [--fragment-length 16] [--stride 8]
raea bank info --bank BANK
raea bank verify --bank BANK          # exit status 1 on any corruption, naming the file
raea bank query --bank BANK --text "push the button down from above" --k 4
"""

from __future__ import annotations

import hashlib
import json
import sys
import wave
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tyro

from raea.bank.build import DEFAULT_FRAGMENT_LENGTH, DEFAULT_STRIDE, BuildConfig, build_bank
from raea.bank.filters import Filter
from raea.bank.index import IndexConfig
from raea.bank.manifest import BankError
from raea.bank.retriever import Retriever, RetrieverConfig
from raea.bank.store import MemoryBank
from raea.bank.verify import verify_bank


@dataclass(frozen=True)
class BuildCmd:
    """Cut episodes of LeRobot datasets into fragments, encode them and write (or append to) a bank."""

    source: Annotated[tuple[Path, ...], tyro.conf.UseAppendAction]
    """Dataset folder (LeRobot v2.1/v3.0); repeat the flag for several."""
    out: Path
    """Bank directory (created, resumed or appended to)."""
    fragment_length: int = DEFAULT_FRAGMENT_LENGTH
    """Steps per fragment."""
    stride: int = DEFAULT_STRIDE
    """Steps between fragment starts."""
    cameras: tuple[str, ...] | None = None
    """Cameras whose keyframes are encoded (default: every camera of the first dataset)."""
    modalities: str = "text,image"
    """Modalities fused into the memory vector: text and image (both are always stored as payload)."""
    batch_size: int = 64
    """Fragments per encoder batch."""
    commit_every: int = 512
    """Fragments per committed segment."""
    index_kind: str = "auto"
    """FAISS index: auto (flat below --flat-threshold rows, else IVF-Flat), flat, ivf or hnsw."""
    flat_threshold: int = IndexConfig.flat_threshold
    """Row count from which 'auto' uses the approximate index."""
    dim: int = 512
    """Fused vector size (new banks)."""
    seed: int = 0
    """Projection seed (new banks)."""
    quiet: bool = False
    """No progress bar."""

    def __post_init__(self) -> None:
        missing = [str(s) for s in self.source if not s.is_dir()]
        if missing:
            raise BankError(f"--source folder(s) not found: {missing}")
        mods = self.modalities.split(",")
        if sorted(mods) != ["image", "text"]:
            raise BankError(
                f"--modalities must be 'text,image' (the fused memory vector), got {self.modalities!r}"
            )


@dataclass(frozen=True)
class InfoCmd:
    """Print what a bank holds: encoder, fragment parameters, sources, tasks, embodiments, counts."""

    bank: Path
    """Bank directory."""
    json: bool = False
    """Print the manifest as JSON."""


@dataclass(frozen=True)
class VerifyCmd:
    """Check every checksum, row count and id of a bank; exit status 1 on any problem."""

    bank: Path
    """Bank directory."""
    quiet: bool = False
    """No progress bar."""


@dataclass(frozen=True)
class QueryCmd:
    """Retrieve the fragments nearest to a text, image or spoken (WAV) instruction."""

    bank: Path
    """Bank directory."""
    text: str | None = None
    """Instruction text."""
    image: Path | None = None
    """Observation image file (PNG/JPEG), used for every camera of the bank."""
    audio: Path | None = None
    """Spoken instruction, a WAV file (transcribed with whisper, then text-encoded)."""
    k: int = 8
    """Results."""
    no_diversity: bool = False
    """Plain top-k (turn off the diversity rule)."""
    exclude_task: tuple[str, ...] = ()
    """Tasks never to return."""

    def __post_init__(self) -> None:
        if self.text is None and self.image is None and self.audio is None:
            raise BankError("query needs --text, --image or --audio")
        for flag, p in (("--image", self.image), ("--audio", self.audio)):
            if p is not None and not p.is_file():
                raise BankError(f"{flag} file not found: {p}")
        if self.k < 1:
            raise BankError(f"--k must be >= 1, got {self.k}")


def _load_encoders(encoder_identity: dict[str, Any] | None, dim: int, seed: int) -> Any:
    from raea.encoders import load_encoders

    if encoder_identity:
        dim, seed = int(encoder_identity["dim"]), int(encoder_identity["seed"])
    return load_encoders(("text", "image"), dim=dim, seed=seed)


def _fingerprint(root: Path) -> str:
    info = root / "meta" / "info.json"
    return hashlib.sha256(info.read_bytes()).hexdigest()[:16] if info.is_file() else "unknown"


def _build(cmd: BuildCmd) -> int:
    from raea.datasets.lerobot import LeRobotDataset

    datasets = [(str(p.resolve()), LeRobotDataset(p)) for p in cmd.source]
    fps: dict[str, dict] = {}
    for name, ds in datasets:
        fps.setdefault(ds.source, {})[name] = _fingerprint(Path(name))
    existing = (cmd.out / "manifest.json").is_file()
    identity = json.loads((cmd.out / "manifest.json").read_text())["encoder"] if existing else None
    encoder = _load_encoders(identity, cmd.dim, cmd.seed)
    cfg = BuildConfig(
        fragment_length=cmd.fragment_length,
        stride=cmd.stride,
        cameras=cmd.cameras,
        batch_size=cmd.batch_size,
        commit_every=cmd.commit_every,
        index=IndexConfig(kind=cmd.index_kind, flat_threshold=cmd.flat_threshold),
    )
    m = build_bank(cmd.out, datasets, encoder, cfg, fingerprints=fps, progress=not cmd.quiet)
    c = m["counts"]
    print(
        f"{cmd.out}: {c['fragments']} fragments from {c['episodes']} episodes, {len(m['tasks'])} tasks, index {m['index']['kind']}"
    )
    return 0


def _info(cmd: InfoCmd) -> int:
    bank = MemoryBank.open(cmd.bank)
    m = bank.manifest
    if cmd.json:
        print(json.dumps(m, indent=1, sort_keys=True))
        return 0
    c = m["counts"]
    print(f"bank        {cmd.bank}   schema_version {m['schema_version']}")
    print(
        f"fragments   {c['fragments']}   episodes {c['episodes']}   segments {c['segments']}   dim {m['dim']}"
    )
    print(
        f"fragments   length {m['fragment_length']}   stride {m['stride']}   cameras {', '.join(m['cameras'])}"
    )
    idx = m.get("index") or {}
    print(f"index       {idx.get('kind', '(none)')} over {idx.get('rows', 0)} rows")
    for mod, e in m["encoder"]["encoders"].items():
        print(f"encoder     {mod}: {e['identity']}")
    print(f"projection  seed {m['encoder']['seed']}   checksum {m['encoder']['projection_checksum'][:16]}")
    for name, s in sorted(m["sources"].items()):
        print(f"source      {name}: {s['episodes']} episodes, {s['fragments']} fragments")
    for name, e in sorted(m["embodiments"].items()):
        print(f"embodiment  {name}: {e['fragments']} fragments")
    for task, n in sorted(m["tasks"].items()):
        print(f"task        {task}: {n} fragments")
    return 0


def _verify(cmd: VerifyCmd) -> int:
    problems = verify_bank(cmd.bank, progress=not cmd.quiet)
    for p in problems:
        print(f"problem: {p}")
    if problems:
        print(f"{cmd.bank}: {len(problems)} problem(s)", file=sys.stderr)
        return 1
    print(f"{cmd.bank}: OK")
    return 0


def read_wav(path: Path) -> tuple[int, np.ndarray]:
    """A PCM WAV file as ``(sample_rate, mono float32 in [-1, 1])``."""
    try:
        with wave.open(str(path), "rb") as w:
            rate, width, channels = w.getframerate(), w.getsampwidth(), w.getnchannels()
            raw = w.readframes(w.getnframes())
    except (wave.Error, EOFError) as e:
        raise BankError(f"--audio {path}: not a PCM WAV file ({e})") from e
    dtypes = {1: np.uint8, 2: np.int16, 4: np.int32}
    if width not in dtypes:
        raise BankError(f"--audio {path}: unsupported sample width {width} bytes")
    x = np.frombuffer(raw, dtypes[width]).astype(np.float32)
    x = ((x - 128.0) / 128.0 if width == 1 else x / float(2 ** (8 * width - 1))).astype(np.float32)
    return rate, x.reshape(-1, channels).mean(axis=1)


def _query_features(cmd: QueryCmd, encoder: Any, bank: MemoryBank) -> dict[str, np.ndarray]:
    feats: dict[str, np.ndarray] = {}
    text = encoder.encoders["text"]
    if cmd.text is not None:
        feats["instr_vec"] = text.encode([cmd.text])
    if cmd.audio is not None:
        from raea.encoders import AudioEncoder

        transcript = AudioEncoder(text).transcribe([read_wav(cmd.audio)])[0]
        print(f"transcript: {transcript!r}")
        if not transcript:
            raise BankError(f"--audio {cmd.audio}: no speech was recognised")
        vec = text.encode([transcript])  # the audio encoder's own path: whisper, then the text encoder
        feats["instr_vec"] = vec if "instr_vec" not in feats else feats["instr_vec"] + vec
    if cmd.image is not None:
        from PIL import Image

        img = np.asarray(Image.open(cmd.image).convert("RGB"), dtype=np.uint8)
        shape = (bank.manifest.get("image_shapes") or {}).get(bank.manifest["cameras"][0])
        if shape and tuple(img.shape[:2]) != tuple(shape):
            img = np.asarray(
                Image.fromarray(img).resize((shape[1], shape[0]), Image.Resampling.BILINEAR), np.uint8
            )
        feats["obs_vec"] = encoder.encoders["image"].encode(img[None])
    return feats


def _query(cmd: QueryCmd) -> int:
    bank = MemoryBank.open(cmd.bank)
    encoder = _load_encoders(bank.manifest["encoder"], 0, 0)
    cfg = RetrieverConfig(k=cmd.k, diversity_threshold=None if cmd.no_diversity else 0.9)
    retriever = Retriever(bank, encoder, cfg)
    exclude = Filter(tasks=frozenset(cmd.exclude_task)) if cmd.exclude_task else None
    scores, ids = retriever.retrieve(_query_features(cmd, encoder, bank), exclude=exclude)
    p = bank.payload(ids[0])
    print(f"{'rank':>4}  {'score':>7}  {'task':<32} {'embodiment':<20} {'source':<16} {'episode':<32} start")
    for r in range(ids.shape[1]):
        if not p["valid"][r]:
            continue
        print(
            f"{r + 1:>4}  {scores[0, r]:7.4f}  {p['task'][r]:<32} {p['embodiment'][r]:<20} {p['source'][r]:<16} "
            f"{p['episode_id'][r]:<32} {p['start'][r]}"
        )
    return 0


def cli(argv: list[str], prog: str) -> int:
    """Entry point of ``raea bank``; returns the exit status."""
    commands: dict[str, Any] = {"build": BuildCmd, "info": InfoCmd, "verify": VerifyCmd, "query": QueryCmd}
    handlers: dict[type, Any] = {BuildCmd: _build, InfoCmd: _info, VerifyCmd: _verify, QueryCmd: _query}
    try:
        try:
            cmd = tyro.extras.subcommand_cli_from_dict(commands, args=argv, prog=prog)
        except SystemExit as e:  # --help (0) or a bad flag / value (2), already printed by tyro
            return int(e.code or 0) if not isinstance(e.code, str) else 2
        return int(handlers[type(cmd)](cmd))
    except (BankError, ValueError) as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 1
