"""The wire codec: openpi-client's own msgpack-numpy round-trips through it, and it refuses what openpi's
reader would accept but should not (object dtypes, short data, deep nesting, ext types)."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from openpi_client import msgpack_numpy

from raea.serve import wire
from raea.serve.wire import WireError

LIMIT = 1 << 20


def test_openpi_messages_round_trip_both_ways() -> None:
    obs = {
        "observation/exterior_image_1_left": np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3),
        "observation/joint_position": np.linspace(-1, 1, 7),
        "mask": np.array([True, False]),
        "step": np.int32(3),
        "gain": np.float32(0.5),
        "prompt": "pick up the cube",
        "nested": {"list": [1, 2.5, "x"]},
    }
    ours = wire.unpack(msgpack_numpy.packb(obs), LIMIT)
    theirs = msgpack_numpy.unpackb(wire.pack(obs))
    for got in (ours, theirs):
        assert got.keys() == obs.keys()
        for k, v in obs.items():
            if isinstance(v, np.ndarray | np.generic):
                assert got[k].dtype == v.dtype
                np.testing.assert_array_equal(got[k], v)
            else:
                assert got[k] == v
    assert wire.pack(obs) == msgpack_numpy.packb(obs)  # byte for byte the same format


def _array(dtype: str, shape: list, data: bytes) -> bytes:
    return msgpack.packb({"a": {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}})


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (_array("|O", [1], b"\x00" * 8), "not allowed"),
        (_array("|V8", [1], b"\x00" * 8), "not allowed"),
        (_array("<c8", [1], b"\x00" * 8), "not allowed"),
        (_array("<U1", [1], b"\x00" * 4), "not allowed"),
        (_array("nonsense", [1], b""), "unknown array dtype"),
        (_array("<f4", [2, 2], b"\x00" * 15), "needs 16 data bytes, got 15"),
        (_array("<f4", [-1], b""), "shape must be a list"),
        (_array("<f4", [1] * 9, b"\x00" * 4), "at most 8 sides"),
        (msgpack.packb({"a": {b"__ndarray__": True, b"data": b""}}), "exactly the fields"),
        (msgpack.packb({"a": {b"__npgeneric__": True, b"data": 300, b"dtype": "|u1"}}), "does not fit"),
        (msgpack.packb({"a": {b"__npgeneric__": True, b"data": "x", b"dtype": "<f4"}}), "must be a number"),
        (msgpack.packb({1: 2}), "not allowed for map key"),
        (msgpack.packb({b"k": 2}), "keys must be strings"),
        (msgpack.packb({"a": msgpack.ExtType(1, b"x")}), "ext type"),
        (msgpack.packb(1) + b"\x01", "bytes follow it"),
        (b"\xc1", "not valid msgpack"),
    ],
)
def test_refusals(data: bytes, message: str) -> None:
    with pytest.raises(WireError, match=message):
        wire.unpack(data, LIMIT)


def test_nesting_and_size_are_bounded() -> None:
    deep: object = 1
    for _ in range(wire.MAX_DEPTH + 1):
        deep = [deep]
    with pytest.raises(WireError, match="nested deeper"):
        wire.unpack(msgpack.packb(deep), LIMIT)
    bomb = b"\x91" * 100_000 + b"\x01"  # 100k nested lists: the decoder's stack limit, not a crash
    with pytest.raises(WireError):
        wire.unpack(bomb, LIMIT)
    with pytest.raises(WireError, match="over the limit"):
        wire.unpack(msgpack.packb(b"x" * 100), 50)


def test_decoded_arrays_are_read_only_views() -> None:
    a = wire.unpack(msgpack_numpy.packb({"a": np.ones(3, np.float32)}), LIMIT)["a"]
    assert not a.flags.writeable  # a request can never write into another's buffer


def test_pack_refuses_unsendable_values() -> None:
    with pytest.raises(TypeError, match="dtype object"):
        wire.pack({"a": np.array([object()])})
    with pytest.raises(TypeError, match="cannot send a set"):
        wire.pack({"a": {1}})
