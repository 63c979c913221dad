"""The policy server's wire format: openpi-client's msgpack-numpy scheme, decoded strictly.

openpi-client 0.1.2 (``openpi_client/msgpack_numpy.py``) sends msgpack maps whose numpy arrays are maps
``{b"__ndarray__": True, b"data": raw bytes, b"dtype": dtype.str, b"shape": [...]}`` and whose numpy
scalars are ``{b"__npgeneric__": True, b"data": value, b"dtype": dtype.str}``. :func:`pack` writes exactly
that; :func:`unpack` reads it, more strictly than openpi's own reader:

- only bool, integer and floating dtypes (never object, void, string, complex or datetime ones);
- an array's ``data`` must hold exactly ``prod(shape) * itemsize`` bytes, its shape at most
  :data:`MAX_NDIM` non-negative sides;
- msgpack ext types are refused, the message size, string/bin/array/map lengths and the nesting depth
  (:data:`MAX_DEPTH`) are bounded;
- nothing is ever unpickled.

Every refusal is a :class:`WireError` whose message says what was wrong (it goes back to the client).
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

from raea.errors import UserError

MAX_DEPTH = 16
"""Deepest nesting of maps and lists in a request (an observation dict is 2-3 deep)."""

MAX_NDIM = 8
"""Most sides of an array in a request."""

MAX_CONTAINER_LEN = 4096
"""Most entries of one map or list in a request."""

MAX_STR_LEN = 1 << 16
"""Longest string in a request (instructions, keys)."""

ALLOWED_KINDS = frozenset("biuf")
"""numpy dtype kinds a request may hold: bool, signed and unsigned integers, floats."""

_ARRAY_KEYS = frozenset({b"__ndarray__", b"data", b"dtype", b"shape"})
_SCALAR_KEYS = frozenset({b"__npgeneric__", b"data", b"dtype"})


class WireError(UserError):
    """A request that is not a well-formed openpi msgpack-numpy message; the message names the fault."""


def pack(obj: Any) -> bytes:
    """``obj`` (dicts, lists, str, numbers, numpy arrays and scalars) as openpi msgpack-numpy bytes."""
    return msgpack.packb(obj, default=_pack_default, use_bin_type=True)


def _pack_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray | np.generic) and obj.dtype.kind not in ALLOWED_KINDS:
        raise TypeError(f"cannot send numpy dtype {obj.dtype} (only bool, integer and float)")
    if isinstance(obj, np.ndarray):
        a = np.ascontiguousarray(obj)
        return {b"__ndarray__": True, b"data": a.tobytes(), b"dtype": a.dtype.str, b"shape": list(a.shape)}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot send a {type(obj).__name__}")


def unpack(data: bytes, max_bytes: int) -> Any:
    """Decodes one request of at most ``max_bytes``; :class:`WireError` for anything malformed."""
    if len(data) > max_bytes:
        raise WireError(
            f"request of {len(data)} bytes is over the limit of {max_bytes} bytes (raea serve --max-message-mb)"
        )
    try:
        obj = msgpack.unpackb(
            data,
            object_hook=_unpack_hook,
            ext_hook=_refuse_ext,
            raw=False,
            strict_map_key=True,
            max_str_len=MAX_STR_LEN,
            max_bin_len=max_bytes,
            max_array_len=MAX_CONTAINER_LEN,
            max_map_len=MAX_CONTAINER_LEN,
        )
    except WireError:
        raise
    except msgpack.ExtraData as e:
        raise WireError(f"request is not one msgpack message: {len(e.extra)} bytes follow it") from None
    except (ValueError, TypeError, msgpack.UnpackException, RecursionError) as e:
        raise WireError(f"request is not valid msgpack ({type(e).__name__}: {e})") from None
    _check_depth(obj)
    return obj


def _refuse_ext(code: int, data: bytes) -> Any:
    raise WireError(f"msgpack ext type {code} is not part of the format")


def _unpack_hook(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        return _array(obj)
    if b"__npgeneric__" in obj:
        return _scalar(obj)
    bad = [k for k in obj if not isinstance(k, str)]
    if bad:
        raise WireError(f"map keys must be strings, got {bad[0]!r}")
    return obj


def _dtype(value: Any) -> np.dtype:
    if not isinstance(value, str):
        raise WireError(f"array dtype must be a dtype string like '<f4', got {value!r}")
    try:
        dtype = np.dtype(value)
    except (TypeError, ValueError):
        raise WireError(f"unknown array dtype {value!r}") from None
    if dtype.kind not in ALLOWED_KINDS or dtype.fields is not None or dtype.subdtype is not None:
        raise WireError(f"array dtype {value!r} is not allowed (only bool, integer and float)")
    return dtype


def _array(obj: dict) -> np.ndarray:
    if set(obj) != _ARRAY_KEYS or obj[b"__ndarray__"] is not True:
        raise WireError(f"an array needs exactly the fields {sorted(k.decode() for k in _ARRAY_KEYS)}")
    dtype, shape, data = _dtype(obj[b"dtype"]), obj[b"shape"], obj[b"data"]
    if (
        not isinstance(shape, list)
        or len(shape) > MAX_NDIM
        or not all(type(s) is int and s >= 0 for s in shape)
    ):
        raise WireError(f"array shape must be a list of at most {MAX_NDIM} sides >= 0, got {shape!r}")
    if not isinstance(data, bytes):
        raise WireError(f"array data must be msgpack bin bytes, got {type(data).__name__}")
    want = math.prod(shape) * dtype.itemsize
    if len(data) != want:
        raise WireError(
            f"array of shape {tuple(shape)} and dtype {dtype.str} needs {want} data bytes, got {len(data)}"
        )
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def _scalar(obj: dict) -> np.generic:
    if set(obj) != _SCALAR_KEYS or obj[b"__npgeneric__"] is not True:
        raise WireError(f"a scalar needs exactly the fields {sorted(k.decode() for k in _SCALAR_KEYS)}")
    dtype, value = _dtype(obj[b"dtype"]), obj[b"data"]
    if type(value) not in (bool, int, float):
        raise WireError(f"scalar data must be a number, got {type(value).__name__}")
    try:
        return dtype.type(value)
    except (OverflowError, ValueError):
        raise WireError(f"scalar {value!r} does not fit dtype {dtype.str}") from None


def _check_depth(obj: Any) -> None:
    """Refuses maps and lists nested deeper than :data:`MAX_DEPTH` (iteratively: no recursion)."""
    stack: list[tuple[Any, int]] = [(obj, 1)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, dict | list):
            if depth > MAX_DEPTH:
                raise WireError(f"request is nested deeper than {MAX_DEPTH} levels")
            stack += [(v, depth + 1) for v in (item.values() if isinstance(item, dict) else item)]
