"""Behaviour-cloning trainer for the policy generator (paper §4: AdamW, MSE, linear decay with warm-up).

The optimiser settings come from a named preset (:data:`PRESETS`): ``"paper"`` is the paper's (AdamW lr
3e-5, weight decay 1e-6, linear decay with 2% warm-up, grad-clip 1.0); ``"cpu"`` (the default) is the same
recipe with lr 1e-3, which trains the small CPU-sized generator far faster in a short budget
(BENCHMARKS.md, "Training").

Training is seeded and resumable bit-exactly: batches are a pure function of ``(seed, step)`` (see
:class:`BatchSource`), and a checkpoint holds model, optimiser, scheduler, RNG states and step. Checkpoints
are folders ``RUN/checkpoints/step-XXXXXXXX/`` written to a temporary folder and renamed into place, with
``RUN/checkpoints/latest`` naming the newest one. Nothing in a checkpoint can run code when it is loaded:
tensors (weights, optimiser moments, RNG states) are safetensors files and everything else is JSON.
"""

from __future__ import annotations

import json
import os
import random
import re
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
from safetensors.torch import save_file
from torch import Tensor, nn
from tqdm.auto import tqdm

from raea.atomic import TEMP_SUFFIX, write_text_atomic
from raea.errors import UserError, suggest
from raea.integrity import sha256_file
from raea.run import CHECKPOINTS_DIR, MODEL_NAME, RunError, load_state_dict_checked, read_safetensors

STATE_TENSORS = "training_state.safetensors"
"""Optimiser moments and RNG states of a checkpoint."""
CHECKSUMS = "checksums.json"
"""sha256 of every file of a checkpoint, written last: a checkpoint folder with it is complete."""
STATE_JSON = "training_state.json"
"""Step, optimiser hyper-parameters, scheduler, the rest of the RNG states and the loss history (written
after :data:`STATE_TENSORS`; the checkpoint is complete once :data:`CHECKSUMS` follows)."""


@dataclass(frozen=True)
class OptimPreset:
    """AdamW + linear decay with warm-up + gradient clipping."""

    lr: float
    weight_decay: float
    warmup_frac: float
    grad_clip: float


PRESETS: dict[str, OptimPreset] = {
    "paper": OptimPreset(lr=3e-5, weight_decay=1e-6, warmup_frac=0.02, grad_clip=1.0),
    "cpu": OptimPreset(lr=1e-3, weight_decay=1e-6, warmup_frac=0.02, grad_clip=1.0),
}


def get_preset(name: str) -> OptimPreset:
    """The preset called ``name``; an unknown name is a :class:`~raea.errors.UserError` with a close match."""
    if name not in PRESETS:
        raise UserError(
            f"unknown optimiser preset {name!r}; choose from {list(PRESETS)}.{suggest(name, PRESETS)}"
        )
    return PRESETS[name]


@dataclass(frozen=True)
class TrainConfig:
    """Length, batch, optimiser preset and bookkeeping of one training run.

    Attributes:
        preset: optimiser preset name (``"cpu"`` or ``"paper"``).
        steps: optimiser steps in total.
        batch_size: samples per step.
        lr: overrides the preset's learning rate when set.
        seed: seeds batches, retrieval dropout and model dropout.
        checkpoint_every: steps between checkpoints (the last step is always checkpointed).
        keep_checkpoints: newest checkpoints kept on disk.
        log_every: steps between TensorBoard scalars.
        threads: torch intra-op threads.
        progress: show a tqdm bar.
        device: where the model trains (``"cpu"``, ``"cuda"``, ``"cuda:N"``).
    """

    preset: str = "cpu"
    steps: int = 2000
    batch_size: int = 32
    lr: float | None = None
    seed: int = 0
    checkpoint_every: int = 500
    keep_checkpoints: int = 2
    log_every: int = 10
    threads: int = 2
    progress: bool = True
    device: str = "cpu"

    def __post_init__(self) -> None:
        get_preset(self.preset)
        for name in ("steps", "batch_size", "checkpoint_every", "keep_checkpoints", "log_every", "threads"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise UserError(f"TrainConfig.{name} must be an integer >= 1, got {value!r}")
        if self.lr is not None and not self.lr > 0:
            raise UserError(f"TrainConfig.lr must be > 0, got {self.lr!r}")

    @property
    def optim(self) -> OptimPreset:
        p = get_preset(self.preset)
        return p if self.lr is None else OptimPreset(self.lr, p.weight_decay, p.warmup_frac, p.grad_clip)


class BatchSource(Protocol):
    """Anything that yields training batches as a pure function of the step (so resume is exact)."""

    def batch(self, step: int, batch_size: int) -> dict[str, Tensor]: ...


class TrainableModel(Protocol):
    """What the trainer needs from a model: ``forward(batch) -> (loss, info)`` and parameters."""

    def __call__(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]: ...
    def parameters(self): ...  # noqa: ANN201


def linear_warmup_decay(total_steps: int, warmup_frac: float) -> Callable[[int], float]:
    """LR multiplier: linear warm-up over ``warmup_frac`` of the steps, then linear decay to 0."""
    warmup = max(1, round(warmup_frac * total_steps))

    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        return max(0.0, (total_steps - step) / max(1, total_steps - warmup))

    return factor


def make_optimizer(model: nn.Module, optim: OptimPreset) -> torch.optim.AdamW:
    """AdamW; no weight decay on biases, norms and embeddings/tokens (1-D parameters)."""
    decay = [p for p in model.parameters() if p.requires_grad and p.ndim >= 2]
    no_decay = [p for p in model.parameters() if p.requires_grad and p.ndim < 2]
    groups = [
        {"params": decay, "weight_decay": optim.weight_decay},
        {"params": no_decay, "weight_decay": 0.0},
    ]
    return torch.optim.AdamW(groups, lr=optim.lr)


class Trainer:
    """Runs behaviour cloning of ``model`` on ``source``, with checkpoints in ``run_dir``."""

    def __init__(
        self,
        model: nn.Module,
        source: BatchSource,
        config: TrainConfig,
        run_dir: str | Path,
        *,
        write_extra: Callable[[Path], None] | None = None,
        tensorboard: bool = True,
    ) -> None:
        """Args:
        model: the generator (``forward(batch) -> (loss, info)``).
        source: the batches.
        config: run settings.
        run_dir: checkpoints and TensorBoard logs go here; an existing checkpoint is resumed, and the
            temporary checkpoint folders a killed run left are removed (one trainer per run folder: the
            ``raea train`` command holds the folder's lock).
        write_extra: called with each checkpoint folder to add files (config.json, stats) to it.
        tensorboard: write TensorBoard scalars to ``run_dir/tb``.
        """
        self.device = torch.device(config.device)
        self.model, self.source, self.config = model.to(self.device), source, config
        self.run_dir = Path(run_dir)
        self.write_extra = write_extra
        self.tensorboard = tensorboard
        torch.set_num_threads(config.threads)
        optim = config.optim
        self.optimizer = make_optimizer(model, optim)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, linear_warmup_decay(config.steps, optim.warmup_frac)
        )
        self.step = 0
        self.history: list[float] = []
        remove_temp_checkpoints(self.run_dir)
        latest = latest_checkpoint(self.run_dir)
        if latest is not None:
            self.load_checkpoint(latest)
        else:
            seed_everything(config.seed)

    def train(self, until: int | None = None) -> dict[str, float]:
        """Trains from the current step to ``until`` (default ``config.steps``); returns a summary."""
        c = self.config
        stop = c.steps if until is None else min(until, c.steps)
        writer = self._writer()
        self.model.train()
        bar = tqdm(total=stop, initial=self.step, desc="train", disable=not c.progress, dynamic_ncols=True)
        t0, n0, loss_ema = time.perf_counter(), self.step, float("nan")
        try:
            while self.step < stop:
                info = self._one_step()
                loss_ema = info["loss"] if np.isnan(loss_ema) else 0.9 * loss_ema + 0.1 * info["loss"]
                rate = (self.step - n0) * c.batch_size / max(time.perf_counter() - t0, 1e-9)
                bar.update(1)
                bar.set_postfix(loss=f"{loss_ema:.4f}", samples_s=f"{rate:.0f}")
                if writer is not None and (self.step % c.log_every == 0 or self.step == stop):
                    for key, value in {**info, "samples_per_s": rate}.items():
                        writer.add_scalar(f"train/{key}", value, self.step)
                if self.step % c.checkpoint_every == 0 or self.step == c.steps:
                    self.save_checkpoint()
        finally:
            bar.close()
            if writer is not None:
                writer.close()
        elapsed = time.perf_counter() - t0
        return {
            "step": float(self.step),
            "loss_ema": loss_ema,
            "seconds": elapsed,
            "samples_per_s": (self.step - n0) * c.batch_size / max(elapsed, 1e-9),
        }

    def _one_step(self) -> dict[str, float]:
        batch = {
            k: v.to(self.device) for k, v in self.source.batch(self.step, self.config.batch_size).items()
        }
        loss, info = self.model(batch)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"loss is {float(loss)} at step {self.step}; check the data and the lr")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.config.optim.grad_clip)
        self.optimizer.step()
        self.scheduler.step()
        self.step += 1
        self.history.append(float(loss.detach()))
        return {**info, "grad_norm": float(grad_norm), "lr": float(self.scheduler.get_last_lr()[0])}

    def _writer(self):  # noqa: ANN202 - SummaryWriter is imported lazily
        if not self.tensorboard:
            return None
        from torch.utils.tensorboard import SummaryWriter

        return SummaryWriter(str(self.run_dir / "tb"), purge_step=self.step)

    # ------------------------------------------------------------------------------------------------
    # checkpoints

    def save_checkpoint(self) -> Path:
        """Writes ``run_dir/checkpoints/step-XXXXXXXX`` atomically and points ``latest`` at it."""
        root = self.run_dir / CHECKPOINTS_DIR
        root.mkdir(parents=True, exist_ok=True)
        final = root / f"step-{self.step:08d}"
        tmp = Path(tempfile.mkdtemp(dir=root, prefix=".tmp-"))
        try:
            weights = {k: v.detach().cpu().contiguous() for k, v in self.model.state_dict().items()}
            save_file(weights, str(tmp / MODEL_NAME))
            tensors, state = _training_state(self)
            save_file(tensors, str(tmp / STATE_TENSORS))
            (tmp / STATE_JSON).write_text(json.dumps(state))
            if self.write_extra is not None:
                self.write_extra(tmp)
            sums = {p.name: sha256_file(p) for p in sorted(tmp.iterdir()) if p.is_file()}
            (tmp / CHECKSUMS).write_text(json.dumps(sums, indent=1))
            if final.exists():
                shutil.rmtree(final)
            os.replace(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        write_text_atomic(root / "latest", final.name)
        self._prune(root)
        return final

    def load_checkpoint(self, folder: Path) -> None:
        """Restores model, optimiser, scheduler, RNG states and step from a checkpoint folder.

        Raises:
            RunError: a file of the checkpoint is missing, corrupt or does not fit the model.
        """
        _check_checkpoint(folder)
        load_state_dict_checked(self.model, folder / MODEL_NAME)
        tensors = read_safetensors(folder / STATE_TENSORS)
        try:
            state = json.loads((folder / STATE_JSON).read_text())
            optim = {
                "state": {
                    int(i): {k: tensors[f"optim.{i}.{k}"] if k in names else other[k] for k in keys}
                    for i, keys, names, other in state["optim"]
                },
                "param_groups": state["param_groups"],
            }
            self.optimizer.load_state_dict(optim)
            self.scheduler.load_state_dict(state["scheduler"])
            torch.set_rng_state(tensors["rng.torch"])
            if "rng.cuda" in tensors and torch.cuda.is_available():
                torch.cuda.set_rng_state_all(list(tensors["rng.cuda"]))
            np.random.set_state(
                {
                    "bit_generator": "MT19937",
                    "state": {
                        "key": tensors["rng.numpy"].numpy().astype(np.uint32),
                        "pos": state["numpy_pos"],
                    },
                    "has_gauss": state["numpy_has_gauss"],
                    "gauss": state["numpy_gauss"],
                }
            )
            random.setstate(
                (
                    state["python_version"],
                    tuple(int(x) for x in tensors["rng.python"].tolist()),
                    state["python_gauss"],
                )
            )
            self.step = int(state["step"])
            self.history = [float(x) for x in state["history"]]
        except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError, RuntimeError) as e:
            raise RunError(
                f"checkpoint {folder} is incomplete or corrupt ({type(e).__name__}: {e}); delete it to restart"
            ) from e

    def _prune(self, root: Path) -> None:
        folders = sorted(p for p in root.glob("step-*") if p.is_dir())
        for old in folders[: -self.config.keep_checkpoints]:
            shutil.rmtree(old, ignore_errors=True)


def _training_state(trainer: Trainer) -> tuple[dict[str, torch.Tensor], dict]:
    """A trainer's optimiser, scheduler and RNG states split into tensors (safetensors) and JSON values."""
    optim = trainer.optimizer.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    per_param = []
    for i, per in optim["state"].items():
        names = [k for k, v in per.items() if isinstance(v, torch.Tensor)]
        for k in names:
            tensors[f"optim.{i}.{k}"] = per[k].detach().cpu().contiguous()
        per_param.append([int(i), list(per), names, {k: v for k, v in per.items() if k not in names}])
    tensors["rng.torch"] = torch.get_rng_state()
    if torch.cuda.is_available() and trainer.device.type == "cuda":
        tensors["rng.cuda"] = torch.stack(torch.cuda.get_rng_state_all())
    np_state = np.random.get_state(legacy=False)
    tensors["rng.numpy"] = torch.from_numpy(np.asarray(np_state["state"]["key"], np.int64))
    py_version, py_state, py_gauss = random.getstate()
    tensors["rng.python"] = torch.tensor(py_state, dtype=torch.int64)
    state = {
        "step": trainer.step,
        "optim": per_param,
        "param_groups": optim["param_groups"],
        "scheduler": trainer.scheduler.state_dict(),
        "numpy_pos": int(np_state["state"]["pos"]),
        "numpy_has_gauss": int(np_state["has_gauss"]),
        "numpy_gauss": float(np_state["gauss"]),
        "python_version": py_version,
        "python_gauss": py_gauss,
        "history": trainer.history,
    }
    return tensors, state


def _check_checkpoint(folder: Path) -> None:
    """Refuses a checkpoint whose files do not match the checksums it was written with."""
    try:
        sums = json.loads((folder / CHECKSUMS).read_bytes().decode("utf-8"))
    except (OSError, ValueError) as e:  # ValueError: not UTF-8 or not JSON
        raise RunError(
            f"checkpoint {folder}: unreadable {CHECKSUMS} ({type(e).__name__}: {e}); delete the checkpoint "
            "to restart"
        ) from e
    if not isinstance(sums, dict) or not all(
        isinstance(k, str) and isinstance(v, str) and Path(k).name == k for k, v in sums.items()
    ):
        raise RunError(
            f"checkpoint {folder}: {CHECKSUMS} is not a map of file names to sha256 (corrupt); delete the "
            "checkpoint to restart"
        )
    for name, sha in sums.items():
        if not (folder / name).is_file() or sha256_file(folder / name) != sha:
            raise RunError(
                f"checkpoint {folder}: {name} is missing or corrupt; delete the checkpoint to restart"
            )


_STEP_FOLDER = re.compile(r"step-[0-9]+")
"""The name of a checkpoint folder (``step-XXXXXXXX``); ``latest`` must hold one."""


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    """The newest complete checkpoint folder of ``run_dir`` (one with its checksums), or ``None``.

    ``checkpoints/latest`` names it; a pointer that is unreadable, damaged or names no complete checkpoint
    is ignored and the newest complete ``step-*`` folder is taken instead.
    """
    root = Path(run_dir) / CHECKPOINTS_DIR
    pointer = root / "latest"
    try:
        name = pointer.read_bytes().decode("utf-8").strip() if pointer.is_file() else ""
    except (OSError, UnicodeDecodeError):
        name = ""
    if _STEP_FOLDER.fullmatch(name) and (root / name / CHECKSUMS).is_file():
        return root / name
    folders = sorted(p for p in root.glob("step-*") if (p / CHECKSUMS).is_file())
    return folders[-1] if folders else None


def remove_temp_checkpoints(run_dir: str | Path) -> list[Path]:
    """Deletes what a killed :meth:`Trainer.save_checkpoint` left in ``run_dir/checkpoints``: its temporary
    folders (``.tmp-*``, partial checkpoints no one reads) and temp files (``.*.tmp``, e.g. of ``latest``);
    returns them. Only for the one process that trains in the run folder (it holds the folder's lock)."""
    root = Path(run_dir) / CHECKPOINTS_DIR
    if not root.is_dir():
        return []
    removed = []
    for p in sorted(root.iterdir()):
        if p.name.startswith(".tmp-") and p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
        elif p.name.startswith(".") and p.name.endswith(TEMP_SUFFIX) and p.is_file():
            p.unlink(missing_ok=True)
            removed.append(p)
    return removed


def seed_everything(seed: int) -> None:
    """Seeds python, numpy and torch."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
