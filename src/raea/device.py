"""Where computation runs, and what the machine is: ``--device`` and the machine line of every report.

Training and inference run on the CPU by default and on a CUDA GPU with ``--device cuda`` where one is
present; nothing changes on the CPU. Reports and summaries describe the machine as measured here (cores,
CPU model, GPU), never as assumed.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path

from raea.errors import UserError

DEVICES = ("cpu", "cuda", "auto")
"""``--device`` values: ``cpu``, ``cuda`` (or ``cuda:N``), ``auto`` (cuda when present, else cpu)."""


def resolve_device(name: str) -> str:
    """The torch device string for ``--device name``.

    Raises:
        UserError: an unknown name, or ``cuda`` on a machine without a usable CUDA device.
    """
    import torch

    base = name.split(":", 1)[0]
    if base not in DEVICES or (":" in name and (base != "cuda" or not name.split(":", 1)[1].isdigit())):
        raise UserError(f"--device must be cpu, cuda, cuda:N or auto, got {name!r}")
    if base == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if base == "cuda":
        if not torch.cuda.is_available():
            raise UserError(
                f"--device {name}: no CUDA device is available here (torch {torch.__version__}); use --device cpu"
            )
        index = int(name.split(":", 1)[1]) if ":" in name else 0
        if index >= torch.cuda.device_count():
            raise UserError(f"--device {name}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return name


def cpu_model() -> str:
    """The CPU's model name (from ``/proc/cpuinfo`` where there is one)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def describe_machine() -> str:
    """One line naming the machine: usable cores, CPU model, architecture and GPU (or "no GPU")."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    gpu = "no GPU"
    try:
        import torch

        if torch.cuda.is_available():
            gpu = f"GPU {torch.cuda.get_device_name(0)}"
    except ImportError:  # pragma: no cover - torch is a dependency
        pass
    return f"{cores}-core {platform.machine()} CPU ({cpu_model()}), {gpu}"
