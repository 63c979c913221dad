"""The ``raea`` command line: one entry point, one subcommand per stage of the pipeline.

Each command parses its dataclass with tyro and calls that stage's function, imported when the command
runs (so ``raea --help`` stays fast and MuJoCo, torch and onnxruntime load only when needed).

One convention for every command: a user's mistake (a missing path, an unknown name, a bad value, a
corrupt file) prints one or two lines naming the problem and the value, and exits with status 2; any other
failure prints one line and exits with status 1. ``--debug`` (anywhere on the line) shows the traceback.
"""

from __future__ import annotations

import os
import sys
import traceback
from collections.abc import Callable
from typing import Any

from raea.errors import UserError, suggest


def _parse(cls: type, argv: list[str], prog: str) -> Any:
    import tyro

    return tyro.cli(cls, args=argv, prog=prog)


def _parse_group(commands: dict[str, Callable[..., Any]], argv: list[str], prog: str) -> Any:
    import tyro

    return tyro.extras.subcommand_cli_from_dict(commands, args=argv, prog=prog)


def _collect(argv: list[str], prog: str) -> int:
    from raea.sim.collect import CollectCmd, run_collect

    return run_collect(_parse(CollectCmd, argv, prog))


def _data(argv: list[str], prog: str) -> int:
    from raea.datasets.commands import InfoCmd, VerifyCmd, run_info, run_verify

    cmd = _parse_group({"info": InfoCmd, "verify": VerifyCmd}, argv, prog)
    return run_info(cmd) if isinstance(cmd, InfoCmd) else run_verify(cmd)


def _bank(argv: list[str], prog: str) -> int:
    from raea.bank.commands import (
        AddCmd,
        BuildCmd,
        InfoCmd,
        QueryCmd,
        VerifyCmd,
        run_add,
        run_build,
        run_info,
        run_query,
        run_verify,
    )

    handlers: dict[type, Callable[[Any], int]] = {
        BuildCmd: run_build,
        AddCmd: run_add,
        InfoCmd: run_info,
        VerifyCmd: run_verify,
        QueryCmd: run_query,
    }
    commands: dict[str, Callable[..., Any]] = {
        "build": BuildCmd,
        "add": AddCmd,
        "info": InfoCmd,
        "verify": VerifyCmd,
        "query": QueryCmd,
    }
    return handlers[type(cmd := _parse_group(commands, argv, prog))](cmd)


def _train(argv: list[str], prog: str) -> int:
    from raea.train.commands import TrainCmd, train

    return train(_parse(TrainCmd, argv, prog))


def _validate(argv: list[str], prog: str) -> int:
    from raea.train.validate import ValidateCmd, run_validate

    return run_validate(_parse(ValidateCmd, argv, prog))


def _baseline(argv: list[str], prog: str) -> int:
    from raea.baselines.commands import MLPCommand, PlayCommand, VINNCommand, run_baseline

    group: dict[str, Callable[..., Any]] = {"mlp": MLPCommand, "vinn": VINNCommand, "play": PlayCommand}
    return run_baseline(_parse_group(group, argv, prog))


def _eval(argv: list[str], prog: str) -> int:
    from raea.eval.commands import EvalCmd, run_eval

    return run_eval(_parse(EvalCmd, argv, prog))


def _serve(argv: list[str], prog: str) -> int:
    from raea.serve.commands import ServeCmd, run_serve

    return run_serve(_parse(ServeCmd, argv, prog))


def _client(argv: list[str], prog: str) -> int:
    from raea.serve.commands import ClientCmd, run_client

    return run_client(_parse(ClientCmd, argv, prog))


def _reproduce(argv: list[str], prog: str) -> int:
    if argv and argv[0].endswith(GENERALIST_SUFFIX):  # raea reproduce metaworld-generalist ...
        from raea.eval.reproduce.generalist_command import GeneralistCmd, reproduce_generalist

        suite = argv[0].removesuffix(GENERALIST_SUFFIX)
        return reproduce_generalist(_parse(GeneralistCmd, [*argv[1:], "--suite", suite], f"{prog} {argv[0]}"))
    from raea.eval.reproduce import ReproduceCmd, reproduce

    return reproduce(_parse(ReproduceCmd, argv, prog))


GENERALIST_SUFFIX = "-generalist"
"""``raea reproduce SUITE-generalist``: the generalist comparison on SUITE."""


COMMANDS: dict[str, tuple[Callable[[list[str], str], int], str]] = {
    "collect": (_collect, "Collect scripted-expert demonstrations of a suite into a LeRobot v3.0 dataset."),
    "data": (_data, "Inspect and validate an episode dataset (LeRobot v2.1/v3.0)."),
    "bank": (_bank, "Build, inspect, verify and query a policy memory bank."),
    "train": (_train, "Train the policy generator by behaviour cloning."),
    "validate": (_validate, "Held-out action-chunk error of a trained run (choose settings on this)."),
    "baseline": (
        _baseline,
        "Train a baseline on the same demos (pretrained-feature MLP, VINN, retrieve-and-play).",
    ),
    "eval": (_eval, "Roll trained policies out in a suite's simulator and report success rates."),
    "reproduce": (_reproduce, "Run the paper's experiment on a suite end to end and write a report."),
    "serve": (_serve, "Serve a trained policy to a robot over openpi's websocket protocol."),
    "client": (_client, "Drive simulator episodes through a running policy server (openpi-client)."),
}
"""Command name -> (handler, one-line help)."""

SUITE_POSITIONAL = ("collect", "eval", "reproduce")
"""Commands whose first word is the suite."""


def _usage() -> str:
    width = max(len(n) for n in COMMANDS)
    lines = [
        "usage: raea COMMAND [ARGS ...] [--debug]",
        "",
        "Retrieval-Augmented Embodied Agents (Zhu et al., CVPR 2024).",
        "",
    ]
    lines += ["commands:"] + [f"  {name:<{width}}  {desc}" for name, (_, desc) in COMMANDS.items()]
    lines += [
        "",
        "Run 'raea COMMAND --help' for a command's options; --debug shows the traceback of a failure.",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Runs ``raea`` with ``argv`` (default: ``sys.argv[1:]``); returns the exit status."""
    args = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in args or os.environ.get("RAEA_DEBUG") == "1"
    args = [a for a in args if a != "--debug"]
    if not args or args[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    if args[0] in ("-V", "--version"):
        from raea import __version__

        print(f"raea {__version__}")
        return 0
    name, rest = args[0], args[1:]
    if name not in COMMANDS:
        print(f"raea: unknown command {name!r}.{suggest(name, COMMANDS)}\n\n{_usage()}", file=sys.stderr)
        return 2
    prog = f"raea {name}"
    if name in SUITE_POSITIONAL and any(a == "--suite" or a.startswith("--suite=") for a in rest):
        print(
            f"{prog}: error: the suite is a positional word: raea {name} SUITE ... (e.g. raea {name} metaworld)",
            file=sys.stderr,
        )
        return 2
    try:
        return int(COMMANDS[name][0](rest, prog) or 0)
    except SystemExit as e:  # tyro: --help (0) or a bad flag / value (2), already printed
        return e.code if isinstance(e.code, int) else (0 if e.code is None else 2)
    except BrokenPipeError:  # the reader went away (raea bank info | head): stop quietly
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    except KeyboardInterrupt:
        print(
            f"{prog}: interrupted; committed work is kept, rerun the same command to resume", file=sys.stderr
        )
        return 130
    except (UserError, FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError) as e:
        if debug:
            traceback.print_exc()
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # a bug in raea, not the user's mistake
        if debug:
            traceback.print_exc()
        print(
            f"{prog}: internal error: {type(e).__name__}: {e} (rerun with --debug for the traceback)",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
