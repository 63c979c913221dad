"""Wall time of one optimiser step of the policy generator, per network shape (batch 64, k 4, pooled image
tokens: what a many-task training run pays per step).

Batches are the synthetic copy task's (:class:`raea.testing.SyntheticCopyTask`); the cost depends only on
the shapes. Two warm-up steps, then the mean of ``--steps``.

Example:
  .venv/bin/python benchmarks/bench_generator_cost.py --threads 1
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro

from raea.device import describe_machine
from raea.policy.configuration_raea import RAEAConfig
from raea.policy.modeling_raea import RAEAGenerator, param_count
from raea.testing import SyntheticCopyTask

SHAPES: dict[str, dict] = {
    "d128 L2 frag16": dict(d_model=128, layers=2, fragment_length=16),
    "d128 L2 frag8": dict(d_model=128, layers=2, fragment_length=8),
    "d128 L1 frag8": dict(d_model=128, layers=1, fragment_length=8),
    "d64 L2 frag8": dict(d_model=64, layers=2, fragment_length=8),
    "d64 L1 frag16": dict(d_model=64, layers=1, fragment_length=16),
    "d128 L2 k0": dict(d_model=128, layers=2, fragment_length=8, k=0),
}


@dataclass(frozen=True)
class Bench:
    """Generator step cost."""

    steps: int = 5
    batch_size: int = 64
    threads: int = 1
    out: Path | None = None


def main() -> None:
    cfg = tyro.cli(Bench)
    torch.set_num_threads(cfg.threads)
    import os

    result: dict = {"machine": describe_machine(), "load_average": os.getloadavg()[0], "shapes": {}}
    for name, shape in SHAPES.items():
        layers = shape["layers"]
        config = RAEAConfig(
            d_model=shape["d_model"],
            main_layers=layers,
            retrieved_layers=layers,
            post_layers=layers,
            fragment_length=shape["fragment_length"],
            k=shape.get("k", 4),
            chunk=4,
            n_cameras=2,
            image_tokens=1,
        )
        batch = SyntheticCopyTask(config, retrieval_k=4).batch(0, cfg.batch_size)
        generator = RAEAGenerator(config)
        opt = torch.optim.AdamW(generator.parameters(), 1e-3)
        times = []
        for i in range(cfg.steps + 2):
            t0 = time.perf_counter()
            loss, _ = generator(batch)
            opt.zero_grad()
            loss.backward()
            opt.step()
            if i >= 2:
                times.append(time.perf_counter() - t0)
        result["shapes"][name] = {
            "s_per_step": sum(times) / len(times),
            "retrieved_tokens": config.k * config.tokens_per_fragment(),
            "params": param_count(generator),
        }
        print(name, result["shapes"][name])
    if cfg.out is not None:
        cfg.out.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
