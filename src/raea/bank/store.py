"""The policy memory bank M, read side: search and payload access by fragment id (paper §3.2).

:class:`MemoryBank` opens a bank directory (see :mod:`raea.bank.manifest` for the layout), memory-maps its
vectors, loads its FAISS index, and answers filtered top-k inner-product searches. Payloads (action and
proprio chunks, masks, raw encoder features) are read from the Parquet segments on first use and kept in
memory.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from raea.bank import index as vindex
from raea.bank.filters import Categorical, Filter, allowed_mask
from raea.bank.manifest import BankError, read_manifest, vectors_open
from raea.bank.segments import STRING_COLUMNS, fixed_column, read_segment
from raea.schema import MAX_DIM

MAX_SEARCH_K = 65_536
"""The most candidates one search returns (a retriever over-fetches up to 64 times its k <= 1024)."""

PAYLOAD_KEYS = (
    "actions",
    "action_mask",
    "proprio",
    "proprio_mask",
    "step_mask",
    "instr_vec",
    "obs_vec",
    "task",
    "episode_id",
    "source",
    "embodiment",
    "instruction",
    "start",
    "valid",
)


class MemoryBank:
    """A read-only view of a bank directory.

    Attributes:
        root: the bank directory.
        manifest: the parsed ``manifest.json``.
        fragment_length: steps per fragment (``L``).
        dim: memory vector size.
        index_config: search-time parameters of the FAISS index.
    """

    def __init__(self, root: Path, manifest: dict[str, Any], index_config: vindex.IndexConfig | None = None):
        self.root = root
        self.manifest = manifest
        self.fragment_length = int(manifest["fragment_length"])
        self.dim = int(manifest["dim"])
        self._n = int(manifest["counts"]["fragments"])
        self.vectors = vectors_open(root / manifest["vectors"]["file"], self._n)
        if self.vectors.shape[1] != self.dim:
            raise BankError(
                f"{root}: vectors have dim {self.vectors.shape[1]} but the manifest says {self.dim}"
            )
        saved = (manifest.get("index") or {}).get("config", {})
        self.index_config = index_config or vindex.IndexConfig(**saved)
        self._index = self._load_index()
        self._columns = self._load_metadata()
        self._payload: dict[str, np.ndarray] | None = None

    @classmethod
    def open(
        cls, path: str | Path, index_config: vindex.IndexConfig | None = None, check: str = "cheap"
    ) -> MemoryBank:
        """Opens the bank at ``path``.

        Only a complete bank opens (a finished build or add). Its files are checked against the manifest's
        checksums: ``check="cheap"`` (default) trusts files unchanged since their last full check,
        ``"full"`` hashes them all.

        Raises:
            BankError: the bank is missing, incomplete, corrupt or inconsistent (the message names the file).
        """
        from raea.bank.verify import check_files

        root = Path(path)
        manifest = read_manifest(root)
        if not manifest.get("complete"):
            raise BankError(
                f"bank {root} is not complete: its build was interrupted or failed; rerun the same "
                "'raea bank build' to finish it"
            )
        if check != "none":
            problems = check_files(root, manifest, full=check == "full")
            if problems:
                more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
                raise BankError(f"{problems[0]}{more}; run 'raea bank verify --bank {root}'")
        return cls(root, manifest, index_config)

    def _load_index(self) -> Any:
        info = self.manifest.get("index")
        if not info:
            return vindex.build_index(self.vectors[:0], self.index_config, kind="flat")
        path = self.root / info["file"]
        if not path.is_file():
            raise BankError(f"index file {path} named by the manifest is missing")
        try:
            index = vindex.load_index(path)
        except RuntimeError as e:
            raise BankError(f"index file {path} is unreadable ({e}); it is corrupt") from e
        if index.ntotal != info["rows"] or index.ntotal > self._n or index.d != self.dim:
            raise BankError(
                f"index file {path} holds {index.ntotal} rows of dim {index.d}; the manifest says "
                f"{info['rows']} rows of dim {self.dim} (bank has {self._n})"
            )
        return index

    def _load_metadata(self) -> dict[str, Categorical]:
        cols: dict[str, list[np.ndarray]] = {c: [] for c in (*STRING_COLUMNS, "start")}
        for seg in self.manifest["segments"]:
            t = read_segment(self.root / seg["file"], columns=list(cols), expect_rows=seg["rows"])
            for c in cols:
                cols[c].append(t.column(c).to_numpy(zero_copy_only=False))
        joined = {c: np.concatenate(v) if v else np.zeros(0, object) for c, v in cols.items()}
        self.starts = joined.pop("start").astype(np.int64)
        out = {c: Categorical(v) for c, v in joined.items()}
        if any(len(c.codes) != self._n for c in out.values()):
            raise BankError(
                f"{self.root}: segments hold {len(self.starts)} rows but the manifest says {self._n}"
            )
        return out

    def __len__(self) -> int:
        return self._n

    def tasks(self) -> set[str]:
        """Task names of the bank's fragments."""
        return set(self._columns["task"].categories)

    def episodes(self) -> set[str]:
        """Episode ids of the bank's fragments."""
        return set(self._columns["episode_id"].categories)

    def episode_keys(self) -> set[str]:
        """Content identities of the bank's episodes (:meth:`raea.datasets.EpisodeSource.episode_key`)."""
        return set(self._columns["episode_key"].categories)

    def sources(self) -> set[str]:
        """Source dataset names of the bank's fragments."""
        return set(self._columns["source"].categories)

    def embodiments(self) -> set[str]:
        """Embodiment names of the bank's fragments."""
        return set(self._columns["embodiment"].categories)

    def column(self, name: str) -> np.ndarray:
        """A metadata column (``source``, ``episode_id``, ``task``, ``embodiment``, ``instruction``) per row."""
        if name not in self._columns:
            raise KeyError(f"no metadata column {name!r}; columns are {sorted(self._columns)}")
        return self._columns[name].values()

    def allowed(self, include: Filter | None = None, exclude: Filter | None = None) -> np.ndarray | None:
        """Boolean row mask of the filters (``None`` when there are none)."""
        return allowed_mask(self._columns, self._n, include, exclude)

    def search(
        self, queries: np.ndarray, k: int, *, include: Filter | None = None, exclude: Filter | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Top-``k`` fragments by inner product with each query, restricted by the filters.

        Args:
            queries: ``(B, dim)`` float32 fused query vectors.
            k: results per query.
            include: only fragments matching it.
            exclude: never fragments matching it.

        Returns:
            scores ``(B, k)`` float32 and ids ``(B, k)`` int64; id ``-1`` (score ``-inf``) where fewer than
            ``k`` fragments are allowed.
        """
        q = np.asarray(queries, dtype=np.float32)
        if q.ndim == 1:
            raise BankError(
                f"queries must be (B, {self.dim}), got a 1-D array of shape {q.shape}; add [None]"
            )
        if not 1 <= k <= MAX_SEARCH_K:
            raise BankError(f"k must be in 1..{MAX_SEARCH_K}, got {k}")
        mask = self.allowed(include, exclude)
        found = min(k, max(self._n, 1))  # never ask the index for more rows than the bank holds
        scores, ids = vindex.search(self._index, self.vectors, q, found, self.index_config, allowed=mask)
        if found < k:
            pad = ((0, 0), (0, k - found))
            scores = np.pad(scores, pad, constant_values=vindex.EMPTY_SCORE)
            ids = np.pad(ids, pad, constant_values=-1)
        return scores, ids

    def _check_ids(self, ids: np.ndarray) -> np.ndarray:
        ids = np.asarray(ids)
        if not np.issubdtype(ids.dtype, np.integer):
            raise TypeError(f"fragment ids must be integers, got dtype {ids.dtype}")
        bad = (ids < -1) | (ids >= self._n)
        if bad.any():
            raise IndexError(f"fragment ids {np.unique(ids[bad])[:5].tolist()} are outside [-1, {self._n})")
        return ids.astype(np.int64)

    def vectors_of(self, ids: np.ndarray) -> np.ndarray:
        """Memory vectors ``(..., dim)`` of fragment ``ids``; zeros where the id is ``-1``."""
        ids = self._check_ids(ids)
        flat = ids.reshape(-1)
        out = np.zeros((flat.size, self.dim), np.float32)
        ok = flat >= 0
        if ok.any():
            out[ok] = self.vectors[flat[ok]]
        return out.reshape((*ids.shape, self.dim))

    def payload(self, ids: np.ndarray) -> dict[str, np.ndarray]:
        """Payload arrays of fragment ``ids`` (any shape ``S``); id ``-1`` gives zeros / empty / ``valid`` False.

        Returns:
            ``actions`` (S, L, 9) f32, ``action_mask`` (S, 9) bool, ``proprio`` (S, L, 9) f32,
            ``proprio_mask`` (S, 9) bool, ``step_mask`` (S, L) bool, ``instr_vec`` (S, instr_dim) f32,
            ``obs_vec`` (S, obs_dim) f32, ``task``/``episode_id``/``source``/``embodiment``/``instruction``
            (S) str, ``start`` (S) int64, ``valid`` (S) bool.
        """
        ids = self._check_ids(ids)
        flat = ids.reshape(-1)
        ok = flat >= 0
        safe = np.where(ok, flat, 0)
        data = self._payload_arrays()
        out: dict[str, np.ndarray] = {}
        for key, arr in data.items():
            if self._n == 0:
                vals = np.zeros((flat.size, *arr.shape[1:]), arr.dtype)
            else:
                vals = arr[safe].copy()
                vals[~ok] = "" if arr.dtype.kind == "U" else 0
            out[key] = vals.reshape((*ids.shape, *arr.shape[1:]))
        out["valid"] = ok.reshape(ids.shape)
        return out

    def _payload_arrays(self) -> dict[str, np.ndarray]:
        if self._payload is not None:
            return self._payload
        L, m = self.fragment_length, self.manifest
        shapes = {
            "actions": ((L, MAX_DIM), np.float32),
            "action_mask": ((MAX_DIM,), bool),
            "proprio": ((L, MAX_DIM), np.float32),
            "proprio_mask": ((MAX_DIM,), bool),
            "step_mask": ((L,), bool),
            "instr_vec": ((int(m["instr_dim"]),), np.float32),
            "obs_vec": ((int(m["obs_dim"]),), np.float32),
        }
        parts: dict[str, list[np.ndarray]] = {k: [] for k in shapes}
        for seg in m["segments"]:
            t = read_segment(self.root / seg["file"], columns=list(shapes), expect_rows=seg["rows"])
            for k, (shape, dtype) in shapes.items():
                parts[k].append(fixed_column(t, k, shape, dtype))
        data = {
            k: np.concatenate(v) if v else np.zeros((0, *shapes[k][0]), shapes[k][1])
            for k, v in parts.items()
        }
        for c in ("task", "episode_id", "source", "embodiment", "instruction"):
            data[c] = self._columns[c].values().astype(str)
        data["start"] = self.starts
        self._payload = data
        return data
