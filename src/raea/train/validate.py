"""Held-out validation of a RAEA run: the action-chunk error on demonstrations it never trained on.

``raea validate --policy RUN --demos VAL`` (and ``raea train --val-demos VAL``) run every frame of the
held-out demos through the generator, with retrieval as at inference (no query dropout; the run's own
query mode and diversity rule), and report the masked MSE of the predicted H-step chunk, in normalised
units (``val_mse``, those of the training loss) and in raw action units (``val_mse_raw``, the one to
compare methods by). Settings are chosen on this, never on evaluation rollouts. ``--rollouts N`` adds
closed-loop validation: N rollouts per task from the held-out demos' starts and further unused starts of
their collection seed (below the evaluation seeds), since a lower held-out error need not mean more successes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from raea.datasets import open_dataset
from raea.errors import UserError
from raea.policy.configuration_raea import parse_observation
from raea.run import check_run, read_run_config
from raea.train.batches import DemoBatchSource, parse_memory_demos, validation_mse
from raea.train.features import demo_features


def check_held_out(train: Any, val: Any) -> None:
    """Raises :class:`~raea.errors.UserError` if the two datasets share an episode (same task and seed)."""

    def keys(ds: Any) -> set[tuple[str, int]]:
        metas = map(ds.episode_meta, range(len(ds)))
        return {(m["task"], m["seed"]) for m in metas if m.get("seed") is not None}

    leaked = sorted(keys(train) & keys(val), key=str)
    if leaked:
        raise UserError(
            f"the validation demos share (task, seed) episode(s) {leaked[:5]} with the training demos"
        )


def validate(
    generator: Any,
    normalizer: Any,
    retriever: Any | None,
    encoder: Any,
    cameras: list[str],
    val_demos: str | Path,
    cache: Path,
    *,
    query: str = "both",
    instruction: str = "text",
    pointcloud_bounds: Any = None,
    seed: int = 0,
    train_demos: Any | None = None,
    tokens: str = "spatial",
    scope: str = "all",
    memory_demos: tuple[int, int] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Validation metrics of a generator on ``val_demos`` (see the module docstring).

    Args:
        generator, normalizer, retriever, encoder, cameras: the run's parts (``retriever`` None for k = 0).
        val_demos: LeRobot dataset of held-out demonstrations.
        cache: feature cache root.
        query: the run's retrieval query mode; instruction: its instruction modality; pointcloud_bounds:
            its point-cloud workspace box; seed: picks the instruction paraphrase of each sample.
        train_demos: the training dataset, to refuse validation demos that overlap it.
        tokens: the run's image tokens ("spatial" or "pooled"); scope: its retrieval scope (each held-out
            sample retrieves from its own task's other episodes with "task" or "instruction").
        memory_demos: ``(lo, hi)``: each held-out episode retrieves from only m of its task's demos, m
            drawn from lo..hi (the same draw for every call with the same ``seed``); ``None``: from all.
        progress: show the feature-caching bar.

    Raises:
        UserError: the validation demos share an episode with ``train_demos``.
    """
    val_ds = open_dataset(val_demos)
    if train_demos is not None:
        check_held_out(train_demos, val_ds)
    features = demo_features(
        val_ds,
        encoder,
        cameras,
        Path(cache),
        instruction=instruction,
        observation=parse_observation(generator.config.observation),
        pointcloud_bounds=pointcloud_bounds,
        tokens=tokens,
        progress=progress,
    )
    source = DemoBatchSource(
        features,
        generator.config,
        normalizer,
        retriever,
        seed=seed,
        query=query,
        training=False,
        scope="all" if scope == "all" else "task",
        memory_demos=memory_demos,
    )
    return validation_mse(generator, source)


def validate_run(
    run: str | Path,
    val_demos: str | Path,
    cache_dir: Path | None = None,
    progress: bool = True,
    encoder: Any | None = None,
    memory_demos: str | None = None,
) -> dict:
    """Validates a finished ``raea train`` run on ``val_demos``; the run's own demos must not overlap them.

    ``encoder`` overrides the run's frozen encoders (tests); its identity must match the saved one.
    ``memory_demos`` ("N" or "LO-HI") overrides the run's own ``--memory-demos`` rule.
    """
    from raea.encoders import default_cache_dir
    from raea.policy.policy import RAEAPolicy

    cfg = read_run_config(run)
    if cfg.policy_type != "raea":
        raise UserError(
            f"{run}: not a 'raea train' run (policy_type {cfg.policy_type!r}); baselines have no validation pass"
        )
    check_run(cfg)
    policy = RAEAPolicy.from_run(cfg, encoder=encoder)
    train = open_dataset(cfg.demos_path) if cfg.demos_path is not None and cfg.demos_path.exists() else None
    return validate(
        policy.generator,
        policy.normalizer,
        policy.retriever,
        policy.encoder,
        policy.cameras,
        val_demos,
        cache_dir or default_cache_dir() / "features",
        query=policy.query_mode,
        instruction=policy.instruction_mode,
        pointcloud_bounds=policy.pointcloud_bounds,
        seed=cfg.seed,
        train_demos=train,
        tokens=str(cfg.get("tokens", "spatial")),
        scope=str(cfg.get("retrieval_scope", "all")),
        memory_demos=parse_memory_demos(memory_demos or (cfg.get("train") or {}).get("memory_demos")),
        progress=progress,
    )


def validation_rollouts(
    run: str | Path, val_demos: str | Path, n: int, workers: int = 2, progress: bool = True
) -> dict:
    """Rolls a run out from ``n`` validation starts per task of its held-out demos (closed-loop validation).

    The starts are those of the held-out demos' collection seed (``raea collect ... --seed S``,
    :func:`raea.eval.rollout.validation_seeds`): the held-out demos' own starts, then unused ones of that seed.
    They are below the evaluation seeds; the leakage guard keeps the run's training demos out.

    Returns:
        ``{"per_task": {task: {"successes", "n", "env_seeds"}}, "successes", "n", "success_rate", "seed_base"}``.
    """
    from raea.eval.rollout import rollout_from_seeds, validation_seeds

    if not 1 <= n <= 10_000:
        raise UserError(f"--rollouts must be in 1..10000, got {n}")
    ds = open_dataset(val_demos)
    base = ((ds.raea or {}).get("fingerprint") or {}).get("seed")
    if not isinstance(base, int):
        raise UserError(
            f"{val_demos}: the held-out demos record no collection seed (meta/raea.json fingerprint.seed); "
            "validation rollouts need demos made by 'raea collect'"
        )
    suite = read_run_config(run).suite
    if suite is None:
        raise UserError(f"{run}: the run records no suite; validation rollouts need its simulator")
    tasks = sorted({str(ds.episode_meta(i)["task"]) for i in range(len(ds))})
    per_task: dict[str, dict[str, Any]] = {}
    total = count = 0
    for task in tasks:
        seeds = validation_seeds(suite, task, n, base)
        # validation, not evaluation: the memory may hold the task (a generalist's tasks left out of its
        # training, a positive control), never an episode started where these rollouts start
        recs = rollout_from_seeds(run, task, seeds, workers=workers, progress=progress, task_in_bank=True)
        wins = sum(r.success for r in recs)
        per_task[task] = {"successes": wins, "n": len(recs), "env_seeds": seeds}
        total, count = total + wins, count + len(recs)
    return {
        "per_task": per_task,
        "successes": total,
        "n": count,
        "success_rate": total / count,
        "seed_base": base,
    }


@dataclass(frozen=True)
class ValidateCmd:
    """Held-out action-chunk error of a trained RAEA run.

    Attributes:
        policy: the run folder (from ``raea train``).
        demos: held-out demonstrations of the run's tasks (never its training demos).
        cache_dir: feature cache root (default: $RAEA_CACHE/features or ~/.cache/raea/features).
        rollouts: also roll the run out in the simulator from this many validation starts per task: the
            held-out demos' own starts, then unused ones of their collection seed; never evaluation seeds.
            Held-out action error and rollout success can disagree (BENCHMARKS.md); 0 = no rollouts.
        workers: processes for the rollouts.
        memory_demos: "N" or "LO-HI": each held-out episode retrieves from only m demos of its task, m
            drawn from LO..HI (default: the run's own --memory-demos rule, else all of them).
        progress: show progress bars.
    """

    policy: Path
    demos: Path
    cache_dir: Path | None = None
    rollouts: int = 0
    workers: int = 2
    memory_demos: str | None = None
    progress: bool = True

    def __post_init__(self) -> None:
        for path, flag in ((self.policy, "--policy"), (self.demos, "--demos")):
            if not path.is_dir():
                raise UserError(
                    f"{flag} {str(path)!r} {'is not a folder' if path.exists() else 'does not exist'}"
                )
        if not 0 <= self.rollouts <= 10_000:
            raise UserError(f"--rollouts must be in 0..10000, got {self.rollouts}")
        if not 1 <= self.workers <= 64:
            raise UserError(f"--workers must be in 1..64, got {self.workers}")
        parse_memory_demos(self.memory_demos)


def run_validate(cmd: ValidateCmd) -> int:
    """The ``raea validate`` stage: prints the metrics as JSON; returns 0."""
    import json

    out = validate_run(cmd.policy, cmd.demos, cmd.cache_dir, cmd.progress, memory_demos=cmd.memory_demos)
    if cmd.rollouts:
        out["val_rollouts"] = validation_rollouts(
            cmd.policy, cmd.demos, cmd.rollouts, cmd.workers, cmd.progress
        )
    print(json.dumps(out, indent=2))
    return 0
