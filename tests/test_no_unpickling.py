"""No file is ever unpickled: pickle can run code, and raea reads files a user may have been given.

The source is parsed (not grepped): a ``torch.load`` must pass ``weights_only=True``, ``np.load`` must not
pass ``allow_pickle=True``, and nothing imports pickle, dill, joblib or marshal or calls ``torch.save``.
"""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "raea"
UNSAFE_MODULES = {"pickle", "cPickle", "dill", "joblib", "marshal", "shelve"}


def _keyword(call: ast.Call, name: str) -> object:
    for kw in call.keywords:
        if kw.arg == name and isinstance(kw.value, ast.Constant):
            return kw.value.value
    return None


def unsafe_calls(source: str) -> list[str]:
    """What in ``source`` could unpickle a file."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import | ast.ImportFrom):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
            found += [f"import {n}" for n in names if n.split(".")[0] in UNSAFE_MODULES]
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
            owner = node.func.value.id if isinstance(node.func.value, ast.Name) else ""
            attr = node.func.attr
            if (owner, attr) == ("torch", "load") and _keyword(node, "weights_only") is not True:
                found.append(f"line {node.lineno}: torch.load without weights_only=True")
            if (owner, attr) == ("torch", "save"):
                found.append(f"line {node.lineno}: torch.save (a pickle)")
            if attr == "load" and owner in ("np", "numpy") and _keyword(node, "allow_pickle") is True:
                found.append(f"line {node.lineno}: np.load(allow_pickle=True)")
    return found


def test_the_source_unpickles_nothing() -> None:
    found = [
        f"{p.relative_to(SRC)}: {what}"
        for p in sorted(SRC.rglob("*.py"))
        for what in unsafe_calls(p.read_text())
    ]
    assert not found, "\n".join(found)


def test_the_scan_catches_what_it_should() -> None:
    assert unsafe_calls("import torch\ntorch.load(str(p), map_location='cpu')")
    assert unsafe_calls("torch.load(p, weights_only=False)")
    assert not unsafe_calls("torch.load(str(p), map_location='cpu', weights_only=True)")
    assert unsafe_calls("import pickle") and unsafe_calls("from joblib import load")
    assert unsafe_calls("np.load(f, allow_pickle=True)") and not unsafe_calls("np.load(f)")
    assert unsafe_calls("torch.save(state, path)")
