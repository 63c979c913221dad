"""What every raea error shares: user mistakes are :class:`UserError`, and unknown names get a hint.

A :class:`UserError` is something a user caused and can fix (a missing path, an unknown task, a bad
value, a corrupt file): the command line prints its message in one or two lines and exits with status 2
(``--debug`` shows the traceback). Any other exception is a bug in raea (exit status 1).
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable, Mapping
from typing import Any


class UserError(Exception):
    """A mistake the user can fix; the message names the problem and the value.

    Not a ``ValueError`` on purpose: tyro turns a ``ValueError`` raised while it builds a command's
    dataclass into a boxed help message, and every raea command should end a user's mistake the same way
    (one line, exit status 2).
    """


def suggest(name: object, choices: Iterable[str]) -> str:
    """A ``" Did you mean 'x'?"`` hint for an unknown ``name``, or ``""`` when nothing is close."""
    close = difflib.get_close_matches(str(name), [str(c) for c in choices], n=1)
    return f" Did you mean {close[0]!r}?" if close else ""


def differences(on_disk: Any, wanted: Any, where: str) -> list[str]:
    """Human-readable differences between two JSON-like values (``where`` names the key path)."""
    if isinstance(on_disk, Mapping) and isinstance(wanted, Mapping):
        out: list[str] = []
        for k in sorted(set(on_disk) | set(wanted), key=str):
            if k not in on_disk:
                out.append(f"{where}.{k}: missing on disk, {wanted[k]!r} requested")
            elif k not in wanted:
                out.append(f"{where}.{k}: {on_disk[k]!r} on disk, not requested")
            else:
                out += differences(on_disk[k], wanted[k], f"{where}.{k}")
        return out
    same = (
        list(on_disk) == list(wanted)
        if isinstance(on_disk, list | tuple) and isinstance(wanted, list | tuple)
        else on_disk == wanted
    )
    return [] if same else [f"{where}: {on_disk!r} on disk, {wanted!r} requested"]
