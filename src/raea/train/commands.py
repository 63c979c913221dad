"""``raea train``: behaviour cloning of the RAEA policy generator on a demos dataset (paper §3.3, §4).

Example::

    raea train --demos data/mw-5tasks-25 --bank banks/mw-others --out runs/raea-s0 --steps 2000
    raea train --demos data/mw-5tasks-25 --k 0 --out runs/bc-s0          # retrieval off: plain BC
    raea train --demos data/mw-5tasks-25 --bank banks/mw-others --out runs/text-s0 --query text --diversity 1
    # a generalist: many tasks, each sample retrieving its own task's other demos, instruction often hidden
    raea train --demos data/mw-45 --bank banks/mw-45 --out runs/gen-s0 --retrieval-scope task \
        --instruction-dropout 0.5 --tokens pooled --d-model 128 --layers 2 --steps 20000
    # the generalist on a new task: its demos added to the bank, then zero steps, or a brief fine-tune
    raea train --init runs/gen-s0 --demos data/new-task-5 --bank banks/mw-45+new --out runs/gen-new --steps 0

RUN ends up holding ``model.safetensors``, ``config.json`` and ``stats.json`` (loadable with
``RAEAPolicy.from_pretrained(RUN)`` and ``raea eval SUITE --policy RUN``), ``train_summary.json``,
``checkpoints/step-*/`` (exact resume: rerun the same command) and ``tb/`` (TensorBoard scalars).
"""

from __future__ import annotations

import json
import re
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

from raea.atomic import write_json_atomic
from raea.datasets import EpisodeSource, dataset_views, environment_state_dim, open_dataset
from raea.device import describe_machine, resolve_device
from raea.encoders.spoken import check_instruction_mode
from raea.errors import UserError, differences
from raea.policy.batch import check_query_mode
from raea.policy.configuration_raea import (
    CROSS_ATTENTION_CHOICES,
    DEFAULT_VIDEO_FRAMES,
    FRAGMENT_TOKENS_CHOICES,
    STATUS_CHOICES,
    RAEAConfig,
    check_choice,
    parse_observation,
)
from raea.policy.modeling_raea import RAEAGenerator, param_count
from raea.policy.persistence import bank_identity, save_generator
from raea.policy.scope import MAX_ANCHOR, SCOPES, check_anchor
from raea.run import CONFIG_NAME, STATS_NAME, SUMMARY_NAME, RunConfig, write_run_config
from raea.schema import STATE_VIEW, check_views
from raea.train.batches import DemoBatchSource, check_memory_demos, parse_memory_demos
from raea.train.features import TOKEN_MODES, dataset_fingerprint, demo_features, demo_normalizer
from raea.train.trainer import TrainConfig, Trainer, get_preset
from raea.train.validate import validate

DEFAULT_STEPS = 2000
DEFAULT_FRAGMENT_LENGTH = 8  # used only when there is no bank (k = 0)
METHOD_LABEL = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,39}")


@dataclass(frozen=True)
class TrainCmd:
    """Train the RAEA policy generator by behaviour cloning.

    Attributes:
        demos: LeRobot dataset of the target demonstrations.
        out: run folder (created; an existing checkpoint in it is resumed).
        bank: memory bank to retrieve from; omit (or --k 0) for the retrieval-off baseline.
        preset: optimiser preset: "cpu" (default, lr 1e-3) or "paper" (lr 3e-5).
        steps: optimiser steps (default 2000).
        k: retrieved fragments per sample; 0 = retrieval off.
        seed: training seed.
        chunk: H, actions predicted per step (1 = the paper's single action).
        cross_attention: "standard" (Q from the main branch) or "literal" (Q from retrieved tokens, Eq. 1-2).
        fusion_gate: tanh-gate the fusion's outputs, starting closed (the network starts as plain BC and
            opens the gate as far as retrieval helps; Flamingo-style, not in the paper).
        status: retrieved status information: "all", "no_proprio" or "no_action_proprio".
        query: retrieval query: "both" (instruction + observation at the first frame, then observation;
            the paper's), "text" (the instruction at every step) or "image" (the observation at every step).
        diversity: the retriever's diversity threshold (paper: 0.9); a value >= 1 turns the rule off.
        fragment_dropout: probability of emptying each retrieved fragment of a training sample
            (whole-fragment dropout; 0 = off, the paper's; not in the paper, an investigation variant).
        retrieval_scope: which fragments a sample retrieves from: "all" (the bank, own episode excluded;
            the paper's), "task" (only its own task's other episodes: the generalist's training; at test
            time the observation's task) or "instruction" (trains as "task"; at test time the task whose
            stored instruction is nearest the given one, so the task is never named). Default: the
            --init run's, else "all".
        tasks: comma-separated tasks of the demos to train on (default: all of them).
        exclude_tasks: comma-separated tasks of the demos never trained on (e.g. to choose settings on
            tasks left out).
        instruction_dropout: probability of hiding the instruction from the main branch of a training
            sample (its vector zeroed; 1 = the network has no instruction input at all), so the task must
            be read from the retrieved demonstrations. The retrieval query keeps the instruction.
        memory_demos: "N" or "LO-HI": each training episode retrieves, per epoch, from only m other demos
            of its task, m drawn from LO..HI, as a new task's memory holds a few demos at test time (default:
            all of them; needs --retrieval-scope task or instruction). Validation uses the same rule.
        tokens: image tokens per camera: "spatial" (the encoder's 16 map tokens, 82 kB a frame to cache)
            or "pooled" (its pooled vector as one token, 16x smaller: for many-task training).
        init: start from the weights of this RAEA run (fine-tuning, or with --steps 0 the same network
            with new memory): the network's shape and inputs, its normalisation statistics and its
            cameras come from RUN, and the options that set them here are ignored.
        anchor: REGENT's output anchoring at inference, its lambda: the predicted actions are pulled
            toward the nearest retrieved fragment's, by exp(-lambda * d) for its distance d in units of
            the bank's distance scale (omit: off). Training is unchanged. With --k 0 the retrieval-off
            network is anchored to --bank: it reads the bank's nearest fragment only for the anchoring.
        anchor_training: REGENT's interpolation trained in, its lambda: the generator's output is
            ``w * a_NN + (1 - w) * a_pred`` for the nearest retrieved fragment (``w = exp(-lambda * d)``, d in
            units of the bank's distance scale), the loss is on that mix, and the network keeps the rule at
            inference: it learns to correct the nearest demonstration rather than to replace it (omit: off;
            needs a bank of one embodiment; not with --anchor).
        method: the method label of the run (its evaluation cells' key; default: "raea" with
            retrieval, "raea-noretrieval" without).
        instruction: instruction modality (paper Table 2): "text" (default), "audio" (spoken by espeak-ng,
            heard by whisper, text-encoded) or "text+audio" (both vectors, summed and normalised).
        observation: main-branch observation (paper Table 2): "image" (default), "image+pointcloud" (the
            step's point cloud as one token per depth view; needs demos collected with --pointcloud),
            "image+video" (pooled vectors of the past --video-frames frames, every --chunk steps back) or
            "image+pointcloud+video"; or "none": no image in the main branch (the cameras still make the
            retrieval query, so the network sees the scene only through the fragments it retrieves).
        fragment_tokens: what each retrieved fragment shows besides its actions and proprio: "all" (its
            instruction and observation vectors; the paper's), "status" (neither: no fragment names its
            task) or "relative" (its observation vector minus the current one).
        video_frames: past frames of the "video" observation.
        pointcloud_bounds: the workspace box the point-cloud encoder renders, "xmin,ymin,zmin,xmax,ymax,zmax"
            in metres (default: the demos' suite's).
        rehearse: demos of other tasks to rehearse while fine-tuning (needs --init, a retrieval-off run):
            the tasks of this dataset that the --init network was trained on, less the target demos', fill
            --rehearse-fraction of every batch, so that a fine-tune on a few demos keeps what the
            pretraining learnt (the pretraining's own demos, typically).
        rehearse_fraction: the share of each batch drawn from --rehearse, in (0, 1).
        val_demos: held-out demonstrations of the same tasks; after training, the action-chunk MSE on them
            (no query dropout) goes into train_summary.json as ``val_mse``. Choose settings on this, never
            on evaluation rollouts.
        batch_size: samples per step.
        d_model: generator width.
        layers: Transformer layers of each stage (main branch, retrieved-policy processor, after fusion).
        lr: overrides the preset's learning rate.
        cameras: comma-separated cameras to use (default: all of the dataset's); "state" alone: the
            simulator's environment state in place of images (REGENT's input; needs a bank of it).
        cache_dir: feature cache root (default: $RAEA_CACHE/features or ~/.cache/raea/features).
        checkpoint_every: steps between checkpoints.
        threads: torch intra-op threads (2 = the machine's cores; 1 is faster when other jobs share them).
        device: where the generator trains: cpu (default), cuda, cuda:N or auto.
        progress: show progress bars.
    """

    demos: Path
    out: Path
    bank: Path | None = None
    preset: str = "cpu"
    steps: int | None = None
    k: int = 4
    seed: int = 0
    chunk: int = 4
    cross_attention: str = "standard"
    fusion_gate: bool = False
    status: str = "all"
    query: str = "both"
    diversity: float = 0.9
    fragment_dropout: float = 0.0
    retrieval_scope: str | None = None
    tasks: str | None = None
    exclude_tasks: str | None = None
    instruction_dropout: float = 0.0
    memory_demos: str | None = None
    tokens: str = "spatial"
    init: Path | None = None
    anchor: float | None = None
    anchor_training: float | None = None
    method: str | None = None
    instruction: str = "text"
    observation: str = "image"
    fragment_tokens: str = "all"
    video_frames: int = DEFAULT_VIDEO_FRAMES
    pointcloud_bounds: str | None = None
    rehearse: Path | None = None
    rehearse_fraction: float = 0.5
    val_demos: Path | None = None
    batch_size: int = 32
    d_model: int = 64
    layers: int = 1
    lr: float | None = None
    cameras: str | None = None
    cache_dir: Path | None = None
    checkpoint_every: int = 500
    threads: int = 2
    device: str = "cpu"
    progress: bool = True

    def __post_init__(self) -> None:
        get_preset(self.preset)
        check_choice("--cross-attention", self.cross_attention, CROSS_ATTENTION_CHOICES)
        check_choice("--status", self.status, STATUS_CHOICES)
        check_choice("--fragment-tokens", self.fragment_tokens, FRAGMENT_TOKENS_CHOICES)
        check_query_mode(self.query, "--query")
        check_instruction_mode(self.instruction, "--instruction")
        parse_observation(self.observation)
        for name, value, low, high in (
            ("--k", self.k, 0, 64),
            ("--chunk", self.chunk, 1, 64),
            ("--video-frames", self.video_frames, 1, 64),
            ("--batch-size", self.batch_size, 1, 65_536),
            ("--d-model", self.d_model, 4, 4096),
            ("--layers", self.layers, 1, 32),
            ("--checkpoint-every", self.checkpoint_every, 1, 10**9),
            ("--threads", self.threads, 1, 256),
            ("--steps", self.steps if self.steps is not None else 1, 0 if self.init else 1, 10**9),
        ):
            if not low <= value <= high:
                raise UserError(f"{name} must be in {low}..{high}, got {value}")
        if not self.diversity >= -1.0:  # NaN fails too
            raise UserError(f"--diversity must be >= -1 (>= 1 turns the rule off), got {self.diversity}")
        for flag, p in (
            ("--fragment-dropout", self.fragment_dropout),
            ("--instruction-dropout", self.instruction_dropout),
        ):
            if not 0.0 <= p <= 1.0:
                raise UserError(f"{flag} must be in [0, 1], got {p}")
        if self.retrieval_scope is not None:
            check_choice("--retrieval-scope", self.retrieval_scope, SCOPES)
        if parse_memory_demos(self.memory_demos) is not None and self.init is None:
            scope = self.retrieval_scope or "all"  # the check, before any work
            check_memory_demos((1, 1), "all" if scope == "all" else "task")
        check_choice("--tokens", self.tokens, TOKEN_MODES)
        check_anchor(self.anchor)
        if self.anchor is not None and self.bank is None:
            raise UserError(
                f"--anchor {self.anchor} pulls the output toward the nearest fragment of a memory: it needs --bank"
            )
        if self.anchor_training is not None and not 0.0 < self.anchor_training <= MAX_ANCHOR:
            raise UserError(f"--anchor-training must be in (0, {MAX_ANCHOR:g}], got {self.anchor_training}")
        if self.anchor is not None and self.anchor_training is not None:
            raise UserError(
                "--anchor and --anchor-training both anchor the output: a network trained with the rule "
                "keeps it at inference; give one"
            )
        if self.anchor_training is not None and (self.k == 0 or self.bank is None):
            raise UserError("--anchor-training anchors to a retrieved fragment: it needs --bank and --k >= 1")
        if self.rehearse is not None and self.init is None:
            raise UserError(
                "--rehearse keeps a pretraining's tasks in view while fine-tuning: it needs --init"
            )
        if not 0.0 < self.rehearse_fraction < 1.0:
            raise UserError(f"--rehearse-fraction must be in (0, 1), got {self.rehearse_fraction}")
        if self.method is not None and not METHOD_LABEL.fullmatch(self.method):
            raise UserError(f"--method must be 1-40 letters, digits, '-' or '_', got {self.method!r}")
        if self.lr is not None and not 0.0 < self.lr < 10.0:
            raise UserError(f"--lr must be in (0, 10), got {self.lr}")
        for flag, path in (
            ("--demos", self.demos),
            ("--val-demos", self.val_demos),
            ("--init", self.init),
            ("--rehearse", self.rehearse),
        ):
            if path is not None and not path.is_dir():
                raise UserError(
                    f"{flag} {str(path)!r} {'is not a folder' if path.exists() else 'does not exist'}"
                )
        if self.bank is not None and self.k > 0 and not self.bank.is_dir():
            raise UserError(
                f"--bank {str(self.bank)!r} {'is not a folder' if self.bank.exists() else 'does not exist'}"
            )
        if self.out.exists() and not self.out.is_dir():
            raise UserError(f"--out {str(self.out)!r} exists and is not a folder")
        if self.cameras is not None and not [c for c in self.cameras.split(",") if c.strip()]:
            raise UserError(f"--cameras names no camera: {self.cameras!r}")
        if self.pointcloud_bounds is not None:
            parse_bounds(self.pointcloud_bounds)

    @property
    def retrieval(self) -> bool:
        return self.bank is not None and self.k > 0

    @property
    def reads_memory(self) -> bool:
        """Whether the policy reads ``--bank``: it retrieves, or its output is anchored to it (``--anchor``)."""
        return self.bank is not None and (self.k > 0 or self.anchor is not None)

    @property
    def scope(self) -> str:
        """``--retrieval-scope`` (after :func:`_with_init`, which fills it from the --init run)."""
        return self.retrieval_scope or "all"

    @property
    def diversity_threshold(self) -> float | None:
        """``--diversity`` as a ``RetrieverConfig.diversity_threshold``: ``None`` (rule off) when >= 1."""
        return None if self.diversity >= 1.0 else float(self.diversity)


INIT_FIELDS = (
    "k",
    "chunk",
    "cross_attention",
    "fusion_gate",
    "status",
    "query",
    "diversity",
    "instruction",
    "observation",
    "fragment_tokens",
    "video_frames",
    "pointcloud_bounds",
    "d_model",
    "layers",
    "tokens",
    "cameras",
    "anchor_training",
)
"""``raea train`` options that ``--init RUN`` takes from RUN (the network's shape and inputs)."""


@dataclass(frozen=True)
class _Init:
    """The run ``--init`` starts from."""

    run: RunConfig
    config: RAEAConfig
    normalizer: Any


def _with_init(cmd: TrainCmd) -> tuple[TrainCmd, _Init | None]:
    """``cmd`` with the options of :data:`INIT_FIELDS` taken from its ``--init`` run, and that run."""
    if cmd.init is None:
        return cmd, None
    from dataclasses import fields, replace

    from raea.policy.persistence import load_generator
    from raea.run import RunError, check_run, read_run_config

    run = read_run_config(cmd.init)
    check_run(run)
    if run.policy_type != "raea":
        raise RunError(f"--init {str(cmd.init)!r} holds a {run.policy_type!r} run, not a RAEA generator")
    generator, normalizer = load_generator(run)
    names = {f.name for f in fields(TrainCmd)}
    train = {k: v for k, v in (run.get("train") or {}).items() if k in INIT_FIELDS and k in names}
    train["cameras"] = ",".join(run.cameras)
    if cmd.retrieval_scope is None:
        train["retrieval_scope"] = run.get("retrieval_scope", "all")
    if generator.config.retrieval and cmd.bank is None:
        raise UserError(
            f"--init {str(cmd.init)!r} retrieves k={generator.config.k} fragments; give --bank (its memory)"
        )
    return replace(cmd, **train), _Init(run, generator.config, normalizer)


def _image_hw(dataset: Any, camera: str) -> list[int] | None:
    if camera == STATE_VIEW:
        return None
    ft = (getattr(dataset, "info", None) or {}).get("features", {}).get(f"observation.images.{camera}")
    if ft and len(ft.get("shape", ())) == 3:
        return [int(ft["shape"][0]), int(ft["shape"][1])]
    return list(dataset.load_episode(0, cameras=[camera]).images[camera].shape[1:3])


def _generator_config(cmd: TrainCmd, features: list, bank: Any | None, cameras: list[str]) -> RAEAConfig:
    observation = parse_observation(cmd.observation)
    return RAEAConfig(
        d_model=cmd.d_model,
        main_layers=cmd.layers,
        retrieved_layers=cmd.layers,
        post_layers=cmd.layers,
        use_instruction=cmd.instruction_dropout < 1.0,
        use_observation="image" in observation,
        fragment_tokens=cmd.fragment_tokens,  # type: ignore[arg-type]
        k=cmd.k if bank is not None else 0,
        fragment_length=bank.fragment_length if bank is not None else DEFAULT_FRAGMENT_LENGTH,
        chunk=cmd.chunk,
        n_cameras=len(cameras),
        image_tokens=int(features[0].tokens.shape[2]),
        obs_dim=int(features[0].pooled.shape[2]),
        cross_attention=cmd.cross_attention,  # type: ignore[arg-type]
        fusion_gate=cmd.fusion_gate,
        status=cmd.status,  # type: ignore[arg-type]
        use_pointcloud="pointcloud" in observation,
        pointcloud_views=int(features[0].pointcloud.shape[1]) if "pointcloud" in observation else 3,
        video_frames=cmd.video_frames if "video" in observation else 0,
        video_stride=cmd.chunk,
        anchor_lambda=float(cmd.anchor_training or 0.0) if bank is not None else 0.0,
        anchor_scale=_anchor_scale(cmd, bank) if cmd.anchor_training and bank is not None else 1.0,
    )


def _anchor_scale(cmd: TrainCmd, bank: Any) -> float:
    """``--anchor-training``'s distance scale: the bank's (a bank of one robot)."""
    from raea.policy.scope import distance_scale

    robots = sorted(bank.embodiments())
    if len(robots) > 1:
        raise UserError(
            f"--anchor-training mixes the nearest fragment's actions into the output, but the bank "
            f"{str(cmd.bank)!r} holds several robots {robots}: their actions are not this robot's commands"
        )
    return distance_scale(bank)


def _select_tasks(cmd: TrainCmd, dataset: EpisodeSource) -> set[str]:
    """The tasks of the demos ``--tasks`` / ``--exclude-tasks`` keep (each named task must be there)."""
    have = sorted({str(dataset.episode_meta(i)["task"]) for i in range(len(dataset))})
    keep = set(have)
    for flag, spec in (("--tasks", cmd.tasks), ("--exclude-tasks", cmd.exclude_tasks)):
        if spec is None:
            continue
        named = {t.strip() for t in spec.split(",") if t.strip()}
        unknown = sorted(named - set(have))
        if unknown or not named:
            raise UserError(
                f"{flag} {spec!r}: {unknown or 'no task'} not in the demos, whose tasks are {have}"
            )
        keep = keep & named if flag == "--tasks" else keep - named
    if not keep:
        raise UserError(f"--tasks / --exclude-tasks leave no task of the demos {have} to train on")
    return keep


def _suite_of(dataset: EpisodeSource) -> str | None:
    """The registered suite whose collections the dataset comes from (its source name), else ``None``."""
    from raea.sim.base import suite_names

    return dataset.source if dataset.source in suite_names() else None


def _run_config(
    cmd: TrainCmd,
    dataset: EpisodeSource,
    cameras: list[str],
    features: list,
    memory: Any | None,
    encoder: Any,
    rcfg: Any,
) -> RunConfig:
    """config.json of the run, besides the generator config (read by RAEAPolicy and the eval harness);
    ``memory``: the bank the policy reads (retrieves from, or is anchored to), or ``None``."""
    hw = _image_hw(dataset, cameras[0])
    tasks = sorted({f.task for f in features})
    observation = parse_observation(cmd.observation)
    extra: dict[str, Any] = {
        "retrieval": cmd.retrieval,
        "image_hw": hw,
        "dataset_fingerprint": dataset_fingerprint(dataset),
        "bank_identity": bank_identity(memory) if memory is not None else None,
        "encoder_identity": json.loads(json.dumps(encoder.identity())),
        "embodiment": dataset.embodiment.to_dict(),
        "retriever": {k: v for k, v in asdict(rcfg).items() if k != "k"},
        "query": cmd.query,
        "retrieval_scope": cmd.scope,
        "anchor": cmd.anchor,
        "tokens": cmd.tokens,
        "instruction": cmd.instruction,
        "observation": cmd.observation,
        "n_action_steps": cmd.chunk,
        "train": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cmd).items()},
    }
    points = None
    if "pointcloud" in observation:
        from raea.datasets.format import POINTCLOUD

        points = int(dataset.features[POINTCLOUD]["shape"][0])
        extra["pointcloud_bounds"] = [list(b) for b in _pointcloud_bounds(cmd, dataset)]
    memory = sorted(set(tasks) & {str(t) for t in memory.tasks()}) if memory is not None else []
    if memory:  # the bank holds the run's own tasks: a memory of their target demonstrations
        extra["memory_tasks"] = memory
    if cmd.init is not None:
        from raea.run import policy_checksum

        extra["init"] = {"path": str(cmd.init.resolve()), "policy_checksum": policy_checksum(cmd.init)}
    return RunConfig(
        "raea",
        method=cmd.method or ("raea" if cmd.retrieval else "raea-noretrieval"),
        suite=_suite_of(dataset),
        cameras=tuple(cameras),
        image_size=hw[0] if hw is not None else RunConfig.image_size,
        pointcloud_points=points,
        train_tasks=tuple(tasks),
        num_demos=len(features) // max(1, len(tasks)),
        seed=cmd.seed,
        demos_path=cmd.demos.resolve(),
        bank_path=cmd.bank.resolve() if memory is not None and cmd.bank is not None else None,
        extra=extra,
    )


def parse_bounds(spec: str) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """``"xmin,ymin,zmin,xmax,ymax,zmax"`` -> ``((xmin, ymin, zmin), (xmax, ymax, zmax))``."""
    try:
        v = [float(x) for x in spec.split(",")]
    except ValueError:
        v = []
    if len(v) != 6 or not all(lo < hi for lo, hi in zip(v[:3], v[3:], strict=True)):
        raise UserError(
            f"--pointcloud-bounds must be six numbers xmin,ymin,zmin,xmax,ymax,zmax with max > min, got {spec!r}"
        )
    return (v[0], v[1], v[2]), (v[3], v[4], v[5])


def _pointcloud_bounds(cmd: TrainCmd, dataset: EpisodeSource) -> Any:
    """The workspace box the point-cloud encoder renders: ``--pointcloud-bounds``, else the dataset's suite's."""
    from raea.sim.base import get_suite

    if cmd.pointcloud_bounds is not None:
        return parse_bounds(cmd.pointcloud_bounds)
    suite = _suite_of(dataset)
    bounds = get_suite(suite).pointcloud_bounds if suite is not None else None
    if bounds is None:
        raise UserError(
            f"--observation image+pointcloud: the demos {str(dataset.root)!r} come from source "
            f"{dataset.source!r}, which is no registered suite with point-cloud bounds; give --pointcloud-bounds"
        )
    return bounds


RESUME_FREE = (
    "out",
    "anchor",
    "progress",
    "threads",
    "checkpoint_every",
    "device",
    "cache_dir",
    "val_demos",
    "demos",
    "bank",
    "rehearse",
)
"""``raea train`` options that may differ between a run and its resumption (they do not change what it learns;
the demos and the bank are compared by their resolved paths and content fingerprints instead, the rehearsed
demos by their fingerprint)."""


@dataclass
class _Prepared:
    """Everything a training run needs before its first step."""

    dataset: EpisodeSource
    cameras: list[str]
    encoder: Any
    cache: Path
    bounds: Any
    features: list
    config: RAEAConfig
    normalizer: Any
    retriever: Any
    source: DemoBatchSource
    run: RunConfig
    init: _Init | None


def _prepare(cmd: TrainCmd, encoder: Any | None, init: _Init | None = None) -> _Prepared:
    """Opens the demos and the bank, caches the features and builds the batch source and the run's config
    (``cmd`` already holds ``init``'s options, :func:`_with_init`)."""
    from raea.bank import MemoryBank, Retriever, RetrieverConfig
    from raea.encoders import default_cache_dir, encoders_for

    dataset = open_dataset(cmd.demos)
    if len(dataset) == 0:
        raise UserError(f"--demos {str(cmd.demos)!r} holds no episodes")
    cameras = (
        [c.strip() for c in cmd.cameras.split(",") if c.strip()] if cmd.cameras else list(dataset.cameras)
    )
    views = dataset_views(dataset)
    unknown = [c for c in cameras if c not in views]
    if unknown:
        raise UserError(f"--cameras {unknown} are not in the demos {str(cmd.demos)!r}; it has {views}")
    check_views(cameras)
    keep = _select_tasks(cmd, dataset)
    # the bank the policy reads: to retrieve from, or (a retrieval-off network with --anchor) to anchor to
    memory = MemoryBank.open(cmd.bank) if cmd.bank is not None and cmd.reads_memory else None
    bank = memory if cmd.retrieval else None
    state = cameras == [STATE_VIEW]
    if memory is not None and (list(memory.manifest["cameras"]) == [STATE_VIEW]) != state:
        raise UserError(
            f"--cameras {','.join(cameras)} but the bank {str(cmd.bank)!r} encodes {','.join(memory.manifest['cameras'])}: "
            f"a policy of the {STATE_VIEW!r} view needs a bank of it, and a policy of cameras a bank of cameras"
        )
    if encoder is None:
        encoder = encoders_for(
            memory.manifest["encoder"] if memory is not None else None,
            state_dim=environment_state_dim(dataset) if state else None,
        )
    cache = Path(cmd.cache_dir or default_cache_dir() / "features")
    observation = parse_observation(cmd.observation)
    if state and set(observation) - {"image"}:
        raise UserError(
            f"--observation {cmd.observation}: point clouds and video are images' companions; a policy of the "
            f"{STATE_VIEW!r} view sees the state alone"
        )
    bounds = _pointcloud_bounds(cmd, dataset) if "pointcloud" in observation else None
    features = _features(cmd, dataset, encoder, cameras, cache, bounds, keep)
    if init is not None:
        config, normalizer = init.config, init.normalizer
        if bank is not None and bank.fragment_length != config.fragment_length:
            raise UserError(
                f"--bank {str(cmd.bank)!r} has fragment length {bank.fragment_length}, but the --init network "
                f"reads fragments of {config.fragment_length} steps"
            )
        for emb in sorted({f.embodiment for f in features}):
            normalizer.get("action", emb)  # the new demos' robot must be one the network knows
    else:
        config = _generator_config(cmd, features, bank, cameras)
        normalizer = demo_normalizer(features, bank)
    rehearsal = _rehearsal(cmd, init, encoder, cameras, cache, bounds, features) if init is not None else []
    rcfg = RetrieverConfig(k=max(config.k, 1), diversity_threshold=cmd.diversity_threshold)
    retriever = Retriever(bank, encoder, rcfg) if bank is not None else None
    source = DemoBatchSource(
        features,
        config,
        normalizer,
        retriever,
        seed=cmd.seed,
        query=cmd.query,
        fragment_dropout=cmd.fragment_dropout,
        scope="all" if cmd.scope == "all" else "task",
        instruction_dropout=cmd.instruction_dropout,
        memory_demos=parse_memory_demos(cmd.memory_demos),
        rehearsal=rehearsal,
        rehearsal_fraction=cmd.rehearse_fraction,
    )
    run = _run_config(cmd, dataset, cameras, features, memory, encoder, rcfg).with_updates(
        generator=config.to_dict()
    )
    if cmd.rehearse is not None:
        run = run.with_updates(
            rehearse={
                "fingerprint": dataset_fingerprint(open_dataset(cmd.rehearse)),
                "tasks": sorted({f.task for f in rehearsal}),
                "episodes": len(rehearsal),
            }
        )
    return _Prepared(
        dataset, cameras, encoder, cache, bounds, features, config, normalizer, retriever, source, run, init
    )


def _features(
    cmd: TrainCmd,
    dataset: EpisodeSource,
    encoder: Any,
    cameras: list[str],
    cache: Path,
    bounds: Any,
    keep: set,
) -> list:
    """The cached features of ``dataset``'s episodes of the tasks ``keep``, as ``cmd`` asks for them."""
    features = demo_features(
        dataset,
        encoder,
        cameras,
        cache,
        instruction=cmd.instruction,
        observation=parse_observation(cmd.observation),
        pointcloud_bounds=bounds,
        tokens=cmd.tokens,
        progress=cmd.progress,
    )
    return [f for f in features if f.task in keep]


def _rehearsal(
    cmd: TrainCmd, init: _Init, encoder: Any, cameras: list[str], cache: Path, bounds: Any, target: list
) -> list:
    """``--rehearse``'s episodes: its tasks that the ``--init`` network was trained on, less the target's."""
    if cmd.rehearse is None:
        return []
    dataset = open_dataset(cmd.rehearse)
    missing = [c for c in cameras if c not in dataset_views(dataset)]
    if missing:
        raise UserError(f"--rehearse {str(cmd.rehearse)!r} lacks the network's views {missing}")
    keep = set(init.run.train_tasks) - {f.task for f in target}
    tasks = {str(dataset.episode_meta(i)["task"]) for i in range(len(dataset))}
    if not keep & tasks:
        raise UserError(
            f"--rehearse {str(cmd.rehearse)!r} holds none of the tasks the --init network was trained on "
            f"(other than the target's): it has {sorted(tasks)}"
        )
    features = _features(cmd, dataset, encoder, cameras, cache, bounds, keep)
    for emb in sorted({f.embodiment for f in features}):
        init.normalizer.get("action", emb)
    return features


def _settings(run: RunConfig) -> dict[str, Any]:
    """What a run learns from: a checkpoint is resumed only when these are the same."""
    train = {k: v for k, v in (run.get("train") or {}).items() if k not in RESUME_FREE}
    return {
        "policy_type": run.policy_type,
        "demos": str(run.demos_path),
        "dataset_fingerprint": run.get("dataset_fingerprint"),
        "bank": str(run.bank_path),
        "bank_identity": run.get("bank_identity"),
        "encoder_identity": run.get("encoder_identity"),
        "generator": run.get("generator"),
        "rehearse": run.get("rehearse"),
        "train": train,
    }


def check_resumable(out: Path, run: RunConfig) -> None:
    """Refuses to continue a run folder that holds a run of other settings (it would mix the two).

    Raises:
        RunError: the folder's checkpoint (or finished run) was trained with other settings; the message
            names up to six of them.
    """
    from raea.run import RunError, read_run_config
    from raea.train.trainer import latest_checkpoint

    latest = latest_checkpoint(out)
    where = latest if latest is not None else out
    if not (where / CONFIG_NAME).is_file():
        return
    previous = read_run_config(where)
    problems = differences(_settings(previous), _settings(run), "settings")
    if problems:
        shown = "; ".join(
            p.replace(" on disk, ", " there, ").replace(" requested", " now") for p in problems[:6]
        )
        raise RunError(
            f"--out {str(out)!r} holds a run trained with other settings ({shown}); rerun with its settings to "
            "resume it, or give another --out"
        )


def run_training(cmd: TrainCmd, encoder: Any | None = None) -> dict[str, Any]:
    """Runs ``raea train``; ``encoder`` overrides the default frozen encoders (tests). Returns the summary.

    The run folder is locked while training; a checkpoint in it is resumed only if it was trained with the
    same settings (:func:`check_resumable`).
    """
    from raea.atomic import folder_lock
    from raea.run import LOCK_NAME, RunError

    t0 = time.perf_counter()
    device = resolve_device(cmd.device)
    cmd, init = _with_init(cmd)
    with folder_lock(cmd.out, LOCK_NAME, "another raea train", RunError):
        p = _prepare(cmd, encoder, init)
        check_resumable(cmd.out, p.run)
        t_features = time.perf_counter() - t0
        torch.manual_seed(cmd.seed)
        generator = RAEAGenerator(p.config)
        if init is not None:
            from raea.run import MODEL_NAME, load_state_dict_checked

            load_state_dict_checked(generator, init.run.path.parent / MODEL_NAME)
        steps = DEFAULT_STEPS if cmd.steps is None else cmd.steps
        if steps == 0:  # the --init network as it is, with this run's memory and labels
            save_generator(cmd.out, generator, p.normalizer, p.run)
            summary: dict[str, Any] = {"step": 0, "samples": len(p.source), "episodes": len(p.features)}
            write_json_atomic(cmd.out / SUMMARY_NAME, {**summary, **_validation(cmd, p, generator)})
            return summary
        tc = TrainConfig(
            preset=cmd.preset,
            steps=steps,
            batch_size=cmd.batch_size,
            lr=cmd.lr,
            seed=cmd.seed,
            checkpoint_every=cmd.checkpoint_every,
            threads=cmd.threads,
            progress=cmd.progress,
            device=device,
        )

        def write_extra(folder: Path) -> None:
            p.normalizer.save(folder / STATS_NAME)
            write_run_config(folder, p.run)

        result = Trainer(generator, p.source, tc, cmd.out, write_extra=write_extra).train()
        save_generator(cmd.out, generator, p.normalizer, p.run)
        val = _validation(cmd, p, generator)
        summary = {
            **result,
            **val,
            "samples": len(p.source),
            "episodes": len(p.features),
            "params": param_count(generator),
            "feature_seconds": t_features,
            "total_seconds": time.perf_counter() - t0,
            "machine": describe_machine(),
            "device": device,
        }
        write_json_atomic(cmd.out / SUMMARY_NAME, summary)
    return summary


def _validation(cmd: TrainCmd, p: _Prepared, generator: RAEAGenerator) -> dict[str, Any]:
    """``--val-demos``: the held-out action-chunk error of the trained generator (empty without it)."""
    if cmd.val_demos is None:
        return {}
    val = validate(
        generator,
        p.normalizer,
        p.retriever,
        p.encoder,
        p.cameras,
        cmd.val_demos,
        p.cache,
        query=cmd.query,
        instruction=cmd.instruction,
        pointcloud_bounds=p.bounds,
        seed=cmd.seed,
        train_demos=p.dataset,
        tokens=cmd.tokens,
        scope=cmd.scope,
        memory_demos=parse_memory_demos(cmd.memory_demos),
        progress=cmd.progress,
    )
    print(
        f"validation: action-chunk MSE {val['val_mse_raw']:.5f} raw ({val['val_mse']:.4f} normalised) "
        f"on {int(val['val_samples'])} samples"
    )
    return val


def train(cmd: TrainCmd) -> int:
    """The ``raea train`` stage: trains, prints a short summary and where the run is; returns 0."""
    summary = run_training(cmd)
    shown = ("step", "loss_ema", "samples_per_s", "total_seconds")
    print(json.dumps({k: summary[k] for k in shown if k in summary}, indent=2))
    print(f"wrote {cmd.out / 'model.safetensors'} and {cmd.out / CONFIG_NAME}")
    return 0
