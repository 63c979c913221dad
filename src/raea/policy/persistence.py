"""A RAEA run folder on disk: the generator's weights, its statistics and its config (paper §3.3).

:func:`save_generator` writes ``model.safetensors``, ``stats.json`` and then ``config.json`` (the commit
point, :mod:`raea.run`); :func:`load_generator` reads them back, refusing files that are missing, corrupt
or do not fit; :func:`open_retriever` opens the run's memory bank with the run's retrieval settings.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from safetensors.torch import save_file

from raea.atomic import atomic_path
from raea.errors import UserError
from raea.policy.configuration_raea import RAEAConfig
from raea.policy.modeling_raea import RAEAGenerator
from raea.policy.normalize import Normalizer
from raea.run import MODEL_NAME, STATS_NAME, RunConfig, RunError, load_state_dict_checked, write_run_config


def save_generator(
    folder: str | Path, generator: RAEAGenerator, normalizer: Normalizer, run: RunConfig
) -> None:
    """Writes model.safetensors, stats.json, then config.json (``run`` + the generator config) atomically."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    with atomic_path(folder / MODEL_NAME) as tmp:
        save_file({k: v.detach().cpu().contiguous() for k, v in generator.state_dict().items()}, str(tmp))
    normalizer.save(folder / STATS_NAME)
    write_run_config(folder, run.with_updates(policy_type="raea", generator=generator.config.to_dict()))


def load_generator(run: RunConfig) -> tuple[RAEAGenerator, Normalizer]:
    """Inverse of :func:`save_generator`: (generator in eval mode, normalizer) of a RAEA run.

    Raises:
        RunError: the run is not a RAEA run, or its weights or stats are missing, corrupt or do not fit.
    """
    folder = run.run_dir or Path(".")
    if run.policy_type != "raea":
        raise RunError(f"{run.path}: policy_type is {run.policy_type!r}, not 'raea'")
    try:
        config = RAEAConfig.from_dict(run.require("generator"))
    except (TypeError, ValueError, UserError) as e:
        raise RunError(f"{run.path}: the 'generator' config is invalid ({e})") from e
    generator = RAEAGenerator(config)
    load_state_dict_checked(generator, folder / MODEL_NAME)
    stats = folder / STATS_NAME
    if not stats.is_file():
        raise RunError(f"RAEA run {str(folder)!r} has no {STATS_NAME}")
    try:
        normalizer = Normalizer.load(stats)
    except (ValueError, KeyError, TypeError) as e:
        raise RunError(f"{stats}: unreadable normalisation stats ({e})") from e
    return generator.eval(), normalizer


def bank_identity(bank: Any) -> dict:
    """What identifies a bank: its root, encoder identity, fragment parameters and counts."""
    m = bank.manifest
    return {
        "root": str(Path(bank.root).resolve()),
        "encoder": m.get("encoder"),
        "fragment_length": m.get("fragment_length"),
        "stride": m.get("stride"),
        "counts": m.get("counts"),
        "schema_version": m.get("schema_version"),
    }


def reads_memory(run: RunConfig) -> bool:
    """Whether the run's policy reads a memory bank: its generator retrieves (``k >= 1``), or its output is
    anchored at inference (``anchor``), which needs the nearest fragment even when the generator
    retrieves nothing (a retrieval-off network anchored to a memory)."""
    return int(run.require("generator")["k"]) > 0 or run.get("anchor") is not None


def open_retriever(run: RunConfig, bank: Any, encoder: Any) -> Any:
    """The run's retriever, over ``bank`` (path or bank) or else its ``bank_path``; with the generator's
    ``k`` (1 for an anchored retrieval-off network, which reads only the nearest fragment's actions, so
    any fragment length serves it)."""
    from raea.bank import MemoryBank, Retriever, RetrieverConfig

    generator = run.require("generator")
    k = int(generator["k"])
    if bank is None:
        bank = run.bank_path
        if bank is None:
            what = f"retrieves (k={k})" if k else f"is anchored to a memory (anchor={run.get('anchor')})"
            raise RunError(f"{run.path}: the policy {what} but has no bank_path")
    if isinstance(bank, str | Path):
        if not Path(bank).exists():
            raise RunError(f"{run.path}: memory bank {str(bank)!r} does not exist; pass bank=...")
        bank = MemoryBank.open(bank)
    if k and bank.fragment_length != generator["fragment_length"]:
        raise RunError(
            f"{run.path}: bank fragment_length {bank.fragment_length} != the generator's {generator['fragment_length']}"
        )
    rcfg = dict(run.get("retriever") or {})
    rcfg["k"] = max(k, 1)
    return Retriever(bank, encoder, RetrieverConfig(**rcfg))
