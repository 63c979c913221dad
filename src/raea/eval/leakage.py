"""The leakage guard (paper §4): an evaluation never lets a policy see data of what it is evaluated on.

The memory bank of an evaluated policy must not hold the evaluated tasks, and neither the bank nor the
policy's demonstrations may hold an episode that starts where an evaluation rollout starts. One exception
is declared by the run: its ``memory_tasks`` (a generalist's memory holds the target demonstrations of a
new task, as its training demos would) may be in the bank, with at most ``num_demos`` episodes each, none
started where a rollout starts.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from pathlib import Path

from raea.errors import UserError
from raea.run import RunConfig


class LeakageError(UserError):
    """The policy's memory bank or demonstrations contain data of what is being evaluated."""


def bank_contents(bank: Path) -> tuple[set[str], set[str]]:
    """(tasks, episode ids) of a memory bank."""
    from raea.bank import MemoryBank

    if not bank.exists():
        raise LeakageError(f"bank_path {str(bank)!r} does not exist; cannot check it for leakage")
    mb = MemoryBank.open(bank)
    return {str(t) for t in mb.tasks()}, {str(e) for e in mb.episodes()}


def _demo_episodes(demos: Path) -> set[tuple[str, int]]:
    from raea.datasets import open_dataset

    ds = open_dataset(demos)
    out = set()
    for i in range(len(ds)):
        meta = ds.episode_meta(i)
        if meta.get("seed") is not None:
            out.add((str(meta["task"]), int(meta["seed"])))
    return out


def bank_source_datasets(bank: Path) -> list[Path]:
    """The dataset folders a memory bank was built from (its manifest's ``sources.*.datasets``)."""
    manifest = bank / "manifest.json"
    if not manifest.is_file():
        raise LeakageError(f"bank {str(bank)!r} has no manifest.json; cannot check it for leakage")
    sources = json.loads(manifest.read_text()).get("sources", {})
    return [Path(d) for src in sources.values() for d in src.get("datasets", {})]


def _check_memory(cfg: RunConfig, bank: Path, tasks: Sequence[str], evaluated: set[tuple[str, int]]) -> None:
    """The bank's episodes of the run's ``memory_tasks``: at most ``num_demos`` per task, from datasets
    whose episodes of that task start below every rollout start."""
    from raea.bank import MemoryBank

    mb = MemoryBank.open(bank)
    task_col, eps = mb.column("task"), mb.column("episode_id")
    for task in tasks:
        held = {str(e) for t, e in zip(task_col, eps, strict=True) if t == task}
        if cfg.num_demos is None or len(held) > cfg.num_demos:
            raise LeakageError(
                f"policy {str(cfg.run_dir)!r}: its memory bank {str(bank)!r} holds {len(held)} episodes of the "
                f"evaluated task {task!r}, more than the run's {cfg.num_demos} target demonstrations"
            )
    for ds in bank_source_datasets(bank):
        if not ds.exists():
            raise LeakageError(
                f"bank {str(bank)!r}: its source dataset {str(ds)!r} does not exist; cannot check the bank's "
                "episodes against the rollout starts"
            )
        started = sorted(e for e in _demo_episodes(ds) & evaluated if e[0] in tasks)
        if started:
            raise LeakageError(
                f"policy {str(cfg.run_dir)!r}: its memory bank {str(bank)!r} holds episode(s) (task, env seed) "
                f"{started[:5]} from {str(ds)!r}, started where the rollouts start"
            )


def check_leakage(
    cfg: RunConfig, tasks: Sequence[str], env_seeds: Iterable[int], *, task_in_bank: bool = False
) -> None:
    """Refuses an evaluation whose data leaks into the policy.

    Args:
        cfg: the policy's run config.
        tasks: evaluated tasks.
        env_seeds: environment seeds of the evaluation rollouts.
        task_in_bank: for validation rollouts only (:func:`raea.eval.rollout_from_seeds`), never for an
            evaluation: the bank may hold the evaluated tasks (the positive control of a memory of the
            task's own demonstrations), but none of the datasets it was built from may hold an episode
            started at one of ``env_seeds``.

    Raises:
        LeakageError: naming the overlapping tasks or (task, seed) episodes.
            Also raised when the bank, or with ``task_in_bank`` one of its source datasets, is missing.
    """
    evaluated = {(t, s) for t in tasks for s in env_seeds}
    if cfg.bank_path is not None and task_in_bank:
        for ds in bank_source_datasets(cfg.bank_path):
            if not ds.exists():
                raise LeakageError(
                    f"bank {str(cfg.bank_path)!r}: its source dataset {str(ds)!r} does not exist; cannot "
                    "check the bank's episodes against the rollout starts"
                )
            started = sorted(_demo_episodes(ds) & evaluated)
            if started:
                raise LeakageError(
                    f"policy {str(cfg.run_dir)!r}: its memory bank {str(cfg.bank_path)!r} holds episode(s) "
                    f"(task, env seed) {started[:5]} from {str(ds)!r}, started where the rollouts start"
                )
    elif cfg.bank_path is not None:
        memory = set(cfg.get("memory_tasks") or ()) & set(tasks)
        if memory:
            _check_memory(cfg, cfg.bank_path, sorted(memory), evaluated)
        bank_tasks, bank_eps = bank_contents(cfg.bank_path)
        tasks = [t for t in tasks if t not in memory]
        overlap = sorted(bank_tasks & set(tasks))
        if overlap:
            raise LeakageError(
                f"policy {str(cfg.run_dir)!r}: its memory bank {str(cfg.bank_path)!r} holds evaluated task(s) "
                f"{overlap}; build the bank without them (the bank never holds evaluated tasks)"
            )
        eps = sorted(e for e in bank_eps if set(e.split("/")) & set(tasks))
        if eps:
            raise LeakageError(
                f"policy {str(cfg.run_dir)!r}: its memory bank {str(cfg.bank_path)!r} holds episode(s) of evaluated "
                f"task(s): {eps[:5]}{' ...' if len(eps) > 5 else ''}"
            )
    if cfg.demos_path is not None and cfg.demos_path.exists():
        demo_eps = sorted(_demo_episodes(cfg.demos_path) & evaluated)
        if demo_eps:
            raise LeakageError(
                f"policy {str(cfg.run_dir)!r}: its demonstrations {str(cfg.demos_path)!r} hold evaluated "
                f"episode(s) (task, env seed) {demo_eps[:5]}; demo seeds must stay below the evaluation seeds"
            )
