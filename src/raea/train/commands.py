"""``raea train``: behaviour cloning of the RAEA policy generator on a demos dataset (paper §3.3, §4).

Example::

    raea train --demos data/mw-5tasks-25 --bank banks/mw-others --out runs/raea-s0 --steps 2000
    raea train --demos data/mw-5tasks-25 --k 0 --out runs/bc-s0          # retrieval off: plain BC
    raea train --demos data/mw-5tasks-25 --bank banks/mw-others --out runs/text-s0 --query text --diversity 1

RUN ends up holding ``model.safetensors``, ``config.json`` and ``stats.json`` (loadable with
``RAEAPolicy.from_pretrained(RUN)`` and ``raea eval --policy RUN``), ``train_summary.json``,
``checkpoints/step-*/`` (exact resume: rerun the same command) and ``tb/`` (TensorBoard scalars).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
import tyro

from raea.atomic import write_json_atomic
from raea.encoders.spoken import INSTRUCTION_MODES
from raea.policy.configuration_raea import (
    CROSS_ATTENTION_CHOICES,
    DEFAULT_VIDEO_FRAMES,
    STATUS_CHOICES,
    RAEAConfig,
    _choice,
    parse_observation,
)
from raea.policy.modeling_raea import RAEAGenerator, param_count
from raea.policy.policy import CONFIG_FILE, STATS_FILE, bank_identity, save_generator
from raea.train.data import (
    QUERY_MODES,
    DemoBatchSource,
    dataset_fingerprint,
    demo_features,
    demo_normalizer,
)
from raea.train.trainer import TrainConfig, Trainer, get_preset
from raea.train.validate import validate

DEFAULT_STEPS = 2000
DEFAULT_FRAGMENT_LENGTH = 8  # used only when there is no bank (k = 0)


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
        instruction: instruction modality (paper Table 2): "text" (default), "audio" (spoken by espeak-ng,
            heard by whisper, text-encoded) or "text+audio" (both vectors, summed and normalised).
        observation: main-branch observation (paper Table 2): "image" (default), "image+pointcloud" (the
            step's point cloud as one token per depth view; needs demos collected with --pointcloud),
            "image+video" (pooled vectors of the past --video-frames frames, every --chunk steps back) or
            "image+pointcloud+video".
        video_frames: past frames of the "video" observation.
        val_demos: held-out demonstrations of the same tasks; after training, the action-chunk MSE on them
            (no query dropout) goes into train_summary.json as ``val_mse``. Choose settings on this, never
            on evaluation rollouts.
        batch_size: samples per step.
        d_model: generator width.
        lr: overrides the preset's learning rate.
        cameras: cameras to use (default: all of the dataset's).
        cache_dir: feature cache root (default: $RAEA_CACHE/features or ~/.cache/raea/features).
        checkpoint_every: steps between checkpoints.
        threads: torch intra-op threads (2 = the machine's cores; 1 is faster when other jobs share them).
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
    instruction: str = "text"
    observation: str = "image"
    video_frames: int = DEFAULT_VIDEO_FRAMES
    val_demos: Path | None = None
    batch_size: int = 32
    d_model: int = 64
    lr: float | None = None
    cameras: tuple[str, ...] | None = None
    cache_dir: Path | None = None
    checkpoint_every: int = 500
    threads: int = 2
    progress: bool = True

    def __post_init__(self) -> None:
        get_preset(self.preset)
        _choice("--cross-attention", self.cross_attention, CROSS_ATTENTION_CHOICES)
        _choice("--status", self.status, STATUS_CHOICES)
        _choice("--query", self.query, QUERY_MODES)
        _choice("--instruction", self.instruction, INSTRUCTION_MODES)
        parse_observation(self.observation)
        if self.video_frames < 1:
            raise ValueError(f"--video-frames must be >= 1, got {self.video_frames}")
        if not self.diversity >= -1.0:  # NaN fails too
            raise ValueError(f"--diversity must be >= -1 (>= 1 turns the rule off), got {self.diversity}")
        if self.k < 0:
            raise ValueError(f"--k must be >= 0, got {self.k}")
        if not 0.0 <= self.fragment_dropout <= 1.0:
            raise ValueError(f"--fragment-dropout must be in [0, 1], got {self.fragment_dropout}")
        if self.steps is not None and self.steps < 1:
            raise ValueError(f"--steps must be >= 1, got {self.steps}")
        if not self.demos.exists():
            raise FileNotFoundError(f"--demos {str(self.demos)!r} does not exist")
        if self.val_demos is not None and not self.val_demos.exists():
            raise FileNotFoundError(f"--val-demos {str(self.val_demos)!r} does not exist")
        if self.bank is not None and self.k > 0 and not self.bank.exists():
            raise FileNotFoundError(f"--bank {str(self.bank)!r} does not exist")

    @property
    def retrieval(self) -> bool:
        return self.bank is not None and self.k > 0

    @property
    def diversity_threshold(self) -> float | None:
        """``--diversity`` as a ``RetrieverConfig.diversity_threshold``: ``None`` (rule off) when >= 1."""
        return None if self.diversity >= 1.0 else float(self.diversity)


def _image_hw(dataset: Any, camera: str) -> list[int]:
    ft = (getattr(dataset, "info", None) or {}).get("features", {}).get(f"observation.images.{camera}")
    if ft and len(ft.get("shape", ())) == 3:
        return [int(ft["shape"][0]), int(ft["shape"][1])]
    return list(dataset.load_episode(0, cameras=[camera]).images[camera].shape[1:3])


def _load_encoder(bank: Any | None) -> Any:
    from raea.encoders import load_encoders

    if bank is None:
        return load_encoders(("text", "image"))
    ident = bank.manifest["encoder"]
    return load_encoders(("text", "image"), dim=int(ident["dim"]), seed=int(ident["seed"]))


def _generator_config(cmd: TrainCmd, features: list, bank: Any | None, cameras: list[str]) -> RAEAConfig:
    observation = parse_observation(cmd.observation)
    return RAEAConfig(
        d_model=cmd.d_model,
        k=cmd.k if bank is not None else 0,
        fragment_length=bank.fragment_length if bank is not None else DEFAULT_FRAGMENT_LENGTH,
        chunk=cmd.chunk,
        n_cameras=len(cameras),
        image_tokens=int(features[0].tokens.shape[2]),
        cross_attention=cmd.cross_attention,  # type: ignore[arg-type]
        fusion_gate=cmd.fusion_gate,
        status=cmd.status,  # type: ignore[arg-type]
        use_pointcloud="pointcloud" in observation,
        pointcloud_views=int(features[0].pointcloud.shape[1]) if "pointcloud" in observation else 3,
        video_frames=cmd.video_frames if "video" in observation else 0,
        video_stride=cmd.chunk,
    )


def _pointcloud_meta(dataset: Any, observation: str) -> dict[str, Any]:
    """What the eval harness needs to give the policy point clouds like the demos' (points per cloud)."""
    if "pointcloud" not in parse_observation(observation):
        return {}
    from raea.datasets.format import POINTCLOUD

    return {"pointcloud_points": int(dataset.features[POINTCLOUD]["shape"][0])}


def _run_meta(
    cmd: TrainCmd, dataset: Any, cameras: list[str], features: list, bank: Any | None, encoder: Any, rcfg: Any
) -> dict[str, Any]:
    """config.json's fields besides the generator config (read by RAEAPolicy and the eval harness)."""
    hw = _image_hw(dataset, cameras[0])
    tasks = sorted({f.task for f in features})
    return {
        "method": "raea" if bank is not None else "raea-noretrieval",
        "retrieval": bank is not None,
        "cameras": cameras,
        "image_size": hw[0],
        "image_hw": hw,
        "train_tasks": tasks,
        "num_demos": len(features) // max(1, len(tasks)),
        "demos_path": str(cmd.demos.resolve()),
        "dataset_fingerprint": dataset_fingerprint(dataset),
        "bank_path": str(cmd.bank.resolve()) if bank is not None and cmd.bank is not None else None,
        "bank_identity": bank_identity(bank) if bank is not None else None,
        "encoder_identity": json.loads(json.dumps(encoder.identity())),
        "embodiment": dataset.embodiment.to_dict(),
        "retriever": {k: v for k, v in asdict(rcfg).items() if k != "k"},
        "query": cmd.query,
        "instruction": cmd.instruction,
        "observation": cmd.observation,
        **_pointcloud_meta(dataset, cmd.observation),
        "n_action_steps": cmd.chunk,
        "seed": cmd.seed,
        "train": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cmd).items()},
    }


def run_training(cmd: TrainCmd, encoder: Any | None = None) -> dict[str, Any]:
    """Runs ``raea train``; ``encoder`` overrides the default frozen encoders (tests). Returns the summary."""
    from raea.bank import MemoryBank, Retriever, RetrieverConfig
    from raea.datasets.lerobot import LeRobotDataset
    from raea.encoders import default_cache_dir

    t0 = time.perf_counter()
    dataset = LeRobotDataset(cmd.demos)
    cameras = list(cmd.cameras or dataset.cameras)
    bank = MemoryBank.open(cmd.bank) if cmd.retrieval and cmd.bank is not None else None
    encoder = encoder if encoder is not None else _load_encoder(bank)
    cache = cmd.cache_dir or default_cache_dir() / "features"
    features = demo_features(
        dataset,
        encoder,
        cameras,
        Path(cache),
        instruction=cmd.instruction,
        observation=parse_observation(cmd.observation),
        progress=cmd.progress,
    )
    config = _generator_config(cmd, features, bank, cameras)
    normalizer = demo_normalizer(features, bank)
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
    )
    meta = _run_meta(cmd, dataset, cameras, features, bank, encoder, rcfg)
    t_features = time.perf_counter() - t0
    torch.manual_seed(cmd.seed)
    generator = RAEAGenerator(config)
    tc = TrainConfig(
        preset=cmd.preset,
        steps=cmd.steps or DEFAULT_STEPS,
        batch_size=cmd.batch_size,
        lr=cmd.lr,
        seed=cmd.seed,
        checkpoint_every=cmd.checkpoint_every,
        threads=cmd.threads,
        progress=cmd.progress,
    )

    def write_extra(folder: Path) -> None:
        normalizer.save(folder / STATS_FILE)
        write_json_atomic(
            folder / CONFIG_FILE, {**meta, "policy_type": "raea", "generator": config.to_dict()}
        )

    result = Trainer(generator, source, tc, cmd.out, write_extra=write_extra).train()
    save_generator(cmd.out, generator, normalizer, meta)
    val = {}
    if cmd.val_demos is not None:
        val = validate(
            generator,
            normalizer,
            retriever,
            encoder,
            cameras,
            cmd.val_demos,
            Path(cache),
            query=cmd.query,
            instruction=cmd.instruction,
            seed=cmd.seed,
            train_demos=dataset,
            progress=cmd.progress,
        )
        print(
            f"validation: action-chunk MSE {val['val_mse_raw']:.5f} raw ({val['val_mse']:.4f} normalised) "
            f"on {int(val['val_samples'])} samples"
        )
    summary = {
        **result,
        **val,
        "samples": len(source),
        "episodes": len(features),
        "params": param_count(generator),
        "feature_seconds": t_features,
        "total_seconds": time.perf_counter() - t0,
        "machine": "2-core CPU container",
    }
    write_json_atomic(cmd.out / "train_summary.json", summary)
    return summary


def cli(argv: list[str], prog: str) -> int:
    """Entry point of ``raea train``."""
    cmd = tyro.cli(TrainCmd, args=argv, prog=prog)
    summary = run_training(cmd)
    print(
        json.dumps({k: summary[k] for k in ("step", "loss_ema", "samples_per_s", "total_seconds")}, indent=2)
    )
    print(f"wrote {cmd.out / 'model.safetensors'} and {cmd.out / 'config.json'}")
    return 0
