"""Content checksums of what raea writes, and a cheap way to re-check them every time a file is opened.

Every writer records the sha256 of the files it commits (a dataset episode's data, videos and audio; a
bank's segments, vectors and index; a run's weights and statistics). ``verify`` commands recompute them
all. Consumers (training, retrieval, evaluation) re-check cheaply: a file whose size and modification time
match a stamp of an earlier full check is trusted; any other is hashed again and refused if it differs.
Stamps live in the user's cache (``$RAEA_CACHE/verified`` or ``~/.cache/raea/verified``), never in the data.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable
from pathlib import Path

from raea.atomic import write_json_atomic


def default_cache_dir(cache_dir: Path | str | None = None) -> Path:
    """raea's cache folder: ``cache_dir``, else ``$RAEA_CACHE``, else ``~/.cache/raea``."""
    if cache_dir is not None:
        return Path(cache_dir)
    env = os.environ.get("RAEA_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "raea"


def sha256_file(path: str | Path, chunk: int = 1 << 22) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def sha256_strings(values: Iterable[str]) -> str:
    """Hex sha256 of a sequence of strings (each terminated, so the split is part of the hash)."""
    h = hashlib.sha256()
    for v in values:
        h.update(v.encode() + b"\0")
    return h.hexdigest()


class Stamps:
    """Files of one folder already hashed and found right: ``name -> (size, mtime_ns, sha256)``.

    Args:
        root: the folder (a dataset, a bank, a run); stamps are kept per folder.
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root).resolve()
        digest = hashlib.sha256(str(self.root).encode()).hexdigest()[:24]
        self.path = default_cache_dir() / "verified" / f"{digest}.json"
        self._stamps: dict[str, list] = {}
        self._dirty = False
        try:
            loaded = json.loads(self.path.read_text())
            if isinstance(loaded, dict) and loaded.get("root") == str(self.root):
                self._stamps = dict(loaded.get("files", {}))
        except (OSError, ValueError):
            pass

    def _key(self, path: Path) -> str:
        path = Path(path).resolve()
        return str(path.relative_to(self.root)) if path.is_relative_to(self.root) else str(path)

    def lookup(self, path: Path) -> str | None:
        """The sha256 ``path`` was last found to have, if its size and time have not changed since."""
        stamp = self._stamps.get(self._key(path))
        try:
            st = Path(path).stat()
        except OSError:
            return None
        return str(stamp[2]) if stamp and stamp[:2] == [st.st_size, st.st_mtime_ns] else None

    def trusted(self, path: Path, sha256: str) -> bool:
        """Whether ``path`` was found to have ``sha256`` and has not changed size or time since."""
        return self.lookup(path) == sha256

    def record(self, path: Path, sha256: str) -> None:
        """Notes that ``path`` was just found (or written) to have ``sha256``."""
        st = Path(path).stat()
        self._stamps[self._key(path)] = [st.st_size, st.st_mtime_ns, sha256]
        self._dirty = True

    def save(self) -> None:
        """Writes the stamps (best effort: an unwritable cache only costs re-hashing next time)."""
        if not self._dirty:
            return
        try:
            write_json_atomic(self.path, {"root": str(self.root), "files": self._stamps}, fsync=False)
            self._dirty = False
        except OSError:
            pass


def check_file(
    path: Path, sha256: str, *, size: int | None = None, stamps: Stamps | None = None
) -> str | None:
    """A problem with ``path`` (missing, another size, other content), or ``None`` when it is right.

    With ``stamps``, a file unchanged since its last full check is not hashed again, and a file found
    right is stamped.
    """
    path = Path(path)
    if not path.is_file():
        return f"{path}: missing"
    if size is not None and path.stat().st_size != size:
        return f"{path}: {path.stat().st_size} bytes, {size} were written (truncated or changed)"
    if stamps is not None and stamps.trusted(path, sha256):
        return None
    if sha256_file(path) != sha256:
        return f"{path}: checksum mismatch (the file changed after it was written, or is corrupt)"
    if stamps is not None:
        stamps.record(path, sha256)
    return None
