"""The policy memory bank M and the policy retriever R (paper §3.2).

- :class:`MemoryBank` — a bank directory (manifest, Parquet fragment segments, memory-mapped vectors,
  FAISS index) opened read-only for filtered top-k search and payload access by fragment id.
- :func:`build_bank` / :class:`BuildConfig` — cut episodes into fragments, encode, commit crash-safely;
  :func:`add_episodes` appends a dataset's episodes to a finished bank, all at once.
- :class:`Retriever` / :class:`RetrieverConfig` — queries from any subset of instruction/observation
  features, the diversity rule, query dropout, include/exclude filters.
- :func:`verify_bank` — checksums and consistency of a bank.
"""

from raea.bank.build import BuildConfig, add_episodes, build_bank
from raea.bank.filters import Filter
from raea.bank.index import IndexConfig
from raea.bank.manifest import BankError
from raea.bank.retriever import Retriever, RetrieverConfig
from raea.bank.store import MemoryBank
from raea.bank.verify import verify_bank

__all__ = [
    "BankError",
    "BuildConfig",
    "Filter",
    "IndexConfig",
    "MemoryBank",
    "Retriever",
    "RetrieverConfig",
    "add_episodes",
    "build_bank",
    "verify_bank",
]
