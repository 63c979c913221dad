"""``raea bank``: build, inspect, verify and query a policy memory bank (paper §3.2).

raea bank build --source DIR [--source DIR ...] --out BANK [--fragment-length 16] [--stride 8]
raea bank add --bank BANK --source DIR [--source DIR ...]   # append to a finished bank, all at once
raea bank info --bank BANK
raea bank verify --bank BANK          # exit status 1 on any corruption, naming the file
raea bank query --bank BANK --text "push the button down from above" --k 4
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tyro

from raea.bank.build import DEFAULT_FRAGMENT_LENGTH, DEFAULT_STRIDE, BuildConfig, add_episodes, build_bank
from raea.bank.filters import Filter
from raea.bank.index import IndexConfig
from raea.bank.manifest import BankError, read_manifest
from raea.bank.retriever import MAX_K, Retriever, RetrieverConfig
from raea.bank.store import MemoryBank
from raea.bank.verify import verify_bank
from raea.schema import STATE_VIEW, check_views


def _folder(flag: str, path: Path) -> None:
    if not path.is_dir():
        raise BankError(f"{flag} {str(path)!r} {'is not a folder' if path.exists() else 'does not exist'}")


@dataclass(frozen=True)
class BuildCmd:
    """Cut episodes of datasets into fragments, encode them and write (or append to) a bank."""

    source: Annotated[tuple[Path, ...], tyro.conf.UseAppendAction]
    """Dataset folder (LeRobot v2.1/v3.0); repeat the flag for several."""
    out: Path
    """Bank directory (created, resumed or appended to)."""
    fragment_length: int = DEFAULT_FRAGMENT_LENGTH
    """Steps per fragment."""
    stride: int = DEFAULT_STRIDE
    """Steps between fragment starts."""
    cameras: str | None = None
    """Comma-separated cameras whose keyframes are encoded (default: every camera of the first dataset);
    "state" alone: the keyframes' environment state (observation.environment_state) in place of images."""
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
    progress: bool = True
    """Show a progress bar."""

    def __post_init__(self) -> None:
        if not self.source:
            raise BankError("give at least one --source dataset")
        for src in self.source:
            _folder("--source", src)
        if self.out.exists() and not self.out.is_dir():
            raise BankError(f"--out {str(self.out)!r} exists and is not a folder")
        for name, value, low, high in (
            ("--fragment-length", self.fragment_length, 1, 1024),
            ("--stride", self.stride, 1, 1024),
            ("--batch-size", self.batch_size, 1, 65_536),
            ("--commit-every", self.commit_every, 1, 10**7),
            ("--dim", self.dim, 8, 8192),
            ("--flat-threshold", self.flat_threshold, 1, 10**9),
        ):
            if not low <= value <= high:
                raise BankError(f"{name} must be in {low}..{high}, got {value}")
        if self.cameras is not None and not _cameras(self.cameras):
            raise BankError(f"--cameras names no camera: {self.cameras!r}")
        check_views(_cameras(self.cameras) or ())
        IndexConfig(kind=self.index_kind)


def _cameras(spec: str | None) -> tuple[str, ...] | None:
    return None if spec is None else tuple(c.strip() for c in spec.split(",") if c.strip())


@dataclass(frozen=True)
class AddCmd:
    """Append the episodes of datasets to a finished bank, all at once (its fragments are retrievable at once)."""

    bank: Path
    """Bank directory (a finished build)."""
    source: Annotated[tuple[Path, ...], tyro.conf.UseAppendAction]
    """Dataset folder; repeat the flag for several. An episode already in the bank is refused."""
    progress: bool = True
    """Show a progress bar."""

    def __post_init__(self) -> None:
        _folder("--bank", self.bank)
        if not self.source:
            raise BankError("give at least one --source dataset")
        for src in self.source:
            _folder("--source", src)


@dataclass(frozen=True)
class InfoCmd:
    """Print what a bank holds: encoder, fragment parameters, sources, tasks, embodiments, counts."""

    bank: Path
    """Bank directory."""
    json: bool = False
    """Print the manifest as JSON."""

    def __post_init__(self) -> None:
        _folder("--bank", self.bank)


@dataclass(frozen=True)
class VerifyCmd:
    """Check every checksum, row count and id of a bank; exit status 1 on any problem."""

    bank: Path
    """Bank directory."""
    progress: bool = True
    """Show a progress bar."""

    def __post_init__(self) -> None:
        _folder("--bank", self.bank)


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
    """Results (at most the bank's size and MAX_K)."""
    no_diversity: bool = False
    """Plain top-k (turn off the diversity rule)."""
    exclude_task: tuple[str, ...] = ()
    """Tasks never to return."""
    embodiment: tuple[str, ...] = ()
    """Return only fragments of these robots (embodiment names, as ``raea bank info`` lists them)."""

    def __post_init__(self) -> None:
        _folder("--bank", self.bank)
        if self.text is None and self.image is None and self.audio is None:
            raise BankError("query needs --text, --image or --audio")
        if self.text is not None and not self.text.strip():
            raise BankError("--text is empty")
        for flag, p in (("--image", self.image), ("--audio", self.audio)):
            if p is not None and not p.is_file():
                raise BankError(f"{flag} file not found: {p}")
        if not 1 <= self.k <= MAX_K:
            raise BankError(f"--k must be in 1..{MAX_K}, got {self.k}")


def run_build(cmd: BuildCmd) -> int:
    """The ``raea bank build`` stage: builds, resumes or appends to the bank; prints its counts."""
    from raea.datasets import environment_state_dim, open_dataset

    datasets = [(str(p.resolve()), open_dataset(p)) for p in cmd.source]
    fps: dict[str, dict] = {}
    for name, ds in datasets:
        fps.setdefault(ds.source, {})[name] = _fingerprint(Path(name))
    existing = (cmd.out / "manifest.json").is_file()
    # an interrupted build (incomplete: MemoryBank.open refuses it) resumes with the encoders it started with
    state_dim = environment_state_dim(datasets[0][1]) if _cameras(cmd.cameras) == (STATE_VIEW,) else None
    encoder = _encoders(read_manifest(cmd.out)["encoder"] if existing else None, cmd.dim, cmd.seed, state_dim)
    cfg = BuildConfig(
        fragment_length=cmd.fragment_length,
        stride=cmd.stride,
        cameras=_cameras(cmd.cameras),
        batch_size=cmd.batch_size,
        commit_every=cmd.commit_every,
        index=IndexConfig(kind=cmd.index_kind, flat_threshold=cmd.flat_threshold),
    )
    m = build_bank(cmd.out, datasets, encoder, cfg, fingerprints=fps, progress=cmd.progress)
    c = m["counts"]
    skipped = (
        f"; {m['skipped_episodes']} episode(s) of the sources were already in it"
        if m["skipped_episodes"]
        else ""
    )
    print(
        f"{cmd.out}: {c['fragments']} fragments from {c['episodes']} episodes, {len(m['tasks'])} tasks, "
        f"index {m['index']['kind']}{skipped}"
    )
    return 0


def run_add(cmd: AddCmd) -> int:
    """The ``raea bank add`` stage: appends the sources' episodes to the bank in one commit; prints its counts."""
    from raea.datasets import open_dataset

    before = MemoryBank.open(cmd.bank)
    datasets = [(str(p.resolve()), open_dataset(p)) for p in cmd.source]
    fps: dict[str, dict] = {}
    for name, ds in datasets:
        fps.setdefault(ds.source, {})[name] = _fingerprint(Path(name))
    m = add_episodes(
        cmd.bank, datasets, _encoders(before.manifest["encoder"]), fingerprints=fps, progress=cmd.progress
    )
    c = m["counts"]
    added = c["fragments"] - len(before)
    print(
        f"{cmd.bank}: +{added} fragments from {c['episodes'] - before.manifest['counts']['episodes']} episodes; now {c['fragments']} fragments"
    )
    return 0


def _encoders(identity: dict | None, dim: int = 512, seed: int = 0, state_dim: int | None = None) -> Any:
    """The encoders of a bank's identity, or new ones of ``dim`` and projection ``seed`` (with a state
    encoder of ``state_dim`` in place of the image encoder, for a bank of the state view)."""
    from raea.encoders import encoders_for, load_encoders

    if identity:
        return encoders_for(identity)
    if state_dim is not None:
        return load_encoders(("text", "state"), dim=dim, seed=seed, state_dim=state_dim)
    return load_encoders(("text", "image"), dim=dim, seed=seed)


def _fingerprint(root: Path) -> str:
    import hashlib

    info = root / "meta" / "info.json"
    return hashlib.sha256(info.read_bytes()).hexdigest()[:16] if info.is_file() else "unknown"


def run_info(cmd: InfoCmd) -> int:
    """The ``raea bank info`` command: prints the manifest (as a summary or as JSON)."""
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
    seen_by = m.get("embodiment_cameras") or {}
    for name, e in sorted(m["embodiments"].items()):
        cams = f", cameras {', '.join(seen_by[name])}" if name in seen_by else ""
        print(f"embodiment  {name}: {e['fragments']} fragments{cams}")
    for task, n in sorted(m["tasks"].items()):
        print(f"task        {task}: {n} fragments")
    return 0


def run_verify(cmd: VerifyCmd) -> int:
    """The ``raea bank verify`` command: every problem on a line; exit status 1 if there is any."""
    import sys

    notes: list[str] = []
    problems = verify_bank(cmd.bank, progress=cmd.progress, notes=notes)
    for n in notes:
        print(f"note: {n}")
    for p in problems:
        print(f"problem: {p}")
    if problems:
        print(f"{cmd.bank}: {len(problems)} problem(s)", file=sys.stderr)
        return 1
    print(f"{cmd.bank}: OK")
    return 0


def _query_features(cmd: QueryCmd, encoder: Any, bank: MemoryBank) -> dict[str, np.ndarray]:
    from raea.datasets.audio import read_wav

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
        if "image" not in encoder.encoders:
            raise BankError(
                f"--image: the bank {str(cmd.bank)!r} encodes the {STATE_VIEW!r} view, not images; query it with --text"
            )
        feats["obs_vec"] = encoder.encoders["image"].encode(_read_image(cmd.image, bank)[None])
    return feats


def _read_image(path: Path, bank: MemoryBank) -> np.ndarray:
    """An image file as uint8 RGB at the bank's keyframe size."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as f:
            img = np.asarray(f.convert("RGB"), dtype=np.uint8)
    except (UnidentifiedImageError, OSError) as e:
        raise BankError(f"--image {path}: not an image file PIL can read ({e})") from e
    shape = (bank.manifest.get("image_shapes") or {}).get(bank.manifest["cameras"][0])
    if shape and tuple(img.shape[:2]) != tuple(shape):
        img = np.asarray(
            Image.fromarray(img).resize((shape[1], shape[0]), Image.Resampling.BILINEAR), np.uint8
        )
    return img


def run_query(cmd: QueryCmd) -> int:
    """The ``raea bank query`` command: prints the retrieved fragments, best first."""
    bank = MemoryBank.open(cmd.bank)
    encoder = _encoders(bank.manifest["encoder"])
    cfg = RetrieverConfig(
        k=min(cmd.k, max(len(bank), 1)), diversity_threshold=None if cmd.no_diversity else 0.9
    )
    retriever = Retriever(bank, encoder, cfg)
    exclude = Filter(tasks=frozenset(cmd.exclude_task)) if cmd.exclude_task else None
    include = Filter(embodiments=frozenset(cmd.embodiment)) if cmd.embodiment else None
    scores, ids = retriever.retrieve(_query_features(cmd, encoder, bank), include=include, exclude=exclude)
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
