"""Training batches from cached demo features, with retrieval per sample (paper §3.2-§3.3).

Samples are every ``(episode, t)`` of the demos; each sample's retrieved fragments come from the bank
(own episode excluded, query dropout), and the batch is built by the policy's own transform
(:func:`raea.policy.batch.collate`), the one inference uses. Batches are a pure function of
``(seed, step)``, as the trainer's :class:`~raea.train.trainer.BatchSource` requires.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from raea.errors import UserError
from raea.policy.batch import (
    ACTION,
    ACTION_MASK,
    ACTION_STEP_MASK,
    Sample,
    check_query_mode,
    collate,
    gather_retrieved,
    query_inputs,
    video_indices,
)
from raea.policy.configuration_raea import RAEAConfig
from raea.policy.normalize import Normalizer
from raea.train.features import EpisodeFeatures


class DemoBatchSource:
    """Training batches from cached demo features, with per-epoch retrieval (a pure function of step).

    Samples are every ``(episode, t)``; the target is the chunk ``a_t..a_{t+H-1}`` (steps past the episode
    end masked). Retrieval query (paper §3.2, ``query="both"``): instruction + observation at an episode's
    first frame, observation only afterwards; ``"text"`` / ``"image"``: the instruction / the observation
    at every step (:func:`query_inputs`); query dropout in training; the sample's own episode is excluded.
    The retrieval of all samples is recomputed once per epoch (one batched call per episode). With
    ``fragment_dropout`` p > 0, each retrieved fragment of a training batch is emptied with probability p
    (whole-fragment dropout; not in the paper), so the generator also learns from fewer fragments.
    ``rehearsal``: episodes of other tasks (a pretraining's) that fill ``rehearsal_fraction`` of every
    training batch, so that a fine-tune on a few demos keeps what the network learnt; ``len`` and
    validation count the target samples only. Retrieval-off networks only.

    Raises:
        ValueError: ``config.k > 0`` without a retriever, ``query`` not in :data:`QUERY_MODES`, or
            ``fragment_dropout`` outside [0, 1].
        UserError: rehearsal with retrieval, or a fraction outside (0, 1).
    """

    def __init__(
        self,
        features: list[EpisodeFeatures],
        config: RAEAConfig,
        normalizer: Normalizer,
        retriever: Any | None = None,
        seed: int = 0,
        query: str = "both",
        training: bool = True,
        fragment_dropout: float = 0.0,
        scope: str = "all",
        instruction_dropout: float = 0.0,
        memory_demos: tuple[int, int] | None = None,
        rehearsal: Sequence[EpisodeFeatures] = (),
        rehearsal_fraction: float = 0.5,
    ) -> None:
        if config.retrieval and retriever is None:
            raise UserError(f"config.k={config.k} needs a retriever (a bank); pass k=0 for plain BC")
        check_query_mode(query)
        for name, p in (("fragment_dropout", fragment_dropout), ("instruction_dropout", instruction_dropout)):
            if not 0.0 <= p <= 1.0:
                raise UserError(f"{name} must be in [0, 1], got {p!r}")
        if rehearsal and config.retrieval:
            raise UserError(
                f"rehearsal mixes other tasks' episodes into a retrieval-off network's batches; this one "
                f"retrieves k={config.k} fragments"
            )
        if rehearsal and not 0.0 < rehearsal_fraction < 1.0:
            raise UserError(f"the rehearsal fraction must be in (0, 1), got {rehearsal_fraction!r}")
        if scope not in ("all", "task"):
            raise UserError(f"training retrieval scope must be 'all' or 'task', got {scope!r}")
        self.scope, self.instruction_dropout = scope, instruction_dropout
        self.memory_demos = check_memory_demos(memory_demos, scope)
        self._task_keys: dict[str, list[str]] = {}
        if self.memory_demos is not None and retriever is not None:
            bank = retriever.bank
            pairs = set(zip(bank.column("task"), bank.column("episode_key"), strict=True))
            for task, key in sorted(pairs):
                self._task_keys.setdefault(str(task), []).append(str(key))
        self.config, self.normalizer = config, normalizer
        self.retriever, self.seed, self.query, self.training = retriever, seed, query, training
        self.fragment_dropout = fragment_dropout
        self.own = sum(f.length for f in features)  # target samples come first in the index
        self.features = [*features, *rehearsal]
        self.rehearsal_fraction = rehearsal_fraction if rehearsal else 0.0
        self.index = np.asarray(
            [(e, t) for e, f in enumerate(self.features) for t in range(f.length)], np.int64
        ).reshape(-1, 2)
        self._epoch: tuple[int, np.ndarray, np.ndarray] | None = None  # (epoch, paraphrase, ids)

    def __len__(self) -> int:
        return self.own

    def _epoch_state(self, epoch: int) -> tuple[np.ndarray, np.ndarray]:
        if self._epoch is not None and self._epoch[0] == epoch:
            return self._epoch[1], self._epoch[2]
        rng = np.random.default_rng([self.seed, 7, epoch])
        para = np.asarray([rng.integers(len(self.features[e].instr)) for e, _ in self.index], np.int64)
        ids = np.full((len(self.index), max(self.config.k, 1)), -1, np.int64)
        if self.config.retrieval:
            from raea.bank import Filter

            assert self.retriever is not None
            for e, f in enumerate(self.features):
                rows = np.flatnonzero(self.index[:, 0] == e)
                t = self.index[rows, 1]
                obs = f.pooled[t].mean(axis=1)  # (n, 1280)
                include = Filter(tasks=frozenset({f.task})) if self.scope == "task" else None
                if self.memory_demos is not None:
                    include = Filter(tasks=frozenset({f.task}), episode_keys=self._memory(f, rng))
                _, ids[rows] = self.retriever.retrieve(
                    query_inputs(self.query, f.instr[para[rows]], obs, t == 0),
                    include=include,
                    exclude=Filter(episode_keys=frozenset({f.key})),
                    training=self.training,
                    rng=rng,
                )
        self._epoch = (epoch, para, ids)
        return para, ids

    def _memory(self, f: EpisodeFeatures, rng: np.random.Generator) -> frozenset[str]:
        """This epoch's memory of episode ``f``: the keys of m other episodes of its task."""
        assert self.memory_demos is not None
        others = [key for key in self._task_keys.get(f.task, []) if key != f.key]
        lo, hi = self.memory_demos
        m = min(len(others), int(rng.integers(lo, hi + 1)))
        return frozenset(str(k) for k in rng.choice(np.asarray(others, dtype=object), m, replace=False))

    def batch(self, step: int, batch_size: int) -> dict[str, Tensor]:
        """The batch of ``step``: samples drawn with a ``(seed, step)`` generator."""
        per_epoch = max(1, len(self.index) // batch_size)
        para, ids = self._epoch_state(step // per_epoch)
        rng = np.random.default_rng([self.seed, step])
        pick = rng.integers(0, self.own, batch_size)
        rehearse = int(round(self.rehearsal_fraction * batch_size)) if self.training else 0
        if rehearse:
            pick[:rehearse] = rng.integers(self.own, len(self.index), rehearse)
        ret = ids[pick]
        if self.training and self.fragment_dropout > 0:
            ret = np.where(rng.random(ret.shape) < self.fragment_dropout, -1, ret)  # -1 = empty slot
        blind = None
        if self.training and self.instruction_dropout > 0:
            blind = rng.random(batch_size) < self.instruction_dropout
        return self._gather(pick, para[pick], ret, blind)

    def batches_in_order(self, batch_size: int) -> Iterator[dict[str, Tensor]]:
        """Every sample once, in order, with epoch 0's paraphrases and retrieval (validation)."""
        para, ids = self._epoch_state(0)
        for lo in range(0, self.own, batch_size):
            pick = np.arange(lo, min(lo + batch_size, self.own))
            yield self._gather(pick, para[pick], ids[pick])

    def _gather(
        self, pick: np.ndarray, para: np.ndarray, ret_ids: np.ndarray, blind: np.ndarray | None = None
    ) -> dict[str, Tensor]:
        """The samples ``pick`` with their paraphrase indices and retrieved ids ``(len(pick), k)``;
        ``blind[i]`` zeroes sample i's instruction vector."""
        c, H = self.config, self.config.chunk
        samples = []
        for i, (s, p) in enumerate(zip(pick, para, strict=True)):
            e, t = self.index[s]
            f = self.features[e]
            if c.use_pointcloud and f.pointcloud is None:
                raise UserError(f"episode {f.episode_id} has no point-cloud features (use_pointcloud)")
            span = np.clip(np.arange(t, t + H), 0, f.length - 1)
            samples.append(
                Sample(
                    embodiment=f.embodiment,
                    tokens=f.tokens[t],
                    instr=np.zeros_like(f.instr[p]) if blind is not None and blind[i] else f.instr[p],
                    proprio=f.proprio[t],
                    proprio_mask=f.proprio_mask,
                    pointcloud=f.pointcloud[t] if c.use_pointcloud and f.pointcloud is not None else None,
                    video=f.pooled[video_indices(int(t), c.video_frames, c.video_stride)]
                    if c.video_frames
                    else None,
                    query_obs=f.pooled[t].mean(axis=0) if c.needs_query_obs else None,
                    actions=f.actions[span],
                    action_mask=f.action_mask,
                    step_mask=np.arange(t, t + H) < f.length,
                )
            )
        retrieved = None
        if c.retrieval:
            assert self.retriever is not None
            first = self.features[self.index[pick[0], 0]].embodiment
            anchor = self.normalizer if c.anchored else None
            retrieved = gather_retrieved(
                self.retriever.bank, ret_ids, self.normalizer.retrieved(), first, anchor
            )
        return collate(samples, c, self.normalizer, retrieved)


MAX_MEMORY_DEMOS = 10_000
"""Bound of ``--memory-demos``."""


def parse_memory_demos(spec: str | None, flag: str = "--memory-demos") -> tuple[int, int] | None:
    """``"1-5"`` -> ``(1, 5)``, ``"3"`` -> ``(3, 3)``, ``None`` -> ``None`` (the whole task in memory).

    Raises:
        UserError: not ``N`` or ``LO-HI`` with ``1 <= LO <= HI <= 10000``; the message names the value.
    """
    if spec is None:
        return None
    parts = str(spec).strip().split("-")
    try:
        lo, hi = (int(parts[0]), int(parts[-1])) if 1 <= len(parts) <= 2 else (0, -1)
    except ValueError:
        lo, hi = 0, -1
    if not 1 <= lo <= hi <= MAX_MEMORY_DEMOS:
        raise UserError(
            f"{flag} must be N or LO-HI demos with 1 <= LO <= HI <= {MAX_MEMORY_DEMOS}, got {spec!r}"
        )
    return lo, hi


def check_memory_demos(memory: tuple[int, int] | None, scope: str) -> tuple[int, int] | None:
    """Returns ``memory`` if it is ``None`` or an ordered pair in 1..10000 with scope ``"task"``."""
    if memory is None:
        return None
    lo, hi = memory
    if not 1 <= lo <= hi <= MAX_MEMORY_DEMOS:
        raise UserError(f"memory_demos must be 1 <= lo <= hi <= {MAX_MEMORY_DEMOS}, got {memory!r}")
    if scope != "task":
        raise UserError(
            "--memory-demos limits a sample's memory to other demos of its own task: it needs "
            f"--retrieval-scope task or instruction, got {scope!r}"
        )
    return int(lo), int(hi)


@torch.no_grad()
def validation_mse(generator: Any, source: DemoBatchSource, batch_size: int = 64) -> dict[str, Any]:
    """Masked MSE of the action chunk over every sample of ``source`` (one pass, in order).

    ``source`` should be built with ``training=False`` (no query dropout) on held-out demonstrations; the
    generator is put in eval mode for the pass and restored after.

    Returns:
        ``val_mse``: in normalised units (those of the training loss); ``val_mse_raw``: in raw action
        units (the error times each dim's std squared), which does not blow up a dimension that is
        constant in the demos (std floored, e.g. a gripper command that is always -1), so it is the one
        to compare methods by; ``val_samples``; ``val_mse_raw_by_task``: the raw error of each task's
        samples (e.g. tasks left out of training against those trained on).
    """
    was_training = generator.training
    generator.eval()
    total, raw, count = 0.0, 0.0, 0.0
    by_task: dict[str, list[float]] = {}
    try:
        for lo, batch in zip(
            range(0, len(source), batch_size), source.batches_in_order(batch_size), strict=True
        ):
            pred = generator.predict(batch)
            mask = batch[ACTION_MASK][:, None, :] & batch[ACTION_STEP_MASK][:, :, None]
            sq = (pred - batch[ACTION]) ** 2 * mask
            feats = [source.features[e] for e in source.index[lo : lo + len(pred), 0]]
            std = np.stack([source.normalizer.get("action", f.embodiment).std for f in feats])
            sq_raw = sq * torch.from_numpy(std**2)[:, None, :]
            total += float(sq.sum())
            raw += float(sq_raw.sum())
            count += float(mask.sum())
            per_sample, n_sample = sq_raw.sum(dim=(1, 2)), mask.sum(dim=(1, 2))
            for f, v, n in zip(feats, per_sample.tolist(), n_sample.tolist(), strict=True):
                acc = by_task.setdefault(f.task, [0.0, 0.0])
                acc[0], acc[1] = acc[0] + v, acc[1] + n
    finally:
        generator.train(was_training)
    n = max(count, 1.0)
    return {
        "val_mse": total / n,
        "val_mse_raw": raw / n,
        "val_samples": float(len(source)),
        "val_mse_raw_by_task": {t: v / max(c, 1.0) for t, (v, c) in sorted(by_task.items())},
    }
