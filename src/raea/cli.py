"""The ``raea`` command line: one entry point, one subcommand group per stage of the pipeline.

Each group lives in its own module, which exposes ``cli(argv: list[str], prog: str) -> int``; the module
is imported only when its group is called, so ``raea --help`` stays fast and a group's heavy
dependencies (MuJoCo, torch, onnxruntime) load only when needed.
"""

from __future__ import annotations

import difflib
import importlib
import sys

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "collect": ("raea.sim.collect", "Collect scripted-expert demonstrations into a LeRobot v3.0 dataset."),
    "data": ("raea.datasets.commands", "Inspect and validate an episode dataset (LeRobot v2.1/v3.0)."),
    "bank": ("raea.bank.commands", "Build, inspect, verify and query a policy memory bank."),
    "train": ("raea.train.commands", "Train the policy generator by behaviour cloning."),
    "validate": (
        "raea.train.validate",
        "Held-out action-chunk error of a trained run (choose settings on this).",
    ),
    "baseline": (
        "raea.baselines.commands",
        "Train a baseline on the same demos (pretrained-feature MLP, VINN).",
    ),
    "eval": ("raea.eval.commands", "Roll a trained policy out in the simulator and report success rates."),
    "reproduce": ("raea.eval.reproduce", "Run the paper's experiment end to end and write a report."),
}


def _usage() -> str:
    width = max(len(n) for n in COMMANDS)
    lines = [
        "usage: raea COMMAND [ARGS ...]",
        "",
        "Retrieval-Augmented Embodied Agents (Zhu et al., CVPR 2024).",
        "",
        "commands:",
    ]
    lines += [f"  {name:<{width}}  {desc}" for name, (_, desc) in COMMANDS.items()]
    lines += ["", "Run 'raea COMMAND --help' for a command's options."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Runs ``raea`` with ``argv`` (default: ``sys.argv[1:]``); returns the exit status."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    if args[0] in ("-V", "--version"):
        from raea import __version__

        print(f"raea {__version__}")
        return 0
    name = args[0]
    if name not in COMMANDS:
        close = difflib.get_close_matches(name, list(COMMANDS), n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        print(f"raea: unknown command {name!r}.{hint}\n\n{_usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    return int(module.cli(args[1:], prog=f"raea {name}") or 0)


if __name__ == "__main__":
    sys.exit(main())
