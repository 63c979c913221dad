"""Training benchmarks for the RAEA generator (paper §3.3-§4).

Subcommands:
  readings   literal vs standard cross-attention on the synthetic retrieval-must-matter task (same budget,
             several seeds); prints final eval losses, median and spread.
  presets    the "paper" optimiser preset vs the "cpu" preset on the same task.
  sizes      ms per training step (batch 32, k = 4, L = 16) of several generator sizes.
  throughput samples/s and wall time of ``raea train`` on a real demos dataset (+ bank), e.g. one
             Meta-World task from 25 demos.

Examples:
  .venv/bin/python benchmarks/bench_train.py readings --seeds 0 1 2 --steps 300 --out /tmp/bench/readings.json
  .venv/bin/python benchmarks/bench_train.py presets --seeds 0 1 2 --steps 300
  .venv/bin/python benchmarks/bench_train.py throughput --demos DS --bank BANK --steps 200
"""

from __future__ import annotations

import json
import statistics
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro

from raea.policy.configuration_raea import RAEAConfig
from raea.policy.modeling_raea import RAEAGenerator, param_count
from raea.testing import SyntheticCopyTask, tiny_config
from raea.train.trainer import TrainConfig, Trainer


def fit(reading: str, preset: str, seed: int, steps: int, threads: int, k: int = 2) -> dict[str, float]:
    """Trains the tiny generator on the copy task; returns eval loss and time."""
    cfg = tiny_config(cross_attention=reading, k=k, d_model=64, chunk=2, fragment_length=4)
    torch.manual_seed(seed)
    model = RAEAGenerator(cfg)
    task = SyntheticCopyTask(cfg, seed=seed)
    tc = TrainConfig(
        preset=preset,
        steps=steps,
        batch_size=32,
        seed=seed,
        progress=False,
        checkpoint_every=10**9,
        threads=threads,
    )
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as run:
        trainer = Trainer(model, task, tc, run, tensorboard=False)
        trainer.train()
    seconds = time.perf_counter() - t0
    model.eval()
    with torch.no_grad():
        ev = [float(model(task.batch(10**7 + i, 128))[0]) for i in range(4)]
    return {"eval_loss": sum(ev) / len(ev), "seconds": seconds, "params": float(param_count(model))}


def _summary(values: list[float]) -> dict[str, float]:
    return {
        "median": statistics.median(values),
        "min": min(values),
        "max": max(values),
        "stdev": statistics.stdev(values) if len(values) > 1 else 0.0,
    }


@dataclass(frozen=True)
class Readings:
    """Literal vs standard cross-attention, same budget, several seeds."""

    seeds: tuple[int, ...] = (0, 1, 2)
    steps: int = 300
    preset: str = "cpu"
    threads: int = 1
    out: Path | None = None


@dataclass(frozen=True)
class Presets:
    """Optimiser presets ("paper", "cpu") on the same task and reading."""

    seeds: tuple[int, ...] = (0, 1, 2)
    steps: int = 300
    reading: str = "standard"
    threads: int = 1
    out: Path | None = None


@dataclass(frozen=True)
class Sizes:
    """Milliseconds per optimiser step for a few generator sizes (synthetic batches)."""

    steps: int = 5
    batch_size: int = 32
    threads: int = 1
    out: Path | None = None


SIZES: dict[str, dict] = {
    "d128-2x2": dict(d_model=128, main_layers=2, retrieved_layers=2),
    "d64-2x2": dict(d_model=64, main_layers=2, retrieved_layers=2),
    "d64-1x1 (default)": dict(d_model=64, main_layers=1, retrieved_layers=1),
    "d64-1x1 k=0": dict(d_model=64, main_layers=1, retrieved_layers=1, k=0),
}


def sizes(cfg: Sizes) -> dict:
    """Times forward + backward + AdamW step per size; median over ``cfg.steps`` after a warm-up."""
    torch.set_num_threads(cfg.threads)
    out: dict = {"machine": "2-core CPU container", "batch_size": cfg.batch_size, "threads": cfg.threads}
    for name, kw in SIZES.items():
        gcfg = RAEAConfig(**{"k": 4, "fragment_length": 16, **kw})
        torch.manual_seed(0)
        model = RAEAGenerator(gcfg)
        task = SyntheticCopyTask(gcfg)
        opt = torch.optim.AdamW(model.parameters(), 1e-3)
        times = []
        for i in range(cfg.steps + 1):
            batch = task.batch(i, cfg.batch_size)
            t0 = time.perf_counter()
            loss, _ = model(batch)
            opt.zero_grad()
            loss.backward()
            opt.step()
            times.append(time.perf_counter() - t0)
        out[name] = {"params": param_count(model), **_summary([1e3 * t for t in times[1:]])}
        print(name, out[name], flush=True)
    return out


@dataclass(frozen=True)
class Throughput:
    """``raea train`` wall time and samples/s on a real dataset."""

    demos: Path
    bank: Path | None = None
    steps: int = 200
    k: int = 4
    batch_size: int = 32
    threads: int = 2
    out: Path | None = None


def run_grid(arms: dict[str, tuple[str, str]], seeds: tuple[int, ...], steps: int, threads: int) -> dict:
    """Runs each arm ``name -> (reading, preset)`` for every seed."""
    result: dict = {"steps": steps, "seeds": list(seeds), "machine": "2-core CPU container", "arms": {}}
    for name, (reading, preset) in arms.items():
        runs = [fit(reading, preset, s, steps, threads) for s in seeds]
        for s, r in zip(seeds, runs, strict=True):
            print(f"{name:>10} seed {s}: eval loss {r['eval_loss']:.4f} ({r['seconds']:.1f} s)", flush=True)
        result["arms"][name] = {
            "runs": runs,
            "eval_loss": _summary([r["eval_loss"] for r in runs]),
            "seconds": _summary([r["seconds"] for r in runs]),
        }
    return result


def throughput(cfg: Throughput) -> dict:
    """Times ``raea train`` end to end (feature caching included) and reads its summary."""
    from raea.train.commands import cli

    with tempfile.TemporaryDirectory() as run:
        argv = ["--demos", str(cfg.demos), "--out", run, "--steps", str(cfg.steps)]
        argv += ["--batch-size", str(cfg.batch_size), "--threads", str(cfg.threads), "--no-progress"]
        argv += ["--bank", str(cfg.bank), "--k", str(cfg.k)] if cfg.bank is not None else ["--k", "0"]
        t0 = time.perf_counter()
        cli(argv, prog="raea train")
        total = time.perf_counter() - t0
        summary = json.loads((Path(run) / "train_summary.json").read_text())
    return {
        "machine": "2-core CPU container",
        "argv": argv,
        "total_seconds": total,
        **summary,
    }


def main() -> None:
    cfg = tyro.extras.subcommand_cli_from_dict(
        {"readings": Readings, "presets": Presets, "sizes": Sizes, "throughput": Throughput},
        prog="bench_train.py",
    )
    if isinstance(cfg, Readings):
        result = run_grid(
            {"standard": ("standard", cfg.preset), "literal": ("literal", cfg.preset)},
            cfg.seeds,
            cfg.steps,
            cfg.threads,
        )
    elif isinstance(cfg, Presets):
        result = run_grid(
            {"paper": (cfg.reading, "paper"), "cpu": (cfg.reading, "cpu")}, cfg.seeds, cfg.steps, cfg.threads
        )
    elif isinstance(cfg, Sizes):
        result = sizes(cfg)
    else:
        result = throughput(cfg)
    text = json.dumps(result, indent=2)
    print(text)
    if cfg.out is not None:
        cfg.out.parent.mkdir(parents=True, exist_ok=True)
        cfg.out.write_text(text)


if __name__ == "__main__":
    main()
