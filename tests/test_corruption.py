"""Corruption suite: every file kind raea writes, damaged four ways, is reported and refused.

For each file kind (dataset metadata, data parquet, video, stats; bank manifest, segments, vectors,
FAISS index; run config, weights, stats; every checkpoint file; the feature cache) and each corruption
(``truncate``: the first half kept; ``random``: random bytes of the same length; ``flip``: one byte
inverted in the middle of the file; ``edit``: a plausible value edit, e.g. one number of a JSON file, one
float of a parquet column rewritten with pyarrow, one vector value changed in place):

- the matching verify (``raea data verify``, ``raea bank verify``, loading the run or the checkpoint)
  reports a problem, and
- the consumer (opening the dataset and reading every episode and its task list; ``MemoryBank.open``,
  its payloads and search, and ``raea bank query``; ``load_policy`` and ``RAEAPolicy.from_pretrained``;
  resuming ``raea train`` with the same command; ``raea train``'s read of its feature cache,
  ``cache_features``) raises a ``UserError`` (``raea.cli.main`` exits 2) instead of using it, or, where
  recovering is right (a checkpoint pointer, a cache entry), returns exactly the clean result.

Where one edit does not show a kind's weak spot, more ``edit-<name>`` cases are added (info.json's fps,
an episode's instruction, raea.json's embodiment).

Some cases are undetectable by design and harmless (the consumer recomputes or ignores the value: see
:data:`HARMLESS`, each with its reason), where the test asserts that the consumer's result is exactly the
clean one. Real holes are ``xfail(strict=True)`` (:data:`HOLES`). The clean artefacts are built once per
module (stand-in encoders, tiny sizes) and copied for each case.
"""

from __future__ import annotations

import json
import re
import shutil
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from crash_synth import dataset_content, fake_encoder, flip_byte, random_bytes, truncate, write_dataset
from raea.errors import UserError

CORRUPTIONS = ("truncate", "random", "flip", "edit")

# ------------------------------------------------------------------------------------------- kinds


@dataclass(frozen=True)
class Kind:
    """A file kind: which artefact holds it, its path there, and its plausible value edit."""

    name: str
    artefact: str  # "ds", "bank", "run", "ckpt", "cache"
    path: Callable[[Path], Path]
    edit: Callable[[Path], None]
    extra: tuple[tuple[str, Callable[[Path], None]], ...] = ()
    """More plausible edits (``edit-<name>`` cases) where one edit does not show the whole kind."""


def _glob1(pattern: str) -> Callable[[Path], Path]:
    def find(root: Path) -> Path:
        hits = sorted(root.glob(pattern))
        assert hits, f"no {pattern} under {root}"
        return hits[0]

    return find


def _latest(rel: str) -> Callable[[Path], Path]:
    def find(root: Path) -> Path:
        folder = sorted((root / "checkpoints").glob("step-*"))[-1]
        return folder / rel

    return find


# ---- plausible edits ------------------------------------------------------------------------------


def _sub_number(pattern: str, change: Callable[[str], str]) -> Callable[[Path], None]:
    """Replaces the first number captured by ``pattern`` (group 1) in a text file, keeping the rest."""

    def edit(path: Path) -> None:
        text = path.read_text()
        m = re.search(pattern, text)
        assert m, f"{pattern!r} not in {path}"
        path.write_text(text[: m.start(1)] + change(m.group(1)) + text[m.end(1) :])

    return edit


def _plus_one(s: str) -> str:
    return str(int(s) + 1)


def _nudge(s: str) -> str:
    return repr(float(s) + 0.25)


def _edit_parquet(column: str, row: int = 0, **write: Any) -> Callable[[Path], None]:
    """Rewrites a parquet file with pyarrow, one value of ``column`` changed (floats by +0.25, the
    first element of a list; strings get a suffix; ints +1)."""

    def edit(path: Path) -> None:
        table = pq.read_table(path)
        values = table.column(column).to_pylist()
        v = values[row]
        values[row] = [_changed(v[0]), *v[1:]] if isinstance(v, list) else _changed(v)
        i = table.column_names.index(column)
        table = table.set_column(i, table.field(i), pa.array(values, type=table.field(i).type))
        pq.write_table(table, path, **write)

    return edit


def _changed(v: Any) -> Any:
    if isinstance(v, bool):
        return not v
    if isinstance(v, float):
        return v + 0.25
    if isinstance(v, int):
        return v + 1
    return f"{v} (edited)"


DS_PARQUET = {"compression": "snappy", "write_page_checksum": True}


def _edit_video(path: Path) -> None:
    """Re-encodes the episode's video with one pixel of one frame changed (raea's own codec)."""
    from raea.datasets.video import decode_video, encode_video

    n = 12
    frames = decode_video(path, np.arange(n) / 10.0, 10.0)
    frames[3, 5, 5] = 255 - frames[3, 5, 5]
    encode_video(path, frames, 10.0)


def _edit_f32_at(offset: Callable[[Path], int]) -> Callable[[Path], None]:
    def edit(path: Path) -> None:
        at = offset(path)
        with open(path, "r+b") as f:
            f.seek(at)
            (v,) = struct.unpack("<f", f.read(4))
            f.seek(at)
            f.write(struct.pack("<f", v + 0.25))

    return edit


def _npy_data_offset(path: Path) -> int:
    with open(path, "rb") as f:
        version = np.lib.format.read_magic(f)
        read = (
            np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        )
        read(f)
        return f.tell()


def _faiss_vector_offset(path: Path) -> int:
    """Where the index stores the bank's first vector (a flat index keeps the raw float32 rows)."""
    vec = np.load(path.parent / "vectors.npy")[0].astype("<f4").tobytes()
    at = path.read_bytes().find(vec)
    assert at >= 0, "the first vector is not stored verbatim in the index"
    return at


def _safetensors_offset(path: Path) -> int:
    """The first float32 element of the first float32 tensor of a safetensors file."""
    data = path.read_bytes()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n])
    name = next(k for k, v in sorted(header.items()) if k != "__metadata__" and v["dtype"] == "F32")
    return 8 + n + header[name]["data_offsets"][0]


def _edit_json(fn: Callable[[Any], None], indent: int | None = 2) -> Callable[[Path], None]:
    def edit(path: Path) -> None:
        data = json.loads(path.read_text())
        fn(data)
        path.write_text(json.dumps(data, indent=indent))

    return edit


def _first_hash_digit(data: dict) -> None:
    name = "model.safetensors"
    h = data[name]
    data[name] = ("1" if h[0] != "1" else "2") + h[1:]


def _older_checkpoint(path: Path) -> None:
    """``latest`` names the older checkpoint instead of the newest."""
    older = sorted(p.name for p in path.parent.glob("step-*"))[0]
    path.write_text(older)


def _edit_npz(path: Path) -> None:
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["actions"] = arrays["actions"].copy()
    arrays["actions"][0, 0] += 0.25
    np.savez(path, **arrays)


def _stats_mean(data: dict) -> None:
    """The first mean of a run's normalisation stats (``{embodiment: {kind: {mean: [...]}}}``)."""
    emb = sorted(k for k in data if not k.startswith("@"))[0]
    kind = sorted(data[emb])[0]
    data[emb][kind]["mean"][0] += 0.25


def _swap_action_names(path: Path) -> None:
    data = json.loads(path.read_text())
    names = data["embodiment"]["action_names"]
    names[0], names[1] = names[1], names[0]
    path.write_text(json.dumps(data, indent=4))


KINDS = [
    Kind("ds meta/info.json", "ds", lambda r: r / "meta/info.json",
         _sub_number(r'"total_frames": (\d+)', _plus_one),
         extra=(("fps", _sub_number(r'"fps": (\d+)', lambda s: str(2 * int(s)))),)),
    Kind("ds meta/episodes parquet", "ds", _glob1("meta/episodes/*/*.parquet"),
         _edit_parquet("videos/observation.images.corner/from_timestamp", row=1, **DS_PARQUET),
         extra=(("instruction", _edit_parquet("raea/instructions", row=1, **DS_PARQUET)),)),
    Kind("ds meta/tasks.parquet", "ds", lambda r: r / "meta/tasks.parquet",
         _edit_parquet("task", **DS_PARQUET)),
    Kind("ds data parquet", "ds", _glob1("data/*/file-000.parquet"), _edit_parquet("action", **DS_PARQUET)),
    Kind("ds video mp4", "ds", _glob1("videos/*/*/file-000.mp4"), _edit_video),
    Kind("ds meta/stats.json", "ds", lambda r: r / "meta/stats.json",
         _sub_number(r'"mean": \[\s*(-?[0-9.e-]+)', _nudge)),
    Kind("ds meta/raea.json", "ds", lambda r: r / "meta/raea.json",
         _sub_number(r'"version": (\d+)', _plus_one), extra=(("embodiment", _swap_action_names),)),
    Kind("bank manifest.json", "bank", lambda r: r / "manifest.json",
         _sub_number(r'"fragments": (\d+)', lambda s: str(int(s) - 1))),
    Kind("bank segment parquet", "bank", _glob1("segments/seg-000000.parquet"),
         _edit_parquet("actions", row=2, compression="zstd", write_page_checksum=True)),
    Kind("bank vectors.npy", "bank", lambda r: r / "vectors.npy", _edit_f32_at(_npy_data_offset)),
    Kind("bank FAISS index", "bank", _glob1("index-*.faiss"), _edit_f32_at(_faiss_vector_offset)),
    Kind("run config.json", "run", lambda r: r / "config.json", _sub_number(r'"seed": (\d+)', _plus_one)),
    Kind("run model.safetensors", "run", lambda r: r / "model.safetensors",
         _edit_f32_at(_safetensors_offset)),
    Kind("run stats.json", "run", lambda r: r / "stats.json", _edit_json(_stats_mean)),
    Kind("ckpt model.safetensors", "ckpt", _latest("model.safetensors"), _edit_f32_at(_safetensors_offset)),
    Kind("ckpt training_state.safetensors", "ckpt", _latest("training_state.safetensors"),
         _edit_f32_at(_safetensors_offset)),
    Kind("ckpt training_state.json", "ckpt", _latest("training_state.json"),
         _sub_number(r'"step": (\d+)', _plus_one)),
    Kind("ckpt config.json", "ckpt", _latest("config.json"), _sub_number(r'"seed": (\d+)', _plus_one)),
    Kind("ckpt stats.json", "ckpt", _latest("stats.json"), _edit_json(_stats_mean)),
    Kind("ckpt checksums.json", "ckpt", _latest("checksums.json"), _edit_json(_first_hash_digit, indent=1)),
    Kind("ckpt latest pointer", "ckpt", lambda r: r / "checkpoints/latest", _older_checkpoint),
    Kind("feature cache npz", "cache", _glob1("*/ep-00000.npz"), _edit_npz),
    Kind("feature cache tokens.npy", "cache", _glob1("*/ep-00000.tokens.npy"),
         _edit_f32_at(lambda p: _npy_data_offset(p) + 8)),
]  # fmt: skip
BY_NAME = {k.name: k for k in KINDS}

# ----------------------------------------------------------------------------------- expectations

HARMLESS: dict[tuple[str, str], tuple[bool | None, str]] = {
    ("ds meta/info.json", "edit"): (
        True,
        "info.json's totals are re-derived from meta/episodes by every reader (and rewritten by the writer "
        "when it reopens the dataset); verify reports the mismatch, the consumer reads the same episodes",
    ),
    ("ds meta/stats.json", "edit"): (
        False,
        "raea never reads meta/stats.json (normalisation is computed from the demos' frames) and the writer "
        "rewrites it from the per-episode stats columns when it reopens the dataset; it is for LeRobot",
    ),
    ("ds meta/raea.json", "edit"): (
        False,
        "readers take only the embodiment and the source from raea.json; its fingerprint is what a resumed "
        "collection must match, and a resuming writer refuses the folder when it differs",
    ),
    ("ds meta/tasks.parquet", "flip"): (
        False,
        "the middle byte of this small file lies in the footer's serialized Arrow schema (key-value "
        "metadata), which pyarrow does not need: the task strings and indices read back unchanged",
    ),
    ("ckpt latest pointer", "edit"): (
        None,
        "a pointer naming an older (complete, checksummed) checkpoint resumes from it: the steps in between "
        "are retrained bit-exactly, so the run ends with the same weights",
    ),
    ("ckpt latest pointer", "truncate"): (
        None,
        "a pointer naming no checkpoint falls back to the newest complete checkpoint folder",
    ),
}
"""(kind, corruption) -> (does verify report it, why the consumer is unaffected): undetectable by design, or
reported but harmless; the test asserts that every consumer's result equals the clean one."""

MAY_RECOVER = {"ckpt latest pointer", "feature cache npz", "feature cache tokens.npy"}
"""Kinds whose consumer may also recover instead of refusing (fall back to the newest checkpoint;
recompute a cache entry): the consumer's result must then equal the clean one."""

NO_VERIFY = {"ckpt latest pointer", "feature cache npz", "feature cache tokens.npy"}
"""Kinds no verify looks at (the pointer is not a checkpoint file; the feature cache has no verify)."""

HOLES: dict[tuple[str, str], str] = {}
"""(kind, corruption) -> the real hole it shows (xfail strict), added with :func:`_hole`; none is open."""


def _hole(kinds: list[str], corruptions: tuple[str, ...], reason: str) -> None:
    for k in kinds:
        for c in corruptions:
            HOLES[(k, c)] = reason


# -------------------------------------------------------------------------------------- artefacts


@dataclass
class Clean:
    """The clean artefacts (built once) and what their consumers read from them."""

    base: Path
    ds: Path
    bank: Path
    run: Path
    cache: Path
    dataset: dict = field(default_factory=dict)
    bank_state: dict = field(default_factory=dict)
    run_state: dict = field(default_factory=dict)
    weights: dict = field(default_factory=dict)
    features: list = field(default_factory=list)


def _train_cmd(clean: Clean, out: Path) -> Any:
    from raea.train.commands import TrainCmd

    return TrainCmd(
        demos=clean.ds, out=out, bank=clean.bank, k=2, steps=4, batch_size=2, chunk=2, d_model=16,
        checkpoint_every=2, cache_dir=clean.cache, threads=1, progress=False,
    )  # fmt: skip


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory):
    from raea.bank import BuildConfig, MemoryBank, build_bank
    from raea.datasets import open_dataset
    from raea.train.commands import run_training

    base = tmp_path_factory.mktemp("clean")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RAEA_CACHE", str(base / "raea-cache"))
        ds = write_dataset(base / "ds", ["drawer-open-v3"], 3, 12)
        other = write_dataset(base / "other", ["hammer-v3", "reach-v3"], 2, 16)
        cfg = BuildConfig(fragment_length=4, stride=2, commit_every=8)
        build_bank(base / "bank", [("other", open_dataset(other))], fake_encoder(), cfg, progress=False)
        c = Clean(base, ds, base / "bank", base / "run", base / "features")
        run_training(_train_cmd(c, c.run), encoder=fake_encoder())
        c.dataset = _dataset_state(ds)
        c.bank_state = _bank_state(MemoryBank.open(c.bank))
        c.run_state = _policy_state(c.run, checked=True)
        c.weights = _weights(c.run / "model.safetensors")
        c.features = _features(c.cache, c)
        yield c


def _dataset_state(root: Path) -> dict:
    """What a consumer reads from a dataset: every episode in full, and the task list."""
    from raea.datasets import open_dataset

    return {"episodes": dataset_content(root), "tasks": list(open_dataset(root).tasks)}


def _weights(path: Path) -> dict[str, np.ndarray]:
    from safetensors.numpy import load_file

    return load_file(str(path))


def _bank_state(bank: Any) -> dict:
    """What a consumer reads from a bank: vectors, every payload, a search, the episodes."""
    n = len(bank)
    q = np.asarray(bank.vectors[: min(n, 5)], np.float32)
    return {
        "n": n,
        "vectors": np.array(bank.vectors),
        "payload": dict(bank.payload(np.arange(n))),
        "search": bank.search(q, k=3),
        "episodes": sorted(bank.episode_keys()),
    }


def _policy_state(folder: Path, checked: bool) -> dict:
    """The loaded generator's weights and normalisation stats (``load_policy`` or ``from_pretrained``)."""
    from raea.policy.policy import RAEAPolicy
    from raea.run import load_policy

    policy: Any = (
        load_policy(folder, encoder=fake_encoder())
        if checked
        else RAEAPolicy.from_pretrained(folder, encoder=fake_encoder())
    )
    return {
        "weights": {k: v.detach().numpy().copy() for k, v in policy.generator.state_dict().items()},
        "stats": json.loads(json.dumps(policy.normalizer.to_dict(), default=str)),
        "cameras": list(policy.cameras),
    }


def _features(cache: Path, clean: Clean) -> list[dict]:
    """What ``raea train`` reads from its feature cache (``cache_features``), as plain arrays."""
    from raea.datasets import open_dataset
    from raea.train.features import cache_features

    ds = open_dataset(clean.ds)
    feats = cache_features(ds, fake_encoder(), list(ds.cameras), cache, progress=False)
    return [{k: np.array(v) if isinstance(v, np.ndarray) else v for k, v in vars(f).items()} for f in feats]


def _same_state(a: Any, b: Any) -> bool:
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same_state(a[k], b[k]) for k in a)
    if isinstance(a, tuple | list):
        return isinstance(b, tuple | list) and len(a) == len(b) and all(map(_same_state, a, b))
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.shape == b.shape and np.array_equal(a, b)
    return bool(a == b)


# ------------------------------------------------------------------------------------- observation


def _outcome(fn: Callable[[], Any], clean: Any) -> str:
    """``refused`` (a UserError), ``same`` (the result equals the clean one), ``different`` (used the
    damaged file silently) or ``crash: ...`` (any other exception)."""
    try:
        value = fn()
    except UserError:
        return "refused"
    except Exception as e:  # noqa: BLE001 - anything else is what the suite reports
        return f"crash: {type(e).__name__}: {str(e)[:120]}"
    return "same" if _same_state(value, clean) else "different"


def _verify(kind: Kind, root: Path) -> str:
    """``reported`` / ``silent`` / ``crash: ...`` of the kind's verify on a damaged copy."""
    try:
        if kind.artefact == "ds":
            from raea.datasets.verify import verify_dataset

            problems: list[str] = verify_dataset(root, progress=False)
        elif kind.artefact == "bank":
            from raea.bank import verify_bank

            problems = verify_bank(root, progress=False)
        elif kind.artefact == "run":
            from raea.run import load_policy

            load_policy(root, encoder=fake_encoder())  # config, checksums, weights, stats
            problems = []
        elif kind.artefact == "ckpt":
            from raea.train.trainer import _check_checkpoint, latest_checkpoint

            folder = latest_checkpoint(root)  # what resuming loads, checked as the trainer checks it
            assert folder is not None
            _check_checkpoint(folder)
            problems = []
        else:
            return "n/a"
    except UserError:
        return "reported"
    except Exception as e:  # noqa: BLE001
        return f"crash: {type(e).__name__}: {str(e)[:120]}"
    return "reported" if problems else "silent"


def _consumers(kind: Kind, root: Path, clean: Clean, monkeypatch: pytest.MonkeyPatch) -> dict[str, str]:
    from raea.bank import MemoryBank
    from raea.cli import main
    from raea.train.commands import run_training

    if kind.artefact == "ds":
        return {"open_dataset + read every episode": _outcome(lambda: _dataset_state(root), clean.dataset)}
    if kind.artefact == "bank":
        import raea.encoders

        monkeypatch.setattr(
            raea.encoders, "encoders_for", lambda identity=None, state_dim=None: fake_encoder()
        )
        rc = main(["bank", "query", "--bank", str(root), "--text", "do hammer-v3", "--k", "2"])
        return {
            "MemoryBank.open + payload/search": _outcome(
                lambda: _bank_state(MemoryBank.open(root)), clean.bank_state
            ),
            "raea bank query": {0: "same", 2: "refused"}.get(rc, f"crash: exit status {rc}"),
        }
    if kind.artefact == "run":
        return {
            "load_policy": _outcome(lambda: _policy_state(root, checked=True), clean.run_state),
            "RAEAPolicy.from_pretrained": _outcome(
                lambda: _policy_state(root, checked=False), clean.run_state
            ),
        }
    if kind.artefact == "ckpt":

        def resume() -> dict:
            run_training(_train_cmd(clean, root), encoder=fake_encoder())  # the same command again
            return _weights(root / "model.safetensors")

        return {"resume raea train": _outcome(resume, clean.weights)}
    return {"raea train's cache_features": _outcome(lambda: _features(root, clean), clean.features)}


def _copy(kind: Kind, clean: Clean, tmp: Path) -> Path:
    src = {"ds": clean.ds, "bank": clean.bank, "run": clean.run, "ckpt": clean.run, "cache": clean.cache}
    dst = tmp / f"damaged-{kind.artefact}"
    shutil.copytree(src[kind.artefact], dst)
    return dst


def _read_offset(path: Path) -> int:
    """The middle byte of the largest column chunk readers load (not a ``stats/...`` column, which no
    reader reads and no checksum covers): the file's middle byte moves with the content's sizes."""
    import pyarrow.parquet as pq

    meta = pq.ParquetFile(path).metadata.row_group(0)
    chunks = [meta.column(j) for j in range(meta.num_columns)]
    chunk = max(
        (c for c in chunks if not c.path_in_schema.startswith("stats")), key=lambda c: c.total_compressed_size
    )
    start = min(o for o in (chunk.dictionary_page_offset, chunk.data_page_offset) if o is not None)
    return int(start + chunk.total_compressed_size // 2)


def corrupt(kind: Kind, how: str, root: Path) -> Path:
    """Applies corruption ``how`` (``truncate``, ``random``, ``flip``, ``edit`` or ``edit-<extra>``)."""
    path = kind.path(root)
    if how == "truncate":
        truncate(path)
    elif how == "random":
        random_bytes(path, seed=len(kind.name))
    elif how == "flip":
        flip_byte(path, _read_offset(path) if kind.name == "ds meta/episodes parquet" else None)
    elif how == "edit":
        kind.edit(path)
    else:
        dict(kind.extra)[how.removeprefix("edit-")](path)
    return path


def observe(kind: Kind, how: str, clean: Clean, tmp: Path, monkeypatch: pytest.MonkeyPatch) -> dict[str, str]:
    """Damages a copy of the kind's artefact; returns what its verify and its consumers did."""
    monkeypatch.setenv("RAEA_CACHE", str(tmp / "raea-cache"))  # no stamps: the copy is checked afresh
    root = _copy(kind, clean, tmp)
    corrupt(kind, how, root)
    return {"verify": _verify(kind, root), **_consumers(kind, root, clean, monkeypatch)}


def expected(kind: Kind, how: str) -> tuple[bool | None, set[str]]:
    """(must verify report it (None: not checked), the consumer outcomes allowed) of a case."""
    if (kind.name, how) in HARMLESS:
        return HARMLESS[(kind.name, how)][0], {"same"}
    if kind.name == "ds meta/stats.json":
        return True, {"same"}  # raea's consumers never read it (see HARMLESS); only verify can tell
    verify = None if kind.name in NO_VERIFY else True
    return verify, {"refused", "same"} if kind.name in MAY_RECOVER else {"refused"}


# ----------------------------------------------------------------------------------------- tests


def cases() -> list[tuple[str, str]]:
    return [(k.name, how) for k in KINDS for how in (*CORRUPTIONS, *(f"edit-{name}" for name, _ in k.extra))]


def _params() -> list[Any]:
    out = []
    for name, how in cases():
        marks = [pytest.mark.xfail(strict=True, reason=HOLES[(name, how)])] if (name, how) in HOLES else []
        out.append(pytest.param(name, how, marks=marks, id=f"{name}-{how}"))
    return out


@pytest.mark.parametrize(("kind_name", "how"), _params())
def test_corruption_is_reported_and_refused(
    clean: Clean, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, kind_name: str, how: str
) -> None:
    kind = BY_NAME[kind_name]
    seen = observe(kind, how, clean, tmp_path, monkeypatch)
    print(f"{kind_name} / {how}: {seen}")
    verify, allowed = expected(kind, how)
    assert not [v for v in seen.values() if v.startswith("crash")], seen  # never another exception type
    if verify is not None:
        assert (seen["verify"] == "reported") is verify, seen
    assert {v for k, v in seen.items() if k != "verify"} <= allowed, seen
